"""Closed-loop stability of the designed controller on the FULL model, over the workspace.

The controller (scheduled Kalman filter + LQI on joint 1, computed torque with
gravity compensation on joints 2-3) is designed on the simplified model
(eqs. 29-32).  Here it is closed around the full model of eq. 21, linearised
at rest at (q2, q3), discretised at the loop period with the drives'
one-cycle torque delay, and the spectral radius of the closed loop is
computed.  The state of the closed loop is

    z = [x (full model, 2n), s_prior (filter, 2 + 2N + 1), u_prev (3), xi (joint-1 integral)].

Coulomb friction is left out of the linearisation (its smoothed sign would act
as a large viscous damper at rest and flatter the result); modal damping and
viscous friction stay in.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg import expm

from controllers.standard import DampedRigidController
from fivebar_hil.config import RobotConfig
from fivebar_hil.control.design import LoopDesign
from fivebar_hil.model.flexible import FlexibleFiveBar
from fivebar_hil.model.rigid import RigidFiveBar


def default_controller(manager: Any) -> DampedRigidController:
    """The built-in default controller (prepared) behind ``manager`` (a ControllerHost or the controller)."""
    ctl = getattr(manager, "controller", manager)
    if not isinstance(ctl, DampedRigidController) or not hasattr(ctl, "ctrl23"):
        raise TypeError("the stability analysis is of the prepared built-in default controller")
    return ctl


def _jacobians(model: FlexibleFiveBar, x0: np.ndarray, tau0: np.ndarray, h: float = 1e-6):
    f0 = model.rhs(0.0, x0, tau0)
    a = np.zeros((len(x0), len(x0)))
    for i in range(len(x0)):
        dx = np.zeros_like(x0)
        dx[i] = h
        a[:, i] = (model.rhs(0.0, x0 + dx, tau0) - model.rhs(0.0, x0 - dx, tau0)) / (2 * h)
    b = np.zeros((len(x0), 3))
    for j in range(3):
        dt = np.zeros(3)
        dt[j] = h
        b[:, j] = (model.rhs(0.0, x0, tau0 + dt) - model.rhs(0.0, x0, tau0 - dt)) / (2 * h)
    return f0, a, b


@dataclass(frozen=True)
class StabilityPoint:
    q2: float
    q3: float
    radius: float            # spectral radius of the discrete closed loop (< 1: stable)
    slowest_hz: float        # frequency of the eigenvalue with the largest magnitude


def _plant(cfg: RobotConfig, q2: float, q3: float, p: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """The full model of ``cfg`` linearised at rest at (q2, q3) with the gravity torques, discretised at ``p`` s
    with the torques held: (phi, gamma, the measurement rows [q1, strain] of the state, n)."""
    rigid = RigidFiveBar(cfg)
    full = FlexibleFiveBar(cfg, friction=False)
    if full.modes is None:
        raise TypeError("the stability analysis is of the 5-bar with its flexible modes")
    n = full.n
    x0 = np.zeros(2 * n)
    x0[1], x0[2] = q2, q3
    g = rigid.gravity(q2, q3)
    _, a, b = _jacobians(full, x0, np.array([0.0, g[1], g[2]]))
    minv = np.linalg.inv(full.mass_matrix(x0[:n]))
    for j in range(3):                       # viscous friction (friction=False dropped it with Coulomb)
        a[n:, n + j] -= minv[:, j] * cfg.joints[j].viscous
    big = np.zeros((2 * n + 3, 2 * n + 3))
    big[:2 * n, :2 * n] = a
    big[:2 * n, 2 * n:] = b
    e = expm(big * p)
    cy = np.zeros((2, 2 * n))
    cy[0, 0] = 1.0
    cy[1, 3:n] = 0.5 * cfg.beam.thickness * full.modes.phi(cfg.beam.gauge_position, 2)
    return e[:2 * n, :2 * n], e[:2 * n, 2 * n:], cy, n


def _gravity_stiffness(gravity: Any, q2: float, q3: float, h: float = 1e-6) -> np.ndarray:
    """d g / d q (3, 3) of the controller's gravity ``gravity(q) -> (3,)`` at (0, q2, q3) (it is evaluated at the
    measured q)."""
    gq = np.zeros((3, 3))
    base = np.array([0.0, q2, q3])
    for j in (1, 2):
        dq = np.zeros(3)
        dq[j] = h
        gq[:, j] = (np.asarray(gravity(base + dq), float) - np.asarray(gravity(base - dq), float)) / (2 * h)
    return gq


def _radius(acl: np.ndarray, q2: float, q3: float, p: float) -> StabilityPoint:
    ev = np.linalg.eigvals(acl)
    i = int(np.argmax(np.abs(ev)))
    s = np.log(ev[i].astype(complex)) / p
    return StabilityPoint(q2, q3, float(np.abs(ev[i])), float(abs(s.imag) / (2 * np.pi)))


def _joint1_rows(ctl: DampedRigidController, design: LoopDesign, q2: float, q3: float, n: int
                 ) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, float]:
    """The filter's tables at (q2, q3) (``ad``, ``bd`` (dim,), ``gain``, ``c``) and joint 1's law as rows: over the
    posterior filter state (k1, zero without damping), over the plant's state (the rigid law's encoder terms),
    and the integral gain."""
    est = design.estimator
    filt = {"ad": est.ad.at(q2, q3), "bd": est.bd.at(q2, q3)[:, 0], "gain": est.gain.at(q2, q3), "c": est.c}
    tables = ctl.joint1.at(q2, q3)                        # the controller's own tables, blended at (q2, q3)
    u_x = np.zeros(2 * n)
    if ctl.damping:
        k1 = np.array(tables["k"][0])
        ki = float(tables["ki"][0]) if ctl.joint1_integral else 0.0
    else:   # joint 1's rigid law at rest: -J1 ((kp + kp') q1 + (kd + kd') qd1 + ki' xi) on the encoder
        j1 = float(tables["inertia"][0])
        kp1, kd1, ki = (j1 * g for g in ctl.joint1_rigid_gains())
        k1 = np.zeros(est.ad.at(q2, q3).shape[0])
        u_x[0], u_x[n] = -kp1, -kd1
    return filt, k1, u_x, ki


def closed_loop_radius(cfg: RobotConfig, design: LoopDesign, manager: Any, q2: float,
                       q3: float) -> StabilityPoint:
    """Spectral radius of the controller closed around the linearised full model at rest at (q2, q3).

    ``manager``: the :class:`~fivebar_hil.control.host.ControllerHost` of a built-in damping controller (or that
    controller, prepared).  The adaptive default controller (:mod:`controllers.adaptive`) is analysed at its
    estimates' limit (:func:`adaptive_radius`: its tables at the plant's payload and stiffness).
    """
    ctl = default_controller(manager)
    if getattr(ctl, "_scheduled", False):
        return adaptive_radius(cfg, manager, q2, q3)
    p = design.period
    phi, gam, cy, n = _plant(cfg, q2, q3, p)
    filt, k1, u_x1, ki = _joint1_rows(ctl, design, q2, q3, n)
    ad, bd, gain = filt["ad"], filt["bd"], filt["gain"]
    dim = ad.shape[0]
    gq = _gravity_stiffness(ctl.setup.model.gravity, q2, q3)
    ctrl23 = ctl.ctrl23
    if ctrl23 is None:
        raise TypeError("the stability analysis is of the 5-bar")
    kp, kd, m = ctrl23.kp, ctrl23.kd, ctl.inertia[1:]
    # controller outputs as linear maps of (x, s_prior); s_post = (I - L C) s_prior + L Cy x
    post_x, post_s = gain @ cy, np.eye(dim) - gain @ filt["c"]
    u_x = np.zeros((3, 2 * n))
    u_s = np.zeros((3, dim))
    u_x[0] = u_x1 - k1 @ post_x
    u_s[0] = -k1 @ post_s
    for i, j in enumerate((1, 2)):
        u_x[j, j] = -m[i] * kp[i]
        u_x[j, n + j] = -m[i] * kd[i]
        u_x[j, :3] += gq[j]
    # the joint-1 integrator: xi[k+1] = xi[k] + P q1[k] (the encoder), u1 -= ki xi[k]
    dz = 2 * n + dim + 3 + 1
    acl = np.zeros((dz, dz))
    ix, is_, iu, ixi = slice(0, 2 * n), slice(2 * n, 2 * n + dim), slice(2 * n + dim, dz - 1), dz - 1
    acl[ix, ix] = phi
    acl[ix, iu] = gam
    acl[is_, ix] = ad @ post_x + np.outer(bd, u_x[0])
    acl[is_, is_] = ad @ post_s + np.outer(bd, u_s[0])
    acl[is_, ixi] = -bd * ki
    acl[iu, ix] = u_x
    acl[iu, is_] = u_s
    acl[iu.start, ixi] = -ki
    acl[ixi, 0] = p
    acl[ixi, ixi] = 1.0
    if ki == 0.0:                            # no integral action: no integrator state
        acl = acl[:-1, :-1]
    return _radius(acl, q2, q3, p)


def adaptive_closed_loop(plant: RobotConfig, manager: Any, q2: float, q3: float, payload: float,
                         stiffness: float) -> np.ndarray:
    """The closed-loop matrix of the adaptive default controller, its estimates at (``payload``, ``stiffness``).

    Identified and frozen stiffness, the LQI's share 1: the scheduled Kalman filter and LQI (their tables at the
    estimates), joints 2-3's computed torque with the description's gravity at the measured q, and the payload
    estimator's loop through joints 2-3 (its estimate follows the torque residual through a first-order filter;
    the estimated mass's gravity torque is added).  State: ``[x plant (2n), s_prior, u_prev (3), xi, qd_prev (3),
    payload estimate]``.
    """
    from controllers.adaptive import payload_regressor

    ctl = default_controller(manager)
    tables: Any = ctl.setup.joint1
    p = ctl.setup.period
    phi, gam, cy, n = _plant(plant, q2, q3, p)
    saved = tables.point
    tables.set_point(payload, stiffness)
    try:
        sched = {k: np.array(v) for k, v in tables.filter_at(q2, q3).items()}
    finally:
        tables.set_point(*saved)
    ad, bd, gain, c = sched["ad"], sched["bd"][:, 0], sched["gain"], sched["cmat"]
    k1, ki = sched["k"], float(sched["ki"][0]) if ctl.joint1_integral else 0.0
    dim = ad.shape[0]
    gq = _gravity_stiffness(ctl.setup.model.gravity, q2, q3)
    assert ctl.ctrl23 is not None
    kp, kd, m = ctl.ctrl23.kp, ctl.ctrl23.kd, ctl.inertia
    yv = np.array(payload_regressor(tables.geometry, q2, q3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    ix, is_ = slice(0, 2 * n), slice(2 * n, 2 * n + dim)
    iu = slice(2 * n + dim, 2 * n + dim + 3)
    ixi = 2 * n + dim + 3
    iv, ip, dz = slice(ixi + 1, ixi + 4), ixi + 4, ixi + 5
    p_row = _payload_row(ctl, yv, gq, n, dz, (iu.start, iv.start, ip))
    post_x = gain @ cy                 # s_post = (I - L C) s_prior + L Cy x
    post_s = np.eye(dim) - gain @ c
    u = np.zeros((3, dz))              # this cycle's torques as rows over the state
    u[0, ix] = -k1 @ post_x
    u[0, is_] = -k1 @ post_s
    u[0, ixi] = -ki
    for j in (1, 2):
        u[j, j] = -m[j] * kp[j - 1]
        u[j, n + j] = -m[j] * kd[j - 1]
        u[j, :3] += gq[j]
        u[j] += yv[j] * p_row
    acl = np.zeros((dz, dz))
    acl[ix, ix] = phi
    acl[ix, iu] = gam
    acl[is_, ix] = ad @ post_x
    acl[is_, is_] = ad @ post_s
    acl[is_] += np.outer(bd, u[0])
    acl[iu] = u
    acl[ixi, 0] = p
    acl[ixi, ixi] = 1.0
    acl[iv, n:n + 3] = np.eye(3)
    acl[ip] = p_row
    if ki == 0.0:
        keep = [i for i in range(dz) if i != ixi]
        acl = acl[np.ix_(keep, keep)]
    return acl


def _payload_row(ctl: Any, yv: np.ndarray, gq: np.ndarray, n: int, dz: int, at: tuple[int, int, int]) -> np.ndarray:
    """The payload estimate of a cycle (before its torque) as a row over the closed loop's state:
    ``dp+ = (1 - alpha) dp + alpha Y.r / |Y|^2`` with the residual ``r_j = u_prev_j - (dg0/dq dq)_j - m_j (qd_j -
    qd_prev_j) / P - visc_j qd_j``, j = 2, 3; ``at``: where u_prev, qd_prev and the estimate sit in the state."""
    iu, iv, ip = at
    p, m, vis = ctl.setup.period, ctl.inertia, np.asarray(ctl._visc)
    alpha = ctl._pe.alpha
    den = yv[1] ** 2 + yv[2] ** 2
    row = np.zeros(dz)
    row[ip] = 1.0 - alpha
    for j in (1, 2):
        w = alpha * yv[j] / den
        row[iu + j] += w
        row[:3] -= w * gq[j]
        row[n + j] -= w * (m[j] / p + vis[j])
        row[iv + j] += w * m[j] / p
    return row


def adaptive_radius(plant: RobotConfig, manager: Any, q2: float, q3: float, payload: float | None = None,
                    stiffness: float | None = None) -> StabilityPoint:
    """Spectral radius of :func:`adaptive_closed_loop`; the estimates default to the plant's own payload and
    stiffness scale against the controller's description (what the estimators converge to)."""
    ctl = default_controller(manager)
    desc = ctl.setup.joint1.design.cfg             # type: ignore[union-attr]
    if payload is None:
        payload = plant.beam.payload_mass
    if stiffness is None:
        stiffness = plant.beam.ei / desc.beam.ei
    return _radius(adaptive_closed_loop(plant, manager, q2, q3, payload, stiffness), q2, q3, ctl.setup.period)


def sweep(cfg: RobotConfig, design: LoopDesign, manager: Any, n2: int = 7,
          n3: int = 7) -> list[StabilityPoint]:
    """Closed-loop radius over the joint-limit box of q2, q3 (the workspace the limits allow)."""
    j2, j3 = cfg.joints[1], cfg.joints[2]
    return [closed_loop_radius(cfg, design, manager, float(a), float(b))
            for a in np.linspace(j2.position_min, j2.position_max, n2)
            for b in np.linspace(j3.position_min, j3.position_max, n3)]


def certificate(plant: RobotConfig, design: LoopDesign, manager: Any, n2: int = 7, n3: int = 7) -> dict[str, Any]:
    """The linear part's stability certificate on ``plant``: the largest closed-loop spectral radius over an
    ``n2 x n3`` grid of the joint-limit box of (q2, q3), where it is, and whether it is below 1."""
    pts = sweep(plant, design, manager, n2, n3)
    worst = max(pts, key=lambda p: p.radius)
    return {"max_radius": worst.radius, "q2": worst.q2, "q3": worst.q3, "dominant_hz": worst.slowest_hz,
            "grid": [n2, n3], "holds": bool(worst.radius < 1.0)}

