"""Joint-space reference trajectories: smooth moves, pick-and-place sequences, CSV files.

Every trajectory maps a time ``t`` (s, from 0 at its start) to joint
positions ``q_ref`` (rad), velocities ``qd_ref`` (rad/s) and accelerations
``qdd_ref`` (rad/s^2), arrays of shape (n_joints,): ``(q1, q2, q3)`` for the
5-bar (q1 = rotation of the linkage plane about the vertical axis, q2/q3 =
in-plane angles of links 1 and 2 from the horizontal, see
:mod:`fivebar_hil.config`), ``(q1,)`` for the single link (the hub angle).
Before ``t = 0`` a trajectory holds its first position, after ``duration`` its
last, with zero velocity and acceleration.

All of them are piecewise polynomials (:class:`scipy.interpolate.PPoly`),
held in :class:`PPolyTrajectory`.  Kinds of interpolation between waypoints
(:data:`KINDS`):

``"quintic"`` (alias ``"minimum-jerk"``)
    rest-to-rest: every waypoint is reached with zero velocity and
    acceleration.  Between two waypoints
    ``q = q_a + (q_b - q_a) * (10 s^3 - 15 s^4 + 6 s^5)``, ``s = (t - t_a)/T``,
    which is the minimum-jerk rest-to-rest motion (Flash & Hogan): the
    Euler-Lagrange equation of ``int (d^3q/dt^3)^2 dt`` is ``d^6q/dt^6 = 0``, a
    quintic, and the six end conditions fix it to this polynomial.  Peak speed
    ``15/8 * |dq| / T`` at mid-move, peak acceleration ``10/sqrt(3) * |dq|/T^2``.
``"via-quintic"``
    passes through interior waypoints without stopping: quintic Hermite
    segments with zero acceleration at every waypoint and, at an interior
    waypoint, the mean of the two neighbouring segment slopes as velocity when
    both slopes have the same sign (else zero, so direction reversals and
    dwells stop exactly).  Position, velocity and acceleration are continuous.
``"spline"``
    a C2 cubic spline (:class:`scipy.interpolate.CubicSpline`) with zero
    (clamped) end velocities.  A run of identical consecutive waypoints is an
    exact stop (a cubic spline would overshoot through it): splines are
    fitted between stops, each clamped to zero velocity at both ends; the
    acceleration may jump where the motion starts or stops.

Trajectories are checked against the joint limits (and, given a torque
model, the drives' torque limits) by :func:`controllers.limits.check_limits`;
:func:`load_csv` does it for every file before returning.
"""
from __future__ import annotations

import math
from array import array
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike
from scipy.interpolate import BPoly, CubicHermiteSpline, CubicSpline, PPoly

from .errors import InputError
from .limits import LimitSummary, RobotLimits, TorqueFn, check_limits

#: interpolation kinds accepted by :func:`point_to_point` and :func:`through_waypoints`
KINDS = ("quintic", "minimum-jerk", "via-quintic", "spline")

#: a polynomial piece whose total variation is below this (rad) counts as standing still
_STILL = 1e-12


@runtime_checkable
class Trajectory(Protocol):
    """What the control loop needs from a reference trajectory (times in s, joints in rad)."""

    name: str
    n_joints: int

    @property
    def duration(self) -> float:
        """Time (s) after which the trajectory holds its final position."""

    @property
    def t_end_of_last_move(self) -> float:
        """Time (s) at which the final move ends; the reference stands still from then on."""

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(q_ref, qd_ref, qdd_ref)`` at time ``t``: rad, rad/s, rad/s^2, each (n_joints,)."""

    def sample_many(self, ts: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The same for an array of N times: three arrays of shape (N, n_joints)."""


