"""Checks of a joint trajectory against the robot's limits, before anything moves.

A trajectory is checked where it will actually be followed: its interpolant,
sampled on a dense time grid to which its knots and the exact extrema of its
positions and velocities are added (see :meth:`critical_times` of
:class:`controllers.trajectory.PPolyTrajectory`).  Checked, in this order:

1. the start: ``q(0)`` within ``start_tolerance`` (rad) of where the robot is
   (``q_start``, by default ``cfg.joints[i].initial_position``);
2. positions within ``[position_min, position_max]`` (rad);
3. speeds ``|qd|`` at most ``velocity_max`` (rad/s);
4. with a ``torque_fn``, the torques needed to follow the trajectory,
   ``|torque_fn(q, qd, qdd)|`` at most ``torque_limit`` (N*m, per joint).

The first violation in time, of the first failing check, is raised as one
:class:`~controllers.errors.InputError` line naming where it is (file, line and
column for a trajectory read from CSV) and the offending value: the worst
value of that first excursion over the limit, and when it occurs.  This module
knows nothing of the dynamics: the torque model is the callable passed in.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike

from .errors import InputError
from .interface import JointLimits

#: ``torque_fn(q, qd, qdd) -> tau``: joint torques (N*m, shape (n_joints,)) needed to
#: follow positions q (rad), velocities qd (rad/s) and accelerations qdd (rad/s^2).
TorqueFn = Callable[[np.ndarray, np.ndarray, np.ndarray], ArrayLike]

class RobotLimits(Protocol):
    """What the checks need of a robot: its name, kind and joint limits (:class:`JointLimits`-like entries).

    The harness's robot description satisfies it; :class:`RobotSpec` is the plain dataclass.
    """

    @property
    def name(self) -> str: ...

    @property
    def kind(self) -> str: ...

    @property
    def source(self) -> str: ...

    @property
    def joints(self) -> Sequence[Any]: ...

    @property
    def n_joints(self) -> int: ...


@dataclass(frozen=True)
class RobotSpec:
    """A robot as the trajectory checks see it: ``kind`` ("fivebar" or "single_link"), joint limits (SI)."""

    name: str
    kind: str
    joints: tuple[JointLimits, ...]
    source: str = "<robot>"

    @property
    def n_joints(self) -> int:
        """Number of motor joints."""
        return len(self.joints)


#: positions and speeds may exceed a limit by this much (numerical round-off).
LIMIT_SLACK = 1e-9


@dataclass(frozen=True)
class LimitSummary:
    """What a checked trajectory needs; all arrays have shape (n_joints,).

    ``q_min``/``q_max`` (rad), ``qd_peak`` = max |qd| (rad/s), ``tau_peak`` =
    max |tau| (N*m, ``None`` without a torque model), over ``n_samples`` times.
    """

    q_min: np.ndarray
    q_max: np.ndarray
    qd_peak: np.ndarray
    tau_peak: np.ndarray | None
    n_samples: int


def _where(traj: Any, t: float, j: int) -> str:
    """The location prefix of a message about joint ``j`` at time ``t``."""
    where = getattr(traj, "where", None)
    if callable(where):
        return where(t, j)
    return f"trajectory {getattr(traj, 'name', '?')!r}: joint q{j + 1} (t = {t:.6g} s)"


#: the check samples a trajectory every ``dt`` in chunks of this many times (bounded memory)
CHECK_CHUNK = 100_000
#: longest trajectory the check takes, in samples (24 h at the default 1 ms step): a longer one is refused
MAX_CHECK_SAMPLES = 86_400_000


def _grid_size(traj: Any, dt: float) -> int:
    """Intervals of the dense grid over ``[0, duration]``; refuses (one line) a trajectory too long to check."""
    if not dt > 0:
        raise ValueError(f"dt = {dt!r}: must be > 0 s")
    T = float(traj.duration)
    if not T < MAX_CHECK_SAMPLES * dt:
        what = getattr(traj, "path", None) or f"trajectory {getattr(traj, 'name', '?')!r}"
        raise InputError(f"{what}: lasts {T:g} s; its limit check samples it every {dt * 1e3:g} ms and takes at "
                         f"most {MAX_CHECK_SAMPLES * dt:g} s ({MAX_CHECK_SAMPLES * dt / 3600:g} h)")
    return max(int(np.ceil(T / dt)), 1)


def sample_chunks(traj: Any, dt: float, chunk: int | None = None):
    """The check times (s) of :func:`sample_times` in increasing chunks of about ``chunk`` times each."""
    T = float(traj.duration)
    n = _grid_size(traj, dt)
    step = T / n
    crit = getattr(traj, "critical_times", None)
    c = np.unique(np.asarray(crit(), dtype=float)) if callable(crit) else np.empty(0)
    c = c[(c >= 0.0) & (c <= T)]
    size = CHECK_CHUNK if chunk is None else chunk
    for a in range(0, n + 1, size):
        b = min(a + size, n + 1)
        g = np.arange(a, b) * step
        if b == n + 1:
            g[-1] = T                                 # as numpy's linspace: the end exactly
        lo = a * step
        hi = b * step if b <= n else math.inf
        cc = c[(c >= lo) & (c < hi)] if a else c[c < hi]
        yield np.unique(np.concatenate([g, cc]))


def sample_times(traj: Any, dt: float) -> np.ndarray:
    """Check times (s): a grid of step ``dt`` over ``[0, duration]`` plus the trajectory's critical times."""
    return np.unique(np.concatenate(list(sample_chunks(traj, dt))))


