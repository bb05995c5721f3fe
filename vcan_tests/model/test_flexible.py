"""5-bar linkage with the flexible link 4: mass matrix against a kinetic energy computed from the
geometry by quadrature, forces against Christoffel symbols and the potential, energy conservation,
the rigid limit, the single-link limit (BeamModes eigenproblem and a finite-element beam),
the fast kernels against the dense equations, outputs."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from fivebar_hil.config import load_config
from fivebar_hil.model import derive
from fivebar_hil.model.beam import modes_for
from fivebar_hil.model.flexible import FlexibleFiveBar
from fivebar_hil.model.integrate import simulate, step_rk4
from fivebar_hil.model.rigid import RigidFiveBar
from vcan_tests import smoke


@pytest.fixture(scope="module")
def cfg():
    return load_config()


@pytest.fixture(scope="module")
def coupled_cfg(cfg):
    """Not decoupled (link 3's CoG moved) and no gravity-free shortcuts: every term is active."""
    links = list(cfg.links)
    links[2] = dataclasses.replace(links[2], com=0.15)
    return dataclasses.replace(cfg, links=tuple(links))


def random_state(rng, n_modes, scale=0.01):
    q = np.r_[rng.uniform(-math.pi, math.pi, 3), rng.normal(0, scale, n_modes)]
    qd = np.r_[rng.normal(0, 1.5, 3), rng.normal(0, 20 * scale, n_modes)]
    return q, qd


# --------------------------------------------------------------------------- independent kinetic energy

def _rot_y(psi):
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def geometry(cfg, modes, q):
    """Bodies of the linkage at q: [(CoG or points (3, m), rotation or None)], strip points, tip frame."""
    L, b = cfg.links, cfg.beam
    q1, q2, q3 = q[:3]
    eta = q[3:]
    er = np.array([math.cos(q1), math.sin(q1), 0.0])
    et = np.array([-math.sin(q1), math.cos(q1), 0.0])
    ez = np.array([0.0, 0.0, 1.0])

    def u(t):
        return math.cos(t) * er + math.sin(t) * ez

    def frame(t):                          # columns: plane normal, in-plane normal, link axis
        return np.column_stack([et, -math.sin(t) * er + math.cos(t) * ez, u(t)])

    A = L[0].length * u(q2)
    links = [(L[0].com * u(q2), frame(q2)), (L[1].com * u(q3), frame(q3)),
             (L[1].length * u(q3) + L[2].com * u(q2), frame(q2)), (A - L[3].com * u(q3), frame(q3))]
    x, _ = modes.quadrature()
    w = eta @ modes.phi(x)
    strip = A[:, None] - np.outer(u(q3), x) + np.outer(et, w)
    tip = A - b.length * u(q3) + (eta @ modes.tip) * et
    tip_frame = frame(q3) @ _rot_y(-(eta @ modes.tip_slope))
    return links, strip, tip, tip_frame


def kinetic_energy(cfg, modes, q, qd, eps=1e-6):
    """Kinetic energy (J) of all bodies, velocities by central differences along qd."""
    L, b = cfg.links, cfg.beam
    gp, gm = geometry(cfg, modes, q + eps * qd), geometry(cfg, modes, q - eps * qd)
    g0 = geometry(cfg, modes, q)

    def vel(a, c):
        return (a - c) / (2 * eps)

    def omega(Rp, Rm, R):
        Om = R.T @ vel(Rp, Rm)
        return np.array([Om[2, 1], Om[0, 2], Om[1, 0]])

    ke = 0.0
    for k in range(4):
        v = vel(gp[0][k][0], gm[0][k][0])
        om = omega(gp[0][k][1], gm[0][k][1], g0[0][k][1])
        ke += 0.5 * L[k].mass * v @ v + 0.5 * np.dot(L[k].inertia, om ** 2)
    _, wq = modes.quadrature()
    vs = vel(gp[1], gm[1])
    ke += 0.5 * b.rho * np.sum(wq * np.sum(vs * vs, axis=0))
    ms = b.rho * b.length
    om4 = omega(gp[0][3][1], gm[0][3][1], g0[0][3][1])
    ke += 0.5 * np.dot([ms * b.width ** 2 / 12, ms * b.thickness ** 2 / 12,
                        ms * (b.width ** 2 + b.thickness ** 2) / 12], om4 ** 2)
    vt = vel(gp[2], gm[2])
    ke += 0.5 * b.payload_mass * vt @ vt
    ke += 0.5 * b.payload_inertia * omega(gp[3], gm[3], g0[3])[1] ** 2
    ke += 0.5 * sum(j.hub_inertia * v ** 2 for j, v in zip(cfg.joints, qd[:3]))
    return ke


def test_kinetic_energy_matches_geometry(coupled_cfg):
    rng = np.random.default_rng(11)
    model = FlexibleFiveBar(coupled_cfg, 4)
    for _ in range(12):
        q, qd = random_state(rng, 4, scale=0.02)
        ke = 0.5 * qd @ model.mass_matrix(q) @ qd
        assert ke == pytest.approx(kinetic_energy(coupled_cfg, model.modes, q, qd), rel=1e-8)


def test_simplified_mass_matrix_drops_m12_m13_and_int_w2(coupled_cfg):
    rng = np.random.default_rng(12)
    full = FlexibleFiveBar(coupled_cfg, 3)
    simp = FlexibleFiveBar(coupled_cfg, 3, simplified=True)
    V = full.mode_vectors
    jp = coupled_cfg.beam.payload_inertia
    l1 = coupled_cfg.links[0].length
    for _ in range(10):
        q, _ = random_state(rng, 3, scale=0.03)
        Mf, Ms = full.mass_matrix(q), simp.mass_matrix(q)
        eta = q[3:]
        W0, W1, S = V @ eta
        int_w2 = eta @ eta - jp * S ** 2
        # eqs. 25-27 (our sign of w): M12 = l1 sin q2 int w dmu, M13 = -sin q3 int a w dmu
        assert Mf[0, 1] == pytest.approx(l1 * math.sin(q[1]) * W0, rel=1e-12)
        assert Mf[0, 2] == pytest.approx(-math.sin(q[2]) * W1, rel=1e-12)
        assert Ms[0, 1] == 0 and Ms[0, 2] == 0
        assert Mf[0, 0] - Ms[0, 0] == pytest.approx(int_w2, rel=1e-9)
        D = Mf - Ms
        D[0, :3] = D[:3, 0] = 0
        assert np.max(np.abs(D)) < 1e-15                          # everything else is kept


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2 ** 32 - 1), n_modes=st.integers(0, 6), simplified=st.booleans(),
       scale=st.floats(1e-4, 0.05))
