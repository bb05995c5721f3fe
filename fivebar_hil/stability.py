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

import numpy as np
from scipy.linalg import expm

from typing import Any

from controllers.standard import DampedRigidController

from .config import RobotConfig
from .design import LoopDesign
from .model.flexible import FlexibleFiveBar
from .model.rigid import RigidFiveBar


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


def closed_loop_radius(cfg: RobotConfig, design: LoopDesign, manager: Any, q2: float,
                       q3: float) -> StabilityPoint:
    """Spectral radius of the controller closed around the linearised full model at rest at (q2, q3).

    ``manager``: the :class:`~fivebar_hil.control.ControllerHost` of the default controller (or that
    controller, prepared).
    """
    ctl = default_controller(manager)
    rigid = RigidFiveBar(cfg)
    full = FlexibleFiveBar(cfg, friction=False)
    n = full.n
    x0 = np.zeros(2 * n)
    x0[1], x0[2] = q2, q3
    g = rigid.gravity(q2, q3)
    tau0 = np.array([0.0, g[1], g[2]])
    f0, a, b = _jacobians(full, x0, tau0)
    # viscous friction of the joints (friction=False dropped it with Coulomb): add it back
    for j in range(3):
        minv = np.linalg.inv(full.mass_matrix(x0[:n]))
        a[n:, n + j] -= minv[:, j] * cfg.joints[j].viscous
    p = design.period
    big = np.zeros((2 * n + 3, 2 * n + 3))
    big[:2 * n, :2 * n] = a
    big[:2 * n, 2 * n:] = b
    e = expm(big * p)
    phi, gam = e[:2 * n, :2 * n], e[:2 * n, 2 * n:]
    est = design.estimator
    ad, bd, gain = est.ad.at(q2, q3), est.bd.at(q2, q3)[:, 0], est.gain.at(q2, q3)
    k1 = design.damping.gains.at(q2, q3)[0]
    ki = float(design.integral_gain.at(q2, q3)[0]) if design.integral_gain is not None and ctl.joint1_integral \
        else 0.0
    c = est.c
    dim = ad.shape[0]
    # measurement y = [q1, strain] from the full state
    cy = np.zeros((2, 2 * n))
    cy[0, 0] = 1.0
    cy[1, 3:n] = 0.5 * cfg.beam.thickness * full.modes.phi(cfg.beam.gauge_position, 2)
    # gravity stiffness compensated by the controller's g(q) evaluated at the measured q
    hstep = 1e-6
    gq = np.zeros((3, 3))
    for j in (1, 2):
        dq = np.zeros(2)
        dq[j - 1] = hstep
        gq[:, j] = (rigid.gravity(q2 + dq[0], q3 + dq[1]) - rigid.gravity(q2 - dq[0], q3 - dq[1])) \
            / (2 * hstep)
    kp, kd, m = ctl.ctrl23.kp, ctl.ctrl23.kd, ctl.inertia[1:]
    # controller outputs as linear maps of (x, s_prior)
    post_x = gain @ cy                       # s_post = (I - L C) s_prior + L Cy x
    post_s = np.eye(dim) - gain @ c
    u_x = np.zeros((3, 2 * n))
    u_s = np.zeros((3, dim))
    u_x[0] = -k1 @ post_x
    u_s[0] = -k1 @ post_s
    for i, j in enumerate((1, 2)):
        u_x[j, j] = -m[i] * kp[i]
        u_x[j, n + j] = -m[i] * kd[i]
        u_x[j, :3] += gq[j]
    # the joint-1 integrator: xi[k+1] = xi[k] + P q1[k] (the encoder), u1 -= ki xi[k]
    u_i = np.zeros(3)
    u_i[0] = -ki
    dz = 2 * n + dim + 3 + 1
    acl = np.zeros((dz, dz))
    ix, is_, iu, ixi = slice(0, 2 * n), slice(2 * n, 2 * n + dim), slice(2 * n + dim, dz - 1), dz - 1
    acl[ix, ix] = phi
    acl[ix, iu] = gam
    acl[is_, ix] = ad @ post_x + np.outer(bd, u_x[0])
    acl[is_, is_] = ad @ post_s + np.outer(bd, u_s[0])
    acl[is_, ixi] = bd * u_i[0]
    acl[iu, ix] = u_x
    acl[iu, is_] = u_s
    acl[iu, ixi] = u_i
    acl[ixi, 0] = p
    acl[ixi, ixi] = 1.0
    if ki == 0.0:                            # no integral action: no integrator state
        acl = acl[:-1, :-1]
    ev = np.linalg.eigvals(acl)
    i = int(np.argmax(np.abs(ev)))
    s = np.log(ev[i].astype(complex)) / p
    return StabilityPoint(q2, q3, float(np.abs(ev[i])), float(abs(s.imag) / (2 * np.pi)))


def sweep(cfg: RobotConfig, design: LoopDesign, manager: Any, n2: int = 7,
          n3: int = 7) -> list[StabilityPoint]:
    """Closed-loop radius over the joint-limit box of q2, q3 (the workspace the limits allow)."""
    j2, j3 = cfg.joints[1], cfg.joints[2]
    return [closed_loop_radius(cfg, design, manager, float(a), float(b))
            for a in np.linspace(j2.position_min, j2.position_max, n2)
            for b in np.linspace(j3.position_min, j3.position_max, n3)]
