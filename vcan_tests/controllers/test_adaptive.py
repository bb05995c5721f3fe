"""The adaptive default controller's design math against references it does not use.

* the payload regressor against the rigid model's inverse dynamics with and without the mass;
* the stiffness estimator on a first-mode response integrated by scipy (and through the full chain:
  filter states that are derivatives of each other);
* the payload estimator on torques of the rigid model with another payload;
* the multilinear tables against functions they must reproduce exactly;
* the adaptive tables against the LQI and Kalman design of :mod:`controllers.damping` and
  :mod:`fivebar_hil.control.estimator` at a grid point.
"""
import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from controllers.adaptive import LowPass4, PayloadEstimator, StiffnessEstimator, TipGeometry, payload_regressor
from fivebar_hil.config import load_config
from fivebar_hil.model.rigid import RigidFiveBar

P = 0.002


def _with_payload(cfg, m):
    return dataclasses.replace(cfg, beam=dataclasses.replace(cfg.beam, payload_mass=m))


@pytest.fixture(scope="module")
def cfg():
    return load_config()


def _geometry(cfg):
    return TipGeometry(cfg.links[0].length, cfg.beam.length, cfg.gravity)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_payload_regressor_is_the_rigid_model_s_torque_per_kg(cfg, seed):
    rng = np.random.default_rng(seed)
    q = np.array([0.0, rng.uniform(0.2, 1.3), rng.uniform(1.85, 2.9)])
    qd, qdd = rng.uniform(-2, 2, 3), rng.uniform(-5, 5, 3)
    a, b = RigidFiveBar(_with_payload(cfg, 0.05)), RigidFiveBar(_with_payload(cfg, 1.05))

    def inverse(m):
        return m.mass_matrix(q[1], q[2]) @ qdd + np.asarray(m.coriolis(q.tolist(), qd.tolist())) \
            + np.asarray(m.gravity(q[1], q[2]))

    y = payload_regressor(_geometry(cfg), q[1], q[2], *qd, *qdd)
    np.testing.assert_allclose(y, inverse(b) - inverse(a), rtol=1e-9, atol=1e-9)


def test_low_pass_states_are_the_output_and_its_derivatives():
    f = LowPass4(10.0, P)
    t = np.arange(0, 2, P)
    u = np.sin(2 * np.pi * 3 * t) + 0.5 * np.sin(2 * np.pi * 0.7 * t)
    out = np.array([f.step(v) for v in u])
    y, yd, ydd = out.T
    k = slice(300, -3)
    np.testing.assert_allclose(yd[k], np.gradient(y, P)[k], rtol=0, atol=2e-3 * np.max(np.abs(yd)))
    np.testing.assert_allclose(ydd[k], np.gradient(yd, P)[k], rtol=0, atol=2e-3 * np.max(np.abs(ydd)))
    g = LowPass4(10.0, P)
    for _ in range(2000):
        last = g.step(1.0)
    assert last[0] == pytest.approx(1.0, abs=1e-9)          # unit gain at DC


@pytest.mark.parametrize("scale", [0.7, 1.0, 1.35])
def test_stiffness_estimator_finds_the_scale_of_a_first_mode_response(scale):
    """A mode e'' + 2 z w e' + w^2 e = -beta q1'' driven by a quintic move of q1 (scipy), w^2 = scale w0^2."""
    w0, beta, zeta, T, D = 2 * np.pi * 3.0, 0.01, 0.005, 1.0, 1.5
    w = w0 * math.sqrt(scale)

    def qdd(t):
        s = min(max(t / T, 0.0), 1.0)
        return D / T ** 2 * 60 * s * (1 - s) * (1 - 2 * s) if t < T else 0.0

    def q1(t):
        s = min(max(t / T, 0.0), 1.0)
        return D * s ** 3 * (10 - 15 * s + 6 * s * s)

    sol = solve_ivp(lambda t, x: [x[1], -w * w * x[0] - 2 * zeta * w * x[1] - beta * qdd(t)], [0, 2], [0, 0],
                    max_step=1e-4, dense_output=True, rtol=1e-10, atol=1e-14)
    est = StiffnessEstimator(P, min_strain=1e-9, min_information=1e-12)
    for t in np.arange(0, 2, P):
        est.update(float(sol.sol(t)[0]), q1(t), beta, 0.0, 0.0, w0, zeta)
    assert est.identified
    assert est.scale == pytest.approx(scale, rel=1e-3)
    assert est.omega2 == pytest.approx(w * w, rel=1e-3)     # the frequency the strain showed, kept


def test_payload_estimator_finds_a_tip_mass_from_joint_torques(cfg):
    """Torques of the rigid model with 0.3 kg at the tip, the estimator's model at 0.05 kg: 0.3 kg, quickly."""
    true, model = RigidFiveBar(_with_payload(cfg, 0.3)), RigidFiveBar(_with_payload(cfg, 0.05))
    est = PayloadEstimator(_geometry(cfg), P, 0.05)
    t = np.arange(0, 1.0, P)
    m_hist = []
    for tk in t:
        q = np.array([0.5 * tk, 0.8 - 0.2 * tk * tk, 2.3 + 0.1 * math.sin(3 * tk)])
        qd = np.array([0.5, -0.4 * tk, 0.3 * math.cos(3 * tk)])
        qdd = np.array([0.0, -0.4, -0.9 * math.sin(3 * tk)])
        est.acceleration(tuple(qd))
        est.qdd = tuple(qdd)                     # the exact acceleration (the difference lags it by P/2)

        def inv(m, q=q, qd=qd, qdd=qdd):
            return m.mass_matrix(q[1], q[2]) @ qdd + np.asarray(m.coriolis(q.tolist(), qd.tolist())) \
                + np.asarray(m.gravity(q[1], q[2]))

        ta, tm = inv(true), inv(model)
        m_hist.append(est.update(tuple(q), tuple(qd), (ta[1], ta[2]), (tm[1], tm[2])))
    assert m_hist[int(0.15 / P)] == pytest.approx(0.3, abs=2e-3)
    assert max(abs(m - 0.3) for m in m_hist[int(0.3 / P):]) < 1e-3


