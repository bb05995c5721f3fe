"""The built-in controllers, registered in the entry-point group ``fivebar_hil.controllers``.

* ``default`` (:class:`DampedRigidController`): the paper's split.  Joints 2-3 run
  the rigid-body computed-torque controller of :mod:`controllers.rigid` (gravity
  compensation, friction and acceleration feed-forward, PD); joint 1 runs the
  scheduled LQR of :mod:`controllers.damping` on the Kalman filter's joint-1 +
  modal estimate, which damps the flexible link while it tracks the reference.
  With ``damping = false`` (``run --no-damping``) joint 1 gets rigid computed
  torque (with integral action) instead.
* ``pd-gravity`` (:class:`JointPDController`): PD with gravity compensation on
  every joint (:class:`controllers.rigid.PDGravityController`), gains from a
  bandwidth on the rigid inertia; no estimate, no damping.

Both clip their torque to the drives' limits themselves (the harness stops a
run whose controller returns more; it never clips).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from .damping import DampingWeights, Lqi, bounded_integral, lqi_tables, reference_state
from .errors import InputError
from .interface import ControllerBase, ControllerSetup, Cycle, Reference, StaleCycle, Torques
from .rigid import PDGravityController, RigidJointController

__all__ = ["DampedRigidController", "JointPDController"]


def _positive(name: str, value: Any) -> float:
    """A parameter that must be a number > 0 (one-line InputError)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise InputError(f"controller parameter {name} = {value!r}: must be a number > 0")
    return float(value)


def _positive_or_none(name: str, value: Any) -> float | None:
    """A parameter that is a number > 0 or not given (None)."""
    return None if value is None else _positive(name, value)


