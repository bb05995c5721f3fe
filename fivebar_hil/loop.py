"""The cyclic loop: SYNC -> decode -> estimate -> control -> encode, once per period.

The loop owns the schedule and the records; the hardware interface
(:class:`fivebar_hil.hardware.CanopenHardware`) owns the bus; the controller
manager (:class:`fivebar_hil.control.ControllerManager`) owns the math.

Pacing:

* lockstep (the embedded plant, default): the next SYNC goes out as soon as the
  cycle's commands are sent; the plant advances one period per SYNC, so the
  run is deterministic for a seed and runs as fast as the machine allows;
* real time (``--realtime`` or an external bus): SYNC k is due at t0 + k*P on
  the wall clock (absolute schedule, sleep then spin, never re-based after an
  overrun); a cycle whose commands are not sent before the next SYNC is due
  is a deadline miss.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .control import ControllerManager, UnsafeCommand
from .realtime import Pacer, RealtimeConditions, enter_realtime, leave_realtime
from .runlog import CycleLog


def log_columns(n_joints: int) -> list[str]:
    """The columns of cycles.csv."""
    cols = ["t", "cycle", "sync_lateness_us", "feedback_latency_us", "compute_us", "command_latency_us", "miss"]
    for j in range(1, n_joints + 1):
        cols += [f"q{j}", f"qd{j}", f"q{j}_ref", f"tau{j}", f"tau{j}_actual", f"q{j}_true"]
    cols += ["strain", "tip_est", "tip_true"]
    return cols


@dataclass
class LoopResult:
    """What a run produced, for the summary."""

    cycles: int = 0
    deadline_misses: int = 0
    stopped_by: str = "completed"
    stop_time_s: float | None = None
    wall_s: float = 0.0
    conditions: RealtimeConditions | None = None
    faults: list = field(default_factory=list)


class ControlLoop:
    """Runs ``manager`` against ``hardware`` for ``n_cycles`` SYNC periods."""

    def __init__(self, hardware, manager: ControllerManager, log: CycleLog, period: float, *,
                 realtime: bool, status: Callable[[int, float, int, float], None] | None = None,
                 status_every: int = 50):
        self.hw = hardware
        self.mgr = manager
        self.log = log
        self.period = period
        self.realtime = realtime
        self.status = status
        self.status_every = status_every
        self.stop_request: str | None = None

    def request_stop(self, reason: str) -> None:
        """Ask the loop to stop safely at the next cycle (signal handlers call this)."""
        self.stop_request = reason

    def run(self, n_cycles: int) -> LoopResult:
        res = LoopResult()
        n = self.mgr.n
        cols = self.log.index
        row = np.full(len(self.log.columns), np.nan)
        i_q = [cols[f"q{j}"] for j in range(1, n + 1)]
        i_qd = [cols[f"qd{j}"] for j in range(1, n + 1)]
        i_ref = [cols[f"q{j}_ref"] for j in range(1, n + 1)]
        i_tau = [cols[f"tau{j}"] for j in range(1, n + 1)]
        i_act = [cols[f"tau{j}_actual"] for j in range(1, n + 1)]
        i_true = [cols[f"q{j}_true"] for j in range(1, n + 1)]
        self.mgr.prepare(n_cycles)
        res.conditions = enter_realtime() if self.realtime else None
        pacer = Pacer(self.period) if self.realtime else None  # t0 after the GC freeze, not before
        # the plant's truth after cycle k's step is the state at SYNC k+1: keep it for the next row
        truth = self.hw.truth()
        wall0 = time.monotonic()
        timeout = self.period if self.realtime else max(1.0, 50 * self.period)
        try:
            for k in range(n_cycles):
                if self.stop_request:
                    res.stopped_by = self.stop_request
                    res.stop_time_s = k * self.period
                    break
                t = k * self.period
                lateness = pacer.wait(k) if pacer else 0.0
                t_sync = self.hw.sync()
                fb = self.hw.read(t_sync + timeout)
                t_fb = time.monotonic()
                miss = 0
                if not fb.complete:
                    miss = 1
                    res.deadline_misses += 1
                    fault = self.hw.check_faults(fb)
                    if fault:
                        res.stopped_by, res.stop_time_s = fault, t
                        break
                    if fb.missing_cycles > self.hw.max_missing_cycles:
                        res.stopped_by = f"feedback missing for {fb.missing_cycles} cycles ({fb.missing})"
                        res.stop_time_s = t
                        break
                else:
                    fault = self.hw.check_faults(fb)
                    if fault:
                        res.stopped_by, res.stop_time_s = fault, t
                        break
                try:
                    out = self.mgr.update(k, fb.q, fb.qd, fb.strain)
                except UnsafeCommand as e:
                    res.stopped_by, res.stop_time_s = e.reason, t
                    break
                t_cmp = time.monotonic()
                t_cmd = self.hw.write(out.tau)
                if pacer and t_cmd > pacer.due(k + 1):
                    miss = 1
                    res.deadline_misses += 1
                row[0] = t
                row[1] = k
                row[2] = lateness * 1e6
                row[3] = (fb.t_last - t_sync) * 1e6 if fb.t_last else math.nan
                row[4] = (t_cmp - t_fb) * 1e6
                row[5] = (t_cmd - t_sync) * 1e6
                row[6] = miss
                row[i_q] = fb.q
                row[i_qd] = fb.qd
                row[i_ref] = out.q_ref
                row[i_tau] = out.tau
                row[i_act] = fb.torque
                row[cols["strain"]] = fb.strain
                row[cols["tip_est"]] = out.tip_estimate
                if truth is not None:
                    row[i_true] = truth.q[:n]
                    row[cols["tip_true"]] = truth.tip_deflection
                self.log.record(row)
                truth = self.hw.truth()
                res.cycles = k + 1
                if self.status and (k % self.status_every == 0 or k == n_cycles - 1):
                    self.status(k, t, res.deadline_misses, out.tip_estimate)
        except KeyboardInterrupt:
            res.stopped_by = "SIGINT"
            res.stop_time_s = res.cycles * self.period
        finally:
            if res.conditions is not None:
                leave_realtime(res.conditions)
            res.wall_s = time.monotonic() - wall0
        return res
