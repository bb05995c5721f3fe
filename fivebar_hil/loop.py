"""The cyclic loop: SYNC -> decode -> checks -> estimate -> control -> encode, once per period.

The loop owns the schedule, the per-cycle checks and the records; the hardware
interface (:class:`fivebar_hil.hardware.CanopenHardware`) owns the bus; the
controller host (:class:`fivebar_hil.control.ControllerHost`) runs the estimator and the
controller (any object of :mod:`controllers.interface`) and checks what it returns.

Pacing:

* lockstep (the embedded plant, default): the next SYNC goes out as soon as the
  cycle's commands are sent; the plant advances one period per SYNC, so the
  run is deterministic for a seed and runs as fast as the machine allows;
* real time (``--realtime`` or an external bus): SYNC k is due at t0 + k*P on
  the wall clock (absolute schedule, sleep then spin, never re-based after an
  overrun); a cycle whose commands are not sent before the next SYNC is due
  is a deadline miss.

Reactions (each ends the loop; the session then runs the safe stop):

* supervision, every cycle (:meth:`CanopenHardware.check_faults`): a device's
  heartbeat lost (consumer time ``[bus] heartbeat_consumer_ms``), a device reset
  or leaving NMT OPERATIONAL, any EMCY other than an error reset, error frames
  (10 within 1 s) or bus-off, a statusword showing FAULT or any state other than
  OPERATION ENABLED;
* feedback unusable for :attr:`SafetyLimits.max_missing_cycles` cycles in a
  row (default 3): a TPDO missing (a malformed frame on its COB-ID is ignored and
  counted: the well-formed one decides), the strain gauge at its ADC's
  full scale (saturated), or a joint position that moved more since the last
  good cycle than the speed limit allows (``velocity_max * VELOCITY_FACTOR``
  per period plus ``STEP_TOLERANCE``: an encoder glitch).  The cycles before that
  *hold the last command*: the torque sent in the last cycle with usable
  feedback is repeated, nothing is computed from the bad values, the filter only
  predicts (:meth:`ControllerHost.hold`; the controller's ``stale`` may decide
  otherwise).  Holding rather than zero torque: a robot holding against gravity
  would drop on one lost frame, and the allowance bounds how long a held command can act (2 periods at the default);
* a joint speed over ``velocity_max * VELOCITY_FACTOR`` (1.2; the default
  moves stay under 0.5 of the limit), or a joint position outside
  ``[position_min - POSITION_MARGIN, position_max + POSITION_MARGIN]`` (0.05 rad:
  the trajectory is checked within the limits before the run, so the margin is
  tracking error plus vibration of joint 1) reached by a plausible motion (a
  jump there is an encoder glitch, above).  Order of the checks on a cycle's
  measurements: speed, plausibility of the position step, position;
* a commanded torque at a drive's limit for ``SATURATION_S`` (0.2 s) in a row;
* the controller host's checks (:class:`~fivebar_hil.control.UnsafeCommand`:
  a measurement not finite, the estimate diverged; a controller that returns
  too few or too many torques, a torque not finite or beyond the drive's
  limit, or raises);
* the bus refusing a frame (:class:`~fivebar_hil.hardware.HardwareFault`), a
  drive's power state machine timing out (:class:`~drivers.errors.DeviceError`);
* a stop request (SIGINT, SIGTERM through :meth:`ControlLoop.request_stop`);
* any other exception in a cycle: kept with its traceback in the result.

Times of faults and ``stop_time_s`` are on the *run clock*: SYNC number ``s``
(1-based, counting the start-up's SYNCs too) at ``(s - 1) * P``, the clock of
the plant's fault specs (``at=``).  ``cycles.csv``'s ``t`` counts from the
loop's first SYNC; ``LoopResult.loop_start_s`` is that SYNC on the run clock.
"""
from __future__ import annotations

import math
import time
import traceback
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from drivers.errors import DeviceError

from .control import ControllerHost, UnsafeCommand
from .hardware import Fault, FaultKind, HardwareFault
from .realtime import Pacer, RealtimeConditions, enter_realtime, leave_realtime
from .runlog import CycleLog

#: joint position margin beyond the configured limits (rad)
POSITION_MARGIN = 0.05
#: joint speed limit factor on ``velocity_max``
VELOCITY_FACTOR = 1.2
#: longest continuous torque saturation at a drive's limit (s)
SATURATION_S = 0.2
#: default allowance of consecutive cycles with unusable feedback (the last one stops)
MAX_MISSING_CYCLES = 3
#: position change between two good cycles beyond the speed limit still taken as plausible (rad)
STEP_TOLERANCE = 1e-3