def _flag(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise InputError(f"controller parameter {name} = {value!r}: must be true or false")
    return value


class DampedRigidController(ControllerBase):
    """Rigid computed torque on joints 2-3, LQR vibration damping (or rigid control) on joint 1.

    Parameters (the ``[controller]`` table): ``damping`` (bool, default true);
    ``bandwidth_hz`` of joints 2-3 (default 4 Hz, at most rate/25 so that the
    one-cycle delay stays small against the period), ``zeta`` (default 0.9);
    ``joint1_bandwidth_hz`` (default 1 Hz, at most rate/25), ``joint1_zeta``
    (0.9) and ``integral_ratio`` (0.5) of joint 1's rigid law without damping;
    ``joint1_integral`` (true) integral action on joint 1, bounded by
    ``integral_limit`` (1 N*m); ``modal_jerk_hz`` (30 Hz; 0 = none) the
    filter of the jerk in the modal rate reference.

    Joint 1 with damping (LQI on the design model, see :mod:`controllers.damping`)::

        u = u_ff - K(q2, q3) (s_hat - s_ref) - ki(q2, q3) xi,   xi = sum P (q1 - q1_ref)

    * ``u_ff``: joint 1 of the rigid inverse dynamics at the reference,
      ``M11(q2, q3) qdd1 + C(q, qd)_1`` (the Coriolis torque of joints 2-3 moving
      while joint 1 turns) plus friction at the reference speed;
    * ``s_ref = [q1, eta_ref, qd1, etad_ref, u_ff]``: the quasi-static deflection
      ``eta_ref = g qdd1`` of the rigid reference motion (``g = -c / omega^2``) and
      its rate ``etad_ref = g j``, ``j`` the reference jerk through a critically
      damped filter at ``modal_jerk_hz`` started at rest: a quintic's jerk steps
      where it starts and stops, and the unfiltered rate reference would ask for an
      impulse there (0.98 N*m at cycle 0 of the default move);
    * ``xi``: the integrated joint-1 error (rad*s), bounded so that ``ki xi`` stays
      within ``integral_limit`` and the total within the drive's limit; it takes out
      the offset that Coulomb friction leaves against the soft (vibration-aware)
      position gain.

    Joint 1 without damping: computed torque with integral action,
    ``tau1 = J1 (qdd_ref + kp e + kd ed + ki int e) + friction`` with the closed-loop
    poles ``(s + a)(s^2 + 2 zeta wn s + wn^2)``, ``a = integral_ratio * wn``.
    """

    wants_estimate = True

    def __init__(self, damping: bool = True, bandwidth_hz: float | None = None, zeta: float = 0.9,
                 joint1_bandwidth_hz: float | None = None, joint1_zeta: float = 0.9, integral_ratio: float = 0.5,
                 joint1_integral: bool = True, integral_limit: float = 1.0, modal_jerk_hz: float = 30.0) -> None:
        self.damping = _flag("damping", damping)
        self.bandwidth_hz = _positive_or_none("bandwidth_hz", bandwidth_hz)
        self.zeta = _positive("zeta", zeta)
        self.joint1_bandwidth_hz = _positive_or_none("joint1_bandwidth_hz", joint1_bandwidth_hz)
        self.joint1_zeta = _positive("joint1_zeta", joint1_zeta)
        self.integral_ratio = _positive("integral_ratio", integral_ratio)
        self.joint1_integral = _flag("joint1_integral", joint1_integral)
        self.integral_limit = _positive("integral_limit", integral_limit)
        self.modal_jerk_hz = None if modal_jerk_hz == 0 else _positive_or_none("modal_jerk_hz", modal_jerk_hz)
        self.weights = DampingWeights()

    def prepare(self, setup: ControllerSetup) -> None:
        super().prepare(setup)
        if setup.joint1 is None:
            raise InputError("controller 'default' needs the harness's joint-1 design (setup.joint1)")
        self.joint1 = setup.joint1
        rate = 1.0 / setup.period
        bw = self.bandwidth_hz if self.bandwidth_hz is not None else min(4.0, rate / 25.0)
        bw1 = self.joint1_bandwidth_hz if self.joint1_bandwidth_hz is not None else min(1.0, rate / 25.0)
        self.n = setup.n_joints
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
        self._period = float(setup.period)
        self._xi = 0.0                    # integrated joint-1 error of the rigid law (rad*s)
        self.lqi = Lqi(setup.period, self._tau_max[0], self.integral_limit, self.joint1_integral)
        self._schedule_lqi(setup)
        self._r1: float | None = None     # joint-1 reference at this cycle's SYNC (given one cycle before)
        self._jf = [0.0, 0.0]             # filtered reference jerk (rad/s^3) and its rate: at rest at the start
        self._ff_memo: tuple | None = None  # the last reference's feed-forward (see _feedforward)
        if self.modal_jerk_hz is not None:
            from scipy.linalg import expm

            wf = 2 * math.pi * self.modal_jerk_hz
            big = np.array([[0.0, 1.0, 0.0], [-wf * wf, -2 * wf, wf * wf], [0.0, 0.0, 0.0]])
            e = expm(big * setup.period)               # zero-order hold of the jerk over one period
            self._jf_a = [[float(v) for v in row] for row in e[:2, :2]]
            self._jf_b = [float(e[0, 2]), float(e[1, 2])]
        wn1 = 2 * math.pi * bw1
        a = wn1 * self.integral_ratio if self.joint1_integral else 0.0
        self._ki1 = a * wn1 ** 2                       # 1/s^3
        self._kd1_extra = a                            # 1/s
        self._kp1_extra = 2 * self.joint1_zeta * wn1 * a   # 1/s^2

    def _schedule_lqi(self, setup: ControllerSetup) -> None:
        """Give the harness the LQI's tables at its (q2, q3) points (with damping)."""
        if self.damping and setup.joint1 is not None:
            setup.joint1.schedule(lqi_tables(setup.joint1.points, self.weights))

    def describe(self) -> str:
        rigid = "rigid computed torque on joints 2-3" if self.fivebar else ""
        if self.damping:
            j1 = "LQI vibration damping on joint 1 from the Kalman filter's modal estimate"
        else:
            j1 = "rigid computed torque with integral action on joint 1, no vibration damping"
        return "; ".join(x for x in (j1, rigid) if x)

    def joint1_rigid_gains(self) -> tuple[float, float, float]:
        """Joint 1's law without damping per unit of its inertia J1: (kp 1/s^2, kd 1/s, ki 1/s^3) on
        ``tau1 = -J1 (kp e + kd ed + ki int e)`` (feed-forward aside)."""
        pd = self.ctrl1_pd
        return float(pd.kp[0]) + self._kp1_extra, float(pd.kd[0]) + self._kd1_extra, self._ki1

    def ahead(self, reference: Reference) -> None:
        """The reference-only part of the step that ``reference`` goes with, before its feedback arrives."""
        self._feedforward(reference)

    def _feedforward(self, r: Reference) -> tuple:
        """What a step (or stale cycle) with reference ``r`` needs of it alone, computed once per reference time:
        (t, q_ref, qd_ref, qdd_ref as lists, friction feed-forward per joint N*m, the 5-bar's joint-1
        inverse dynamics N*m or None, the filtered joint-1 jerk rad/s^3).  The jerk filter moves on here."""
        memo = self._ff_memo
        if memo is not None and memo[0] == r.t:
            return memo
        r_q, r_qd, r_qdd = r.q.tolist(), r.qd.tolist(), r.qdd.tolist()
        vis, cou = self._visc, self._coul
        ff = [vis[j] * r_qd[j] + cou[j] * math.tanh(r_qd[j] * 100.0) for j in range(self.n)]
        model = self.setup.model
        u_ff = (float(model.mass_matrix(r.q)[0, 0]) * r_qdd[0] + float(model.coriolis(r.q, r.qd)[0]) + ff[0]
                if self.fivebar else None)
        jerk = self._filtered_jerk(float(r.qddd[0])) if self.damping else 0.0
        memo = (r.t, r_q, r_qd, r_qdd, ff, u_ff, jerk)
        self._ff_memo = memo
        return memo

    def step(self, c: Cycle) -> Torques:
        setup = self.setup
        ql, qdl = c.q.tolist(), c.qd.tolist()
        r = c.reference
        _, r_q, r_qd, r_qdd, ff, u_ff, jerk = self._feedforward(r)
        q2, q3 = (ql[1], ql[2]) if self.n > 1 else (0.0, 0.0)
        sched = self.joint1.at(q2, q3)
        j1 = float(sched["inertia"][0])
        if u_ff is None:
            u_ff = j1 * r_qdd[0] + ff[0]
        p = self._period
        e1 = ql[0] - self._r1 if self._r1 is not None else 0.0     # joint-1 error at this SYNC (rad)
        self._r1 = r_q[0]
        tau = [0.0] * self.n
        if self.ctrl23 is not None:
            g = setup.model.gravity(c.q)
            ctl, m = self.ctrl23, self._inertia
            for i, j in enumerate((1, 2)):
                tau[j] = ctl.torque_of(i, ql[j], qdl[j], r_q[j], r_qd[j], r_qdd[j], float(g[j]), m[j]) + ff[j]
        if self.damping:
            if c.estimate is None:
                raise InputError("controller 'default' with damping needs the modal estimate")
            s_ref = reference_state(self._n_modes + 1, r_q[0], r_qd[0], r_qdd[0], jerk, sched["modal_gain"], u_ff)
            tau[0] = self.lqi.torque(c.estimate.state, s_ref, u_ff, sched["k"][0], float(sched["ki"][0]), e1)
        else:
            e1d = qdl[0] - r_qd[0]
            tau[0] = (self.ctrl1_pd.torque_of(0, ql[0], qdl[0], r_q[0], r_qd[0], r_qdd[0], 0.0, j1) + ff[0]
                      - j1 * (self._kp1_extra * e1 + self._kd1_extra * e1d + self._ki1 * self._xi))
            if self._ki1:
                self._xi = bounded_integral(self._xi + p * e1, j1 * self._ki1, 0.0, self.integral_limit,
                                            self._tau_max[0])
        lim = self._tau_max
        for j in range(self.n):
            t = tau[j]
            tau[j] = lim[j] if t > lim[j] else -lim[j] if t < -lim[j] else t
        return tau

    def _filtered_jerk(self, qddd: float) -> float:
        """The joint-1 reference jerk (rad/s^3) through the critically damped filter (one period on)."""
        if self.modal_jerk_hz is None:
            return qddd
        (a00, a01), (a10, a11) = self._jf_a
        y, yd = self._jf
        self._jf = [a00 * y + a01 * yd + self._jf_b[0] * qddd, a10 * y + a11 * yd + self._jf_b[1] * qddd]
        return self._jf[0]

    def stale(self, cycle: StaleCycle) -> Torques:
        """No feedback: repeat the last torque; the integral holds, the reference filter moves on."""
        self._r1 = float(cycle.reference.q[0])
        self._feedforward(cycle.reference)         # the reference filter moves on (once per reference)
        return cycle.last_torque


class JointPDController(ControllerBase):
    """PD with gravity compensation on every joint: ``tau = Kp e + Kd ed + g(q) + friction(qd_ref)``.

    Parameters: ``bandwidth_hz`` (default 1 Hz, at most rate/25) and ``zeta``
    (default 0.9) give ``Kp = m wn^2``, ``Kd = 2 zeta wn m`` on the diagonal of the
    rigid inertia at the start; or ``kp`` (N*m/rad) and ``kd`` (N*m*s/rad), a
    number or one per joint.
    """

    def __init__(self, bandwidth_hz: float | None = None, zeta: float = 0.9,
                 kp: float | Sequence[float] | None = None, kd: float | Sequence[float] | None = None) -> None:
        self.bandwidth_hz = _positive_or_none("bandwidth_hz", bandwidth_hz)
        self.zeta = _positive("zeta", zeta)
        if (kp is None) != (kd is None):
            raise InputError("controller parameters kp and kd: give both or neither")
        self.kp, self.kd = kp, kd

    #: PD control has no vibration damping
    damping = False

    def describe(self) -> str:
        return "PD with gravity compensation on every joint; no vibration damping"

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