def test_mass_matrix_symmetric_positive_definite(coupled_cfg, seed, n_modes, simplified, scale):
    model = FlexibleFiveBar(coupled_cfg, n_modes, simplified=simplified)
    q, _ = random_state(np.random.default_rng(seed), n_modes, scale)
    M = model.mass_matrix(q)
    assert M.shape == (3 + n_modes, 3 + n_modes)
    assert np.array_equal(M, M.T)
    assert np.linalg.eigvalsh(M).min() > 0


# --------------------------------------------------------------------------- forces

@pytest.mark.parametrize("simplified", [False, True])
def test_velocity_forces_are_christoffel_terms(coupled_cfg, simplified):
    model = FlexibleFiveBar(coupled_cfg, 3, simplified=simplified, friction=False, damping=False)
    n = model.n
    rng = np.random.default_rng(21)
    eps = 1e-6
    for _ in range(6):
        q, qd = random_state(rng, 3, scale=0.02)
        dM = []
        for k in range(n):
            dq = np.zeros(n)
            dq[k] = eps
            dM.append((model.mass_matrix(q + dq) - model.mass_matrix(q - dq)) / (2 * eps))
        ref = np.array([sum(0.5 * (dM[j][k, i] + dM[i][k, j] - dM[k][i, j]) * qd[i] * qd[j]
                            for i in range(n) for j in range(n)) for k in range(n)])
        c = model.forces(q, qd) - model.forces(q, np.zeros(n))
        np.testing.assert_allclose(c, ref, rtol=1e-6, atol=1e-7 * (1 + qd @ qd))


def test_static_forces_are_gradient_of_potential(coupled_cfg):
    """h(q, 0) = dV/dq; the elastic part 1/2 eta^T K eta with K = int EI phi'' phi'' (quadrature)."""
    model = FlexibleFiveBar(coupled_cfg, 4, friction=False, damping=False)
    K = model.modes.stiffness_matrix()
    rng = np.random.default_rng(22)
    eps = 1e-6
    for _ in range(5):
        q, _ = random_state(rng, 4, scale=1e-3)      # elastic energy O(1 J): finite differences stay exact
        x = np.r_[q, np.zeros(model.n)]
        elastic = model.energy(x)[1] - model.energy(np.r_[q[:3], np.zeros(4), np.zeros(model.n)])[1]
        assert elastic == pytest.approx(0.5 * q[3:] @ K @ q[3:], rel=1e-9)
        num = []
        for k in range(model.n):
            dx = np.zeros(2 * model.n)
            dx[k] = eps
            num.append((sum(model.energy(x + dx)) - sum(model.energy(x - dx))) / (2 * eps))
        np.testing.assert_allclose(model.forces(q, np.zeros(model.n)), num, rtol=1e-7, atol=1e-8)


