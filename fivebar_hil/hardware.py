"""The hardware interface of the loop: the CANopen master's drives and gauge, read -> write once per cycle.

:class:`CanopenHardware` wraps :class:`drivers.master.Master`: ``sync()`` sends
the SYNC, ``read(deadline)`` returns the cycle's feedback in SI, ``write(tau)``
sends the torques with this cycle's controlwords.  It also owns the start-up
(NMT, SDO configuration, power state machine to OPERATION ENABLED), the
supervision of each cycle (:meth:`CanopenHardware.check_faults`: heartbeats,
EMCYs, the bus, this cycle's statuswords) and the safe stop (quick stop with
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
from dataclasses import dataclass
from enum import StrEnum

import can
import numpy as np

from drivers.cia402_states import State, decode_statusword
from drivers.cyclic_io import Feedback
from drivers.emcy import EmcyRecord
from drivers.heartbeat import HeartbeatEvent, HeartbeatEventKind
from drivers.master import BusAlert, Master, SafeStopReport


class FaultKind(StrEnum):
    """Why the master stopped the robot (the values are the names in ``summary.json`` and ``--json``)."""

    HEARTBEAT = "heartbeat"          #: a device's heartbeat lost
    RESET = "reset"                  #: a device's boot-up message (it reset)
    NMT = "nmt"                      #: a device left NMT OPERATIONAL
    EMCY = "emcy"                    #: an EMCY other than an error reset
    STATUSWORD = "statusword"        #: a drive in FAULT or out of OPERATION ENABLED
    FEEDBACK = "feedback"            #: feedback unusable (TPDOs missing, gauge saturated, encoder glitch)
    BUS = "bus"                      #: error frames, bus-off, a frame the bus refused
    ESTIMATE = "estimate"            #: the estimate not finite or diverged
    COMMAND = "command"              #: a measurement or torque not finite (the control law's checks)
    LIMIT = "limit"                  #: a joint position or speed out of bounds
    SATURATION = "saturation"        #: torque at a drive's limit too long
    SIGNAL = "signal"                #: SIGINT, SIGTERM
    DEVICE = "device"                #: a drive's CiA 402 transition timed out
    EXCEPTION = "exception"          #: an error in the loop
    STARTUP = "start-up"             #: the start-up failed
    SAFE_STOP = "safe-stop"          #: the safe stop could not confirm a drive
    SUPERVISION = "supervision"      #: any other supervision event


@dataclass(frozen=True)
class Fault:
    """A reason to stop the robot, as the master saw it.

    ``kind``: a :class:`FaultKind` (its value given as a string is taken too;
    an unknown one is a ``ValueError``).
    ``detail``: one line naming the node (and for an EMCY the code and its CiA
    301/402 meaning).  ``t``: the run clock (s) of the cycle it was acted on.
    """

    kind: FaultKind
    detail: str
    node: int | None = None
    code: int | None = None
    meaning: str | None = None
    t: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.kind, FaultKind):
            object.__setattr__(self, "kind", FaultKind(self.kind))

    def as_dict(self) -> dict:
        d = {"source": "master", "kind": self.kind.value, "node": self.node, "t": self.t, "detail": self.detail}
        if self.code is not None:
            d["code"] = f"0x{self.code:04X}"
            d["meaning"] = self.meaning
        return d


class HardwareFault(Exception):
    """The hardware cannot carry on (the bus refused a frame): ``fault`` says why."""

    def __init__(self, fault: Fault):
        self.fault = fault
        super().__init__(fault.detail)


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
    raw: Feedback


class CanopenHardware:
    """The master's devices as the loop's hardware interface.

    ``quick_stop_timeout`` (s): how long the safe stop lets a drive ramp its torque
    down before disabling it (see :meth:`drivers.master.Master.safe_stop`).
    ``lockstep``: the embedded plant in lockstep: the safe stop waits for each
    cycle's feedback up to ``LOCKSTEP_FEEDBACK_S`` (the plant answers when the
    machine lets it, not within a period) -- a drive that does not answer at all
    then costs ``silent_cycles`` of those waits.  ``busy_wait_s``: in a real-time
    run, how long after each SYNC the loop's thread polls the bus for the cycle's
    TPDOs without sleeping (s, 0 = it sleeps in the kernel until each frame; see
    :meth:`drivers.network.BusReceiver.poll`).
    """

    LOCKSTEP_FEEDBACK_S = 0.25

    def __init__(self, master: Master, plant=None, max_missing_cycles: int = 3, quick_stop_timeout: float = 0.1,
                 lockstep: bool = False, busy_wait_s: float = 0.0):
        self.master = master
        self.busy_wait_s = float(busy_wait_s)
        self.plant = plant
        self.max_missing_cycles = max_missing_cycles
        self.quick_stop_timeout = quick_stop_timeout
        self.lockstep = lockstep
        self._fb: Any = None
        self._missing_run = 0
        self.n = master.n_joints
        self._zero = np.zeros(self.n)
        self._nodes = [d.node_id for d in master.drives]
        self.stop_report: SafeStopReport | None = None
        #: in a real-time cyclic run (begin_cycles): the bus's timers (the master heartbeat) run after each
        #: cycle's RPDOs, not in its feedback wait, and that wait polls for ``busy_wait_s`` after the SYNC
        self._realtime_cycles = False

    def start(self, enable_timeout: float = 3.0, lockstep: bool = False, holding_torque=None) -> None:
        """Start-up of every device and the power sequence to OPERATION ENABLED.

        ``holding_torque(q) -> tau`` (N*m): sent during the sequence (zero without it), so
        that the arm is held against gravity from the moment each brake releases.

        ``lockstep``: each SYNC of the power sequence waits for all its TPDOs (up to
        ``enable_timeout``), so against the embedded plant the sequence always takes
        the same number of SYNCs and a seeded run is reproducible.
        """
        self.master.startup()
        budget = enable_timeout / 4 if lockstep else None
        def hold(fb):
            q = np.asarray(fb.q, dtype=float)
            return holding_torque(q) if np.all(np.isfinite(q)) else np.zeros(self.n)

        self.master.run_power_sequence(State.OPERATION_ENABLED, timeout=enable_timeout, feedback_budget=budget,
                                       torque_fn=hold if holding_torque is not None else None)

    @property
    def syncs_sent(self) -> int:
        """SYNCs the master has sent since its start-up began (the run clock counts them)."""
        return self.master.sync.count

    def sync(self) -> float:
        try:
            return self.master.io.send_sync()
        except can.CanError as e:
            raise HardwareFault(Fault(FaultKind.BUS, f"bus: SYNC not sent ({_one_line(e)})")) from e

    def read(self, deadline: float) -> CycleFeedback:
        io = self.master.io
        rt = self._realtime_cycles
        busy = io.sync_time + self.busy_wait_s if rt and self.busy_wait_s > 0 else None
        fb = io.wait_feedback(deadline, timers=not rt, busy_until=busy)
        self._fb = fb
        self._missing_run = 0 if fb.complete else self._missing_run + 1
        return CycleFeedback(fb.q, fb.qd, fb.torque, fb.strain, fb.complete, fb.last_rx, fb.missing,
                             self._missing_run, fb)

    def write(self, tau: np.ndarray) -> float:
        """Send the torques (N*m) with this cycle's controlwords; returns the time the last RPDO was sent."""
        cws = self.master.controlwords(self._fb)
        powered = all(p.operation_enabled for p in self.master.power)
        try:
            t = self.master.io.send_commands(tau if powered else self._zero, cws)
        except can.CanError as e:
            raise HardwareFault(Fault(FaultKind.BUS, f"bus: RPDO not sent ({_one_line(e)})")) from e
        if self._realtime_cycles:
            rx = self.master.receiver
            if rx is not None and rx.reads_here():
                rx.run_timers(time.monotonic())
        return t

    def begin_cycles(self, realtime: bool = False) -> None:
        """The loop's thread reads the bus from now on (no thread hand-off between SYNC and the RPDOs).

        ``realtime``: the bus's timers (the master heartbeat) run right after each cycle's RPDOs and while
        the loop waits for its next slot, never between a SYNC and the RPDOs; and the wait for a cycle's
        TPDOs polls without sleeping for ``busy_wait_s`` after its SYNC."""
        self.master.begin_cycles()
        self._realtime_cycles = bool(realtime)

    def end_cycles(self) -> None:
        self._realtime_cycles = False
        self.master.end_cycles()

    def idle(self, until: float) -> None:
        """Between cycles: serve the bus (trace, SDO, EMCY, heartbeats) until ``until`` (monotonic s)."""
        self.master.idle(until)

    def flush(self) -> None:
        """Hand the frames of the cycle to the run's trace (lockstep: no idle time between cycles)."""
        rx = self.master.receiver
        if rx is not None:
            rx.flush()

    def check_faults(self, fb: CycleFeedback) -> Fault | None:
        """A reason to stop, or None: supervision alerts (heartbeat, NMT, EMCY, bus) and this cycle's statuswords.

        A statusword counts in the cycle it arrives: FAULT (or FAULT REACTION ACTIVE),
        or any state other than OPERATION ENABLED, stops the run.
        """
        alerts = self.master.poll_alerts()
        if alerts:
            return fault_of(alerts[0])
        raw = fb.raw
        for j, node in enumerate(self._nodes):
            sw = raw.statusword_of(j)
            if sw is None:
                continue
            state = decode_statusword(sw)
            if state is State.OPERATION_ENABLED:
                continue
            if state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                return Fault(FaultKind.STATUSWORD, f"node {node}: drive in FAULT (statusword 0x{sw:04X})", node)
            return Fault(FaultKind.STATUSWORD, f"node {node}: drive left OPERATION ENABLED ({state.value}, "
                                       f"statusword 0x{sw:04X})", node)
        return None

    def truth(self) -> dict | None:
        return None if self.plant is None else self.plant.truth()

    def safe_stop(self) -> float:
        """Quick stop with zero torque on every drive, then disable voltage; returns the time it took (s).

        The report (cycles, states, drives that did not answer) is :attr:`stop_report`.
        """
        t0 = time.monotonic()
        budget = max(self.master.period, self.LOCKSTEP_FEEDBACK_S) if self.lockstep else None
        self.stop_report = self.master.safe_stop(self.quick_stop_timeout, feedback_budget=budget)
        return time.monotonic() - t0

    def close(self) -> None:
        self.master.close()


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return f"{type(e).__name__}: {text}" if text else type(e).__name__