def _first_bad(bad: np.ndarray, excess: np.ndarray) -> tuple[int, int] | None:
    """(sample, joint) of the worst ``excess`` within the earliest run of True in a (N, n) mask.

    The earliest violating sample picks the joint (lowest first); the run of
    consecutive violating samples of that joint from there gives the sample
    where the limit is exceeded most, so that messages quote the peak.
    """
    rows = np.flatnonzero(bad.any(axis=1))
    if rows.size == 0:
        return None
    k = int(rows[0])
    j = int(np.flatnonzero(bad[k])[0])
    ok = np.flatnonzero(~bad[k:, j])
    end = k + (int(ok[0]) if ok.size else bad.shape[0] - k)
    seg = np.where(np.isfinite(excess[k:end, j]), excess[k:end, j], np.inf)
    return k + int(np.argmax(seg)), j


def check_limits(traj: Any, cfg: RobotLimits, torque_fn: TorqueFn | None = None,
                 torque_limit: ArrayLike | None = None, dt: float = 1e-3, *,
                 q_start: ArrayLike | None = None, start_tolerance: float = 1e-2) -> LimitSummary:
    """Check ``traj`` against ``cfg``'s joint limits; raise :class:`InputError` on the first violation.

    ``traj`` is any trajectory with ``duration``, ``n_joints`` and
    ``sample_many(ts)`` (optionally ``critical_times()`` and ``where(t, j)``).
    ``torque_limit`` (N*m) is a scalar or an array (n_joints,) and is required
    with ``torque_fn``.  ``dt`` (s) is the sampling step.  Returns the peaks.
    """
    n = cfg.n_joints
    if int(traj.n_joints) != n:
        raise InputError(f"trajectory {getattr(traj, 'name', '?')!r} has {traj.n_joints} joints; "
                        f"robot {cfg.name!r} ({cfg.kind}) has {n}")
    qs, lo, hi, vmax = _joint_limits(cfg.joints[:n], q_start, n)
    lim = _torque_limits(torque_fn, torque_limit, n)
    q_min, q_max, qd_peak = np.full(n, np.inf), np.full(n, -np.inf), np.zeros(n)
    tau_peak = np.zeros(n) if lim is not None else None
    later: str | None = None            # the first speed or torque violation (a later position one comes first)
    samples = 0
    for ci, ts in enumerate(sample_chunks(traj, dt)):
        q, qd, qdd = (np.asarray(a, dtype=float) for a in traj.sample_many(ts))
        samples += int(ts.size)
        q_min, q_max = np.minimum(q_min, q.min(axis=0)), np.maximum(q_max, q.max(axis=0))
        qd_peak = np.maximum(qd_peak, np.abs(qd).max(axis=0))
        if ci == 0:
            _check_start(traj, q, qs, start_tolerance)          # 1. start
        _check_positions(traj, ts, q, lo, hi)                   # 2. positions
        if later is not None:
            continue
        later = _speed_violation(traj, ts, qd, vmax)            # 3. speeds
        if later is None and lim is not None and torque_fn is not None and tau_peak is not None:
            later, tau_peak = _torque_chunk(traj, ts, (q, qd, qdd), torque_fn, lim, tau_peak)   # 4. torques
    if later is not None:
        raise InputError(later)
    return LimitSummary(q_min, q_max, qd_peak, tau_peak, samples)