def test_friction_and_damping_terms(cfg):
    base = FlexibleFiveBar(cfg, 3, friction=False, damping=False)
    full = FlexibleFiveBar(cfg, 3)
    rng = np.random.default_rng(23)
    q, qd = random_state(rng, 3)
    d = full.forces(q, qd) - base.forces(q, qd)
    j = cfg.joints
    np.testing.assert_allclose(d[:3], [jj.viscous * v + jj.coulomb * math.tanh(v / 1e-3) for jj, v in zip(j, qd[:3])],
                               rtol=1e-12)
    np.testing.assert_allclose(d[3:], 2 * cfg.beam.damping_ratio * full.modes.omega * qd[3:], rtol=1e-12)


@pytest.mark.parametrize("simplified", [False, True])
@pytest.mark.parametrize("n_modes", [0, 1, 3, 5])
def test_fast_kernels_match_dense_equations(coupled_cfg, simplified, n_modes):
    model = FlexibleFiveBar(coupled_cfg, n_modes, simplified=simplified)
    rng = np.random.default_rng(30 + n_modes)
    for _ in range(10):
        q, qd = random_state(rng, n_modes, scale=0.02)
        tau = rng.normal(0, 0.5, 3)
        ref = np.linalg.solve(model.mass_matrix(q), np.r_[tau, np.zeros(n_modes)] - model.forces(q, qd))
        np.testing.assert_allclose(model.accel(q, qd, tau), ref, rtol=1e-9, atol=1e-9 * np.max(np.abs(ref)))
        np.testing.assert_allclose(model.rhs(0.0, np.r_[q, qd], tau), np.r_[qd, ref],
                                   rtol=1e-9, atol=1e-9 * np.max(np.abs(ref)))


def test_fused_step_equals_rk4_on_rhs(cfg):
    model = FlexibleFiveBar(cfg, 3)
    x0 = np.r_[0.1, 0.8, 2.3, 0.003, -0.001, 0.0002, 0.5, -0.2, 0.3, 0.0, 0.01, 0.0]
    tau = (0.05, 0.6, 0.2)
    h = 5e-4
    ref = x0.copy()
    for _ in range(8):
        k1 = model.rhs(0, ref, tau)
        k2 = model.rhs(0, ref + h / 2 * k1, tau)
        k3 = model.rhs(0, ref + h / 2 * k2, tau)
        k4 = model.rhs(0, ref + h * k3, tau)
        ref = ref + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    np.testing.assert_allclose(step_rk4(model, x0, tau, 8 * h, substeps=8), ref, rtol=1e-12, atol=1e-15)
    t, X = simulate(model, x0, lambda t, x: tau, 8 * h, 2 * h, substeps=2)
    np.testing.assert_allclose(X[-1], ref, rtol=1e-12, atol=1e-15)
    assert len(t) == 5 and t[-1] == pytest.approx(8 * h)


# --------------------------------------------------------------------------- energy, limits

@pytest.mark.parametrize("simplified", [False, True])
def test_energy_conserved_without_torque_friction_damping(coupled_cfg, simplified):
    model = FlexibleFiveBar(coupled_cfg, 3, simplified=simplified, friction=False, damping=False)
    x0 = np.r_[0.0, 0.8, 2.3, 0.004, -0.001, 0.0005, 1.5, 0.6, -0.8, 0.02, 0.0, 0.0]
    sol = solve_ivp(lambda t, x: model.rhs_list(x.tolist(), 0.0, 0.0, 0.0), (0.0, 10.0), x0,
                    method="DOP853", rtol=1e-11, atol=1e-12, t_eval=np.linspace(0, 10, 201))
    assert sol.success
    E = np.array([model.energy(x) for x in sol.y.T])
    total = E.sum(axis=1)
    assert np.ptp(E[:, 0]) > 0.1 * E[:, 0].max()
    assert np.max(np.abs(total - total[0])) < 1e-6 * np.max(np.abs(total))
    assert np.max(np.abs(total - total[0])) < 1e-6 * E[:, 0].max()


