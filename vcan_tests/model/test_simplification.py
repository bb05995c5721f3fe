"""The simplified model is eqs. 29-32, and the orders of magnitude of docs/simplification.md."""
from __future__ import annotations

import math

import numpy as np
import pytest

from fivebar_hil.config import load_config
from fivebar_hil.model.flexible import FlexibleFiveBar
from fivebar_hil.model.rigid import RigidFiveBar
from fivebar_hil.model.simplification import NEAR_VERTICAL, PICK_AND_PLACE, compare_responses, near_vertical_study


@pytest.fixture(scope="module")
def cfg():
    return load_config()


def dM11(rigid, q2, q3, eps=1e-6):
    return ((rigid.mass_matrix(q2 + eps, q3)[0, 0] - rigid.mass_matrix(q2 - eps, q3)[0, 0]) / (2 * eps),
            (rigid.mass_matrix(q2, q3 + eps)[0, 0] - rigid.mass_matrix(q2, q3 - eps)[0, 0]) / (2 * eps))


def test_models_are_eqs_29_to_32(cfg):
    """Equations written out by hand (our sign of w = minus the paper's) for the decoupled robot."""
    simp = FlexibleFiveBar(cfg, 3, simplified=True, friction=False, damping=False)
    full = FlexibleFiveBar(cfg, 3, friction=False, damping=False)
    rigid = RigidFiveBar(cfg)
    m = simp.modes
    c0, gamma = m.int_rho_phi, m.gamma
    jp = cfg.beam.payload_inertia
    d1 = gamma - jp * m.tip_slope
    l1 = cfg.links[0].length
    rng = np.random.default_rng(5)
    for _ in range(10):
        q = np.r_[rng.uniform(-3, 3, 3), rng.normal(0, 0.01, 3)]
        qd = np.r_[rng.normal(0, 2, 3), rng.normal(0, 0.2, 3)]
        q1d, q2d, q3d = qd[:3]
        s2, c2, s3, c3 = math.sin(q[1]), math.cos(q[1]), math.sin(q[2]), math.cos(q[2])
        eta, etad = q[3:], qd[3:]
        xi2, xi3 = dM11(rigid, q[1], q[2])
        g = rigid.gravity(q[1], q[2])
        b = l1 * c2 * c0 - c3 * gamma
        M = np.eye(6)
        M[:3, :3] = rigid.mass_matrix(q[1], q[2])
        M[0, 3:] = M[3:, 0] = b
        np.testing.assert_allclose(simp.mass_matrix(q), M, rtol=1e-12, atol=1e-15)
        h = np.r_[(xi2 * q2d + xi3 * q3d) * q1d - l1 * s2 * q2d * (c0 @ etad) + s3 * q3d * (gamma @ etad),
                  -0.5 * xi2 * q1d ** 2 + l1 * s2 * q1d * (c0 @ etad) + g[1],
                  -0.5 * xi3 * q1d ** 2 - s3 * q1d * (gamma @ etad) + g[2],
                  -l1 * s2 * q1d * q2d * c0 + s3 * q1d * q3d * gamma + m.omega ** 2 * eta]
        np.testing.assert_allclose(simp.forces(q, qd), h, rtol=1e-6, atol=1e-8)
        # the full mode equations: the whole Coriolis forcing and the centrifugal term
        he = (-2 * l1 * s2 * q1d * q2d * c0 + s3 * q1d * q3d * (gamma + d1)
              - q1d ** 2 * (eta - jp * m.tip_slope * (m.tip_slope @ eta)) + m.omega ** 2 * eta)
        np.testing.assert_allclose(full.forces(q, qd)[3:], he, rtol=1e-10, atol=1e-12)


def test_pick_and_place_stays_within_limits(cfg):
    mv = PICK_AND_PLACE
    ts = np.linspace(0, mv.t_end, 401)
    ref = np.array([np.r_[mv.reference(t)[0], mv.reference(t)[1]] for t in ts])
    for k, j in enumerate(cfg.joints):
        assert j.position_min <= ref[:, k].min() and ref[:, k].max() <= j.position_max
        assert np.max(np.abs(ref[:, 3 + k])) < j.velocity_max
    assert mv.end[0] - mv.start[0] == pytest.approx(math.pi / 2)
    assert mv.duration == 1.0