def log_columns(n_joints: int) -> list[str]:
    """The columns of cycles.csv.

    ``t_epoch``: the SYNC's send time in seconds since 1970 (the time base of can.log's
    candump timestamps; the monotonic send time plus the wall clock's offset taken when the
    loop starts); ``held``: 1 when the cycle's feedback was incomplete and the last command was
    repeated (its stale measurements are left empty); ``tau{j}_plant``: the torque
    the embedded plant applied from this cycle's SYNC on (its truth, empty without
    one): the command of the cycle before, quantised by the drive.
    """
    cols = ["t", "cycle", "sync_lateness_us", "feedback_latency_us", "compute_us", "command_latency_us", "miss",
            "held"]
    for j in range(1, n_joints + 1):
        cols += [f"q{j}", f"qd{j}", f"q{j}_ref", f"tau{j}", f"tau{j}_actual", f"q{j}_true", f"tau{j}_plant"]
    cols += ["strain", "tip_est", "tip_true", "t_epoch"]
    return cols


@dataclass(frozen=True)
class SafetyLimits:
    """The loop's checks outside the control law (SI; margins already applied)."""

    position_min: tuple[float, ...]      # rad
    position_max: tuple[float, ...]      # rad
    velocity_max: tuple[float, ...]      # rad/s
    torque_max: tuple[float, ...]        # N*m, the drives' limit
    saturation_cycles: int               # consecutive cycles at the torque limit that stop the run
    max_missing_cycles: int = MAX_MISSING_CYCLES
    nodes: tuple[int, ...] = ()
    gauge_node: int | None = None
    period: float = 0.0                  # s

    @classmethod
    def from_config(cls, cfg, period: float, torque_max, max_missing_cycles: int = MAX_MISSING_CYCLES,
                    position_margin: float = POSITION_MARGIN, velocity_factor: float = VELOCITY_FACTOR,
                    saturation_s: float = SATURATION_S) -> "SafetyLimits":
        """From ``cfg.joints`` (``period`` s, ``torque_max`` N*m per joint)."""
        js = cfg.joints[:cfg.n_joints]
        return cls(tuple(j.position_min - position_margin for j in js),
                   tuple(j.position_max + position_margin for j in js),
                   tuple(j.velocity_max * velocity_factor for j in js),
                   tuple(float(t) for t in torque_max),
                   max(1, math.ceil(saturation_s / period - 1e-9)), max_missing_cycles,
                   tuple(d.node_id for d in cfg.drives[:cfg.n_joints]), cfg.gauge.node_id, period)

    def node(self, j: int) -> int | None:
        return self.nodes[j] if j < len(self.nodes) else None

    def velocity_fault(self, qd: list[float]) -> Fault | None:
        """A joint speed over its bound (a Fault naming joint and node), else None."""
        for j in range(len(self.velocity_max)):
            w = qd[j]
            if abs(w) > self.velocity_max[j]:
                return Fault(FaultKind.LIMIT, f"joint {j + 1} (node {self.node(j)}): speed {w:.3f} rad/s over "
                                      f"{self.velocity_max[j]:.3f} rad/s ({VELOCITY_FACTOR:g} x velocity_max)",
                             self.node(j))
        return None

    def position_fault(self, q: list[float]) -> Fault | None:
        """A joint position outside its bounds (a Fault naming joint and node), else None."""
        for j in range(len(self.position_min)):
            v = q[j]
            if v < self.position_min[j] or v > self.position_max[j]:
                return Fault(FaultKind.LIMIT, f"joint {j + 1} (node {self.node(j)}): position {v:.4f} rad outside "
                                      f"[{self.position_min[j]:.4f}, {self.position_max[j]:.4f}] (limits "
                                      f"+/- {POSITION_MARGIN:g} rad)", self.node(j))
        return None

    def step_problem(self, q: list[float], last: list[float], cycles: int) -> tuple[str, int | None] | None:
        """(what, node) for a joint position that moved more in ``cycles`` periods since ``last`` than its speed
        limit allows, else None."""
        for j in range(len(self.position_min)):
            d = q[j] - last[j]
            allowed = self.velocity_max[j] * self.period * cycles + STEP_TOLERANCE
            if abs(d) > allowed:
                return (f"joint {j + 1} (node {self.node(j)}): position step {d:+.4f} rad in {cycles} cycle(s), "
                        f"over the {allowed:.4f} rad its speed limit allows (encoder glitch)", self.node(j))
        return None


