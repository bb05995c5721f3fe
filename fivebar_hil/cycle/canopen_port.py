"""The hardware interface of the loop: the CANopen master's drives and gauge, read -> write once per cycle.

:class:`CanopenHardware` wraps :class:`drivers.master.Master`: ``sync()`` sends
the SYNC, ``read(deadline)`` returns the cycle's feedback in SI, ``write(tau)``
sends the torques with this cycle's controlwords.  It also owns the start-up
(NMT, SDO configuration, power state machine to OPERATION ENABLED), the
supervision events of each cycle (:meth:`CanopenHardware.alert`: heartbeats,
NMT, EMCYs, the bus; the statuswords are the supervisor's) and the safe stop (quick stop with
zero torque, then disable voltage: :meth:`drivers.master.Master.safe_stop`).
With an embedded plant, ``truth()`` gives the plant's true state for the run's
report.

A bus that refuses a frame (``can.CanError`` from ``send``: bus-off, a full
transmit queue, an interface gone) raises :class:`HardwareFault` from
``sync``/``write``: the loop stops on it.
"""
from __future__ import annotations

import time
from typing import Any

import can
import numpy as np

from drivers.cia402_states import State
from drivers.cyclic_io import Feedback
from drivers.emcy import EmcyRecord
from drivers.heartbeat import HeartbeatEvent, HeartbeatEventKind
from drivers.master import BusAlert, Master, SafeStopReport
from fivebar_hil.cycle.port import HardwarePort, RunMode, Truth
from fivebar_hil.faults import Fault, FaultKind, HardwareFault


def fault_of(event) -> Fault:
    """The :class:`Fault` of a supervision event of :meth:`drivers.master.Master.poll_alerts`."""
    if isinstance(event, EmcyRecord):
        return Fault(FaultKind.EMCY, str(event), event.node, event.code, event.meaning)
    if isinstance(event, HeartbeatEvent):
        kind = {HeartbeatEventKind.EXPIRED: FaultKind.HEARTBEAT,
                HeartbeatEventKind.BOOTUP: FaultKind.RESET}.get(event.kind, FaultKind.NMT)
        return Fault(kind, str(event), event.node)
    if isinstance(event, BusAlert):
        return Fault(FaultKind.BUS, str(event))
    return Fault(FaultKind.SUPERVISION, str(event))