def _joint_limits(joints: Sequence[Any], q_start: ArrayLike | None,
                  n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per joint (n,): the start position (rad; ``q_start``, else each joint's initial position), position_min,
    position_max (rad) and velocity_max (rad/s)."""
    qs = (np.array([j.initial_position for j in joints]) if q_start is None
          else np.broadcast_to(np.asarray(q_start, dtype=float), (n,)))
    lo = np.array([j.position_min for j in joints])
    hi = np.array([j.position_max for j in joints])
    vmax = np.array([j.velocity_max for j in joints])
    return qs, lo, hi, vmax


def _torque_limits(torque_fn: TorqueFn | None, torque_limit: ArrayLike | None, n: int) -> np.ndarray | None:
    """The torque limit per joint (N*m, (n,)) when there is a torque model, else None."""
    if torque_fn is None:
        return None
    if torque_limit is None:
        raise ValueError("torque_limit (N*m) is required with torque_fn")
    return np.broadcast_to(np.asarray(torque_limit, dtype=float), (n,))


def _check_start(traj: Any, q: np.ndarray, qs: np.ndarray, start_tolerance: float) -> None:
    """InputError unless the first sample ``q[0]`` (rad) is within ``start_tolerance`` (rad) of ``qs``."""
    jump = np.abs(q[0] - qs)
    bad = np.flatnonzero(jump > start_tolerance)
    if bad.size:
        j = int(bad[0])
        raise InputError(f"{_where(traj, 0.0, j)}: starts at {q[0, j]:.6g} rad, {jump[j]:.4g} rad from the "
                         f"robot's position {qs[j]:.6g} rad (allowed: {start_tolerance:g} rad)")


def _check_positions(traj: Any, ts: np.ndarray, q: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
    """InputError at the first excursion of positions ``q`` (rad, at times ``ts``, s) out of ``[lo, hi]``."""
    over = np.maximum(lo - q, q - hi)
    first = _first_bad(over > LIMIT_SLACK, over)
    if first is not None:
        k, j = first
        side = f"below position_min = {lo[j]:g}" if q[k, j] < lo[j] else f"above position_max = {hi[j]:g}"
        raise InputError(f"{_where(traj, ts[k], j)}: position {q[k, j]:.6g} rad is {side} rad")


def _speed_violation(traj: Any, ts: np.ndarray, qd: np.ndarray, vmax: np.ndarray) -> str | None:
    """The message of the first excursion of speeds ``|qd|`` (rad/s, at ``ts``, s) over ``vmax``, else None."""
    over = np.abs(qd) - vmax
    first = _first_bad(over > LIMIT_SLACK, over)
    if first is None:
        return None
    k, j = first
    return f"{_where(traj, ts[k], j)}: velocity {qd[k, j]:.6g} rad/s exceeds velocity_max = {vmax[j]:g} rad/s"


def _torque_chunk(traj: Any, ts: np.ndarray, motion: tuple[np.ndarray, np.ndarray, np.ndarray], torque_fn: TorqueFn,
                  lim: np.ndarray, tau_peak: np.ndarray) -> tuple[str | None, np.ndarray]:
    """The torques a chunk needs (``motion``: q rad, qd rad/s, qdd rad/s^2 at ``ts``, s) against ``lim`` (N*m):
    (the message of the first excursion or a non-finite torque, ``tau_peak``) or (None, the peak |tau| updated)."""
    q, qd, qdd = motion
    n = lim.shape[0]
    tau = np.array([np.asarray(torque_fn(q[k], qd[k], qdd[k]), dtype=float).reshape(n) for k in range(ts.size)])
    over = np.abs(tau) - lim
    first = _first_bad(~np.isfinite(tau) | (over > 0), over)
    if first is None:
        return None, np.maximum(tau_peak, np.abs(tau).max(axis=0))
    k, j = first
    return (f"{_where(traj, ts[k], j)}: needs torque {tau[k, j]:.4g} N*m, over the "
            f"limit {lim[j]:g} N*m (q = {np.array2string(q[k], precision=4)} rad, "
            f"qd = {np.array2string(qd[k], precision=3)} rad/s, "
            f"qdd = {np.array2string(qdd[k], precision=3)} rad/s^2)"), tau_peak
