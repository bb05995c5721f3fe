"""The cyclic loop: SYNC -> decode -> supervise -> estimate -> control -> encode, once per period, on any port.

The loop owns the schedule and the records; the port (:mod:`fivebar_hil.cycle.port`: the CAN bus, the
bus-less simulation or a recorded log) owns the hardware; the supervisor (:mod:`fivebar_hil.cycle.supervisor`)
judges each cycle's feedback and command; the controller host (:class:`fivebar_hil.control.host.ControllerHost`)
runs the estimator and the controller (any object of :mod:`controllers.interface`) and checks what it returns.

Pacing (the port's :class:`~fivebar_hil.cycle.port.RunMode`): in lockstep the next SYNC goes out as soon as the
cycle's commands are sent (deterministic for a seed, as fast as the machine allows); in real time SYNC k is due
at t0 + k*P on the wall clock (absolute schedule, sleep then spin, never re-based after an overrun), and a cycle
whose commands are not sent before the next SYNC is due is a deadline miss.

Reactions (each ends the loop; the runner then runs the safe stop): the supervisor's :class:`Stop`; the
controller host's checks (:class:`~fivebar_hil.control.host.UnsafeCommand`, with its kind: a measurement not
finite, the estimate diverged, a controller that returns too few or too many torques, a torque not finite or
beyond the drive's limit, or raises); the port's :class:`~fivebar_hil.faults.HardwareFault` (the bus refusing a
frame); a drive's power state machine timing out (:class:`~drivers.errors.DeviceError`); a stop request
(SIGINT, SIGTERM through :meth:`ControlLoop.request_stop`); any other exception in a cycle (kept with its
traceback).

Times of faults and ``stop_time_s`` are on the *run clock*: SYNC number ``s`` (1-based, counting the
start-up's SYNCs too) at ``(s - 1) * P``, the clock of the plant's fault specs (``at=``).  ``cycles.csv``'s
``t`` counts from the loop's first SYNC; ``LoopResult.loop_start_s`` is that SYNC on the run clock.
"""
from __future__ import annotations

import math
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from drivers.cyclic_io import Feedback
from drivers.errors import DeviceError
from fivebar_hil.control.host import ControllerHost, StepResult, UnsafeCommand
from fivebar_hil.cycle.port import HardwarePort
from fivebar_hil.cycle.supervisor import UPDATE, SafetyLimits, Stop, Supervisor
from fivebar_hil.faults import Fault, FaultKind, HardwareFault, at
from fivebar_hil.machine.realtime import Pacer, RealtimeConditions, enter_realtime, leave_realtime


def log_columns(n_joints: int) -> list[str]:
    """The columns of cycles.csv.

    ``t_epoch``: the SYNC's send time in seconds since 1970 (the time base of can.log's
    candump timestamps; the monotonic send time plus the wall clock's offset taken when the
    loop starts); ``held``: 1 when the cycle's feedback was incomplete and the last command was
    repeated (its stale measurements are left empty); ``tau{j}_plant``: the torque
    the embedded plant applied from this cycle's SYNC on (its truth, empty without
    one): the command of the cycle before, quantised by the drive; ``statusword{j}``: the drive's CiA 402
    statusword (0x6041) the cycle's feedback holds (empty when it has none that counts: not received yet, or
    stale), added last.
    """
    cols = ["t", "cycle", "sync_lateness_us", "feedback_latency_us", "compute_us", "command_latency_us", "miss",
            "held"]
    for j in range(1, n_joints + 1):
        cols += [f"q{j}", f"qd{j}", f"q{j}_ref", f"tau{j}", f"tau{j}_actual", f"q{j}_true", f"tau{j}_plant"]
    cols += ["strain", "tip_est", "tip_true", "t_epoch"]
    cols += [f"statusword{j}" for j in range(1, n_joints + 1)]
    return cols


class RunLog(Protocol):
    """Where the loop puts one row a cycle (:class:`~fivebar_hil.records.runlog.CycleLog`, ``MemoryLog``)."""

    columns: list[str]
    by_loop: bool

    def record(self, row: list[float]) -> None: ...

    def background(self, until: float) -> bool: ...

    def pending_cost(self) -> float: ...


