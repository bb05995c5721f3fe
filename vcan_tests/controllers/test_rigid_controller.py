"""Rigid-body joint controllers on a decoupled 2-DOF rigid plant written here.

The plant is joints 2 and 3 of the 5-bar as the simplified model has them
(eqs. 30-31 without the beam couplings): two double integrators with
constant inertias ``M_i`` and gravity torques ``G_i cos q_i``, optionally with
viscous and Coulomb friction.  Joint 1 is not part of it (held at 0).
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from controllers.errors import InputError as UserError
from controllers.rigid import FrictionFeedforward, PDGravityController, RigidJointController, rigid_joints
from controllers.trajectory import named_trajectory, pick_and_place
from fivebar_hil.config import load_config

CFG = load_config()
M = np.array([0.20, 0.062, 0.031])          # kg*m^2 (joint 1 entry unused by the plant)
G = np.array([0.0, 1.2, 0.35])              # N*m, gravity torque amplitude
HOME = np.array([j.initial_position for j in CFG.joints])
J = [1, 2]


def gravity(q: np.ndarray) -> np.ndarray:
    """g(q) of the plant (N*m)."""
    return G * np.cos(q)


def plant_qdd(q, qd, tau, viscous=0.0, coulomb=0.0, inertia=M):
    """Joint accelerations (rad/s^2) of the rigid plant; joint 1 stays still."""
    qdd = (tau - gravity(q) - viscous * qd - coulomb * np.tanh(qd / 1e-3)) / inertia
    qdd[0] = 0.0
    return qdd


def simulate_sampled(ctrl, traj, q0, rate=500.0, substeps=4, viscous=0.0, coulomb=0.0, inertia=M,
                     model_inertia=M):
    """The controller at ``rate`` Hz, torque held between samples (zero-order hold), RK4 plant."""
    dt = 1.0 / rate
    h = dt / substeps
    n = int(round(traj.duration * rate)) + 1
    q, qd = np.array(q0, float), np.zeros(3)
    err = np.zeros((n, 3))
    for k in range(n):
        t = k * dt
        q_ref, qd_ref, qdd_ref = traj.sample(t)
        err[k] = q_ref - q
        tau = ctrl.torques(q, qd, q_ref, qd_ref, qdd_ref, gravity(q), model_inertia)

        def f(qq, vv, tau=tau):
            return vv, plant_qdd(qq, vv, tau, viscous, coulomb, inertia)
        for _ in range(substeps):
            k1 = f(q, qd)
            k2 = f(q + h / 2 * k1[0], qd + h / 2 * k1[1])
            k3 = f(q + h / 2 * k2[0], qd + h / 2 * k2[1])
            k4 = f(q + h * k3[0], qd + h * k3[1])
            q = q + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            qd = qd + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    return err


def closed_loop_rhs(ctrl, q_ref):
    """Continuous-time closed loop at a fixed reference, state (q2, q3, qd2, qd3)."""
    def rhs(_t, x):
        q = np.array([0.0, x[0], x[1]])
        qd = np.array([0.0, x[2], x[3]])
        tau = ctrl.torques(q, qd, q_ref, np.zeros(3), np.zeros(3), gravity(q), M)
        return np.concatenate([x[2:], plant_qdd(q, qd, tau)[J]])
    return rhs


def by_imag(p):
    """Poles ordered by imaginary then real part (robust to round-off)."""
    p = np.asarray(p)
    return p[np.lexsort((p.real.round(6), p.imag.round(6)))]


def design(wn, zeta):
    return np.array([-zeta * wn + 1j * wn * np.sqrt(1 - zeta ** 2), -zeta * wn - 1j * wn * np.sqrt(1 - zeta ** 2)])


# --------------------------------------------------------------------------- tracking

def test_computed_torque_tracks_the_pick_and_place_well_under_a_milliradian() -> None:
    ctrl = RigidJointController.from_bandwidth(30.0, 1.0, M)
    err = simulate_sampled(ctrl, pick_and_place(CFG), HOME)
    peak = np.abs(err[:, J]).max()
    print(f"computed torque, 500 Hz zero-order hold: peak tracking error {peak:.3g} rad")
    assert peak < 1e-4
    assert np.abs(err[:, 0]).max() > 1.0              # joint 1 is not this controller's: it never moved


def test_tracking_with_model_errors_and_friction_feedforward() -> None:
    """10 % inertia error and friction in the plant: the friction feed-forward takes most of the error away."""
    visc, coul = np.array([0, 0.02, 0.02]), np.array([0, 0.02, 0.02])
    traj = pick_and_place(CFG)
    errs = {}
    for ff in (False, True):
        fr = FrictionFeedforward(visc[J], coul[J], velocity_scale=0.01) if ff else None
        ctrl = RigidJointController.from_bandwidth(30.0, 1.0, friction=fr)
        e = simulate_sampled(ctrl, traj, HOME, viscous=visc, coulomb=coul, inertia=1.1 * M)
        errs[ff] = np.abs(e[:, J]).max()
    print(f"peak error with friction and 10 % inertia error: {errs[False]:.3g} rad without, "
          f"{errs[True]:.3g} rad with friction feed-forward")
    assert errs[True] < 1e-3
    assert errs[True] < 0.3 * errs[False]


# --------------------------------------------------------------------------- design

@pytest.mark.parametrize("wn,zeta", [(25.0, 0.7), (12.0, 0.4)])
def test_offset_decays_as_the_designed_second_order_response(wn: float, zeta: float) -> None:
    ctrl = RigidJointController.from_bandwidth(wn, zeta, M)
    e0 = np.array([0.05, -0.03])
    x0 = np.concatenate([HOME[J] - e0, [0.0, 0.0]])
    ts = np.linspace(0, 1.0, 501)
    sol = solve_ivp(closed_loop_rhs(ctrl, HOME), (0, 1.0), x0, t_eval=ts, rtol=1e-10, atol=1e-12)
    e = HOME[J][:, None] - sol.y[:2]
    wd = wn * np.sqrt(1 - zeta ** 2)
    closed_form = np.exp(-zeta * wn * ts) * (np.cos(wd * ts) + zeta / np.sqrt(1 - zeta ** 2) * np.sin(wd * ts))
    np.testing.assert_allclose(e, np.outer(e0, closed_form), atol=1e-7)


@pytest.mark.parametrize("kind", ["computed-torque", "pd-gravity"])
def test_closed_loop_poles_of_the_linearised_error_dynamics_equal_the_design(kind: str) -> None:
    wn, zeta = 20.0, 0.6
    if kind == "computed-torque":
        ctrl = RigidJointController.from_bandwidth(wn, zeta, M)
        np.testing.assert_allclose(by_imag(ctrl.design_poles()[0]), by_imag(design(wn, zeta)))
    else:
        ctrl = PDGravityController.from_bandwidth(wn, zeta, M)
    q_ref = np.array([0.0, 0.5, 2.0])                 # gravity has a slope here: g'(q) = -G sin q != 0
    rhs = closed_loop_rhs(ctrl, q_ref)
    x_eq = np.array([0.5, 2.0, 0.0, 0.0])
    assert np.allclose(rhs(0, x_eq), 0.0, atol=1e-12)
    h = 1e-6
    A = np.column_stack([(rhs(0, x_eq + h * e) - rhs(0, x_eq - h * e)) / (2 * h) for e in np.eye(4)])
    poles = by_imag(np.linalg.eigvals(A))
    np.testing.assert_allclose(poles, by_imag(np.tile(design(wn, zeta), 2)), atol=1e-5)


def test_gravity_is_rejected_with_zero_steady_state_error() -> None:
    wn, zeta = 15.0, 0.9
    q_ref = np.array([0.0, 0.3, 2.0])
    x0 = np.array([0.25, 2.1, 0.0, 0.0])
    pd = PDGravityController.from_bandwidth(wn, zeta, M)
    for ctrl in (pd, RigidJointController.from_bandwidth(wn, zeta)):
        sol = solve_ivp(closed_loop_rhs(ctrl, q_ref), (0, 3.0), x0, rtol=1e-10, atol=1e-13)
        np.testing.assert_allclose(sol.y[:2, -1], q_ref[J], atol=1e-8)

    class NoGravity(PDGravityController):
        def torques(self, q, qd, q_ref, qd_ref, qdd_ref, gravity, inertia_diag):
            return super().torques(q, qd, q_ref, qd_ref, qdd_ref, None, inertia_diag)

    bare = NoGravity(pd.joints, pd.kp, pd.kd)
    sol = solve_ivp(closed_loop_rhs(bare, q_ref), (0, 3.0), x0, rtol=1e-10, atol=1e-13)
    # without compensation the error settles where Kp e = G cos(q_ref - e)
    for i, j in enumerate(J):
        e_ss = brentq(lambda e, i=i, j=j: pd.kp[i] * e - G[j] * np.cos(q_ref[j] - e), -1, 1)
        assert q_ref[j] - sol.y[i, -1] == pytest.approx(e_ss, rel=1e-5)
        assert abs(e_ss) > 1e-3


# --------------------------------------------------------------------------- interface

def test_controllers_act_on_their_joints_only_and_add_up() -> None:
    rng = np.random.default_rng(3)
    args = [rng.normal(size=3) for _ in range(5)] + [gravity(HOME), M]
    both = RigidJointController.from_bandwidth(20.0, 0.8, joints=(1, 2))
    tau = both.torques(*args)
    assert tau.shape == (3,) and tau[0] == 0.0
    split = sum(RigidJointController.from_bandwidth(20.0, 0.8, joints=(j,)).torques(*args) for j in (1, 2))
    np.testing.assert_allclose(tau, split)
    q, qd, q_ref, qd_ref, qdd_ref, g, m = args
    expected = m * (qdd_ref + 400.0 * (q_ref - q) + 32.0 * (qd_ref - qd)) + g
    np.testing.assert_allclose(tau[J], expected[J])
    pd = PDGravityController.from_bandwidth(20.0, 0.8, M)
    np.testing.assert_allclose(pd.torques(*args)[J], (M * (400.0 * (q_ref - q) + 32.0 * (qd_ref - qd)) + g)[J])


def test_friction_feedforward_from_the_config() -> None:
    fr = FrictionFeedforward.from_config(CFG)
    np.testing.assert_allclose(fr.viscous, [CFG.joints[1].viscous, CFG.joints[2].viscous])
    v = np.array([0.3, -2.0])
    np.testing.assert_allclose(fr.torque(v), fr.viscous * v + fr.coulomb * np.tanh(v / 0.05))
    slope = fr.viscous[0] + fr.coulomb[0] / 0.05                        # smooth through v = 0
    assert fr.torque(np.array([1e-6, -1e-6]))[0] == pytest.approx(slope * 1e-6, rel=1e-6)
    ctrl = RigidJointController.from_bandwidth(20.0, 1.0, friction=fr)
    z = np.zeros(3)
    qd_ref = np.array([0.0, 0.3, -2.0])
    np.testing.assert_allclose(ctrl.torques(z, z, z, qd_ref, z, z, M)[J],
                               fr.torque(qd_ref[J]) + M[J] * 40.0 * qd_ref[J])


def test_single_link_uses_the_hub_joint() -> None:
    cfg = load_config("single_link")
    joints = rigid_joints(cfg)
    assert joints == (0,) and rigid_joints(CFG) == (1, 2)
    ctrl = PDGravityController.from_bandwidth(10.0, 0.7, [0.02], joints=joints,
                                              friction=FrictionFeedforward.from_config(cfg, joints))
    tr = named_trajectory("pick-and-place", cfg)
    tau = ctrl.torques(np.zeros(1), np.zeros(1), *tr.sample(0.5), gravity=np.zeros(1))
    assert tau.shape == (1,) and tau[0] > 0


@pytest.mark.parametrize("wn,zeta", [(0.0, 1.0), (-5.0, 1.0), (10.0, 0.0), (float("nan"), 1.0)])
def test_bad_design_values_are_user_errors(wn: float, zeta: float) -> None:
    with pytest.raises(UserError):
        RigidJointController.from_bandwidth(wn, zeta)
    with pytest.raises(UserError):
        PDGravityController.from_bandwidth(wn, zeta, M)


def test_pd_needs_positive_inertias() -> None:
    with pytest.raises(UserError, match="inertia_diag"):
        PDGravityController.from_bandwidth(10.0, 1.0, [0.1, 0.0, 0.03])
