"""On-line estimates of what the joint-1 damping design depends on: the tip payload and the strip's stiffness.

The LQI of :mod:`controllers.damping` damps the strip well only on the plant it was designed for: its
Kalman filter and gains rest on the first modal frequencies, and those move by a factor 5.5 over a tip
payload of 0-0.5 kg and by +/-14 % over a bending stiffness EI of 0.7-1.3x (``docs/robustness.md``).
A fixed design cannot cover that (the third mode goes unstable at EI 0.85 with a design for 1.0; the
measured reduction halves at 2.5 % of frequency error), so the default controller schedules the design
on two estimates made here, both pure functions of what the controller is given each cycle:

* :class:`PayloadEstimator`: joints 2-3 carry gravity, so a tip mass shows in their torques.  The torque
  the drives apply (the last command) minus the rigid model's torque for the measured motion (the
  description's payload ``payload0``) is, for a point mass ``dm`` more at the tip, ``dm * Y(q, qd, qdd)``
  (:func:`payload_regressor`: gravity, inertia and centrifugal terms of the tip point); ``dm`` is its
  least-squares value over joints 2 and 3 through a first-order filter.  The joint acceleration is the
  backward difference of the measured velocity (the drives report it to 4e-5 rad/s).
* :class:`StiffnessEstimator`: the first mode's equation (paper eq. 32, mode 1, in strain units),
  ``e1'' + 2 zeta w1 e1' + w1^2 e1 = -beta q1'' - f``, holds for the first mode's share ``e1`` of the
  root strain with ``beta = s1 c1`` (gauge strain per modal coordinate times the joint-1 coupling) and
  the Coriolis forcing ``f`` known from the model; the strain of the higher modes is close to its
  quasi-static value ``g23 q1''`` there.  Both sides go through the same 4th-order low-pass (so the
  derivatives are states of the filter, and the higher modes are filtered out); ``w1^2`` is then the
  least-squares ratio of the two, exponentially weighted.  The stiffness scale is
  ``s = w1^2 / w1(EI = description)^2`` (EI scales every w_i^2 by s).  Before the strain has shown
  enough of the first mode the estimate is not trusted (:attr:`StiffnessEstimator.identified`).

Both are linear-in-the-parameter least squares on measured signals; neither needs the modal
frequencies it estimates to be right to start with.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .damping import DampingWeights, bounded_integral, reference_state
from .errors import InputError
from .interface import ControllerSetup, Cycle, Reference, StaleCycle, Torques
from .standard import DampedRigidController, _flag, _positive

__all__ = ["TipGeometry", "payload_regressor", "tip_terms", "regressor_of", "PayloadEstimator", "LowPass4",
           "StiffnessEstimator", "AdaptiveDampedController"]


@dataclass(frozen=True)
class TipGeometry:
    """Where a tip point mass sits: links 1 (``l1``, m) and the strip (``h4``, m), gravity (m/s^2)."""

    l1: float
    h4: float
    gravity: float


def payload_regressor(g: TipGeometry, q2: float, q3: float, qd1: float, qd2: float, qd3: float,
                      qdd1: float, qdd2: float, qdd3: float) -> tuple[float, float, float]:
    """Joint torques (N*m) per kg of point mass at the strip's (undeflected) tip, for the motion (q, qd, qdd).

    The tip is at radius ``r = l1 cos q2 - h4 cos q3`` and height ``z = l1 sin q2 - h4 sin q3`` in the plane
    that q1 turns about the vertical: joint 1 needs ``r^2 qdd1 + 2 r r' qd1``, joints 2-3
    ``(r'' - r qd1^2) dr/dq_j + (z'' + g) dz/dq_j``.
    """
    return regressor_of(tip_terms(g, q2, q3), g.gravity, qd1, qd2, qd3, qdd1, qdd2, qdd3)


def tip_terms(g: TipGeometry, q2: float, q3: float) -> tuple[float, ...]:
    """The tip's radius ``r`` and its derivatives at (q2, q3): ``(r, dr/dq2, dr/dq3, dz/dq2, dz/dq3)`` (m/rad)."""
    l1, h4 = g.l1, g.h4
    c2, s2, c3, s3 = math.cos(q2), math.sin(q2), math.cos(q3), math.sin(q3)
    return (l1 * c2 - h4 * c3, -l1 * s2, h4 * s3, l1 * c2, -h4 * c3)