class CanopenHardware(HardwarePort):
    """The master's devices as the loop's port.

    ``mode``: the run's :class:`~fivebar_hil.cycle.port.RunMode`.  In lockstep (the embedded plant) the power
    sequence waits for each SYNC's TPDOs and the safe stop waits for each cycle's feedback up to
    ``LOCKSTEP_FEEDBACK_S`` (the plant answers when the machine lets it, not within a period).
    ``quick_stop_timeout`` (s): how long the safe stop lets a drive ramp its torque down before disabling it
    (see :meth:`drivers.master.Master.safe_stop`).  ``busy_wait_s``: in a real-time run, how long after each
    SYNC the loop's thread polls the bus for the cycle's TPDOs without sleeping (s, 0 = it sleeps in the
    kernel until each frame; see :meth:`drivers.network.BusReceiver.poll`).  ``plant``: an embedded plant
    whose truth the records get (None: real drives, or a plant process).
    """

    LOCKSTEP_FEEDBACK_S = 0.25

    def __init__(self, master: Master, mode: RunMode, plant: Any = None, quick_stop_timeout: float = 0.1,
                 busy_wait_s: float = 0.0):
        self.master = master
        self.mode = mode
        self.busy_wait_s = float(busy_wait_s)
        self.plant = plant
        self.quick_stop_timeout = quick_stop_timeout
        self._fb: Feedback | None = None
        self._start_tau: np.ndarray | None = None    # the last holding torque the power sequence sent (N*m)
        self._t_sync = 0.0          # the last SYNC's send time (monotonic s)
        self.n = master.n_joints
        self._zero = np.zeros(self.n)
        self.stop_report: SafeStopReport | None = None
        #: in a real-time cyclic run (begin_cycles): the bus's timers (the master heartbeat) run after each
        #: cycle's RPDOs, not in its feedback wait, and that wait polls for ``busy_wait_s`` after the SYNC
        self._realtime_cycles = False

    def start(self, enable_timeout: float = 3.0, holding_torque=None) -> None:
        """Start-up of every device and the power sequence to OPERATION ENABLED.

        ``holding_torque(q) -> tau`` (N*m): sent during the sequence (zero without it), so
        that the arm is held against gravity from the moment each brake releases.  In lockstep
        each SYNC of the power sequence waits for all its TPDOs (up to ``enable_timeout``), so
        against the embedded plant the sequence always takes the same number of SYNCs and a seeded
        run is reproducible.
        """
        self.master.startup()
        budget = enable_timeout / 4 if self.mode.lockstep else None

        def hold(fb):
            q = np.asarray(fb.q, dtype=float)
            tau = holding_torque(q) if np.all(np.isfinite(q)) else np.zeros(self.n)
            self._start_tau = np.array(tau, dtype=float)    # the power sequence's cycle sends it next
            return tau

        self.master.run_power_sequence(State.OPERATION_ENABLED, timeout=enable_timeout, feedback_budget=budget,
                                       torque_fn=hold if holding_torque is not None else None)

    @property
    def syncs_sent(self) -> int:
        """SYNCs the master has sent since its start-up began (the run clock counts them)."""
        return self.master.sync.count

    def sync(self) -> float:
        try:
            self._t_sync = t = self.master.send_sync()
            return t
        except can.CanError as e:
            raise HardwareFault(Fault(FaultKind.BUS, f"bus: SYNC not sent ({_one_line(e)})")) from e

    def read(self, deadline: float) -> Feedback:
        rt = self._realtime_cycles
        busy = self._t_sync + self.busy_wait_s if rt and self.busy_wait_s > 0 else None
        self._fb = fb = self.master.wait_feedback(deadline, timers=not rt, busy_until=busy)
        return fb

    def write(self, tau: np.ndarray) -> float:
        """Send the torques (N*m) with this cycle's controlwords; returns the time the last RPDO was sent."""
        if self._fb is None:
            raise RuntimeError("write() before the cycle's read()")
        try:
            t = self.master.send_commands(tau, self._fb, torque_when_enabled=True)
        except can.CanError as e:
            raise HardwareFault(Fault(FaultKind.BUS, f"bus: RPDO not sent ({_one_line(e)})")) from e
        if self._realtime_cycles:
            rx = self.master.receiver
            if rx is not None and rx.reads_here():
                rx.run_timers(time.monotonic())
        return t

    def start_torque(self) -> np.ndarray | None:
        """The holding torque (N*m) the power sequence sent last (None: it sent zero)."""
        return None if self._start_tau is None else self._start_tau.copy()

    def alert(self) -> Fault | None:
        """The first supervision alert (heartbeat, NMT, EMCY, bus) since the last cycle, as a Fault."""
        alerts = self.master.poll_alerts()
        return fault_of(alerts[0]) if alerts else None

    def begin_cycles(self) -> None:
        """The loop's thread reads the bus from now on (no thread hand-off between SYNC and the RPDOs).

        In real time the bus's timers (the master heartbeat) run right after each cycle's RPDOs and while
        the loop waits for its next slot, never between a SYNC and the RPDOs; and the wait for a cycle's
        TPDOs polls without sleeping for ``busy_wait_s`` after its SYNC."""
        self.master.begin_cycles()
        self._realtime_cycles = self.mode.realtime
        io = self.master.io
        if io is not None and self.mode.realtime:
            # the SYNC comes from the producer: taken as soon as it is in, as the TPDOs are
            io.sync_busy_s = self.busy_wait_s

    def end_cycles(self) -> None:
        self._realtime_cycles = False
        if self.master.io is not None:
            self.master.io.sync_busy_s = 0.0
        self.master.end_cycles()

    def serve(self, until: float) -> None:
        """Between cycles: serve the bus (trace, SDO, EMCY, heartbeats) until ``until`` (monotonic s)."""
        self.master.idle(until)

    def end_cycle(self) -> None:
        """Hand the frames of the cycle to the run's trace (lockstep: no idle time between cycles)."""
        rx = self.master.receiver
        if rx is not None:
            rx.flush()

    def truth(self) -> Truth | None:
        return None if self.plant is None else self.plant.truth()

    def sync_slot(self) -> float | None:
        """The producer's slot of the last SYNC taken (monotonic s), None when the master sends the SYNC."""
        m = self.master
        if m.producer is None or not m.following:
            return None
        return m.producer.sync_slot(m.sync.count)

    def safe_stop(self) -> float:
        """Quick stop with zero torque on every drive, then disable voltage; returns the time it took (s).

        The report (cycles, states, drives that did not answer) is :attr:`stop_report`.
        """
        t0 = time.monotonic()
        budget = max(self.master.period, self.LOCKSTEP_FEEDBACK_S) if self.mode.lockstep else None
        self.stop_report = self.master.safe_stop(self.quick_stop_timeout, feedback_budget=budget)
        return time.monotonic() - t0

    def close(self) -> None:
        self.master.close()


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return f"{type(e).__name__}: {text}" if text else type(e).__name__