def test_without_modes_it_is_the_rigid_model(coupled_cfg):
    flex = FlexibleFiveBar(coupled_cfg, 0, friction=False, damping=False)
    rigid = RigidFiveBar(coupled_cfg)
    assert flex.n == 3 and flex.modes is None
    rng = np.random.default_rng(40)
    for _ in range(20):
        q, qd = random_state(rng, 0)
        np.testing.assert_allclose(flex.mass_matrix(q), rigid.mass_matrix(q[1], q[2]), rtol=1e-14, atol=1e-17)
        np.testing.assert_allclose(flex.forces(q, qd), rigid.coriolis(q, qd) + rigid.gravity(q[1], q[2]),
                                   rtol=1e-12, atol=1e-14)
        x = np.r_[q, qd]
        assert flex.energy(x) == pytest.approx(rigid.energy(x), rel=1e-13)


def single_link_equivalent_hub(cfg):
    """Rigid inertia about the vertical axis with A on it (q2 = pi/2) and link 4 horizontal
    pointing outwards (q3 = pi): link 1 vertical (I33), link 2 and link 4's rigid part
    horizontal (I22 + m d^2), link 3 vertical at radius l2 (I33 + m l2^2), strip section
    (m t^2 / 12 about the vertical in-plane normal), motor 1's hub."""
    L, b = cfg.links, cfg.beam
    return (cfg.joints[0].hub_inertia + L[0].inertia[2] + L[1].inertia[1] + L[1].mass * L[1].com ** 2
            + L[2].inertia[2] + L[2].mass * L[1].length ** 2 + L[3].inertia[1] + L[3].mass * L[3].com ** 2
            + b.rho * b.length * b.thickness ** 2 / 12)


def linearised_frequencies(model, q):
    """Frequencies (rad/s) of the q1 + modes subsystem with q2, q3 held, about rest at q."""
    n = model.n
    idx = [0] + list(range(3, n))
    M = model.mass_matrix(q)[np.ix_(idx, idx)]
    K = np.zeros((n, n))
    eps = 1e-6
    for j in range(n):
        dq = np.zeros(n)
        dq[j] = eps
        K[:, j] = (model.forces(q + dq, np.zeros(n)) - model.forces(q - dq, np.zeros(n))) / (2 * eps)
    w2 = scipy.linalg.eigh(K[np.ix_(idx, idx)], M, eigvals_only=True)
    return np.sqrt(np.sort(w2)[1:])


@pytest.mark.parametrize("n_modes", [3, 8])
def test_single_link_limit(cfg, beam_fe, n_modes):
    model = FlexibleFiveBar(cfg, n_modes, friction=False, damping=False)
    q = np.zeros(model.n)
    q[1], q[2] = math.pi / 2, math.pi
    w = linearised_frequencies(model, q)
    # single link on a hub: M = [[I_h + I_b, gamma^T], [gamma, I]], K = diag(0, omega^2)
    m = modes_for(cfg.beam, n_modes)
    ih = single_link_equivalent_hub(cfg)
    Mr = np.eye(n_modes + 1)
    Mr[0, 0] = ih + m.inertia_about_root
    Mr[0, 1:] = Mr[1:, 0] = m.gamma
    wr = np.sqrt(np.sort(scipy.linalg.eigh(np.diag(np.r_[0.0, m.omega ** 2]), Mr, eigvals_only=True))[1:])
    np.testing.assert_allclose(w, wr, rtol=1e-7)
    # the continuum, by finite elements (hub root, tip body): converged from above
    b = cfg.beam
    fe = beam_fe(b.length, b.ei, b.rho, 200, root="hub", hub_inertia=ih, payload_mass=b.payload_mass,
                 payload_inertia=b.payload_inertia)
    np.testing.assert_allclose(w[:3], fe[:3], rtol=1e-5)
    # assumed modes give an upper bound of the continuum's frequencies; the reference itself is only as
    # exact as its round-off allows (its spread over 100, 200 and 400 elements, ~1e-7..1e-6 relative)
    fes = np.array([beam_fe(b.length, b.ei, b.rho, ne, root="hub", hub_inertia=ih, payload_mass=b.payload_mass,
                            payload_inertia=b.payload_inertia)[:3] for ne in (100, 400)] + [fe[:3]])
    spread = np.ptp(fes, axis=0) / fes.min(axis=0)
    assert np.all(spread < 1e-5)
    assert np.all(w[:3] >= fes.min(axis=0) * (1 - 2 * spread)), (w[:3], fes)
    # the hub's inertia lifts the frequencies above the clamped ones
    assert np.all(w > m.omega)


