"""The controller host: one cycle's estimate -> controller -> checks, for any controller.

The control law itself is a controller of :mod:`controllers.interface` (the
built-in ones in :mod:`controllers.standard`, or the user's own), named by
``--controller NAME`` / ``--controller module:Class`` or the ``[controller]``
table of the robot description; :func:`~fivebar_hil.control.registry.load_controller`
resolves the name through the entry-point group ``fivebar_hil.controllers``.

Per cycle (the loop calls :meth:`ControllerHost.update` once per SYNC):

1. the Kalman filter corrects the joint-1 + modal state with the SYNC-time
   joint-1 angle and root strain; an estimate that is not finite or 0.5 rad
   off the encoder stops the run;
2. the controller gets a :class:`~controllers.interface.Cycle` (with the
   estimate if it wants it) and returns the joint torques;
3. checks: the right number of torques, all finite, within the drives' limits;
   a controller that raises stops the run too (:class:`UnsafeCommand`, one line);
4. after the cycle's commands are sent, :meth:`ControllerHost.finish`: the filter
   predicts with the joint-1 torque just commanded (it acts from the next SYNC, the
   drives' one-cycle delay), and a controller with an ``ahead(reference)`` method is
   given the next cycle's reference, so that the work that depends only on the
   reference (feed-forward) is done before that cycle's feedback arrives.  What lies
   between the feedback and the command is 1-3 only.

No I/O and no clock: the time is the cycle number times the period.
"""
from __future__ import annotations

import dataclasses
import math
import traceback
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from controllers.errors import InputError
from controllers.interface import Cycle, ModalEstimate, Reference, StaleCycle
from fivebar_hil.config import RobotConfig
from fivebar_hil.control.adaptive import AdaptiveTables, FilterSchedule, design_adaptive, wants_adaptive
from fivebar_hil.control.design import LoopDesign
from fivebar_hil.control.estimator import EstimatorKind, make_estimator
from fivebar_hil.control.registry import DEFAULT_CONTROLLER, load_controller
from fivebar_hil.control.setup import Blend, controller_setup
from fivebar_hil.errors import UserError
from fivebar_hil.faults import FaultKind

#: torque beyond the drive's limit by this fraction (round-off) is still accepted
TORQUE_SLACK = 1e-9
#: references are precomputed this many cycles at a time (ahead of the loop, after a cycle's commands)
REF_CHUNK = 512


class UnsafeCommand(Exception):
    """A check failed: the loop must stop the robot. ``reason`` is one line; ``traceback`` of an exception;
    ``kind``: :attr:`FaultKind.COMMAND` (a measurement or torque, the controller) or :attr:`FaultKind.ESTIMATE`."""

    def __init__(self, reason: str, tb: str | None = None, kind: FaultKind = FaultKind.COMMAND):
        self.reason = reason
        self.traceback = tb
        self.kind = kind
        super().__init__(reason)


@dataclass
class StepResult:
    """What one update produced (SI)."""

    tau: np.ndarray          # commanded joint torques (N*m)
    q_ref: np.ndarray        # references at this SYNC (rad)
    tip_estimate: float      # m
    estimate: np.ndarray     # joint-1 + modal posterior state


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return f"{type(e).__name__}" + (f": {text}" if text else "")