@dataclass
class LoopResult:
    """What a run produced, for the summary.

    ``stopped_by``: ``"completed"`` or the stop reason in one line; ``fault``: the
    stop reason as a :class:`~fivebar_hil.faults.Fault` (``None`` when completed);
    ``stop_time_s``: run clock of the cycle the stop was decided in; ``faults``: what
    was detected (dicts, :meth:`Fault.as_dict`); ``loop_start_s``: the loop's first
    SYNC on the run clock; ``held_cycles``: cycles that repeated the last command;
    ``malformed_frames``: frames on the feedback's COB-IDs with the wrong length, an RTR or a
    29-bit identifier (ignored: the cycle's own frames decide); ``skipped_syncs``: SYNCs of a SYNC producer
    the loop came too late for (held rows: the producer repeated the last commands);
    ``exception`` / ``traceback``: an error raised in a cycle.
    """

    cycles: int = 0
    deadline_misses: int = 0
    stopped_by: str = "completed"
    stop_time_s: float | None = None
    wall_s: float = 0.0
    conditions: RealtimeConditions | None = None
    faults: list = field(default_factory=list)
    fault: Fault | None = None
    loop_start_s: float = 0.0
    held_cycles: int = 0
    malformed_frames: int = 0
    skipped_syncs: int = 0
    exception: BaseException | None = None
    traceback: str | None = None

    def stop(self, fault: Fault) -> None:
        """Record the reason the loop stops (the first one counts)."""
        if self.fault is None:
            self.fault = fault
            self.stopped_by = fault.detail
            self.stop_time_s = fault.t
        self.faults.append(fault.as_dict())


@dataclass
class _Times:
    """One cycle's clock readings (monotonic s; NaN where the port has no clock) and its lateness (s)."""

    lateness: float
    sync: float
    feedback: float
    computed: float
    command: float


class _Rows:
    """Builds each cycle's row of ``cycles.csv`` (the columns of :func:`log_columns`) as a list of floats."""

    def __init__(self, n: int, period: float, epoch: float) -> None:
        self.n, self.period, self.epoch = n, period, epoch
        self.truth: Any = None        # the plant's truth at this cycle's SYNC (after the last step)

    def skipped(self, k: int, out: StepResult) -> list[float]:
        """The row of a cycle the loop came too late for (a SYNC producer held the commands): no measurement,
        held, a miss; the command and reference it held."""
        nan = math.nan
        row = [k * self.period, k, nan, nan, nan, nan, 1, 1]
        ref, tau = out.q_ref.tolist(), out.tau.tolist()
        for j in range(self.n):
            row += (nan, nan, ref[j], tau[j], nan, nan, nan)
        row += (nan, out.tip_estimate, nan, nan)
        row += [nan] * self.n         # no feedback: no statusword that counts
        return row

    def row(self, k: int, miss: int, held: bool, fb: Feedback, out: StepResult, tm: _Times,
            plant_torque: Sequence[float] | None) -> list[float]:
        nan = math.nan
        n = self.n
        ql, qdl, act = fb.q.tolist(), fb.qd.tolist(), fb.torque.tolist()
        strain = fb.strain
        if held:                      # what arrived is logged; held values are left empty
            stale = fb.stale.tolist()
            ql = [nan if s else v for v, s in zip(ql, stale, strict=True)]
            qdl = [nan if s else v for v, s in zip(qdl, stale, strict=True)]
            act = [nan if s else v for v, s in zip(act, stale, strict=True)]
            if fb.strain_stale:
                strain = nan
        last = fb.last_rx
        row = [k * self.period, k, tm.lateness * 1e6, (last - tm.sync) * 1e6 if last else nan,
               (tm.computed - tm.feedback) * 1e6, (tm.command - tm.sync) * 1e6, miss, 1 if held else 0]
        ref, tau = out.q_ref.tolist(), out.tau.tolist()
        truth = self.truth
        qt = truth.q if truth is not None else [nan] * n
        tp = plant_torque if plant_torque is not None else [nan] * n
        for j in range(n):
            row += (ql[j], qdl[j], ref[j], tau[j], act[j], qt[j], tp[j])
        row += (strain, out.tip_estimate, truth.tip_deflection if truth is not None else nan,
                tm.sync + self.epoch)
        row += [nan if s else float(w) for w, s in zip(fb.statusword.tolist(), fb.statusword_stale.tolist(),
                                                      strict=True)]
        return row