def regressor_of(terms: tuple[float, ...], gravity: float, qd1: float, qd2: float, qd3: float, qdd1: float,
                 qdd2: float, qdd3: float) -> tuple[float, float, float]:
    """:func:`payload_regressor` from the :func:`tip_terms` at the configuration (d2r/dq2^2 = -dz/dq2, etc.)."""
    r, r2, r3, z2, z3 = terms
    rd = r2 * qd2 + r3 * qd3
    rdd = r2 * qdd2 + r3 * qdd3 - z2 * qd2 * qd2 - z3 * qd3 * qd3
    zdd = z2 * qdd2 + z3 * qdd3 + r2 * qd2 * qd2 + r3 * qd3 * qd3
    radial = rdd - r * qd1 * qd1
    vertical = zdd + gravity
    return (r * r * qdd1 + 2.0 * r * rd * qd1, radial * r2 + vertical * z2, radial * r3 + vertical * z3)


class PayloadEstimator:
    """The tip mass (kg) from joints 2-3's torques: ``payload0 + dm``, ``dm`` least squares through a low-pass.

    ``update(q, qd, tau_applied, tau_model)``: ``tau_applied`` the torques the drives apply now (the last
    command), ``tau_model`` the rigid model's torques for the measured motion at the description's payload
    (gravity, Coriolis, inertia, friction; joints 2 and 3 are used).  Two first-order filters: a fast one
    (``time_constant`` s), which is the estimate for ``track_time`` s from the start and from every moment
    the two differ by more than ``jump * (1 + mass / jump_scale)`` kg (a part gripped or released: the
    estimate then settles in some 0.1 s; the threshold grows with the mass, whose estimate wanders more
    during a swing when it is heavy), and a slow one (``slow_time_constant`` s) following it otherwise (a
    steady mass: quiet); the
    estimate is held within ``[m_min, m_max]``.  Until the first velocity difference exists the
    acceleration is taken as zero.
    """

    def __init__(self, geometry: TipGeometry, period: float, payload0: float, time_constant: float = 0.03,
                 m_min: float = 0.0, m_max: float = 2.0, slow_time_constant: float = 1.0, jump: float = 0.005,
                 track_time: float = 0.25, jump_scale: float = math.inf):
        self.geometry = geometry
        self.period = float(period)
        self.payload0 = float(payload0)
        self.m_min, self.m_max = float(m_min), float(m_max)
        self.alpha = 1.0 - math.exp(-self.period / time_constant)
        self.alpha_slow = 1.0 - math.exp(-self.period / slow_time_constant)
        self.jump = float(jump)
        self.jump_scale = float(jump_scale)
        self.track_cycles = int(round(track_time / self.period))
        self._track = self.track_cycles       # cycles left in which the estimate is the fast filter's
        self.mass = self.payload0
        self._fast = self.payload0
        self._qd: tuple[float, float, float] | None = None
        self.qdd = (0.0, 0.0, 0.0)

    @property
    def steady(self) -> bool:
        """Whether the estimate is the slow filter's (no change of the mass being followed)."""
        return self._track == 0

    def acceleration(self, qd: tuple[float, float, float]) -> tuple[float, float, float]:
        """Backward difference of the measured joint velocities (rad/s^2); kept as :attr:`qdd`."""
        last = self._qd
        self._qd = qd
        if last is None:
            return self.qdd
        p = self.period
        self.qdd = ((qd[0] - last[0]) / p, (qd[1] - last[1]) / p, (qd[2] - last[2]) / p)
        return self.qdd

    def update(self, q: tuple[float, float, float], qd: tuple[float, float, float],
               tau_applied: tuple[float, float], tau_model: tuple[float, float], terms: tuple | None = None) -> float:
        """One cycle; returns the estimated tip mass (kg).  ``terms``: :func:`tip_terms` near ``q`` (computed
        here when not given)."""
        qdd = self.qdd
        t = terms if terms is not None else tip_terms(self.geometry, q[1], q[2])
        _, y2, y3 = regressor_of(t, self.geometry.gravity, qd[0], qd[1], qd[2], qdd[0], qdd[1], qdd[2])
        den = y2 * y2 + y3 * y3
        if den > 1e-12:
            dm = ((tau_applied[0] - tau_model[0]) * y2 + (tau_applied[1] - tau_model[1]) * y3) / den
            m = self.payload0 + dm
            fast = self._fast = self._fast + self.alpha * (m - self._fast)
            # the slow filter follows a steady mass quietly; at the start and after a change beyond ``jump``
            # (a part gripped or released) the fast one is the estimate for ``track_time``
            if abs(fast - self.mass) > self.jump * (1.0 + self.mass / self.jump_scale):
                self._track = self.track_cycles
            if self._track > 0:
                self._track -= 1
                self.mass = fast
            else:
                self.mass += self.alpha_slow * (fast - self.mass)
            self.mass = min(self.m_max, max(self.m_min, self.mass))
        return self.mass


