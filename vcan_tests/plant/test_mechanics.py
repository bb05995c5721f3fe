"""The plant's mechanics and sensor models, against independent references."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import scipy.linalg

from fivebar_hil.config import load_config
from fivebar_hil.devices import gauge_scaling, joint_scaling
from fivebar_hil.model.beam import modes_for
from fivebar_hil.model.single_link import single_link_matrices
from fivebar_hil.plant.physics import (
    OSC_H_MAX,
    REAL_H_MAX,
    FiveBarMechanics,
    SingleLinkMechanics,
    make_mechanics,
    substeps_for,
)
from fivebar_hil.plant.sensors import Encoder, StrainGauge, TorqueStage

SINGLE = load_config("single_link")
FIVEBAR = load_config("fivebar")
DT = SINGLE.bus.period


def frictionless(cfg):
    return dataclasses.replace(cfg, joints=tuple(dataclasses.replace(j, viscous=0.0, coulomb=0.0)
                                                 for j in cfg.joints))


def zoh_reference(cfg, dt):
    """Exact zero-order-hold discretisation (matrix exponential) of the linear single link."""
    modes = modes_for(cfg.beam)
    M, K, B = single_link_matrices(modes, cfg.joints[0].hub_inertia)
    n = M.shape[0]
    D = np.diag(np.r_[0.0, 2 * cfg.beam.damping_ratio * modes.omega])
    mi = np.linalg.inv(M)
    A = np.block([[np.zeros((n, n)), np.eye(n)], [-mi @ K, -mi @ D]])
    big = np.zeros((2 * n + 1, 2 * n + 1))
    big[:2 * n, :2 * n] = A
    big[:2 * n, 2 * n] = np.r_[np.zeros(n), mi @ B]
    e = scipy.linalg.expm(big * dt)
    return e[:2 * n, :2 * n], e[:2 * n, 2 * n], modes, n


def test_single_link_rk4_matches_the_exact_discretisation():
    cfg = frictionless(SINGLE)
    m = SingleLinkMechanics(cfg)
    phi, gam, modes, n = zoh_reference(cfg, DT)
    gauge = modes.surface_strain(cfg.beam.gauge_position, cfg.beam.thickness)
    torque = 0.3 * np.sign(np.sin((np.arange(500) + 0.5) * DT * 2 * np.pi * 3))     # 3 Hz square wave
    x = np.zeros(2 * n)
    th, th_ref, st, st_ref = [], [], [], []
    for T in torque:
        m.step(np.array([T]), DT)
        x = phi @ x + gam * T
        th.append(m.q[0]), th_ref.append(x[0]), st.append(m.root_strain), st_ref.append(gauge @ x[1:n])
    th, th_ref, st, st_ref = map(np.array, (th, th_ref, st, st_ref))
    assert np.max(np.abs(th - th_ref)) < 1e-6 * np.max(np.abs(th_ref))
    assert np.max(np.abs(st - st_ref)) < 3e-4 * np.max(np.abs(st_ref))
    assert m.t == pytest.approx(500 * DT)


def test_single_link_angular_momentum_is_the_torque_impulse():
    """Without friction dL/dt = T exactly, L = (I_h + I_b) theta' + gamma . eta' (damping is internal)."""
    cfg = frictionless(SINGLE)
    m = SingleLinkMechanics(cfg)
    modes = m.modes
    impulse = 0.0
    rng = np.random.default_rng(3)
    for _ in range(200):
        T = rng.uniform(-0.5, 0.5)
        m.step(np.array([T]), DT)
        impulse += T * DT
    x = m.state
    n = m.n
    L = (cfg.joints[0].hub_inertia + modes.inertia_about_root) * x[n] + modes.gamma @ x[n + 1:]
    assert L == pytest.approx(impulse, rel=1e-9, abs=1e-12)


def test_single_link_friction_stops_it_and_strain_sign():
    m = SingleLinkMechanics(SINGLE)
    m.step(np.array([0.2]), DT)
    m.step(np.array([0.2]), DT)
    # the strip lags behind the accelerating hub: w < 0, w'' < 0 at the root, so the gauge side is compressed
    assert m.qd[0] > 0 and m.tip_deflection < 0 and m.root_strain < 0
    for _ in range(1500):
        m.step(np.array([0.0]), DT)
    assert abs(m.qd[0]) < 1e-3                  # Coulomb + viscous friction brought the hub to rest


def test_fivebar_energy_is_conserved_without_losses():
    m = FiveBarMechanics(FIVEBAR, friction=False, damping=False)
    e0 = sum(m.model.energy(m.state))
    for _ in range(250):
        m.step(np.array([0.0, 0.0, 0.0]), DT)
    kin, pot = m.model.energy(m.state)
    assert kin > 0.1                            # it did fall
    assert abs(kin + pot - e0) < 1e-8 * kin


def test_fivebar_mechanics_outputs_are_the_models():
    m = make_mechanics(FIVEBAR)
    assert isinstance(m, FiveBarMechanics) and m.n_joints == 3
    for _ in range(20):
        m.step(np.array([1.0, 0.0, 0.0]), DT)
    q = m.state[:m.n]
    assert m.tip_deflection == m.model.tip_deflection(q) != 0
    assert m.root_strain == pytest.approx(float(m.model.strain(q, FIVEBAR.beam.gauge_position)))
    assert list(m.q) == list(q[:3])
    with pytest.raises(ValueError):
        m.step(np.array([math.nan, 0.0, 0.0]), DT)


def test_substeps_bound_the_step():
    for rates in ((1.0, 0.0), (250.0, 3000.0), (726.0, 995.0), (614.0, 1333.0), (5e4, 10.0)):
        for dt in (1e-3, 2e-3, 1e-2):
            n = substeps_for(rates, dt)
            h = dt / n
            assert rates[0] * h <= OSC_H_MAX and rates[1] * h <= REAL_H_MAX
            if n > 1:
                h1 = dt / (n - 1)
                assert rates[0] * h1 > OSC_H_MAX or rates[1] * h1 > REAL_H_MAX


def reference_rates(f, x, n_tau: int = 3) -> tuple[float, float]:
    """The (oscillatory, real) rates written here: the Jacobian of the right-hand side by Richardson-extrapolated
    central differences (steps h and 2h, fourth order), its eigenvalues split into complex pairs and real ones."""
    x0 = np.asarray(x, float)
    zero = (0.0,) * n_tau

    def central(j: int, h: float) -> np.ndarray:
        e = np.zeros_like(x0)
        e[j] = h
        return (np.asarray(f((x0 + e).tolist(), *zero)) - np.asarray(f((x0 - e).tolist(), *zero))) / (2 * h)

    cols = []
    for j in range(len(x0)):
        h = 5e-7 * max(1.0, abs(x0[j]))
        cols.append((4 * central(j, h) - central(j, 2 * h)) / 3)
    ev = np.linalg.eigvals(np.column_stack(cols))
    pair = np.abs(ev.imag) > 1e-3 * np.abs(ev)
    return max((abs(v) for v in ev[pair]), default=0.0), max((abs(v) for v in ev[~pair]), default=0.0)


@pytest.mark.parametrize("cfg", [SINGLE, FIVEBAR], ids=["single_link", "fivebar"])
def test_rates_are_the_modes_and_the_friction(cfg):
    m = make_mechanics(cfg)
    osc, real = m.rates
    # against a Jacobian and an eigenvalue split of the test's own (not jacobian_rates again, which m.rates is):
    # catches a wrong difference quotient, column or eigenvalue classification in jacobian_rates
    assert reference_rates(m._f, m.state.tolist()) == pytest.approx((osc, real), rel=1e-4)
    if cfg.kind == "single_link":
        # the oscillatory rate is the free link's highest natural frequency (exact eigenproblem K v = w^2 M v)
        modes = modes_for(cfg.beam)
        M, K, _ = single_link_matrices(modes, cfg.joints[0].hub_inertia)
        w_max = math.sqrt(max(scipy.linalg.eigh(K, M, eigvals_only=True)))
        assert osc == pytest.approx(w_max, rel=5e-3)     # shifted a little by damping and friction
        # the real rate: the friction slope at rest over the link's inertia (Schur complement of M)
        s = 1.0 / np.linalg.inv(M)[0, 0]
        slope = cfg.joints[0].viscous + cfg.joints[0].coulomb / 1e-3
        assert real == pytest.approx(slope / s, rel=1e-2)
    else:
        # above the strip's highest clamped mode (the linkage only adds to it), below twice it
        w3 = modes_for(cfg.beam).omega[-1]
        assert w3 < osc < 2 * w3
    n = m.substeps(cfg.bus.period)
    assert osc * cfg.bus.period / n <= OSC_H_MAX


def test_encoder_and_torque_stage():
    s = joint_scaling(SINGLE.drives[0])
    enc = Encoder(s)
    inc = 2 * math.pi / (s.encoder_increments * s.gear_ratio)
    assert enc.position(10.4 * inc) == 10 and enc.position(-10.6 * inc) == -11
    assert enc.velocity(123.4 * inc) == 123
    assert TorqueStage.command(500, 2000) == (500, False)
    assert TorqueStage.command(2500, 2000) == (2000, True)
    assert TorqueStage.command(-32768, 2000) == (-2000, True)
    assert TorqueStage.command(30000, 65535) == (30000, False)
    assert TorqueStage(s).to_si(1000) == pytest.approx(s.rated_torque * s.gear_ratio)


def test_strain_gauge_noise_and_saturation():
    p = SINGLE.gauge
    scale = gauge_scaling(p)
    g = StrainGauge(scale, p.noise_std, np.random.default_rng(11))
    strain = 1000 * p.strain_per_count
    counts = np.array([g.sample(strain) for _ in range(20000)])
    assert abs(counts.mean() - 1000) < 0.1
    # rounding adds 1/12 count^2 of variance to the noise
    expect = math.sqrt((p.noise_std / p.strain_per_count) ** 2 + 1 / 12)
    assert counts.std() == pytest.approx(expect, rel=0.03)
    assert g.sample(1.0) == scale.count_max and g.saturated(scale.count_max)
    assert g.sample(-1.0) == scale.count_min
    quiet = StrainGauge(scale, 0.0, np.random.default_rng(0))
    assert quiet.sample(-2.4 * p.strain_per_count) == -2