class PPolyTrajectory:
    """A trajectory given by a piecewise polynomial ``q(t)`` on ``[0, duration]``.

    ``pp`` is a :class:`scipy.interpolate.PPoly` with breakpoints from 0 to the
    duration (s) and values in rad, shape (n_joints,) (a scalar-valued ``pp``
    is a one-joint trajectory).  Velocity and acceleration are its exact
    derivatives.
    """

    def __init__(self, pp: PPoly, name: str = "trajectory") -> None:
        c = np.asarray(pp.c, dtype=float)
        if c.ndim == 2:
            c = c[:, :, None]
        x = np.asarray(pp.x, dtype=float)
        if c.ndim != 3 or x[0] != 0.0 or not np.all(np.diff(x) > 0):
            raise ValueError("pp must be a (vector-valued) PPoly with increasing breakpoints from t = 0")
        self.name = name
        self.n_joints = int(c.shape[2])
        self._pp = PPoly(c, x)
        self._dpp = self._pp.derivative(1)
        self._ddpp = self._pp.derivative(2)
        self._duration = float(x[-1])
        # standing still on interval i: the non-constant terms vary by less than _STILL
        h = np.diff(x)
        k = c.shape[0] - 1
        powers = np.arange(k, 0, -1)[:, None]                       # (k, 1): exponents of c[:-1]
        variation = (np.abs(c[:-1]) * (h[None, :] ** powers)[:, :, None]).sum(axis=0).max(axis=1)
        moving = np.flatnonzero(variation > _STILL)
        self._t_end = float(x[moving[-1] + 1]) if moving.size else 0.0
        self._q_first = self._pp(0.0)
        self._q_last = self._pp(self._duration)
        #: changes of the tip body along the trajectory (:class:`PayloadEvent`; the pick-and-place's picked part)
        self.payload_events: tuple = ()

    # ------------------------------------------------------------------ protocol
    @property
    def duration(self) -> float:
        """Time (s) after which the trajectory holds its final position."""
        return self._duration

    @property
    def t_end_of_last_move(self) -> float:
        """End (s) of the last polynomial piece that moves; 0 for a trajectory that never moves."""
        return self._t_end

    @property
    def knots(self) -> np.ndarray:
        """Breakpoints (s) of the piecewise polynomial."""
        return self._pp.x.copy()

    @property
    def pp(self) -> PPoly:
        """The position polynomial ``q(t)`` (rad), values of shape (n_joints,)."""
        return self._pp

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(q_ref, qd_ref, qdd_ref)`` at time ``t`` (s): rad, rad/s, rad/s^2, each (n_joints,)."""
        t = float(t)
        if t < 0.0 or t > self._duration:
            z = np.zeros(self.n_joints)
            return (self._q_first if t < 0.0 else self._q_last).copy(), z, z.copy()
        return self._pp(t), self._dpp(t), self._ddpp(t)

    def sample_many(self, ts: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``sample`` at N times ``ts`` (s): three arrays of shape (N, n_joints)."""
        ts = np.atleast_1d(np.asarray(ts, dtype=float))
        tc = np.clip(ts, 0.0, self._duration)
        inside = ((ts >= 0.0) & (ts <= self._duration))[:, None]
        return self._pp(tc), np.where(inside, self._dpp(tc), 0.0), np.where(inside, self._ddpp(tc), 0.0)

    # ------------------------------------------------------------------ checking
    def critical_times(self) -> np.ndarray:
        """Knots and the times of every joint's position and velocity extrema (s), sorted."""
        ts = [self._pp.x]
        for d in (self._dpp, self._ddpp):
            for j in range(self.n_joints):
                r = PPoly(d.c[:, :, j], d.x).roots(extrapolate=False)
                ts.append(r[np.isfinite(r)])
        return np.unique(np.concatenate(ts))

    def where(self, t: float, j: int) -> str:
        """Location of a problem with joint ``j`` (0-based) at time ``t`` (s), for messages."""
        return f"trajectory {self.name!r}: joint q{j + 1} (t = {t:.6g} s)"

    def __repr__(self) -> str:
        return (f"{type(self).__name__}({self.name!r}, n_joints={self.n_joints}, duration={self._duration:g} s, "
                f"t_end_of_last_move={self._t_end:g} s)")


# ---------------------------------------------------------------------- building blocks

def minimum_jerk(s: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rest-to-rest profile ``p(s) = 10 s^3 - 15 s^4 + 6 s^5`` and ``p'(s)``, ``p''(s)`` on s in [0, 1]."""
    x = np.clip(np.asarray(s, dtype=float), 0.0, 1.0)
    return (x ** 3 * (10 - 15 * x + 6 * x * x), 30 * x * x * (1 - x) ** 2, 60 * x * (1 - x) * (1 - 2 * x))


def _as_points(times: ArrayLike, positions: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(times, dtype=float).reshape(-1)
    q = np.asarray(positions, dtype=float)
    if q.ndim == 1:
        q = q[:, None]
    if q.ndim != 2 or q.shape[0] != t.size:
        raise InputError(f"waypoints: {t.size} times but positions of shape {np.shape(positions)}; "
                        "need one row of joint positions (rad) per time")
    if t.size < 2:
        raise InputError("waypoints: need at least two points")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))):
        raise InputError("waypoints: times and positions must be finite")
    if t[0] != 0.0:
        raise InputError(f"waypoints: the first time is {t[0]:g} s; it must be 0")
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        k = int(bad[0]) + 1
        raise InputError(f"waypoints: time {t[k]:g} s (point {k + 1}) does not increase (previous: {t[k - 1]:g} s)")
    return t, q


