"""The hardware interface of the loop: the CANopen master's drives and gauge, read -> write once per cycle.

:class:`CanopenHardware` wraps :class:`drivers.master.Master`: ``sync()`` sends
the SYNC, ``read(deadline)`` returns the cycle's feedback in SI, ``write(tau)``
sends the torques with this cycle's controlwords.  It also owns the start-up
(NMT, SDO configuration, power state machine to OPERATION ENABLED) and the safe
stop (quick stop with zero torque, then disable voltage).  With an embedded
plant, ``truth()`` gives the plant's true state for the run's report.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from drivers.cia402_states import State
from drivers.master import Master


@dataclass
class CycleFeedback:
    """What the loop needs of one cycle's feedback (SI)."""

    q: np.ndarray
    qd: np.ndarray
    torque: np.ndarray
    strain: float
    complete: bool
    t_last: float            # monotonic time of the last frame received (s), NaN if none
    missing: tuple
    missing_cycles: int      # consecutive incomplete cycles
    raw: object


class CanopenHardware:
    """The master's devices as the loop's hardware interface."""

    def __init__(self, master: Master, plant=None, max_missing_cycles: int = 3):
        self.master = master
        self.plant = plant
        self.max_missing_cycles = max_missing_cycles
        self._fb = None
        self._missing_run = 0
        self.n = master.n_joints
        self._zero = np.zeros(self.n)

    def start(self, enable_timeout: float = 3.0, lockstep: bool = False) -> None:
        """Start-up of every device and the power sequence to OPERATION ENABLED (zero torque).

        ``lockstep``: each SYNC of the power sequence waits for all its TPDOs (up to
        ``enable_timeout``), so against the embedded plant the sequence always takes
        the same number of SYNCs and a seeded run is reproducible.
        """
        self.master.startup()
        budget = enable_timeout / 4 if lockstep else None
        self.master.run_power_sequence(State.OPERATION_ENABLED, timeout=enable_timeout, feedback_budget=budget)

    def sync(self) -> float:
        return self.master.io.send_sync()

    def read(self, deadline: float) -> CycleFeedback:
        fb = self.master.io.wait_feedback(deadline)
        self._fb = fb
        self._missing_run = 0 if fb.complete else self._missing_run + 1
        rx = fb.rx_time
        t_last = float(np.nanmax(rx)) if np.any(np.isfinite(rx)) else math.nan
        return CycleFeedback(fb.q, fb.qd, fb.torque, fb.strain, fb.complete, t_last, fb.missing,
                             self._missing_run, fb)

    def write(self, tau: np.ndarray) -> float:
        """Send the torques (N*m) with this cycle's controlwords; returns the time the last RPDO was sent."""
        cws = self.master.controlwords(self._fb)
        powered = all(p.operation_enabled for p in self.master.power)
        return self.master.io.send_commands(tau if powered else self._zero, cws)

    def check_faults(self, fb: CycleFeedback) -> str | None:
        """A one-line reason to stop, or None: supervision alerts (heartbeat, EMCY) and drive faults."""
        alerts = self.master.check()
        if alerts:
            return alerts[0]
        for p in self.master.power:
            if p.state is State.FAULT or p.fault_latched:
                return f"node {p.node_id}: drive in FAULT (statusword 0x{p.statusword or 0:04X})"
            if p.target is State.OPERATION_ENABLED and p.state is not None and not p.operation_enabled:
                return f"node {p.node_id}: drive left OPERATION ENABLED ({p.state.value})"
        return None

    def truth(self) -> dict | None:
        return None if self.plant is None else self.plant.truth()

    def safe_stop(self, timeout: float = 0.5) -> float:
        """Quick stop with zero torque on every drive, then disable voltage; returns the time it took (s)."""
        t0 = time.monotonic()
        io = self.master.io
        if io is None:
            return 0.0
        for target in (State.QUICK_STOP_ACTIVE, State.SWITCH_ON_DISABLED):
            self.master.request_power(target)
            end = time.monotonic() + timeout
            while time.monotonic() < end:
                t = io.send_sync()
                fb = io.wait_feedback(t + self.master.period)
                self._fb = fb
                io.send_commands(self._zero, self.master.controlwords(fb))
                if all(p.reached for p in self.master.power):
                    break
                time.sleep(self.master.period)
        return time.monotonic() - t0

    def close(self) -> None:
        self.master.close()
