"""The built-in controllers, registered in the entry-point group ``fivebar_hil.controllers``.

* ``default`` (:class:`DampedRigidController`): the paper's split.  Joints 2-3 run
  the rigid-body computed-torque controller of :mod:`controllers.rigid` (gravity
  compensation, friction and acceleration feed-forward, PD); joint 1 runs the
  scheduled LQR of :mod:`controllers.damping` on the Kalman filter's joint-1 +
  modal estimate, which damps the flexible link while it tracks the reference.
  With ``damping = false`` (``run --no-damping``) joint 1 gets the same kind of
  rigid computed torque as the other joints instead.
* ``pd-gravity`` (:class:`JointPDController`): PD with gravity compensation on
  every joint (:class:`controllers.rigid.PDGravityController`), gains from a
  bandwidth on the rigid inertia; no estimate, no damping.

Both clip their torque to the drives' limits themselves (the harness stops a
run whose controller returns more; it never clips).
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from .damping import reference_state
from .errors import InputError
from .interface import ControllerBase, ControllerSetup, Cycle, Torques
from .rigid import PDGravityController, RigidJointController

__all__ = ["DampedRigidController", "JointPDController"]


def _positive(name: str, value: Any, allow_none: bool = True) -> float | None:
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise InputError(f"controller parameter {name} = {value!r}: must be a number > 0")
    return float(value)


def _flag(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise InputError(f"controller parameter {name} = {value!r}: must be true or false")
    return value


class DampedRigidController(ControllerBase):
    """Rigid computed torque on joints 2-3, LQR vibration damping (or rigid control) on joint 1.

    Parameters (the ``[controller]`` table): ``damping`` (bool, default true);
    ``bandwidth_hz`` of joints 2-3 (default 4 Hz, at most rate/25 so that the
    one-cycle delay stays small against the period), ``zeta`` (default 0.9);
    ``joint1_bandwidth_hz`` (default 1 Hz, at most rate/25) and ``joint1_zeta``
    (0.9) of joint 1's rigid law without damping.

    Joint 1 with damping: ``u = u_ff - K(q2, q3) (s_hat - s_ref)`` with the
    rigid feed-forward ``u_ff = J1 qdd1_ref + friction(qd1_ref)`` and the
    reference state ``s_ref`` of :func:`controllers.damping.reference_state`
    (the quasi-static deflection of a rigid reference motion).
    """

    wants_estimate = True

    def __init__(self, damping: bool = True, bandwidth_hz: float | None = None, zeta: float = 0.9,
                 joint1_bandwidth_hz: float | None = None, joint1_zeta: float = 0.9) -> None:
        self.damping = _flag("damping", damping)
        self.bandwidth_hz = _positive("bandwidth_hz", bandwidth_hz)
        self.zeta = _positive("zeta", zeta, allow_none=False)
        self.joint1_bandwidth_hz = _positive("joint1_bandwidth_hz", joint1_bandwidth_hz)
        self.joint1_zeta = _positive("joint1_zeta", joint1_zeta, allow_none=False)

    def prepare(self, setup: ControllerSetup) -> None:
        super().prepare(setup)
        if setup.joint1 is None:
            raise InputError("controller 'default' needs the harness's joint-1 design (setup.joint1)")
        rate = 1.0 / setup.period
        bw = self.bandwidth_hz if self.bandwidth_hz is not None else min(4.0, rate / 25.0)
        bw1 = self.joint1_bandwidth_hz if self.joint1_bandwidth_hz is not None else min(1.0, rate / 25.0)
        n = setup.n_joints
        self.n = n
        q0 = setup.q_initial
        self.inertia = np.diag(setup.model.mass_matrix(q0)).astype(float).copy()
        self.fivebar = setup.kind == "fivebar"
        self.ctrl23 = (RigidJointController.from_bandwidth(2 * math.pi * bw, self.zeta, self.inertia, joints=(1, 2))
                       if self.fivebar else None)
        self.ctrl1_pd = RigidJointController.from_bandwidth(2 * math.pi * bw1, self.joint1_zeta, self.inertia,
                                                            joints=(0,))
        self._visc = [float(v) for v in setup.viscous]
        self._coul = [float(v) for v in setup.coulomb]
        self._inertia = [float(v) for v in self.inertia]
        self._tau_max = [float(v) for v in setup.torque_max]
        self._n_modes = setup.joint1.n_modes
        self._xi = 0.0          # integrated joint-1 error (rad*s)

    def step(self, c: Cycle) -> Torques:
        setup = self.setup
        ql, qdl = c.q.tolist(), c.qd.tolist()
        r = c.reference
        r_q, r_qd, r_qdd = r.q.tolist(), r.qd.tolist(), r.qdd.tolist()
        q2, q3 = (ql[1], ql[2]) if self.n > 1 else (0.0, 0.0)
        sched = setup.joint1.at(q2, q3)
        j1 = sched.inertia
        vis, cou = self._visc, self._coul
        ff = [vis[j] * r_qd[j] + cou[j] * math.tanh(r_qd[j] * 100.0) for j in range(self.n)]
        u_ff = j1 * r_qdd[0] + ff[0]
        tau = [0.0] * self.n
        if self.ctrl23 is not None:
            g = setup.model.gravity(c.q)
            ctl, m = self.ctrl23, self._inertia
            for i, j in enumerate((1, 2)):
                tau[j] = ctl.torque_of(i, ql[j], qdl[j], r_q[j], r_qd[j], r_qdd[j], float(g[j]), m[j]) + ff[j]
        if self.damping:
            if c.estimate is None:
                raise InputError("controller 'default' with damping needs the modal estimate")
            s_ref = reference_state(self._n_modes + 1, r_q[0], r_qd[0], r_qdd[0], float(r.qddd[0]),
                                    sched.modal_gain, u_ff)
            tau[0] = u_ff - float(sched.gain @ (c.estimate.state - s_ref))
        else:
            tau[0] = self.ctrl1_pd.torque_of(0, ql[0], qdl[0], r_q[0], r_qd[0], r_qdd[0], 0.0, j1) + ff[0]
        lim = self._tau_max
        for j in range(self.n):
            t = tau[j]
            tau[j] = lim[j] if t > lim[j] else -lim[j] if t < -lim[j] else t
        return tau


class JointPDController(ControllerBase):
    """PD with gravity compensation on every joint: ``tau = Kp e + Kd ed + g(q) + friction(qd_ref)``.

    Parameters: ``bandwidth_hz`` (default 1 Hz, at most rate/25) and ``zeta``
    (default 0.9) give ``Kp = m wn^2``, ``Kd = 2 zeta wn m`` on the diagonal of the
    rigid inertia at the start; or ``kp`` (N*m/rad) and ``kd`` (N*m*s/rad), a
    number or one per joint.
    """

    def __init__(self, bandwidth_hz: float | None = None, zeta: float = 0.9,
                 kp: float | Sequence[float] | None = None, kd: float | Sequence[float] | None = None) -> None:
        self.bandwidth_hz = _positive("bandwidth_hz", bandwidth_hz)
        self.zeta = _positive("zeta", zeta, allow_none=False)
        if (kp is None) != (kd is None):
            raise InputError("controller parameters kp and kd: give both or neither")
        self.kp, self.kd = kp, kd

    def prepare(self, setup: ControllerSetup) -> None:
        super().prepare(setup)
        joints = tuple(range(setup.n_joints))
        from .rigid import FrictionFeedforward

        friction = FrictionFeedforward(setup.viscous, setup.coulomb, 0.01)
        if self.kp is not None:
            self.law = PDGravityController(joints, np.asarray(self.kp, dtype=float),
                                           np.asarray(self.kd, dtype=float), friction)
        else:
            bw = self.bandwidth_hz if self.bandwidth_hz is not None else min(1.0, 1.0 / setup.period / 25.0)
            m = np.diag(setup.model.mass_matrix(setup.q_initial))
            self.law = PDGravityController.from_bandwidth(2 * math.pi * bw, self.zeta, m, joints=joints,
                                                          friction=friction)
        self._lim = np.asarray(setup.torque_max, dtype=float)

    def step(self, c: Cycle) -> Torques:
        r = c.reference
        tau = self.law.torques(c.q, c.qd, r.q, r.qd, gravity=self.setup.model.gravity(c.q))
        return np.clip(tau, -self._lim, self._lim)