class LowPass4:
    """``wc^4 / (s + wc)^4`` discretised with a zero-order hold; its state is ``[y, y', y'', y''']``.

    ``step(u)`` returns ``(y, y', y'')`` at the sample (before ``u`` is applied) and advances one period.
    """

    def __init__(self, cutoff_hz: float, period: float):
        from scipy.linalg import expm

        w = 2.0 * math.pi * cutoff_hz
        a = np.zeros((4, 4))
        a[0, 1] = a[1, 2] = a[2, 3] = 1.0
        a[3] = [-w ** 4, -4 * w ** 3, -6 * w ** 2, -4 * w]
        big = np.zeros((5, 5))
        big[:4, :4] = a
        big[3, 4] = w ** 4
        e = expm(big * period)
        self._a = [[float(v) for v in row] for row in e[:4, :4]]
        self._b = [float(v) for v in e[:4, 4]]
        self.x = [0.0, 0.0, 0.0, 0.0]

    def reset(self, u: float) -> None:
        """At rest at the steady state of a constant input ``u``."""
        self.x = [float(u), 0.0, 0.0, 0.0]

    def step(self, u: float) -> tuple[float, float, float]:
        x = self.x
        a, b = self._a, self._b
        self.x = [a[i][0] * x[0] + a[i][1] * x[1] + a[i][2] * x[2] + a[i][3] * x[3] + b[i] * u for i in range(4)]
        return x[0], x[1], x[2]