class SaturationWatch:
    """Cycles in a row each joint's command has been at its drive's limit (``SafetyLimits.saturation_cycles`` stop).

    Counted in cycles, so a lockstep run stops on the same cycle every time.
    """

    def __init__(self, lim: SafetyLimits) -> None:
        self.lim = lim
        self._limit = [0.999999 * t for t in lim.torque_max]
        self._run = [0] * len(lim.torque_max)

    def check(self, tau: list[float]) -> Fault | None:
        """Count this cycle's torques ``tau`` (N*m); a SATURATION fault once a joint has been at its limit too long."""
        lim, run, fault = self.lim, self._run, None
        for j in range(len(run)):
            if abs(tau[j]) >= self._limit[j]:
                run[j] += 1
                if run[j] >= lim.saturation_cycles:
                    fault = Fault(FaultKind.SATURATION,
                                  f"joint {j + 1} (node {lim.node(j)}): torque at the drive's limit "
                                  f"{lim.torque_max[j]:g} N*m for {run[j]} cycles ({run[j] * lim.period:g} s) in a row",
                                  lim.node(j))
            else:
                run[j] = 0
        return fault


@dataclass
class LoopResult:
    """What a run produced, for the summary.

    ``stopped_by``: ``"completed"`` or the stop reason in one line; ``fault``: the
    stop reason as a :class:`~fivebar_hil.hardware.Fault` (``None`` when completed);
    ``stop_time_s``: run clock of the cycle the stop was decided in; ``faults``: what
    was detected (dicts, :meth:`Fault.as_dict`); ``loop_start_s``: the loop's first
    SYNC on the run clock; ``held_cycles``: cycles that repeated the last command;
    ``malformed_frames``: frames on the feedback's COB-IDs with the wrong length, an RTR or a
    29-bit identifier (ignored: the cycle's own frames decide);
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
    exception: BaseException | None = None
    traceback: str | None = None

    def stop(self, fault: Fault) -> None:
        """Record the reason the loop stops (the first one counts)."""
        if self.fault is None:
            self.fault = fault
            self.stopped_by = fault.detail
            self.stop_time_s = fault.t
        self.faults.append(fault.as_dict())


class ControlLoop:
    """Runs ``manager`` (a :class:`ControllerHost`) against ``hardware`` for ``n_cycles`` SYNC periods.

    ``limits``: the checks outside the control law (default: from the manager's
    config); ``on_start``: called once right before the first cycle (the loop's
    clock starts then).
    """

    def __init__(self, hardware, manager: ControllerHost, log: CycleLog, period: float, *,
                 realtime: bool, status: Callable[[int, float, int, float], None] | None = None,
                 status_every: int = 50, limits: SafetyLimits | None = None,
                 on_start: Callable[[], None] | None = None):
        self.hw = hardware
        self.mgr = manager
        self.log = log
        self.period = period
        self.realtime = realtime
        self.status = status
        self.status_every = status_every
        self.limits = limits if limits is not None else SafetyLimits.from_config(
            manager.cfg, period, manager.tau_max, getattr(hardware, "max_missing_cycles", MAX_MISSING_CYCLES))
        self.on_start = on_start
        self.stop_request: str | None = None

    def prepare(self, n_cycles: int) -> None:
        """Everything the loop needs before its first SYNC that takes time (the references of every cycle).

        Call it before the drives are enabled: between the power sequence and the first
        cycle the drives get no SYNC and no command.
        """
        self.mgr.prepare(n_cycles)
        self._prepared = n_cycles

    def request_stop(self, reason: str) -> None:
        """Ask the loop to stop safely at the next cycle (signal handlers call this)."""
        if self.stop_request is None:
            self.stop_request = reason

    def run(self, n_cycles: int) -> LoopResult:
        res = LoopResult()
        n = self.mgr.n
        P = self.period
        lim = self.limits
        cols = self.log.index
        row = np.full(len(self.log.columns), np.nan)
        i_q = [cols[f"q{j}"] for j in range(1, n + 1)]
        i_qd = [cols[f"qd{j}"] for j in range(1, n + 1)]
        i_ref = [cols[f"q{j}_ref"] for j in range(1, n + 1)]
        i_tau = [cols[f"tau{j}"] for j in range(1, n + 1)]
        i_act = [cols[f"tau{j}_actual"] for j in range(1, n + 1)]
        i_true = [cols[f"q{j}_true"] for j in range(1, n + 1)]
        i_plant = [cols[f"tau{j}_plant"] for j in range(1, n + 1)]
        i_held, i_strain = cols["held"], cols["strain"]
        i_epoch = cols.get("t_epoch")
        refill = getattr(self.mgr, "refill", None)
        saturation = SaturationWatch(lim)
        if getattr(self, "_prepared", None) != n_cycles:
            self.prepare(n_cycles)
        s0 = int(getattr(self.hw, "syncs_sent", 0))   # SYNCs of the start-up: the run clock's offset
        res.loop_start_s = s0 * P
        # real-time set-up first (mlockall faults in every page of a large process, which can take
        # longer than a heartbeat consumer time): the threaded receiver keeps producing the master
        # heartbeat meanwhile, and only then does the loop's thread take the bus over
        res.conditions = enter_realtime() if self.realtime else None
        begin = getattr(self.hw, "begin_cycles", None)
        if begin is not None:
            begin(realtime=self.realtime)             # the loop's thread reads the bus from here on
        pacer = Pacer(P) if self.realtime else None  # t0 after the GC freeze, not before
        # the plant's truth after cycle k's step is the state at SYNC k+1: keep it for the next row
        truth = self.hw.truth()
        plant_s0 = truth.syncs if truth is not None else 0
        last_tau = np.zeros(n)
        last_q: list[float] | None = None        # positions of the last cycle with usable feedback
        bad_run = 0                               # consecutive cycles with unusable feedback
        wall0 = time.monotonic()
        epoch = time.time() - time.monotonic()      # wall clock - monotonic: t_epoch of a SYNC
        timeout = P if self.realtime else max(1.0, 50 * P)
        idle = _between_cycles(getattr(self.hw, "idle", None), self.log)   # serves the bus (and writes the log)
        flush = getattr(self.hw, "flush", None)        # hands the cycle's frames to the trace (lockstep)
        k = 0
        try:
            if self.on_start is not None:
                self.on_start()
            for k in range(n_cycles):
                t_run = round((s0 + k) * P, 9)
                if self.stop_request:
                    res.stop(Fault(FaultKind.SIGNAL, self.stop_request, t=t_run))
                    break
                t = k * P
                lateness = pacer.wait(k, idle) if pacer else 0.0
                t_sync = self.hw.sync()
                fb = self.hw.read(t_sync + timeout)
                t_fb = time.monotonic()
                miss = 0
                fault = self.hw.check_faults(fb)
                if fault is not None:
                    res.stop(_at(fault, t_run))
                    break
                raw = fb.raw
                bad = None
                if raw.bad:
                    res.malformed_frames += raw.bad
                if fb.missing:
                    miss = 1
                    res.deadline_misses += 1
                    bad = ", ".join(fb.missing) + " missing"
                    bad_node = _node_of(fb.missing)
                elif raw.strain_saturated:
                    bad, bad_node = f"strain gauge (node {lim.gauge_node}) at its ADC's full scale", lim.gauge_node
                else:
                    ql, qdl = fb.q.tolist(), fb.qd.tolist()
                    fault = lim.velocity_fault(qdl)
                    if fault is not None:
                        res.stop(_at(fault, t_run))
                        break
                    step = lim.step_problem(ql, last_q, bad_run + 1) if last_q is not None else None
                    if step is not None:
                        bad, bad_node = step
                if bad is not None:
                    bad_run += 1
                    if bad_run >= lim.max_missing_cycles:
                        res.stop(Fault(FaultKind.FEEDBACK,
                                       f"feedback unusable for {bad_run} cycle(s) in a row: {bad}",
                                       bad_node, t=t_run))
                        break
                    try:
                        out = self.mgr.hold(k, last_tau)
                    except UnsafeCommand as e:
                        res.traceback = e.traceback
                        res.stop(Fault(FaultKind.COMMAND, e.reason, t=t_run))
                        break
                    res.held_cycles += 1
                else:
                    bad_run = 0
                    last_q = ql
                    fault = lim.position_fault(ql)
                    if fault is not None:
                        res.stop(_at(fault, t_run))
                        break
                    try:
                        out = self.mgr.update(k, fb.q, fb.qd, fb.strain)
                    except UnsafeCommand as e:
                        kind = FaultKind.ESTIMATE if e.reason.startswith("estimate") else FaultKind.COMMAND
                        res.traceback = e.traceback
                        res.stop(Fault(kind, e.reason, t=t_run))
                        break
                    fault = saturation.check(out.tau.tolist())
                    if fault is not None:
                        res.stop(_at(fault, t_run))
                        break
                t_cmp = time.monotonic()
                t_cmd = self.hw.write(out.tau)
                last_tau = out.tau
                try:
                    self.mgr.finish()              # the filter's predict, the controller's ahead: commands are out
                except UnsafeCommand as e:
                    res.traceback = e.traceback
                    res.stop(Fault(FaultKind.COMMAND, e.reason, t=t_run))
                    break
                if refill is not None:
                    refill(k)                      # references of later cycles, after the commands are out
                if pacer is None and flush is not None:
                    flush()
                if pacer and t_cmd > pacer.due(k + 1) and not miss:
                    miss = 1                       # a cycle is one miss, however many of its deadlines it missed
                    res.deadline_misses += 1
                row[0] = t
                row[1] = k
                row[2] = lateness * 1e6
                row[3] = (fb.t_last - t_sync) * 1e6 if fb.t_last else math.nan
                row[4] = (t_cmp - t_fb) * 1e6
                row[5] = (t_cmd - t_sync) * 1e6
                row[6] = miss
                if i_epoch is not None:
                    row[i_epoch] = t_sync + epoch
                row[i_ref] = out.q_ref
                row[i_tau] = out.tau
                row[cols["tip_est"]] = out.tip_estimate
                if bad is None:
                    row[i_held] = 0
                    row[i_q] = fb.q
                    row[i_qd] = fb.qd
                    row[i_act] = fb.torque
                    row[i_strain] = fb.strain
                else:                      # what arrived is logged; held values are left empty
                    stale = raw.stale
                    row[i_held] = 1
                    row[i_q] = np.where(stale, np.nan, fb.q)
                    row[i_qd] = np.where(stale, np.nan, fb.qd)
                    row[i_act] = np.where(stale, np.nan, fb.torque)
                    row[i_strain] = math.nan if raw.strain_stale else fb.strain
                if truth is not None:
                    row[i_true] = truth.q[:n]
                    row[cols["tip_true"]] = truth.tip_deflection
                truth = self.hw.truth()
                if truth is not None and truth.syncs == plant_s0 + k + 1:
                    row[i_plant] = truth.torque[:n]
                else:
                    row[i_plant] = math.nan
                self.log.record(row)
                res.cycles = k + 1
                if self.status and (k % self.status_every == 0 or k == n_cycles - 1):
                    self.status(k, t, res.deadline_misses, out.tip_estimate)
        except HardwareFault as e:
            res.stop(_at(e.fault, round((s0 + k) * P, 9)))
        except DeviceError as e:          # a drive's power state machine timed out (no statusword, no transition)
            res.stop(Fault(FaultKind.DEVICE, str(e), e.node_id, t=round((s0 + k) * P, 9)))
        except KeyboardInterrupt:
            res.stop(Fault(FaultKind.SIGNAL, "SIGINT", t=round((s0 + k) * P, 9)))
        except Exception as e:  # noqa: BLE001 - any error: stop safely, report it in one line
            res.exception = e
            res.traceback = traceback.format_exc()
            text = " ".join(str(e).split())
            res.stop(Fault(FaultKind.EXCEPTION,
                           f"error in cycle {k}: {type(e).__name__}" + (f": {text}" if text else ""),
                           t=round((s0 + k) * P, 9)))
        finally:
            if res.conditions is not None:
                leave_realtime(res.conditions)
            end = getattr(self.hw, "end_cycles", None)
            if end is not None:
                end()
            res.wall_s = time.monotonic() - wall0
        return res


def _between_cycles(serve: Callable[[float], None] | None, log: Any) -> Callable[[float], None] | None:
    """What the real-time loop does while it waits for its next slot, until ``until`` (monotonic s).

    ``serve(until)``: the hardware's (hand the trace the cycle's frames, serve the bus until
    then); ``log``: a run log the loop writes itself (``by_loop``: :meth:`CycleLog.background`),
    done here in the loop's thread so that no writer thread takes the interpreter from a cycle.
    The log's work goes last, in the stretch its pending work was measured to need: the bus is
    served first, and the process's other threads (an embedded plant in-process integrates its
    cycle once the command is in) have the interpreter while the loop only waits for frames."""
    if log is None or not getattr(log, "by_loop", False):
        return serve
    write = log.background
    cost = log.pending_cost

    def idle(until: float) -> None:
        if serve is not None:
            serve(min(until, max(time.monotonic(), until - cost())))
        write(until)
        if serve is not None:
            serve(until)
        else:
            rest = until - time.monotonic()
            if rest > 0:
                time.sleep(rest)
    return idle


def _at(fault: Fault, t: float) -> Fault:
    """``fault`` stamped with the run clock ``t`` (s)."""
    from dataclasses import replace

    return replace(fault, t=t)


def _node_of(missing: tuple) -> int | None:
    """The node of the missing frames when they are all one node's (names ``node<N>.<pdo>``)."""
    nodes = {m.split(".")[0] for m in missing}
    if len(nodes) == 1:
        name = nodes.pop()
        if name.startswith("node") and name[4:].isdigit():
            return int(name[4:])
    return None