def _via_velocities(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Waypoint velocities (rad/s): mean neighbouring slope where both slopes share a sign, else 0."""
    slope = np.diff(q, axis=0) / np.diff(t)[:, None]
    v = np.zeros_like(q)
    left, right = slope[:-1], slope[1:]
    v[1:-1] = np.where(left * right > 0, 0.5 * (left + right), 0.0)
    return v


def _spline_with_stops(t: np.ndarray, q: np.ndarray) -> PPoly:
    """Clamped C2 cubic splines between exact stops (runs of identical rows); cubic PPoly."""
    m, n = t.size - 1, q.shape[1]
    c = np.zeros((4, m, n))
    c[3] = q[:-1]
    moving = np.any(q[1:] != q[:-1], axis=1)
    i = 0
    while i < m:
        if not moving[i]:
            i += 1
            continue
        k = i
        while k < m and moving[k]:
            k += 1
        c[:, i:k, :] = CubicSpline(t[i:k + 1], q[i:k + 1], bc_type="clamped").c
        i = k
    return PPoly(c, t)


def through_waypoints(times: ArrayLike, positions: ArrayLike, kind: str = "quintic",
                      name: str = "waypoints") -> PPolyTrajectory:
    """A trajectory through waypoints ``positions[k]`` (rad, (n_joints,)) at ``times[k]`` (s, from 0).

    ``kind`` is one of :data:`KINDS` (see the module docstring); every kind
    starts and ends at rest.
    """
    t, q = _as_points(times, positions)
    if kind in ("quintic", "minimum-jerk", "via-quintic"):
        v = _via_velocities(t, q) if kind == "via-quintic" else np.zeros_like(q)
        y = np.stack([q, v, np.zeros_like(q)], axis=1)              # (points, derivative, joint)
        pp = PPoly.from_bernstein_basis(BPoly.from_derivatives(t, y))
    elif kind == "spline":
        pp = _spline_with_stops(t, q)
    else:
        raise InputError(f"trajectory kind {kind!r}: must be one of {', '.join(KINDS)}")
    return PPolyTrajectory(pp, name)


def point_to_point(q0: ArrayLike, q1: ArrayLike, duration: float, kind: str = "quintic",
                   name: str = "point-to-point") -> PPolyTrajectory:
    """A rest-to-rest move from ``q0`` to ``q1`` (rad, scalars or (n_joints,)) in ``duration`` s.

    ``"quintic"``/``"minimum-jerk"`` (the same polynomial) and
    ``"via-quintic"`` give the quintic; ``"spline"`` between two points is the
    clamped cubic ``3 s^2 - 2 s^3``, whose acceleration jumps at both ends.
    """
    if not (math.isfinite(duration) and duration > 0):
        raise InputError(f"move duration {duration!r} s: must be > 0")
    a, b = np.broadcast_arrays(np.atleast_1d(np.asarray(q0, float)), np.atleast_1d(np.asarray(q1, float)))
    return through_waypoints([0.0, duration], np.stack([a, b]), kind, name)


class MoveSequence:
    """Builds a waypoint sequence from a start position: moves and dwells, then :meth:`build`.

    >>> traj = MoveSequence([0.0, 0.8, 2.4]).move_by([1.57, 0, 0], 1.0).dwell(0.5).build()
    """

    def __init__(self, start: ArrayLike) -> None:
        self._t = [0.0]
        self._q = [np.atleast_1d(np.asarray(start, dtype=float)).copy()]

    @property
    def position(self) -> np.ndarray:
        """The position (rad) reached so far."""
        return self._q[-1].copy()

    @property
    def time(self) -> float:
        """The time (s) reached so far."""
        return self._t[-1]

    def _append(self, q: ArrayLike, duration: float, what: str) -> MoveSequence:
        if not (math.isfinite(duration) and duration > 0):
            raise InputError(f"{what} duration {duration!r} s: must be > 0")
        q = np.broadcast_to(np.asarray(q, dtype=float), self._q[0].shape).copy()
        self._t.append(self._t[-1] + float(duration))
        self._q.append(q)
        return self

    def move_to(self, q: ArrayLike, duration: float) -> MoveSequence:
        """Move to ``q`` (rad) in ``duration`` (s)."""
        return self._append(q, duration, "move")

    def move_by(self, dq: ArrayLike, duration: float) -> MoveSequence:
        """Move by ``dq`` (rad) in ``duration`` (s)."""
        return self._append(self._q[-1] + np.asarray(dq, dtype=float), duration, "move")

    def dwell(self, duration: float) -> MoveSequence:
        """Stand still for ``duration`` (s)."""
        return self._append(self._q[-1], duration, "dwell")

    def build(self, kind: str = "quintic", name: str = "sequence") -> PPolyTrajectory:
        """The trajectory through the waypoints (see :func:`through_waypoints`)."""
        return through_waypoints(self._t, np.stack(self._q), kind, name)


# ---------------------------------------------------------------------- named trajectories

def _joint_arrays(cfg: RobotLimits) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    js = cfg.joints[:cfg.n_joints]
    return (np.array([j.initial_position for j in js]), np.array([j.position_min for j in js]),
            np.array([j.position_max for j in js]))


def _signed_move(cfg: RobotLimits, j: int, start: float, amount: float, what: str) -> float:
    """``start + amount`` if within joint ``j``'s limits, else ``start - amount``; else a InputError."""
    jp = cfg.joints[j]
    for target in (start + amount, start - amount):
        if jp.position_min <= target <= jp.position_max:
            return target
    raise InputError(f"{cfg.source}: {what}: joint q{j + 1} cannot move {amount:g} rad either way from "
                    f"{start:g} rad within its limits [{jp.position_min:g}, {jp.position_max:g}] rad")


@dataclass(frozen=True)
class PayloadEvent:
    """The tip body changes at trajectory time ``t`` (s) by ``mass`` (kg) and ``inertia`` (kg*m^2 about the
    bending axis): positive when a part is gripped, negative when it is released."""

    t: float
    mass: float
    inertia: float = 0.0


def pick_and_place(cfg: RobotLimits, *, swing: float | None = None, lower: Sequence[float] = (-0.24, -0.14),
                   move_time: float = 1.0, dwell: float = 0.5, rest: float = 2.0, start_hold: float = 0.0,
                   kind: str = "quintic", pick_mass: float = 0.0, pick_inertia: float = 0.0) -> PPolyTrajectory:
    """The default pick-and-place cycle, from the joints' initial positions ``H``.

    5-bar: after ``start_hold`` s, swing q1 by ``swing`` (default pi/2 rad;
    the other way if that would leave the joint limits) in ``move_time`` s
    while q2, q3 move by ``lower`` (rad; the default lowers the tip about
    0.1 m at nearly constant reach on the default robot, clipped 0.02 rad
    inside the limits) to the place pose; ``dwell`` s there; swing back and
    raise to ``H`` in ``move_time`` s; then ``rest`` s at ``H`` (keep it
    >= 1.5 s to measure residual vibration over the last second).
    Single link: the hub moves by ``swing`` (default pi/3 = 60 deg) and back.

    ``pick_mass`` (kg) > 0: a part of that mass (and rotary inertia ``pick_inertia``, kg*m^2, about the
    bending axis) is gripped at the start pose at rest (t = ``start_hold``, where the first move starts) and
    released at the place pose (when the first move ends); the trajectory's ``payload_events`` lists the two
    :class:`PayloadEvent` (the plant applies them; the controller is not told).
    """
    for name, v in (("pick_mass", pick_mass), ("pick_inertia", pick_inertia)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise InputError(f"pick-and-place: {name} = {v!r} must be a number >= 0")
    h, lo, hi = _joint_arrays(cfg)
    if swing is None:
        swing = math.pi / 2 if cfg.kind == "fivebar" else math.pi / 3
    place = h.copy()
    place[0] = _signed_move(cfg, 0, h[0], float(swing), "pick-and-place swing")
    if cfg.kind == "fivebar":
        drop = np.asarray(lower, dtype=float).reshape(2)
        margin = np.minimum(0.02, 0.25 * (hi[1:] - lo[1:]))
        place[1:] = np.clip(h[1:] + drop, lo[1:] + margin, hi[1:] - margin)
    seq = MoveSequence(h)
    if start_hold > 0:
        seq.dwell(start_hold)
    seq.move_to(place, move_time).dwell(dwell).move_to(h, move_time).dwell(rest)
    traj = seq.build(kind, "pick-and-place")
    if pick_mass > 0 or pick_inertia > 0:
        t0 = float(start_hold)
        traj.payload_events = (PayloadEvent(t0, float(pick_mass), float(pick_inertia)),
                               PayloadEvent(t0 + float(move_time), -float(pick_mass), -float(pick_inertia)))
    return traj


def step_q1(cfg: RobotLimits, *, amplitude: float = 0.2, move_time: float = 0.2, start_hold: float = 0.5,
            rest: float = 2.0) -> PPolyTrajectory:
    """A quick quintic step of q1 by ``amplitude`` rad (the other way if out of limits) in ``move_time`` s.

    The other joints stand still at their initial positions; ``start_hold`` s
    before the step, ``rest`` s after it.
    """
    h, _, _ = _joint_arrays(cfg)
    target = h.copy()
    target[0] = _signed_move(cfg, 0, h[0], float(amplitude), "step-q1")
    seq = MoveSequence(h)
    if start_hold > 0:
        seq.dwell(start_hold)
    return seq.move_to(target, move_time).dwell(rest).build("quintic", "step-q1")


def hold(cfg: RobotLimits, *, duration: float = 3.0) -> PPolyTrajectory:
    """Stand still at the joints' initial positions for ``duration`` s."""
    h, _, _ = _joint_arrays(cfg)
    return MoveSequence(h).dwell(duration).build("quintic", "hold")


def sweep(cfg: RobotLimits, *, fraction: float = 0.8, speed_fraction: float = 0.5,
          rest: float = 1.5) -> PPolyTrajectory:
    """Every joint at once from its initial position to the low and high ends of ``fraction`` of its range and back.

    Rest-to-rest quintic moves, each timed so that no joint's peak speed
    exceeds ``speed_fraction * velocity_max``; then ``rest`` s.
    """
    if not (0 < fraction <= 1 and 0 < speed_fraction <= 1):
        raise InputError(f"sweep: fraction = {fraction!r} and speed_fraction = {speed_fraction!r} must be in (0, 1]")
    h, lo, hi = _joint_arrays(cfg)
    vmax = np.array([j.velocity_max for j in cfg.joints[:cfg.n_joints]])
    margin = 0.5 * (1 - fraction) * (hi - lo)
    low, high = np.minimum(lo + margin, h), np.maximum(hi - margin, h)
    seq = MoveSequence(h)
    for target in (low, high, h):
        t_move = max(float(np.max(15 / 8 * np.abs(target - seq.position) / (speed_fraction * vmax))), 0.2)
        seq.move_to(target, t_move)
    return seq.dwell(rest).build("quintic", "sweep")



# ---------------------------------------------------------------------- excitation

def clamped_free_hz(length: float, ei: float, rho: float, payload_mass: float = 0.0, n: int = 2) -> np.ndarray:
    """First ``n`` natural frequencies (Hz) of a uniform clamped-free beam with a tip point mass.

    Roots of ``1 + cos(bL) cosh(bL) + mu bL (cos(bL) sinh(bL) - sin(bL) cosh(bL)) = 0``,
    ``mu = payload_mass / (rho length)``, ``omega = (bL)^2 sqrt(ei / (rho length^4))``; the tip's
    rotary inertia is left out (it only sets how wide the excitation band must be here).
    """
    from scipy.optimize import brentq

    mu = payload_mass / (rho * length)

    def f(x: float) -> float:
        # divided by cosh(x) to keep it bounded
        return 1.0 / math.cosh(x) + math.cos(x) + mu * x * (math.cos(x) * math.tanh(x) - math.sin(x))

    roots: list[float] = []
    x, step = 1e-3, 0.01
    while len(roots) < n:
        if f(x) * f(x + step) < 0:
            roots.append(brentq(f, x, x + step, xtol=1e-12))
        x += step
    return np.array(roots) ** 2 * math.sqrt(ei / (rho * length ** 4)) / (2 * math.pi)


class ChirpTrajectory(PPolyTrajectory):
    """A joint-1 chirp (:func:`chirp`); ``band_hz`` (f_lo, f_hi) and ``sweep_time`` (s) say what it covers."""

    band_hz: tuple[float, float]
    sweep_time: float
    start_hold: float


def chirp(cfg: RobotLimits, *, band_hz: Sequence[float] | None = None, sweep_time: float = 24.0,
          amplitude: float = 0.015, speed_fraction: float = 0.3, torque_fraction: float = 0.25,
          taper: float = 0.5, start_hold: float = 0.2, rest: float = 2.0,
          torque_fn: TorqueFn | None = None, torque_limit: ArrayLike | None = None,
          knot_step: float = 1e-3) -> ChirpTrajectory:
    """An exponential chirp of joint 1 about its initial position; the other joints hold theirs.

    ``q1(t) = q1_0 + w(t) A(f(t)) sin(phi(t))`` with the instantaneous frequency
    ``f(t) = f_lo (f_hi / f_lo)^(t / sweep_time)`` (s after ``start_hold``), so every mode
    gets the same number of cycles per octave; ``w`` raises and lowers the envelope over
    ``taper`` s (raised cosine: the move starts and ends at rest); then ``rest`` s still (the
    free decay).  The amplitude (rad) is the smallest of ``amplitude``, the joint's limits
    (``amplitude`` also keeps ``2 amplitude`` inside them), ``speed_fraction * velocity_max /
    (2 pi f)`` and ``torque_fraction * torque_limit / (J1 (2 pi f)^2)`` (smoothly combined),
    ``J1`` the joint-1 inertia from ``torque_fn`` at the start (N*m per rad/s^2); without a
    torque model the torque bound is left to the limit check.

    ``band_hz``: default from 0.5 x the first to 1.5 x the second clamped-free mode of the
    configured strip (:func:`clamped_free_hz`, payload included): the band covers the link's
    first two modes whatever the hub does -- up to the loop rate / :data:`CHIRP_RATE_RATIO` (at a low
    rate the band ends there, and the second mode may lie above it).  The polynomial is a quintic Hermite interpolant of
    the exact position, velocity and acceleration at knots ``knot_step`` s apart.
    """
    _check_chirp_rate(cfg)
    f_lo, f_hi = _chirp_band(cfg, band_hz)
    _check_chirp_settings(sweep_time, amplitude, taper, speed_fraction, torque_fraction)
    h, lo, hi = _joint_arrays(cfg)
    room = min(h[0] - lo[0], hi[0] - h[0])
    a0 = min(float(amplitude), 0.5 * room)
    if not a0 > 0:
        raise InputError(f"{cfg.source}: chirp: joint q1 starts at its limit; no room to move")
    vmax = cfg.joints[0].velocity_max
    inertia, tau1 = _joint1_inertia(cfg, h, torque_fn, torque_limit)
    k = f_hi / f_lo
    amp = _chirp_amplitude(a0, speed_fraction * vmax, inertia, torque_fraction * tau1)
    envelope = _chirp_envelope(amp, f_lo, k, sweep_time, taper)
    s, motion = _chirp_knots(envelope, f_lo, k, sweep_time, knot_step)
    pp = _chirp_ppoly(h, cfg.n_joints, s + start_hold, motion, start_hold, rest)
    traj = ChirpTrajectory(pp, "chirp")
    traj.band_hz = (f_lo, f_hi)
    traj.sweep_time = float(sweep_time)
    traj.start_hold = float(start_hold)
    return traj


def _chirp_band(cfg: RobotLimits, band_hz: Sequence[float] | None) -> tuple[float, float]:
    """The chirp's band (f_lo, f_hi) in Hz: ``band_hz``, by default 0.5 x the first to 1.5 x the second
    clamped-free mode of ``cfg``'s flexible link; InputError unless 0 < f_lo < f_hi, both finite."""
    if band_hz is None:
        b = getattr(cfg, "beam", None)
        if b is None:
            raise InputError(f"{cfg.source}: chirp: give band_hz (the robot description has no flexible link)")
        f = clamped_free_hz(b.length, b.ei, b.rho, b.payload_mass, 2)
        band_hz = (0.5 * float(f[0]), _loop_ceiling(cfg, 1.5 * float(f[1])))
    f_lo, f_hi = (float(v) for v in band_hz)
    if not (math.isfinite(f_lo) and math.isfinite(f_hi) and 0 < f_lo < f_hi):
        raise InputError(f"chirp: band {f_lo:g}-{f_hi:g} Hz: needs 0 < f_lo < f_hi (the loop rate caps the top at "
                         f"rate / {CHIRP_RATE_RATIO:g}: use a faster rate)")
    return f_lo, f_hi


#: the chirp's top frequency is at most the loop rate over this: ten samples a period, the drives' one-cycle delay
#: costing at most 36 degrees of phase (faster, a loop at low rate drives the hub into its limits)
CHIRP_RATE_RATIO = 10.0


#: the slowest loop (Hz) a chirp runs at: below it the drives' one-cycle delay lets the strip's first resonance
#: drive joint 1 past its speed limit or the gauge to full scale (measured on the sweep grid's plants, payload
#: 0-0.5 kg, EI 0.7-1.3x: at 100 Hz 2 of 3 nominal-payload plants stop, at 200 Hz one of 12, at 250 Hz and above
#: none; docs/analyses.md)
CHIRP_MIN_RATE_HZ = 250.0


def _check_chirp_rate(cfg: RobotLimits) -> None:
    """InputError when the robot description's loop rate is below :data:`CHIRP_MIN_RATE_HZ`."""
    rate = float(getattr(getattr(cfg, "bus", None), "rate_hz", 0.0) or 0.0)
    if 0 < rate < CHIRP_MIN_RATE_HZ:
        raise InputError(f"trajectory 'chirp' at {rate:g} Hz: needs a loop rate of at least {CHIRP_MIN_RATE_HZ:g} Hz "
                         "(slower, the drives' one-cycle delay lets the strip's first resonance drive joint 1 past "
                         "its limits)")


def _loop_ceiling(cfg: RobotLimits, f_hi: float) -> float:
    """``f_hi`` (Hz) capped at the loop rate / :data:`CHIRP_RATE_RATIO` (the robot description's ``bus.rate_hz``)."""
    bus = getattr(cfg, "bus", None)
    rate = float(getattr(bus, "rate_hz", 0.0) or 0.0)
    return min(f_hi, rate / CHIRP_RATE_RATIO) if rate > 0 else f_hi


def _check_chirp_settings(sweep_time: float, amplitude: float, taper: float, speed_fraction: float,
                          torque_fraction: float) -> None:
    """InputError unless sweep_time (s), amplitude (rad) and taper (s) are finite and > 0 and the speed and
    torque fractions are in (0, 1]."""
    for name, v in (("sweep_time", sweep_time), ("amplitude", amplitude), ("taper", taper)):
        if not (math.isfinite(v) and v > 0):
            raise InputError(f"chirp: {name} = {v!r}: must be > 0")
    if not (0 < speed_fraction <= 1 and 0 < torque_fraction <= 1):
        raise InputError("chirp: speed_fraction and torque_fraction must be in (0, 1]")


def _joint1_inertia(cfg: RobotLimits, h: np.ndarray, torque_fn: TorqueFn | None,
                    torque_limit: ArrayLike | None) -> tuple[float | None, float]:
    """(J1, joint 1's torque limit): the joint-1 inertia at positions ``h`` (rad) from ``torque_fn`` (N*m per
    rad/s^2, the torque of a unit joint-1 acceleration less the torque at rest) and the limit (N*m); (None, 0)
    without a torque model and limit."""
    if torque_fn is None or torque_limit is None:
        return None, 0.0
    z = np.zeros(cfg.n_joints)
    e1 = z.copy()
    e1[0] = 1.0
    inertia = float(np.asarray(torque_fn(h, z, e1))[0] - np.asarray(torque_fn(h, z, z))[0])
    tau1 = float(np.broadcast_to(np.asarray(torque_limit, dtype=float), (cfg.n_joints,))[0])
    return inertia, tau1


def _chirp_amplitude(a0: float, speed: float, inertia: float | None,
                     torque: float) -> Callable[[np.ndarray], np.ndarray]:
    """The amplitude (rad) at frequencies ``fr`` (Hz): ``a0`` (rad), ``speed / (2 pi f)`` (``speed``: the allowed
    speed, rad/s) and, with a positive ``inertia`` (N*m per rad/s^2), ``torque / (J1 (2 pi f)^2)`` (``torque``:
    the allowed torque, N*m), smoothly combined (a 4-norm of their inverses)."""
    def amp(fr: np.ndarray) -> np.ndarray:
        w = 2 * math.pi * fr
        parts = [np.full_like(fr, a0) ** -4, (speed / w) ** -4]
        if inertia is not None and inertia > 0:
            parts.append((torque / (inertia * w * w)) ** -4)
        return sum(parts) ** -0.25
    return amp


def _chirp_envelope(amp: Callable[[np.ndarray], np.ndarray], f_lo: float, k: float, sweep_time: float,
                    taper: float) -> Callable[[np.ndarray], np.ndarray]:
    """The envelope (rad) at times ``s`` (s into the sweep): the amplitude at the instantaneous frequency
    ``f_lo k^(s / sweep_time)`` (Hz) times raised-cosine tapers of ``taper`` s at both ends."""
    def envelope(s: np.ndarray) -> np.ndarray:
        fr = f_lo * k ** (np.clip(s, 0.0, sweep_time) / sweep_time)
        up = np.clip(s / taper, 0.0, 1.0)
        down = np.clip((sweep_time - s) / taper, 0.0, 1.0)
        w = 0.25 * (1 - np.cos(np.pi * up)) * (1 - np.cos(np.pi * down))
        return w * amp(fr)
    return envelope


def _chirp_knots(envelope: Callable[[np.ndarray], np.ndarray], f_lo: float, k: float, sweep_time: float,
                 knot_step: float) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Knot times ``s`` (s into the sweep, ``knot_step`` s apart) and joint 1's offset there: (q rad, qd rad/s,
    qdd rad/s^2) of ``envelope(s) sin(phi(s))``, the envelope's derivatives by central differences, all three
    zero at both ends."""
    lnk = math.log(k)
    n_knots = int(math.ceil(sweep_time / knot_step))
    s = np.linspace(0.0, sweep_time, n_knots + 1)
    d = 1e-5
    e = envelope(s)
    e1 = (envelope(s + d) - envelope(s - d)) / (2 * d)
    e2 = (envelope(s + d) - 2 * e + envelope(s - d)) / (d * d)
    e[[0, -1]] = e1[[0, -1]] = e2[[0, -1]] = 0.0
    phi = 2 * math.pi * f_lo * sweep_time / lnk * (k ** (s / sweep_time) - 1.0)
    w1 = 2 * math.pi * f_lo * k ** (s / sweep_time)
    w2 = w1 * lnk / sweep_time
    sp, cp = np.sin(phi), np.cos(phi)
    q = e * sp
    qd = e1 * sp + e * w1 * cp
    qdd = e2 * sp + 2 * e1 * w1 * cp + e * w2 * cp - e * w1 * w1 * sp
    return s, (q, qd, qdd)


def _chirp_ppoly(h: np.ndarray, n: int, t: np.ndarray, motion: tuple[np.ndarray, np.ndarray, np.ndarray],
                 start_hold: float, rest: float) -> PPoly:
    """The quintic Hermite interpolant through joint 1's (q, qd, qdd) ``motion`` about ``h`` (rad) at times ``t``
    (s), the other joints at ``h``; a knot at rest at 0 with ``start_hold`` > 0 and ``rest`` s after the end."""
    q, qd, qdd = motion
    y = np.zeros((len(t), 3, n))
    y[:, 0, :] = h
    y[:, 0, 0] += q
    y[:, 1, 0] = qd
    y[:, 2, 0] = qdd
    pieces = [y]
    times = [t]
    if start_hold > 0:
        first = np.zeros((1, 3, n))
        first[0, 0] = h
        pieces.insert(0, first)
        times.insert(0, np.array([0.0]))
    if rest > 0:
        last = np.zeros((1, 3, n))
        last[0, 0] = h
        pieces.append(last)
        times.append(np.array([t[-1] + rest]))
    return PPoly.from_bernstein_basis(BPoly.from_derivatives(np.concatenate(times), np.concatenate(pieces)))


_REGISTRY: dict[str, tuple[Callable[..., PPolyTrajectory], str]] = {
    "pick-and-place": (pick_and_place, "swing q1 90 deg in 1 s while lowering q2/q3, dwell, swing back, "
                                       "rest 2 s (single link: 60 deg hub move and back)"),
    "step-q1": (step_q1, "quick 0.2 rad quintic step of q1 in 0.2 s after 0.5 s, then rest 2 s"),
    "hold": (hold, "stand still at the initial positions for 3 s"),
    "sweep": (sweep, "all joints through 80 % of their range and back at half speed, then rest 1.5 s"),
    "chirp": (chirp, "joint 1 alone: exponential chirp over 0.5 x the first to 1.5 x the second mode of the "
                     "strip in 24 s within speed and torque limits, then rest 2 s (excitation for identify)"),
}

#: the trajectory used when none is named
DEFAULT_TRAJECTORY = "pick-and-place"


def list_trajectories() -> dict[str, str]:
    """Names of the named trajectories (default first) -> one-line descriptions."""
    return {name: desc for name, (_, desc) in _REGISTRY.items()}


def named_trajectory(name: str, cfg: RobotLimits, **params: Any) -> PPolyTrajectory:
    """The named trajectory for robot ``cfg``; ``params`` are the builder's keyword arguments."""
    key = name.strip().lower().replace("_", "-")
    if key not in _REGISTRY:
        raise InputError(f"unknown trajectory {name!r}; named trajectories: {', '.join(_REGISTRY)}")
    return _REGISTRY[key][0](cfg, **params)


# ---------------------------------------------------------------------- CSV files

class CsvTrajectory(PPolyTrajectory):
    """A trajectory read from a CSV file; messages name the file, line and column."""

    def __init__(self, pp: PPoly, path: str, lines: Sequence[int], has_velocity: bool) -> None:
        super().__init__(pp, Path(path).name)
        self.path = str(path)
        self.lines = tuple(lines)
        self.has_velocity = has_velocity
        #: what the file needs (set by :func:`load_csv` once it passed the checks)
        self.limits: LimitSummary | None = None

    def where(self, t: float, j: int) -> str:
        x = self._pp.x
        k = int(np.argmin(np.abs(x - t)))
        if abs(x[k] - t) <= 1e-9 * max(1.0, abs(t)):
            return f"{self.path}:{self.lines[k]}: column q{j + 1} (t = {t:.6g} s)"
        i = int(np.clip(np.searchsorted(x, t, side="right") - 1, 0, len(self.lines) - 2))
        return (f"{self.path}:{self.lines[i]}: column q{j + 1} (t = {t:.6g} s, between lines "
                f"{self.lines[i]} and {self.lines[i + 1]})")


def _read_rows(path: Path, cfg: RobotLimits) -> tuple[list[str], np.ndarray, list[int]]:
    """Parse and validate the rows of a trajectory file: (column names, values (rows, cols), line numbers).

    The file is read line by line into flat arrays of floats (no copy of its text, no list per row).
    """
    try:
        with open(path, encoding="utf-8-sig") as f:
            return _parse_rows(path, f, cfg)
    except FileNotFoundError:
        raise InputError(f"{path}: trajectory file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read trajectory file: {e}") from None


def _parse_rows(path: Path, f: Any, cfg: RobotLimits) -> tuple[list[str], np.ndarray, list[int]]:
    """The header, values (rows, cols) and line numbers of the lines of trajectory file ``f`` (named ``path``)."""
    n = cfg.n_joints
    pos_cols = ["t"] + [f"q{i + 1}" for i in range(n)]
    vel_cols = [f"qd{i + 1}" for i in range(n)]
    expected = f"'{', '.join(pos_cols)}' (optionally followed by '{', '.join(vel_cols)}')"
    header: list[str] | None = None
    values = array("d")
    lines = array("q")
    t_last = 0.0
    for ln, raw in enumerate(f, start=1):
        body = raw.split("#", 1)[0].strip()
        if not body:
            continue
        cells = [c.strip() for c in body.split(",")]
        if header is None:
            header = _parse_header(path, ln, cells, (pos_cols, pos_cols + vel_cols), expected, cfg)
            continue
        row = _parse_row(path, ln, cells, header)
        if not lines and row[0] != 0.0:
            raise InputError(f"{path}:{ln}: column t = {cells[0]}: the first point must be at t = 0")
        if lines and not row[0] > t_last:
            raise InputError(f"{path}:{ln}: column t = {cells[0]}: time must increase (line {lines[-1]} "
                             f"has t = {t_last:g})")
        values.extend(row)
        lines.append(ln)
        t_last = row[0]
    if header is None:
        raise InputError(f"{path}: empty trajectory file; expected a header line {expected} and rows")
    if len(lines) < 2:
        raise InputError(f"{path}: {len(lines)} data row(s); a trajectory needs at least two (t = 0 and an end)")
    data = np.frombuffer(values, dtype=float).reshape(len(lines), len(header)).copy()
    return header, data, lines.tolist()


def _parse_header(path: Path, ln: int, cells: list[str], allowed: tuple[list[str], ...], expected: str,
                  cfg: RobotLimits) -> list[str]:
    """The column names of header line ``cells`` (line ``ln`` of ``path``, lower case), one of ``allowed``; else
    an InputError saying what was ``expected``."""
    names = [c.lower() for c in cells]
    if names not in allowed:
        n = cfg.n_joints
        looks_numeric = all(_is_number(c) for c in cells)
        what = "no header line" if looks_numeric else f"header {', '.join(cells)!r}"
        raise InputError(f"{path}:{ln}: {what}; expected {expected} for a {cfg.kind} robot "
                         f"with {n} joint{'s' if n > 1 else ''}")
    return names


def _parse_row(path: Path, ln: int, cells: list[str], header: list[str]) -> list[float]:
    """The values of data line ``cells`` (line ``ln`` of ``path``; t in s, positions in rad, velocities in rad/s),
    one per ``header`` column, each a finite number; else an InputError."""
    if len(cells) != len(header):
        raise InputError(f"{path}:{ln}: {len(cells)} columns; the header has {len(header)} ({', '.join(header)})")
    row = []
    for name, cell in zip(header, cells, strict=False):
        try:
            v = float(cell)
        except ValueError:
            raise InputError(f"{path}:{ln}: column {name} = {cell!r}: not a number") from None
        if not math.isfinite(v):
            raise InputError(f"{path}:{ln}: column {name} = {cell!r}: must be finite")
        row.append(v)
    return row


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def load_csv(path: str | Path, cfg: RobotLimits, torque_fn: TorqueFn | None = None,
             torque_limit: ArrayLike | None = None, *, q_start: ArrayLike | None = None,
             start_tolerance: float = 1e-2, dt: float = 1e-3) -> CsvTrajectory:
    """Read and check a trajectory file; raise :class:`InputError` (file:line: column ...) on any problem.

    Format: comma-separated, a header line ``t, q1, q2, q3`` (single link:
    ``t, q1``), optionally followed by velocity columns ``qd1, qd2, qd3``;
    then one row per point, t in s from exactly 0, strictly increasing,
    positions in rad, velocities in rad/s.  ``#`` starts a comment; blank
    lines are ignored.  Without velocity columns the points are joined by
    clamped C2 cubic splines (exact stops at runs of identical rows, see
    ``"spline"`` in the module docstring); with them, by a C1 cubic Hermite
    spline through the given velocities, which must then be zero at the first
    and last rows.  Rows are checked against the position and speed limits,
    then the interpolant itself by :func:`~controllers.limits.check_limits`
    (start within ``start_tolerance`` rad of ``q_start``, default the initial
    positions; torques when ``torque_fn`` and ``torque_limit`` (N*m) are given).
    """
    path = Path(path)
    header, data, lines = _read_rows(path, cfg)
    n = cfg.n_joints
    t, q = data[:, 0], data[:, 1:1 + n]
    qd = data[:, 1 + n:] if len(header) > 1 + n else None
    for j, jp in enumerate(cfg.joints[:n]):
        for k in np.flatnonzero((q[:, j] < jp.position_min) | (q[:, j] > jp.position_max)):
            raise InputError(f"{path}:{lines[k]}: column q{j + 1} = {q[k, j]:g}: outside the joint limits "
                            f"[{jp.position_min:g}, {jp.position_max:g}] rad")
        if qd is not None:
            for k in np.flatnonzero(np.abs(qd[:, j]) > jp.velocity_max):
                raise InputError(f"{path}:{lines[k]}: column qd{j + 1} = {qd[k, j]:g}: exceeds velocity_max "
                                f"= {jp.velocity_max:g} rad/s")
            for end in (0, len(lines) - 1):
                if qd[end, j] != 0.0:
                    raise InputError(f"{path}:{lines[end]}: column qd{j + 1} = {qd[end, j]:g}: the "
                                    f"{'first' if end == 0 else 'last'} point must be at rest (0 rad/s)")
    pp = CubicHermiteSpline(t, q, qd) if qd is not None else _spline_with_stops(t, q)
    traj = CsvTrajectory(pp, str(path), lines, qd is not None)
    traj.limits = check_limits(traj, cfg, torque_fn, torque_limit, dt, q_start=q_start,
                               start_tolerance=start_tolerance)
    return traj


def list_examples() -> list[str]:
    """Names of the example trajectory files shipped in ``controllers/examples``."""
    d = resources.files("controllers").joinpath("examples")
    return sorted(p.name[:-4] for p in d.iterdir() if p.name.endswith(".csv"))


def example_path(name: str) -> Path:
    """Path of the shipped example trajectory ``name`` (see :func:`list_examples`)."""
    if name not in list_examples():
        raise InputError(f"unknown example trajectory {name!r}; examples: {', '.join(list_examples())}")
    return Path(str(resources.files("controllers").joinpath("examples", f"{name}.csv")))


def trajectory_from_spec(spec: str, cfg: RobotLimits, torque_fn: TorqueFn | None = None,
                         torque_limit: ArrayLike | None = None, *, q_start: ArrayLike | None = None,
                         dt: float = 1e-3) -> tuple[PPolyTrajectory, LimitSummary]:
    """A checked trajectory from a name (:func:`list_trajectories`) or a CSV file path, and its peaks."""
    key = spec.strip().lower().replace("_", "-")
    if key in _REGISTRY:
        # the chirp sizes its amplitude from the torque model (joint-1 inertia) and limits
        extra = {"torque_fn": torque_fn, "torque_limit": torque_limit} if key == "chirp" else {}
        traj = named_trajectory(key, cfg, **extra)
        return traj, check_limits(traj, cfg, torque_fn, torque_limit, dt, q_start=q_start)
    if Path(spec).is_file():
        csv = load_csv(spec, cfg, torque_fn, torque_limit, q_start=q_start, dt=dt)
        assert csv.limits is not None
        return csv, csv.limits
    raise InputError(f"trajectory {spec!r}: neither a named trajectory ({', '.join(_REGISTRY)}) "
                    "nor an existing CSV file")