@dataclass
class _Run:
    """What one run of the loop keeps from cycle to cycle."""

    s0: int                               # SYNCs of the start-up: the run clock's offset
    supervisor: Supervisor
    rows: _Rows
    pacer: Pacer | None
    timeout: float                        # s the loop waits for a cycle's feedback
    idle: Callable[[float], None] | None  # what the loop does while it waits for its next slot
    plant_s0: int                         # the plant's SYNC count at the loop's first cycle
    last_tau: np.ndarray = field(default_factory=lambda: np.zeros(0))
    follows: bool = False                 # a SYNC producer of the port's own sends the SYNCs
    begun: bool = False                   # the first cycle's SYNC was taken


class ControlLoop:
    """Runs ``host`` (a :class:`ControllerHost`) on ``port`` for ``n_cycles`` SYNC periods, a row a cycle in ``log``.

    ``limits``: the supervisor's (default: from the host's config and the port's run mode);
    ``status(k, t, misses, tip_estimate)``: progress every ``status_every`` cycles; ``on_start``: called once
    right before the first cycle (the loop's clock starts then).
    """

    def __init__(self, port: HardwarePort, host: ControllerHost, log: RunLog, *,
                 status: Callable[[int, float, int, float], None] | None = None, status_every: int = 50,
                 limits: SafetyLimits | None = None, on_start: Callable[[], None] | None = None):
        self.port = port
        self.mode = port.mode
        self.host = host
        self.log = log
        self.period = host.period
        self.status = status
        self.status_every = status_every
        self.limits = limits if limits is not None else SafetyLimits.from_config(
            host.cfg, self.period, host.tau_max, self.mode.max_missing_cycles)
        self.on_start = on_start
        self.stop_request: str | None = None
        self._prepared: int | None = None

    def prepare(self, n_cycles: int) -> None:
        """Everything the loop needs before its first SYNC that takes time (the references of every cycle).

        Call it before the drives are enabled: between the power sequence and the first
        cycle the drives get no SYNC and no command.
        """
        self.host.prepare(n_cycles)
        self._prepared = n_cycles

    def request_stop(self, reason: str) -> None:
        """Ask the loop to stop safely at the next cycle (signal handlers call this)."""
        if self.stop_request is None:
            self.stop_request = reason

    def run(self, n_cycles: int) -> LoopResult:
        if self._prepared != n_cycles:
            self.prepare(n_cycles)
        res = LoopResult()
        port, realtime = self.port, self.mode.realtime
        s0 = int(port.syncs_sent)
        res.loop_start_s = s0 * self.period
        # real-time set-up first (mlockall faults in every page of a large process, which can take
        # longer than a heartbeat consumer time): the threaded receiver (or the SYNC producer) keeps producing
        # the master heartbeat meanwhile, and only then does the loop's thread take the bus over
        res.conditions = enter_realtime() if realtime else None
        wall0 = time.monotonic()
        k = 0
        try:
            port.begin_cycles()
            run = self._start(int(port.syncs_sent))
            s0 = run.s0
            res.loop_start_s = s0 * self.period
            if self.on_start is not None:
                self.on_start()
            while k < n_cycles:
                nxt = self._cycle(k, run, res)
                s0 = run.s0
                if nxt is None:
                    break
                k = nxt
        except HardwareFault as e:
            res.stop(at(e.fault, self._t_run(s0, k)))
        except DeviceError as e:          # a drive's power state machine timed out (no statusword, no transition)
            res.stop(Fault(FaultKind.DEVICE, str(e), e.node_id, t=self._t_run(s0, k)))
        except KeyboardInterrupt:
            res.stop(Fault(FaultKind.SIGNAL, "SIGINT", t=self._t_run(s0, k)))
        except Exception as e:  # noqa: BLE001 - any error: stop safely, report it in one line
            res.exception = e
            res.traceback = traceback.format_exc()
            text = " ".join(str(e).split())
            what = f"error in cycle {k}: {type(e).__name__}" + (f": {text}" if text else "")
            res.stop(Fault(FaultKind.EXCEPTION, what, t=self._t_run(s0, k)))
        finally:
            if res.conditions is not None:
                leave_realtime(res.conditions)
            port.end_cycles()
            res.wall_s = time.monotonic() - wall0
        return res

    def _t_run(self, s0: int, k: int) -> float:
        return round((s0 + k) * self.period, 9)

    def _start(self, s0: int) -> _Run:
        """The per-run state, taken right before the first cycle."""
        realtime = self.mode.realtime
        slot = self.port.sync_slot()
        # t0 after the GC freeze, not before; on a SYNC producer's schedule when it sends the SYNCs
        pacer = (Pacer(self.period) if slot is None else Pacer(self.period, t0=slot + self.period)) if realtime \
            else None
        rows = _Rows(self.host.n, self.period, time.time() - time.monotonic())
        # the plant's truth after cycle k's step is the state at SYNC k+1: kept for the next row
        rows.truth = self.port.truth()
        return _Run(s0, Supervisor(self.limits), rows, pacer,
                    self.period if realtime else max(1.0, 50 * self.period),
                    _between_cycles(self.port.serve, self.log) if realtime else None,
                    rows.truth.syncs if rows.truth is not None else 0, self._start_torque(), slot is not None)

    def _start_torque(self) -> np.ndarray:
        """What a cycle without usable feedback holds before the loop has commanded: the torques the start-up
        left the drives acting on (N*m), zero where the port knows of none."""
        tau = self.port.start_torque()
        return np.zeros(self.host.n) if tau is None else np.asarray(tau, dtype=float)

    def _cycle(self, k: int, run: _Run, res: LoopResult) -> int | None:
        """Cycle ``k``: SYNC, feedback, verdict, command, the row; the next cycle, None when the loop stops here."""
        if self.stop_request:
            res.stop(Fault(FaultKind.SIGNAL, self.stop_request, t=self._t_run(run.s0, k)))
            return None
        port, pacer = self.port, run.pacer
        lateness = pacer.wait(k, run.idle) if pacer is not None else 0.0
        t_sync = port.sync()
        if run.follows:
            nk = self._follow(k, run, res)
            if nk is None or nk >= (self._prepared or 0):
                return None            # stopped, or the run's time passed while the loop came late
            slot = port.sync_slot()
            if slot is not None and pacer is not None:  # the pacer on this SYNC's slot: the next cycle a period on
                pacer.t0 = slot - nk * self.period
                lateness = max(0.0, t_sync - slot)
            k = nk
        fb = port.read(t_sync + run.timeout)
        t_fb = time.monotonic() if port.clock else math.nan
        if fb.bad:
            res.malformed_frames += fb.bad
        miss = 1 if fb.missing else 0
        res.deadline_misses += miss
        verdict = run.supervisor.supervise(fb, port.alert())
        if type(verdict) is Stop:
            res.stop(at(verdict.fault, self._t_run(run.s0, k)))
            return None
        held = verdict is not UPDATE
        out = self._command(k, held, fb, run, res)
        if out is None:
            return None
        t_cmp = time.monotonic() if port.clock else math.nan
        t_cmd = port.write(out.tau)
        run.last_tau = out.tau
        if not self._finish(k, run, res):
            return None
        if pacer is None:
            port.end_cycle()
        elif t_cmd > pacer.due(k + 1) and not miss:
            miss = 1                   # a cycle is one miss, however many of its deadlines it missed
            res.deadline_misses += 1
        self._record(k, miss, held, fb, out, _Times(lateness, t_sync, t_fb, t_cmp, t_cmd), run)
        res.cycles = k + 1
        if self.status and (k % self.status_every == 0 or k == self._prepared_last):
            self.status(k, k * self.period, res.deadline_misses, out.tip_estimate)
        return k + 1

    def _finish(self, k: int, run: _Run, res: LoopResult) -> bool:
        """The rest of cycle ``k`` once its commands are out; False when that stops the loop."""
        try:
            self.host.finish()         # the filter's predict, the controller's ahead: commands are out
        except UnsafeCommand as e:
            res.traceback = e.traceback
            res.stop(Fault(e.kind, e.reason, t=self._t_run(run.s0, k)))
            return False
        self.host.refill(k)            # references of later cycles, after the commands are out
        return True

    def _follow(self, k: int, run: _Run, res: LoopResult) -> int | None:
        """The cycle of the SYNC just taken from the port's producer: the loop's first SYNC is cycle 0 (the
        schedule's origin); a SYNC later than cycle ``k``'s means the loop came late for the ones between, which
        the producer held the last commands for: each becomes a held row (the estimator predicts over it), and
        too many stop the run (the supervisor's allowance of unusable cycles).  None when the loop stops."""
        port = self.port
        n = int(port.syncs_sent)
        if not run.begun:
            run.begun = True
            run.s0 = n - 1
            res.loop_start_s = run.s0 * self.period
            return k
        behind = n - (run.s0 + k + 1)
        if behind <= 0:
            return k
        res.skipped_syncs += behind
        stop = run.supervisor.skipped(behind)
        if stop is not None:
            res.stop(at(stop.fault, self._t_run(run.s0, k + behind)))
            return None
        end = min(k + behind, self._prepared or 0)
        for j in range(k, end):
            out = self.host.hold(j, run.last_tau)
            run.last_tau = out.tau
            if not self._finish(j, run, res):
                return None
            res.held_cycles += 1
            res.deadline_misses += 1
            self.log.record(run.rows.skipped(j, out))
            res.cycles = j + 1
        return k + behind

    @property
    def _prepared_last(self) -> int:
        return (self._prepared or 0) - 1

    def _command(self, k: int, held: bool, fb: Feedback, run: _Run, res: LoopResult) -> StepResult | None:
        """The cycle's command: the controller's from usable feedback, else the held one; None when it stops."""
        try:
            if held:
                out = self.host.hold(k, run.last_tau)
                res.held_cycles += 1
                return out
            out = self.host.update(k, fb.q, fb.qd, fb.strain)
        except UnsafeCommand as e:
            res.traceback = e.traceback
            res.stop(Fault(e.kind, e.reason, t=self._t_run(run.s0, k)))
            return None
        fault = run.supervisor.command(out.tau.tolist())
        if fault is not None:
            res.stop(at(fault, self._t_run(run.s0, k)))
            return None
        return out

    def _record(self, k: int, miss: int, held: bool, fb: Feedback, out: StepResult, tm: _Times, run: _Run) -> None:
        rows = run.rows
        truth = self.port.truth()
        plant_torque = truth.torque if truth is not None and truth.syncs == run.plant_s0 + k + 1 else None
        self.log.record(rows.row(k, miss, held, fb, out, tm, plant_torque))
        rows.truth = truth


def _between_cycles(serve: Callable[[float], None], log: Any) -> Callable[[float], None]:
    """What the real-time loop does while it waits for its next slot, until ``until`` (monotonic s).

    ``serve(until)``: the port's (hand the trace the cycle's frames, serve the bus until then);
    ``log``: a run log the loop writes itself (``by_loop``: :meth:`CycleLog.background`),
    done here in the loop's thread so that no writer thread takes the interpreter from a cycle.
    The log's work goes last, in the stretch its pending work was measured to need: the bus is
    served first, and the process's other threads (an embedded plant in-process integrates its
    cycle once the command is in) have the interpreter while the loop only waits for frames."""
    if log is None or not getattr(log, "by_loop", False):
        return serve
    write = log.background
    cost = log.pending_cost

    def idle(until: float) -> None:
        serve(min(until, max(time.monotonic(), until - cost())))
        write(until)
        serve(until)
    return idle