def test_multibank_reproduces_a_multilinear_function():
    from fivebar_hil.control.adaptive import MultiBank

    axes = [[0.0, 0.3, 1.0], [1.0, 2.0], [-1.0, 0.0, 0.5, 2.0]]
    g = np.meshgrid(*axes, indexing="ij")
    f = 1.0 + 2 * g[0] - 3 * g[1] + 0.5 * g[2] + g[0] * g[1] * g[2]          # linear along each axis
    bank = MultiBank(axes, {"f": f, "v": np.stack([f, -f], axis=-1)})
    for x in [(0.1, 1.5, -0.3), (0.9, 1.01, 1.9), (0.3, 2.0, 0.0)]:
        want = 1.0 + 2 * x[0] - 3 * x[1] + 0.5 * x[2] + x[0] * x[1] * x[2]
        out = bank.at(*x)
        assert float(out["f"]) == pytest.approx(want)
        np.testing.assert_allclose(out["v"], [want, -want])


def test_adaptive_tables_hold_the_lqi_and_kalman_design_at_their_grid_points(cfg):
    """A grid point of the tables equals :func:`controllers.damping.lqi_gain` and the steady-state Kalman gain
    of that plant's joint-1 model (payload and EI of the point)."""
    from controllers.adaptive import AdaptiveDampedController
    from controllers.damping import lqi_gain
    from fivebar_hil.control.adaptive import design_adaptive
    from fivebar_hil.control.design import default_grid, joint1_model, noise_model
    from fivebar_hil.control.estimator import steady_state_gain
    from fivebar_hil.model.beam import modes_for
    from fivebar_hil.model.flexible import FlexibleFiveBar
    from fivebar_hil.model.joint1 import discretise

    weights = AdaptiveDampedController.adaptive_weights
    ad = design_adaptive(cfg, weights=weights)
    ip, js, i2, i3 = 3, 4, 1, 3
    p, s = ad.payloads[ip], ad.stiffness[js]
    grid = default_grid(cfg)
    q2, q3 = float(grid.q2[i2]), float(grid.q3[i3])
    plant = dataclasses.replace(cfg, beam=dataclasses.replace(cfg.beam, payload_mass=p,
                                                              youngs_modulus=cfg.beam.youngs_modulus * s))
    m = joint1_model(plant, q2, q3, modes_for(plant.beam), FlexibleFiveBar(plant, simplified=True))
    d = discretise(m, ad.period, delay=True)
    k, ki = lqi_gain(d, weights)
    nz = noise_model(cfg)
    gain, _ = steady_state_gain(d, nz.process_cov(d, np.linalg.inv(m.mass)[:, 0]), nz.measurement_cov())
    w1 = -math.sqrt(m.stiffness[1, 1] / s)
    row = ad.bank.at(w1, math.sqrt(s), q2, q3)
    np.testing.assert_allclose(row["k"], k[0], rtol=1e-6)
    assert float(row["ki"][0]) == pytest.approx(ki, rel=1e-6)
    np.testing.assert_allclose(row["gain"], gain, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(row["ad"], d.ad, rtol=1e-9, atol=1e-12)


def test_tables_first_frequency_is_the_strip_s_and_payload_of_inverts_it(cfg):
    """:meth:`AdaptiveTables.first_frequency` at a grid payload is the clamped strip's first mode with that tip body
    (:func:`modes_for`, the beam's own solution); :meth:`payload_of` gives the payload back, between grid points
    too, and clamps outside the tables' range."""
    from controllers.adaptive import AdaptiveDampedController
    from fivebar_hil.control.adaptive import AdaptiveTables, design_adaptive
    from fivebar_hil.control.design import design_loop
    from fivebar_hil.model.beam import modes_for

    ad = design_adaptive(cfg, weights=AdaptiveDampedController.adaptive_weights)
    t = AdaptiveTables(ad, design_loop(cfg))
    for p in (ad.payloads[0], ad.payloads[2], ad.payloads[-1]):
        w = float(modes_for(dataclasses.replace(cfg.beam, payload_mass=float(p))).omega[0])
        assert t.first_frequency(float(p)) == pytest.approx(w, rel=1e-3)
    for p in (0.0, 0.004, 0.02, 0.2, 0.47):
        assert t.payload_of(t.first_frequency(p)) == pytest.approx(p, abs=1e-9)
    assert t.payload_of(10 * t.first_frequency(0.0)) == ad.payloads[0]
    assert t.payload_of(0.1 * t.first_frequency(float(ad.payloads[-1]))) == ad.payloads[-1]