class ControllerHost:
    """Runs one controller against the loop: estimator, the controller's calls, the checks.

    ``controller`` is an object of :mod:`controllers.interface` (already built,
    not yet prepared); ``name`` is how messages call it.  The constructor calls
    its ``prepare`` (before any bus is opened); errors there are one-line
    :class:`InputError`.
    """

    def __init__(self, cfg: RobotConfig, design: LoopDesign, trajectory: Any, controller: Any, *,
                 name: str = DEFAULT_CONTROLLER, estimator: EstimatorKind | str = EstimatorKind.FAST):
        self.cfg = cfg
        self.design = design
        self.trajectory = trajectory
        self.controller = controller
        self.name = name
        self.n = cfg.n_joints
        self.period = design.period
        self.blend = Blend(design)
        self.setup = controller_setup(cfg, design, self.blend)
        schedule: Any = self.blend
        #: the controller schedules on the tip payload and the strip's stiffness (:mod:`.adaptive`)
        self.adaptive = wants_adaptive(controller, cfg, design.period)
        if self.adaptive:
            if str(estimator) != EstimatorKind.FAST.value:
                raise InputError(f"controller {name!r}: its tables over the payload and the stiffness run with "
                                 f"--estimator {EstimatorKind.FAST.value} only")
            tables = AdaptiveTables(design_adaptive(cfg, 1.0 / design.period, getattr(controller, "weights", None)),
                                    design)
            self.setup = dataclasses.replace(self.setup, joint1=tables)
            schedule = FilterSchedule(tables)
        self.tau_max = self.setup.torque_max
        self._lim = [float(t) * (1.0 + TORQUE_SLACK) for t in self.tau_max]
        q0 = self.setup.q_initial
        x0 = np.zeros(design.estimator.c.shape[1])
        x0[0] = q0[0]
        self.estimator = make_estimator(estimator, design.estimator, schedule, x0,
                                        scheduled_measurement=self.adaptive)
        self.n_modes = design.modes.n_modes
        self.wants_estimate = bool(getattr(controller, "wants_estimate", False))
        #: whether the controller damps the link's vibration (its ``damping`` attribute; False without one)
        self.damps = getattr(controller, "damping", False) is True
        prepare = getattr(controller, "prepare", None)
        if prepare is not None:
            try:
                prepare(self.setup)
            except (InputError, UserError) as e:
                raise InputError(f"controller {name!r}: {e}") from None
            except Exception as e:  # noqa: BLE001 - a controller that cannot prepare: one line, nothing moves
                raise InputError(f"controller {name!r}: prepare failed: {_one_line(e)}") from None
        ahead = getattr(controller, "ahead", None)
        self._ahead: Callable[[Reference], Any] | None = ahead if callable(ahead) else None
        #: the cycle whose commands are out but whose :meth:`finish` has not run:
        #: (k, the joint-1 torque (N*m) to predict with or None, its result)
        self._open: tuple[int, float | None, StepResult] | None = None
        self._ref_memo: tuple[int, Reference] | None = None
        self._ref: tuple[np.ndarray, ...] | None = None
        self._ref_base = 0
        self._n_ref = 0

    # ------------------------------------------------------------------ checks
    def _checked(self, what: str, value: Any) -> np.ndarray:
        """``value`` as n torques (N*m) if it passes the checks, else :class:`UnsafeCommand`."""
        try:
            tau = np.array(value, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise UnsafeCommand(f"controller {self.name!r}: {what} returned {type(value).__name__}, not "
                                f"{self.n} numbers") from None
        if tau.size != self.n:
            raise UnsafeCommand(f"controller {self.name!r}: {what} returned {tau.size} torque(s) for "
                                f"{self.n} joints")
        tl = tau.tolist()
        for j in range(self.n):
            t = tl[j]
            if not math.isfinite(t):
                raise UnsafeCommand(f"controller {self.name!r}: {what}: torque of joint {j + 1} not finite ({t})")
            if abs(t) > self._lim[j]:
                raise UnsafeCommand(f"controller {self.name!r}: {what}: torque of joint {j + 1} {t:.4g} N*m beyond "
                                    f"the drive's limit {float(self.tau_max[j]):g} N*m")
        return tau

    @property
    def description(self) -> str:
        """The controller's own one-line description (``describe()``), else its class's ``module:Class``."""
        fn = getattr(self.controller, "describe", None)
        text = None
        if callable(fn):
            try:
                text = " ".join(str(fn()).split())
            except Exception:  # noqa: BLE001 - a description is not worth stopping for
                text = None
        cls = type(self.controller)
        return text or f"{cls.__module__}:{cls.__qualname__}"

    def _call(self, what: str, fn: Callable[..., Any], arg: Any) -> np.ndarray:
        try:
            value = fn(arg)
        except UnsafeCommand:
            raise
        except Exception as e:  # noqa: BLE001 - any error of the controller: stop safely, one line, traceback kept
            raise UnsafeCommand(f"controller {self.name!r} raised in {what}: {_one_line(e)}",
                                traceback.format_exc()) from None
        return self._checked(what, value)

    # ------------------------------------------------------------------ before the loop
    def holding_torque(self, q: np.ndarray) -> np.ndarray:
        """Torques (N*m) that hold the arm still at ``q`` (rad): the controller's, checked; default gravity."""
        fn = getattr(self.controller, "holding_torque", None)
        if fn is None:
            fn = self.setup.model.gravity
        return self._call("holding_torque", fn, np.asarray(q, dtype=float))

    def prepare(self, n_cycles: int) -> None:
        """Sample the trajectory at the first SYNC times k*P before the loop starts (at most :data:`REF_CHUNK` x 2).

        The references of later cycles are sampled ahead by :meth:`refill`, a chunk at a
        time, so that their memory does not grow with the run's length.
        """
        self._n_ref = n_cycles + 2
        self._ref_base = 0
        self._ref = None
        self._ref_memo = None
        self._open = None
        self._fill(0, min(self._n_ref, 2 * REF_CHUNK))
        self._call_ahead(1)          # the first cycle's reference-only work, before the first SYNC

    def _fill(self, start: int, end: int) -> None:
        """Precomputed references for SYNCs ``start``..``end - 1``, dropping those before the current cycle."""
        ts = np.arange(start, end) * self.period
        q, qd, qdd = self.trajectory.sample_many(ts)
        # the jerk at a chunk's first SYNC is exact for a piecewise polynomial (differenced otherwise)
        new: tuple[np.ndarray, ...] = (np.asarray(q, dtype=float), np.asarray(qd, dtype=float),
                                       np.asarray(qdd, dtype=float),
                                       np.asarray(_jerk(self.trajectory, ts, qdd), dtype=float))
        old = self._ref
        if old is not None:
            keep = max(0, start - REF_CHUNK - self._ref_base)       # the last chunk stays (k - 1 is still read)
            new = tuple(np.concatenate([a[keep:], b]) for a, b in zip(old, new, strict=False))
            self._ref_base += keep
        ref = tuple(np.ascontiguousarray(a) for a in new)
        for a in ref:
            a.flags.writeable = False
        self._ref = ref

    def refill(self, k: int) -> None:
        """After cycle ``k``'s commands: sample the next chunk of references when fewer than a chunk are left."""
        ref = self._ref
        if ref is None:
            return
        end = self._ref_base + len(ref[0])
        if end - k <= REF_CHUNK and end < self._n_ref:
            self._fill(end, min(self._n_ref, end + REF_CHUNK))

    def reference(self, k: int) -> Reference:
        """The reference at SYNC k, t = k*P (precomputed by :meth:`prepare` / :meth:`refill`, else sampled).

        The last one asked for is kept: :meth:`finish` and the next cycle's controller get the same object.
        """
        memo = self._ref_memo
        if memo is not None and memo[0] == k:
            return memo[1]
        ref = self._ref
        r = None
        if ref is not None:
            i = k - self._ref_base
            if 0 <= i < len(ref[0]):
                r = Reference(k * self.period, ref[0][i], ref[1][i], ref[2][i], ref[3][i])
        if r is None:
            t = k * self.period
            q, qd, qdd = self.trajectory.sample(t)
            jerk = _jerk(self.trajectory, np.array([t]), np.atleast_2d(qdd))[0]
            r = Reference(t, q, qd, qdd, jerk)
        self._ref_memo = (k, r)
        return r

    # ------------------------------------------------------------------ cycles
    def _estimate(self) -> ModalEstimate:
        x = self.estimator.x.copy()
        x.flags.writeable = False
        return ModalEstimate(x, self.n_modes, self.estimator.tip_deflection())

    def update(self, k: int, q: np.ndarray, qd: np.ndarray, strain: float) -> StepResult:
        """Cycle k (SYNC at t = k*P) with the SYNC-time measurements (rad, rad/s, strain): the torques.

        Call :meth:`finish` once they are sent (the result's ``tip_estimate`` is set then); a cycle left
        unfinished is finished here first, so a caller without a bus may skip it.
        """
        self.finish()
        ql, qdl = q.tolist(), qd.tolist()
        if not (all(map(math.isfinite, ql)) and all(map(math.isfinite, qdl)) and math.isfinite(strain)):
            raise UnsafeCommand("measurement not finite")
        q2, q3 = (ql[1], ql[2]) if self.n > 1 else (0.0, 0.0)
        s_hat = self.estimator.correct(np.array([ql[0], strain]), q2, q3)
        sl = s_hat.tolist()
        if not all(map(math.isfinite, sl)) or abs(sl[0] - ql[0]) > 0.5:
            raise UnsafeCommand("estimate diverged (not finite or joint-1 estimate 0.5 rad off the encoder)",
                                kind=FaultKind.ESTIMATE)
        est = None
        if self.wants_estimate:
            st = s_hat.copy()
            st.flags.writeable = False
            est = ModalEstimate(st, self.n_modes, self.estimator.tip_of(st))
        qv, qdv = q.copy(), qd.copy()
        qv.flags.writeable = qdv.flags.writeable = False
        cyc = Cycle(k, k * self.period, qv, qdv, float(strain), self.reference(k + 1), est)
        tau = self._call("step", self.controller.step, cyc)
        ref = self._ref
        i = k - self._ref_base if ref is not None else -1
        q_ref = ref[0][i] if ref is not None and 0 <= i < len(ref[0]) else self.reference(k).q
        out = StepResult(tau, q_ref, math.nan, s_hat)
        self._open = (k, float(tau[0]), out)
        return out

    def finish(self) -> None:
        """The rest of the cycle whose commands were just sent (between cycles, off the feedback-to-command path).

        The filter predicts one period with the joint-1 torque commanded (scheduled at the cycle's
        (q2, q3)), the result's ``tip_estimate`` (m) is the predicted tip deflection, and the
        controller's ``ahead`` gets the reference of the next cycle.  Raises :class:`UnsafeCommand`
        when ``ahead`` raises.
        """
        open_ = self._open
        if open_ is None:
            return
        self._open = None
        k, t1, out = open_
        if t1 is not None:
            self.estimator.predict(t1)       # at the cycle's (q2, q3): the blend of its correction
            out.tip_estimate = self.estimator.tip_deflection()
        self._call_ahead(k + 2)

    def _call_ahead(self, k: int) -> None:
        """The controller's ``ahead`` with the reference at SYNC ``k`` (that of cycle ``k - 1``'s step)."""
        ahead = self._ahead
        if ahead is None:
            return
        try:
            ahead(self.reference(k))
        except Exception as e:  # noqa: BLE001 - any error of the controller: stop safely, one line, traceback kept
            raise UnsafeCommand(f"controller {self.name!r} raised in ahead: {_one_line(e)}",
                                traceback.format_exc()) from None

    def hold(self, k: int, tau: np.ndarray) -> StepResult:
        """Cycle k without usable measurements: the controller's ``stale`` decides (default: ``tau`` again).

        Nothing is computed from the stale feedback: the filter only predicts one
        period with the joint-1 torque that acts (no correction), scheduled at the
        configuration of the last good cycle.
        """
        self.finish()
        self.estimator.predict(float(tau[0]))      # at the configuration of the last good cycle
        fn = getattr(self.controller, "stale", None)
        out = np.asarray(tau, dtype=float)
        if fn is not None:
            last_tau = out.copy()
            last_tau.flags.writeable = False
            cyc = StaleCycle(k, k * self.period, self.reference(k + 1), last_tau,
                             self._estimate() if self.wants_estimate else None)
            out = self._call("stale", fn, cyc)
        res = StepResult(out, self.reference(k).q, self.estimator.tip_deflection(), self.estimator.x.copy())
        self._open = (k, None, res)            # finish: the controller's ahead for the next cycle
        return res


def _jerk(trajectory: Any, ts: np.ndarray, qdd: np.ndarray) -> np.ndarray:
    """The reference's third derivative (rad/s^3) at ``ts``: exact for a piecewise polynomial, else differenced."""
    pp = getattr(trajectory, "pp", None)
    if pp is not None and hasattr(pp, "derivative"):
        tc = np.clip(ts, 0.0, float(trajectory.duration))
        j = np.asarray(pp.derivative(3)(tc), dtype=float).reshape(len(ts), -1)
        inside = ((ts >= 0.0) & (ts <= float(trajectory.duration)))[:, None]
        return np.where(inside, j, 0.0)
    qdd = np.asarray(qdd, dtype=float).reshape(len(ts), -1)
    if len(ts) < 2:
        return np.zeros_like(qdd)
    return np.asarray(np.gradient(qdd, ts, axis=0))


def build_host(cfg: RobotConfig, design: LoopDesign, trajectory: Any, spec: str | None = None,
               params: Mapping[str, Any] | None = None, *,
               estimator: EstimatorKind | str = EstimatorKind.FAST) -> ControllerHost:
    """The host of controller ``spec`` (default :data:`DEFAULT_CONTROLLER`) built with ``params``."""
    name = spec or DEFAULT_CONTROLLER
    ctl = load_controller(name, params)
    return ControllerHost(cfg, design, trajectory, ctl, name=name, estimator=estimator)
