"""The tip-body change of :mod:`fivebar_hil.model.payload`, checked against bookkeeping it does not use.

The mapping itself uses the new model's mass matrix and the tip kinematics; the checks use each model's
own mass matrix and kinetic energy (momentum of the joints conserved in a grip, energy carried away in a
release) and the deflection field itself (positions continuous).
"""
import dataclasses

import numpy as np
import pytest

from fivebar_hil.config import load_config
from fivebar_hil.model.beam import modes_for
from fivebar_hil.model.flexible import FlexibleFiveBar
from fivebar_hil.model.payload import map_payload_change, part_mass_matrix, projection


def _with_tip(cfg, mass, inertia=None):
    beam = dataclasses.replace(cfg.beam, payload_mass=mass,
                               payload_inertia=cfg.beam.payload_inertia if inertia is None else inertia)
    return dataclasses.replace(cfg, beam=beam)


@pytest.fixture(scope="module")
def cfgs():
    cfg = load_config()
    return _with_tip(cfg, 0.05), _with_tip(cfg, 0.35, 2.0e-6 + 4e-5)


def _state(seed=0):
    rng = np.random.default_rng(seed)
    q = np.array([0.3, 0.7, 2.3, 0.0, 0.0, 0.0])
    q[3:] = 1e-3 * rng.standard_normal(3) * np.array([1.0, 0.2, 0.05])
    qd = np.concatenate([rng.uniform(-1.5, 1.5, 3), 0.05 * rng.standard_normal(3) * np.array([1.0, 0.3, 0.1])])
    return np.concatenate([q, qd])


def _kinetic(model, x):
    n = model.n
    return 0.5 * float(x[n:] @ model.mass_matrix(x[:n]) @ x[n:])


def test_projection_onto_the_same_modes_is_the_identity(cfgs):
    m = modes_for(cfgs[0].beam)
    np.testing.assert_allclose(projection(m, m), np.eye(m.n_modes), atol=1e-9)


def test_the_deflection_field_is_continuous(cfgs):
    old, new = cfgs
    x = _state(1)
    y = np.asarray(map_payload_change(old, new, x))
    mo, mn = modes_for(old.beam), modes_for(new.beam)
    a = np.linspace(0.0, old.beam.length, 41)
    w_old = x[3:6] @ mo.phi(a)
    w_new = y[3:6] @ mn.phi(a)
    assert np.max(np.abs(w_new - w_old)) < 0.02 * np.max(np.abs(w_old))       # 3 modes: truncation only
    assert abs((y[3:6] @ mn.tip) - (x[3:6] @ mo.tip)) < 0.02 * abs(x[3:6] @ mo.tip)
    np.testing.assert_array_equal(y[:3], x[:3])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_grip_at_rest_conserves_the_joints_momenta_and_dissipates(cfgs, seed):
    old, new = cfgs
    x = _state(seed)
    y = np.asarray(map_payload_change(old, new, x))
    mo, mn = FlexibleFiveBar(old), FlexibleFiveBar(new)
    p_before = (mo.mass_matrix(x[:6]) @ x[6:])[:3]
    p_after = (mn.mass_matrix(y[:6]) @ y[6:])[:3]
    np.testing.assert_allclose(p_after, p_before, rtol=2e-3, atol=1e-6)
    assert _kinetic(mn, y) < _kinetic(mo, x)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_release_carries_away_the_part_s_kinetic_energy(cfgs, seed):
    heavy, light = cfgs[1], cfgs[0]
    x = _state(seed)
    y = np.asarray(map_payload_change(heavy, light, x))
    mh, ml = FlexibleFiveBar(heavy), FlexibleFiveBar(light)
    n = mh.n
    # the part's kinetic energy from the heavy model's tip kinematics (finite differences along qd)
    h = 1e-6
    v_tip = (mh.tip_position(x[:n] + h * x[n:]) - mh.tip_position(x[:n] - h * x[n:])) / (2 * h)
    w_b = x[n] * np.cos(x[2]) - float(mh.modes.tip_slope @ x[n + 3:])
    dm = heavy.beam.payload_mass - light.beam.payload_mass
    dj = heavy.beam.payload_inertia - light.beam.payload_inertia
    t_part = 0.5 * dm * float(v_tip @ v_tip) + 0.5 * dj * w_b ** 2
    assert _kinetic(ml, y) == pytest.approx(_kinetic(mh, x) - t_part, rel=5e-3)
    np.testing.assert_array_equal(y[n:n + 3], x[n:n + 3])          # the joints keep their rates


def test_part_mass_matrix_is_the_tip_mass_share_of_the_joint_block(cfgs):
    """At zero deflection the joint block of the mass matrix does not depend on the modal basis: the part's
    share computed from the tip kinematics equals the difference of the two models' joint blocks."""
    old, new = cfgs
    mo, mn = FlexibleFiveBar(old), FlexibleFiveBar(new)
    q = np.array([0.2, 0.6, 2.4, 0.0, 0.0, 0.0])
    dm = new.beam.payload_mass - old.beam.payload_mass
    dj = new.beam.payload_inertia - old.beam.payload_inertia
    share = part_mass_matrix(mn, q, dm, dj)[:3, :3]
    diff = mn.mass_matrix(q)[:3, :3] - mo.mass_matrix(q)[:3, :3]
    np.testing.assert_allclose(share, diff, rtol=1e-6, atol=1e-9)


def test_grip_then_release_keeps_the_positions(cfgs):
    old, new = cfgs
    x = _state(3)
    back = np.asarray(map_payload_change(new, old, map_payload_change(old, new, x)))
    np.testing.assert_allclose(back[:6], x[:6], atol=2e-3 * np.max(np.abs(x[3:6])))