# --------------------------------------------------------------------------- outputs

def test_tip_position_deflection_and_strain(cfg):
    model = FlexibleFiveBar(cfg, 3)
    q = np.array([0.4, 0.9, 2.2, 0.01, -0.002, 0.0005])
    l1, h4 = cfg.links[0].length, cfg.beam.length
    rigid_tip_plane = l1 * np.array([math.cos(0.9), math.sin(0.9)]) - h4 * np.array([math.cos(2.2), math.sin(2.2)])
    er = np.array([math.cos(0.4), math.sin(0.4), 0.0])
    et = np.array([-math.sin(0.4), math.cos(0.4), 0.0])
    rigid_tip = rigid_tip_plane[0] * er + np.array([0, 0, rigid_tip_plane[1]])
    w = model.tip_deflection(q)
    assert w == pytest.approx(float(model.modes.phi(h4) @ q[3:]), rel=1e-12)
    np.testing.assert_allclose(model.tip_position(q), rigid_tip + w * et, rtol=1e-12, atol=1e-15)
    q0 = q.copy()
    q0[3:] = 0
    np.testing.assert_allclose(model.tip_position(q0), rigid_tip, atol=1e-15)
    # strain = (t/2) w'' ; at the root w'' = sum eta_i phi_i''(0)
    t = cfg.beam.thickness
    assert model.strain(q, 0.0) == pytest.approx(t / 2 * model.modes.root_curvature @ q[3:], rel=1e-10)
    a = np.array([0.0, 0.01, 0.25])
    np.testing.assert_allclose(model.strain(q, a), t / 2 * q[3:] @ model.modes.phi(a, 2), rtol=1e-12)
    rigid = FlexibleFiveBar(cfg, 0)
    assert rigid.tip_deflection(q[:3]) == 0.0 and rigid.strain(q[:3], 0.01) == 0.0


def test_bad_arguments(cfg):
    with pytest.raises(ValueError, match="n_modes"):
        FlexibleFiveBar(cfg, -1)
    model = FlexibleFiveBar(cfg, 2)
    with pytest.raises(ValueError, match="5 generalised coordinates"):
        model.mass_matrix(np.zeros(4))


def test_generated_module_is_up_to_date():
    """Re-deriving reproduces the committed generated code."""
    assert derive.generate_source() == derive.GENERATED.read_text()


@pytest.mark.benchmark
@pytest.mark.parametrize("simplified", [False, True])
def test_benchmark_ten_seconds_three_modes(cfg, simplified, benchmark_smoke):
    """CPU time of 10 s of simulated time, 3 modes, 2 ms cycle, RK4 with 1, 2 and 4 substeps,
    torques from a joint PD recomputed every cycle (printed, not asserted; smoke mode: 0.2 s simulated)."""
    import time

    model = FlexibleFiveBar(cfg, 3, simplified=simplified)
    n = model.n
    ref = (0.5, 1.0, 2.0)

    def pd(t, x):
        return tuple(2.0 * (r - x[k]) - 0.3 * x[n + k] for k, r in enumerate(ref))

    x0 = np.zeros(2 * n)
    x0[:3] = (0.0, 0.785398, 2.356194)
    name = "simplified" if simplified else "full"
    seconds, dt = (0.2 if benchmark_smoke else 10.0), 0.002
    steps = int(round(seconds / dt))
    for substeps in (1, 2, 4):
        t0 = time.process_time()
        _, X = simulate(model, x0, pd, seconds, dt, substeps)
        cpu = time.process_time() - t0
        assert np.all(np.isfinite(X))
        if benchmark_smoke:
            assert X.shape == (steps + 1, 2 * n), X.shape
            smoke.figures(f"{name} x {substeps}: CPU s, real-time factor, us per step",
                          [cpu, seconds / cpu, cpu / (steps * substeps) * 1e6], (3,))
        print(f"\n{name} model, 3 modes, {seconds:g} s at 2 ms x {substeps} RK4 substeps: {cpu:.3f} s CPU, "
              f"{seconds / cpu:.1f}x real time, {cpu / (steps * substeps) * 1e6:.1f} us per RK4 step")