@pytest.fixture(scope="module")
def pick_and_place(cfg):
    return compare_responses(cfg, PICK_AND_PLACE, hybrid=True)


def test_joint_equations_dropped_terms_are_small(pick_and_place):
    _, t = pick_and_place
    m11 = t["q1: M11 q1dd (kept)"]
    for k in ("q1: M12 q2dd (dropped)", "q1: M13 q3dd (dropped)", "q1: rho int w^2 q1dd (dropped)",
              "q1: Coriolis of the dropped terms"):
        assert t[k] < 1e-2 * m11, k
    for j in ("q2", "q3"):
        inertial = t[f"{j}: M{j[1]}{j[1]} {j}dd (kept)"]
        grav = t[f"{j}: gravity (kept)"]
        dropped = [v for k, v in t.items() if k.startswith(j) and ("dropped" in k)]
        assert dropped and max(dropped) < 0.05 * inertial and max(dropped) < 0.02 * grav
    # the Coriolis terms 33-34 that the simplified model keeps are just as small
    assert t["q2: eq. 33 term q1d l1 sin q2 int rho wdot (kept)"] < 0.05 * t["q2: M22 q2dd (kept)"]
    assert t["q3: eq. 34 term -q1d sin q3 int rho a wdot (kept)"] < 0.05 * t["q3: M33 q3dd (kept)"]
    # ... while the coupling term is not
    assert t["q1: coupling sum b_i eta_i_dd (kept)"] > 0.05 * m11


def test_mode_equations_lose_half_the_coriolis_forcing(pick_and_place):
    cmp, t = pick_and_place
    kept, dropped = t["modes: Coriolis forcing of eq. 32 (kept)"], t["modes: dropped Coriolis forcing"]
    assert dropped == pytest.approx(kept, rel=0.05)
    assert 0.1 < dropped / t["modes: coupling b q1dd (kept)"] < 0.5
    assert t["modes: dropped centrifugal -q1d^2 eta"] < 0.05 * dropped
    # the response: a difference of order 10 % of the deflection, from the mode equations
    assert 2e-3 < cmp.tip_max_full < 5e-2
    rel = cmp.diff_rms_same_torques / cmp.tip_rms_full
    assert 0.05 < rel < 0.5
    assert cmp.diff_rms_closed_loop / cmp.tip_rms_full == pytest.approx(rel, rel=0.3)
    assert cmp.diff_rms_hybrid < 0.1 * cmp.diff_rms_same_torques
    assert cmp.joint_drift_same_torques < 0.05


def test_near_vertical_coupling_vanishes_and_error_grows(cfg):
    rows = near_vertical_study(cfg)
    assert [r["name"] for r in rows] == [n for n, _, _ in NEAR_VERTICAL]
    coupling = [r["coupling"] for r in rows]
    ratio = [r["dropped"] / r["coupling"] for r in rows]
    rel = [r["diff_rms"] / r["tip_rms"] for r in rows]
    assert all(a > b for a, b in zip(coupling, coupling[1:]))
    assert all(a < b for a, b in zip(ratio, ratio[1:]))
    assert ratio[-1] > 20 * ratio[0]
    assert rel[0] < 0.1 and rel[-1] > 5 * rel[0]
    # straight up: the strip on the q1 axis, no coupling at all
    full = FlexibleFiveBar(cfg, 3)
    q = np.zeros(6)
    q[1] = q[2] = math.pi / 2
    assert np.max(np.abs(full.mass_matrix(q)[0, 3:])) < 1e-12
    # link 4 vertical alone keeps the translational part l1 cos q2 c0
    q[1] = 0.75
    np.testing.assert_allclose(full.mass_matrix(q)[0, 3:], cfg.links[0].length * math.cos(0.75)
                               * full.modes.int_rho_phi, rtol=1e-12, atol=1e-15)