class StiffnessEstimator:
    """The strip's stiffness scale ``s = EI / EI_description`` from the root strain and the joint-1 motion.

    Each cycle: :meth:`update` with the measured strain (-), the joint-1 angle (rad), the first mode's
    ``beta`` (strain per rad/s^2 of joint 1 through the coupling, ``s1 c1``), ``g23`` (quasi-static strain
    of the higher modes per rad/s^2 at the description's EI), ``forcing`` (the first mode's Coriolis
    forcing in strain units, ``s1 h1``), ``w1_0`` (rad/s, the first clamped frequency at the current
    payload and the description's EI) and ``zeta`` (modal damping ratio).

    ``time_constant`` (s) of the exponential weighting; updates are skipped while the filtered strain is
    below ``min_strain`` (the noise then dominates, and the estimate is kept).  :attr:`identified` turns
    true once the weighted first-mode information ``sum phi^2`` exceeds ``min_information`` (strain^2
    samples) and the estimate has settled (within ``settle_tol``, relative, over the last half period of
    the first mode and at least ``settle_min_s``), and stays true; :attr:`scale` is clamped to
    ``[s_min, s_max]``.  With ``freeze`` (default)
    the estimate is kept from then on: once the LQI damps the strip it shapes the strain after its own
    model, and the regression would then confirm whatever scale it was given (measured: a 3 % drift).
    """

    def __init__(self, period: float, cutoff_hz: float = 10.0, time_constant: float = 2.0,
                 min_strain: float = 1e-6, min_information: float = 3e-7, s_min: float = 0.4,
                 s_max: float = 2.0, prior: float = 1.0, freeze: bool = True, settle_tol: float = 0.01,
                 settle_min_s: float = 0.1):
        self.period = float(period)
        self._filter = LowPass4(cutoff_hz, period)       # one filter for three signals: strain, angle, forcing
        self._ad = np.array(self._filter._a)
        self._bd = np.array(self._filter._b).reshape(4, 1)
        self._x = np.zeros((4, 3))
        self.lam = math.exp(-self.period / time_constant)
        self.min_strain = float(min_strain)
        self.min_information = float(min_information)
        self.s_min, self.s_max = float(s_min), float(s_max)
        self.scale = float(prior)
        self.identified = False
        self.freeze = bool(freeze)
        self.settle_tol = float(settle_tol)
        self.settle_min_s = float(settle_min_s)
        self._hist: list[float] = []
        self._k = 0
        self._num = 0.0
        self._den = 0.0
        self._wden = 0.0
        self._info = 0.0
        self._started = False
        #: the first clamped frequency squared (rad^2/s^2) the regression measured, fixed when :attr:`identified`
        #: turns true: what the strain says whatever the payload estimate was meanwhile
        self.omega2: float | None = None

    def pause(self) -> None:
        """Nothing to learn now (the arm at rest): the next :meth:`update` starts the filters afresh, at rest at its
        sample; the regression and the settling history are kept."""
        self._started = False

    def restart(self) -> None:
        """Forget the regression (its coefficients rested on a payload that has since changed); the filters run on."""
        self._num = self._den = self._wden = self._info = 0.0
        self._hist.clear()

    @property
    def information(self) -> float:
        """The weighted sum of the squared first-mode strain (strain^2 samples)."""
        return self._info

    def update(self, strain: float, q1: float, beta: float, g23: float, forcing: float, w1_0: float,
               zeta: float, learn: bool = True) -> float:
        """One cycle; returns the stiffness scale (the last trusted value while there is too little signal).
        ``learn`` false: the filters move on, the regression takes nothing in (its coefficients are not right
        now)."""
        if self.identified and self.freeze:
            return self.scale
        u = (strain, q1, forcing)
        if not self._started:                 # the filters start at rest at the first sample
            self._x[0] = u
            self._started = True
        x = self._x
        (e0, _, f0), (e1, _, _), (e2, a2, _) = x[:3].tolist()
        self._x = self._ad @ x + self._bd * u
        s = self.scale
        w2_0 = w1_0 * w1_0
        phi = -(e0 - g23 / s * a2)                     # the first mode's strain share, filtered
        y = e2 + 2.0 * zeta * w1_0 * math.sqrt(s) * e1 + beta * a2 + f0
        if learn and abs(phi) >= self.min_strain:
            lam = self.lam
            psi = w2_0 * phi                           # y = s psi: s is the same whatever the payload
            self._num = lam * self._num + psi * y
            self._den = lam * self._den + psi * psi
            self._wden = lam * self._wden + w2_0 * phi * phi
            self._info = lam * self._info + phi * phi
            if self._den > 0.0:
                self.scale = min(self.s_max, max(self.s_min, self._num / self._den))
        # settled: enough first-mode information, and the estimate has stayed within ``settle_tol`` over the
        # last half period of the first mode (at least ``settle_min_s``)
        k = self._k
        self._k += 1
        if not self.identified and k % 10 == 0:
            hist = self._hist
            hist.append(self.scale)
            period1 = 2.0 * math.pi / (w1_0 * math.sqrt(self.scale))
            n = max(2, int(math.ceil(max(self.settle_min_s, 0.5 * period1) / (10 * self.period))) + 1)
            if len(hist) > 200:
                del hist[:-200]
            if self._info >= self.min_information and len(hist) >= n:
                recent = hist[-n:]
                if max(recent) - min(recent) <= self.settle_tol * self.scale:
                    self.identified = True
                    # s = sum(psi y) / sum(psi^2) with psi = w2_0 phi and y ~ omega^2 phi: omega^2 = s w2_eff,
                    # w2_eff = sum(w2_0^2 phi^2) / sum(w2_0 phi^2) (the w2_0 the regression's samples had)
                    self.omega2 = self.scale * (self._den / self._wden if self._wden > 0.0 else w2_0)
        return self.scale


# ---------------------------------------------------------------------- the controller


class AdaptiveDampedController(DampedRigidController):
    """The default controller: :class:`~controllers.standard.DampedRigidController`'s LQI, scheduled on line.

    The harness tabulates the joint-1 design (Kalman filter and LQI on this controller's :attr:`weights`) over
    the tip payload, the strip's stiffness scale and (q2, q3) when a controller declares :attr:`joint1_axes`;
    ``setup.joint1`` is then an adaptive table: ``at(q2, q3)`` at the point last given to ``set_point(payload,
    stiffness)``.  Each cycle this controller estimates the payload (:class:`PayloadEstimator`) and the
    stiffness scale (:class:`StiffnessEstimator`) and sets the point (the filter's next prediction and
    correction use it too).

    Joint 1 runs the collocated rigid law of ``damping = false`` (computed torque with integral action, on
    the estimated joint-1 inertia) until the stiffness is identified, which a move does within its first
    0.1-0.3 s; then the LQI takes over within ``blend_s`` (linear blend of the two torques).  Collocated
    PD on joint 1 is stable whatever the strip's frequencies; the LQI is stable on the design point it is
    scheduled on (:mod:`fivebar_hil.analysis.stability`).  Joints 2-3: the rigid computed torque of the
    standard controller with the estimated payload's torques (:func:`payload_regressor` at the reference) added.

    Parameters (besides the standard controller's): ``blend_s`` (0.1 s), ``payload_time_constant``
    (0.03 s), ``stiffness_time_constant`` (2 s), ``stiffness_cutoff_hz`` (10 Hz, the estimator's
    low-pass), ``hold_integral`` (true: joint 1's integral runs only while the reference stands still and the
    error is within ``integral_band``, 0.02 rad: it is there for the offset that Coulomb friction leaves).
    ``damping = false`` is the standard controller's ``--no-damping`` law, unscheduled (the baseline of the
    reductions); on a robot without adaptive tables (the single-link rig, or a loop slower than
    :attr:`min_rate_hz`) it is the standard controller.
    """

    #: the axes this controller schedules the joint-1 tables on (the harness builds those tables for it)
    joint1_axes: tuple[str, ...] | None = ("payload", "stiffness")
    #: below this loop rate (Hz) the harness gives the standard tables and this is the standard controller (the
    #: adaptive design's harder tip weight is not stable at 50 Hz on the full model)
    min_rate_hz = 100.0
    #: the LQI weights of the adaptive design: its design point is known (payload and stiffness are estimated),
    #: so the tip deflection is weighted harder than in the fixed design (5 um against 10 um per N*m; 3 um damps
    #: the light strip faster but leaves joint 1 lagging a picked part's move: 7x after its release, 12x at 5 um)
    adaptive_weights = DampingWeights(tip_deflection=5e-6)
    #: kg (grown by 1 + payload / 0.1 kg): a payload estimate this far from the one the first mode's frequency was
    #: measured with is another payload (a part gripped or released), not the estimate's wander
    payload_band = 0.015

    def __init__(self, damping: bool = True, blend_s: float = 0.1, payload_time_constant: float = 0.03,
                 stiffness_time_constant: float = 2.0, stiffness_cutoff_hz: float = 10.0,
                 hold_integral: bool = True, integral_band: float = 0.02, **params: Any) -> None:
        super().__init__(damping=damping, **params)
        self.hold_integral = _flag("hold_integral", hold_integral)
        self.integral_band = _positive("integral_band", integral_band)
        self.blend_s = _positive("blend_s", blend_s)
        self.payload_time_constant = _positive("payload_time_constant", payload_time_constant)
        self.stiffness_time_constant = _positive("stiffness_time_constant", stiffness_time_constant)
        self.stiffness_cutoff_hz = _positive("stiffness_cutoff_hz", stiffness_cutoff_hz)
        if self.damping:
            self.weights = self.adaptive_weights
        else:
            self.joint1_axes = None            # the plain rigid law on the description's tables
        self._scheduled = False

    def _schedule_lqi(self, setup: ControllerSetup) -> None:
        t = setup.joint1
        self._scheduled = bool(self.damping and self.fivebar and hasattr(t, "set_point"))
        if not self._scheduled:
            # no adaptive tables (the single-link rig, a slow loop, or without damping): the standard controller
            super()._schedule_lqi(setup)

    def prepare(self, setup: ControllerSetup) -> None:
        super().prepare(setup)
        if not self._scheduled:
            return
        t: Any = setup.joint1
        self._geom = t.geometry
        self._p0 = float(t.payload0)
        self._zeta = float(t.zeta)
        self._pe = PayloadEstimator(self._geom, setup.period, self._p0, self.payload_time_constant)
        self._se = StiffnessEstimator(setup.period, self.stiffness_cutoff_hz, self.stiffness_time_constant)
        self._payload = self._p0
        self._alpha = 0.0                      # share of the LQI in joint 1's torque
        self._dalpha = setup.period / self.blend_s
        self._xi_pd = 0.0
        self._last_tau: list[float] | None = None     # the torques acting now (this controller's last command)
        self._tables = t
        #: (payload kg, stiffness scale) the tables hold once the stiffness is identified
        self._follow: tuple[float, float] | None = None
        self._kept: float | None = None       # the stiffness scale kept while the payload changes
        t.set_point(self._payload, self._se.scale)
        #: the point last given to the tables, and how far it may move before they need it again
        self._sent = (self._payload, self._se.scale)
        self._quanta = (float(getattr(t, "payload_quantum", 0.0)), float(getattr(t, "stiffness_quantum", 0.0)))

    def describe(self) -> str:
        if not self._scheduled:
            return super().describe()
        return ("LQI vibration damping on joint 1 scheduled on on-line estimates of the tip payload (joints 2-3's "
                "torques) and of the strip's stiffness (the strain's first mode), collocated rigid law until the "
                "stiffness is identified; rigid computed torque with the estimated payload on joints 2-3")

    @property
    def schedule_point(self) -> tuple[float, float] | None:
        """(payload kg, stiffness scale) the joint-1 tables are scheduled on; None without adaptive tables."""
        if not self._scheduled:
            return None
        return self._sent

    @property
    def identified(self) -> bool:
        """Whether the stiffness estimate is trusted (the LQI is in)."""
        return bool(self._scheduled and self._se.identified)

    def _feedforward(self, r: Reference) -> tuple:
        """The standard controller's feed-forward memo extended by the torques per kg of tip mass along the
        reference (:func:`payload_regressor`), the rigid model's Coriolis torques there (for the payload
        estimator) and the tip terms; one Coriolis evaluation for both."""
        memo = self._ff_memo
        if memo is not None and memo[0] == r.t:
            return memo
        if not self._scheduled:
            return super()._feedforward(r)
        r_q, r_qd, r_qdd = r.q.tolist(), r.qd.tolist(), r.qdd.tolist()
        vis, cou = self._visc, self._coul
        tanh = math.tanh
        ff = [vis[j] * r_qd[j] + cou[j] * tanh(r_qd[j] * 100.0) for j in range(self.n)]
        model = self.setup.model
        cor = model.coriolis(r.q, r.qd).tolist()
        u_ff = float(model.mass_matrix(r.q)[0, 0]) * r_qdd[0] + cor[0] + ff[0]
        jerk = self._filtered_jerk(float(r.qddd[0]))
        terms = tip_terms(self._geom, r_q[1], r_q[2])
        y = regressor_of(terms, self._geom.gravity, r_qd[0], r_qd[1], r_qd[2], r_qdd[0], r_qdd[1], r_qdd[2])
        memo = (r.t, r_q, r_qd, r_qdd, ff, u_ff, jerk, y, cor, terms)
        self._ff_memo = memo
        return memo

    def _estimates(self, c: Cycle, ql: list[float], qdl: list[float], cor: list[float], terms: tuple,
                   g: list[float], still: bool) -> float:
        """This cycle's payload estimate (kg); the stiffness estimator moves on until it is identified, except
        while the arm is at rest (``still``: the reference stands; joint 1 too)."""
        qdv = (qdl[0], qdl[1], qdl[2])
        qdd = self._pe.acceleration(qdv)
        vis, cou, m = self._visc, self._coul, self._inertia
        tanh = math.tanh
        tm2 = g[1] + m[1] * qdd[1] + cor[1] + vis[1] * qdl[1] + cou[1] * tanh(qdl[1] * 1e3)
        tm3 = g[2] + m[2] * qdd[2] + cor[2] + vis[2] * qdl[2] + cou[2] * tanh(qdl[2] * 1e3)
        lt = self._last_tau
        # the first cycle's acting torques are the holding torques of the start-up, which a replay need not
        # have asked for: the estimate starts with the second cycle
        payload = (self._pe.update((ql[0], ql[1], ql[2]), qdv, (lt[1], lt[2]), (tm2, tm3), terms) if lt is not None
                   else self._payload)
        if self._se.identified:
            return payload
        if still and -1e-3 < qdl[0] < 1e-3:
            self._se.pause()                # the arm at rest: no first-mode signal to learn from, nothing to do
        else:
            co = self.joint1.at(ql[1], ql[2])
            beta, g23 = float(co["beta"][0]), float(co["g23"][0])
            q11, q12, q13, q22, q23, q33 = co["quad"].tolist()
            k11, k12, k13, k22, k23, k33 = co["kquad"].tolist()
            a, b, cc = qdl[0], qdl[1], qdl[2]
            aa, ab, ac, bb, bc, ccc = a * a, a * b, a * cc, b * b, b * cc, cc * cc
            strain = float(c.strain)
            forcing = (q11 * aa + q12 * ab + q13 * ac + q22 * bb + q23 * bc + q33 * ccc
                       + (k11 * aa + k12 * ab + k13 * ac + k22 * bb + k23 * bc + k33 * ccc) * strain)
            self._se.update(strain, ql[0], beta, g23, forcing, 1.0 / math.sqrt(float(co["w1"][0])), self._zeta)
            se = self._se
            if se.identified and se.omega2 is not None:
                # the payload the regression's samples stood for (its w2_0 = omega^2 / s), not this cycle's
                # estimate: at it the tables' stiffness is the regression's own scale
                self._follow = (self._tables.payload_of(math.sqrt(se.omega2 / se.scale)), se.scale)
        return payload

    def _point_for(self, payload: float) -> tuple[float, float]:
        """(payload kg, stiffness scale) the joint-1 tables are scheduled on.

        Until the stiffness is identified: the estimates.  Then the point the regression stood for (the payload
        whose first clamped frequency at the description's EI times the identified scale is the frequency the
        strain showed, :attr:`StiffnessEstimator.omega2`), held while the payload estimate wanders within
        ``payload_band`` of it: during a move that estimate is off by grams where the joints' friction differs
        from the description, and near no payload the first mode moves 3 % per gram; following it would move
        the first mode where the strain says it is not, and scaling the stiffness to keep the first mode would
        move the higher ones.  Beyond the band (a part gripped or released): the estimated payload at the
        identified stiffness, and once the payload estimate is steady again that point is held in turn."""
        se = self._se
        if self._follow is None:
            return payload, se.scale
        p_ref, scale = self._follow
        if self._kept is None:
            if abs(payload - p_ref) <= self.payload_band * (1.0 + p_ref / 0.1):
                return p_ref, scale
            self._kept = scale
        kept = self._kept
        if self._pe.steady:
            self._follow = (payload, kept)
            self._kept = None
        return payload, kept

    def step(self, c: Cycle) -> Torques:
        if not self._scheduled:
            return super().step(c)
        setup = self.setup
        ql, qdl = c.q.tolist(), c.qd.tolist()
        r = c.reference
        _, r_q, r_qd, r_qdd, ff, u_ff, jerk, yff, cor, terms = self._feedforward(r)
        q2, q3 = ql[1], ql[2]
        sched = self.joint1.at(q2, q3)              # at the point set last cycle (the filter's too)
        j1 = float(sched["inertia"][0])
        gain, ki_tab, modal_gain = sched["k"], float(sched["ki"][0]), sched["modal_gain"]
        p = self._period
        e1 = ql[0] - self._r1 if self._r1 is not None else 0.0
        self._r1 = r_q[0]
        g = setup.model.gravity(c.q).tolist()
        payload = self._estimates(c, ql, qdl, cor, terms, g, r_qd[0] == 0.0 and r_qdd[0] == 0.0)
        dm = payload - self._p0
        # ---- joints 2-3: rigid computed torque + the estimated payload's torques
        tau = [0.0] * self.n
        ctl, m = self.ctrl23, self._inertia
        assert ctl is not None                   # scheduled: the 5-bar
        for i, j in ((0, 1), (1, 2)):
            tau[j] = ctl.torque_of(i, ql[j], qdl[j], r_q[j], r_qd[j], r_qdd[j], g[j], m[j]) + ff[j] + dm * yff[j]
        # ---- joint 1: collocated rigid law until identified, then the LQI (blended)
        u1_ff = u_ff + dm * yff[0]
        alpha = self._alpha
        t_lqi = t_pd = 0.0
        lim1 = self._tau_max[0]
        if alpha < 1.0:
            e1d = qdl[0] - r_qd[0]
            t_pd = (self.ctrl1_pd.torque_of(0, ql[0], qdl[0], r_q[0], r_qd[0], r_qdd[0], 0.0, j1) + ff[0]
                    + dm * yff[0] - j1 * (self._kp1_extra * e1 + self._kd1_extra * e1d + self._ki1 * self._xi_pd))
            if self._ki1:
                self._xi_pd = bounded_integral(self._xi_pd + p * e1, j1 * self._ki1, 0.0, self.integral_limit, lim1)
        if alpha > 0.0 or self._se.identified:
            if c.estimate is None:
                raise InputError("controller 'default' with damping needs the modal estimate")
            s_ref = reference_state(self._n_modes + 1, r_q[0], r_qd[0], r_qdd[0], jerk, modal_gain, u1_ff)
            # the integral takes out the offset Coulomb friction leaves at rest; during a move the LQI lets
            # joint 1 lag on purpose (not to excite the strip), and integrating that lag winds it up
            hold = not self.hold_integral or (r_qd[0] == 0.0 and abs(e1) < self.integral_band)
            t_lqi = self.lqi.torque(c.estimate.state, s_ref, u1_ff, gain, ki_tab, e1, integrate=hold)
        tau[0] = (1.0 - alpha) * t_pd + alpha * t_lqi
        if self._se.identified:
            self._alpha = min(1.0, alpha + self._dalpha)
        lim = self._tau_max
        for j in range(self.n):
            t = tau[j]
            tau[j] = lim[j] if t > lim[j] else -lim[j] if t < -lim[j] else t
        self._last_tau = tau
        self._payload = payload
        at, scale = self._point_for(payload)
        sent = self._sent
        if abs(at - sent[0]) > self._quanta[0] or abs(scale - sent[1]) > self._quanta[1] * sent[1]:
            self.joint1.set_point(at, scale)   # type: ignore[attr-defined]
            self._sent = (at, scale)
        return tau

    def stale(self, cycle: StaleCycle) -> Torques:
        out = super().stale(cycle)
        if self._scheduled:
            self._last_tau = [float(v) for v in out]
        return out
