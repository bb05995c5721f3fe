"""The CANopen master: the robot's drives and gauge started up and run as one cyclic I/O unit.

:class:`Master` builds one :class:`~drivers.cia402.Cia402Drive` per
:class:`~drivers.cia402.DriveSetup` of its :class:`MasterSetup` (joint j on
``setup.drives[j].node_id``: 3 drives for the 5-bar, 1 for the single link)
and the :class:`~drivers.gauge.StrainGauge` of ``setup.gauge``,
runs the master heartbeat, supervises the devices' heartbeats and EMCYs,
and after :meth:`Master.startup` offers :attr:`Master.io`, a
:class:`~drivers.cyclic_io.CyclicIO`, plus one
:class:`~drivers.cia402.PowerControl` per drive for the controlwords.

Start-up order: master heartbeat on; all devices reset at once, then each
boot-up awaited (``options.bootup_timeout`` for all together); each device
configured (SDO, read back); the cyclic path built from the read-back
mappings; NMT start of each device, confirmed by its heartbeat; heartbeat
supervision on.  For the cyclic run, :meth:`Master.begin_cycles` makes the
calling thread read the bus itself (the network's
:class:`~drivers.network.BusReceiver` is driven by it, see :mod:`drivers.network`):
the cycles, their supervision and the master heartbeat (a timer of the receiver,
or the kernel's broadcast manager on SocketCAN) all run in that thread, until
:meth:`Master.end_cycles` hands reception back to the receiver's thread.

Supervision (:meth:`Master.poll_alerts`, once a cycle): heartbeat lost or a
device reset or leaving OPERATIONAL (monitored devices), every EMCY other
than an error reset, and the bus itself (:class:`BusErrorMonitor`: error
frames as python-can delivers them, bus-off).

Clocks (:mod:`drivers.clock`): every timer of the master -- heartbeat
consumer times, CiA 402 transition timeouts, the power sequence's limit, the
error-frame window -- reads :attr:`Master.clock`: the wall clock, or with
``lockstep=True`` the SYNC clock (SYNCs sent times the period), on which the
master heartbeat is also produced (every n-th SYNC from the first SYNC on), so
that a lockstep run against the plant stops at the same SYNC every time.

Safe stop (:meth:`Master.safe_stop`): quick stop (controlword 0x0002) with zero
torque to every drive at once, one cycle per period until each drive reports
a state without torque, then disable voltage (0x0000) until it confirms
SWITCH ON DISABLED; bounded in cycles, and a drive that stops answering is not
waited for.

A SYNC producer of its own (``producer``, :mod:`drivers.producer`; real-time runs): the master heartbeat
comes from it from the start-up on (on SocketCAN the kernel's broadcast manager keeps it), and the SYNC from
the power sequence's first cycle to the end of the safe stop; the cycles follow its SYNCs
(:meth:`drivers.cyclic_io.CyclicIO.follow_sync`) and it repeats the last RPDOs at a SYNC the loop does not
answer.  Leaving (:meth:`Master.close`): the SYNC stops, every device the safe stop left without torque gets
its consumer heartbeat entry of the master (0x1016) written back to 0, and only then does the master
heartbeat stop, so that no device raises a heartbeat error after a clean stop.
"""
from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import can
import canopen
import numpy as np

from .cia402 import Cia402Drive, DriveSetup, PowerControl
from .cia402_states import CW_DISABLE_VOLTAGE, CW_QUICK_STOP, State, decode_statusword
from .clock import CLOCK_EPS, WALL, Clock, SyncClock
from .cyclic_io import CyclicIO, Feedback
from .device import CanopenDevice, DeviceReport, StartupOptions
from .emcy import EmcyMonitor, EmcyRecord
from .errors import ConfigurationError, DeviceError, DriveFault, StateTimeout
from .gauge import GaugeSetup, StrainGauge
from .heartbeat import HeartbeatConsumer, HeartbeatEvent, HeartbeatEventKind, HeartbeatProducer, heartbeat_times_problem
from .network import bus_of, receiver_of
from .objects import Nmt, NmtState, Obj, emcy_meaning
from .producer import CyclicProducer, ProducerError
from .sync import SyncProducer

__all__ = ["Master", "MasterSetup", "CyclicIO", "Feedback", "BusAlert", "BusAlertKind", "BusErrorMonitor",
           "SafeStopReport"]

#: SocketCAN error class bit "bus off" in an error frame's identifier (linux/can/error.h)
CAN_ERR_BUSOFF = 0x00000040
#: power states in which a CiA 402 drive produces no torque
NO_TORQUE_STATES = (State.NOT_READY_TO_SWITCH_ON, State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON,
                    State.SWITCHED_ON, State.FAULT)
#: SDO aborts of a write the device refuses in its present state (CiA 301: 0x08000020-0x08000022)
_STATE_ABORTS = frozenset({0x08000020, 0x08000021, 0x08000022})
#: states that end the safe stop of a drive once disable voltage (0x0000) has been sent
_STOPPED_STATES = (State.NOT_READY_TO_SWITCH_ON, State.SWITCH_ON_DISABLED, State.FAULT)


class BusAlertKind(StrEnum):
    """What a :class:`BusAlert` reports (the values are the names in JSON and logs)."""

    ERROR_FRAMES = "error-frames"    #: ``count`` error frames within ``window`` s
    BUS_OFF = "bus-off"              #: the interface reports bus-off


@dataclass(frozen=True)
class BusAlert:
    """Trouble of the bus itself: ``kind`` a :class:`BusAlertKind`; ``time`` on the monitor's clock (s)."""

    kind: BusAlertKind
    count: int
    window: float
    time: float

    def __str__(self) -> str:
        if self.kind is BusAlertKind.BUS_OFF:
            return "bus: bus-off (the CAN controller stopped taking part in bus traffic)"
        return f"bus: {self.count} error frames within {self.window:g} s"


class BusErrorMonitor(can.Listener):
    """Counts the error frames the interface delivers and notices bus-off.

    python-can hands error frames to listeners as messages with ``is_error_frame``
    (SocketCAN: when the socket's error mask lets them through; the identifier
    carries the error class, :data:`CAN_ERR_BUSOFF` for bus-off).  ``limit``
    error frames within ``window`` s, or one bus-off frame, or ``bus.state`` =
    ``ERROR`` (interfaces that report their controller state; read at most every
    ``state_poll`` s) give a :class:`BusAlert` from :meth:`check`.  A healthy bus
    carries no error frames at all; a few can come from a connector being
    plugged, so a single one is counted, not acted on.  Times on ``clock``
    (:mod:`drivers.clock`; in a lockstep run the SYNC clock: the window is
    counted in periods).
    """

    def __init__(self, bus: can.BusABC, limit: int = 10, window: float = 1.0, state_poll: float = 0.1,
                 clock: Clock = WALL):
        if limit < 1 or not window > 0:
            raise ValueError(f"error-frame limit {limit} within {window} s: need limit >= 1 and window > 0")
        self.bus = bus
        self.clock = clock
        self.limit = limit
        self.window = window
        self.state_poll = state_poll
        #: error frames received since construction
        self.count = 0
        self._times: deque[float] = deque(maxlen=limit)
        self._busoff = False
        self._lock = threading.Lock()
        self._next_state_poll = 0.0

    def on_message_received(self, msg: can.Message) -> None:
        if not msg.is_error_frame:
            return
        now = self.clock.now()
        with self._lock:
            self.count += 1
            self._times.append(now)
            if msg.arbitration_id & CAN_ERR_BUSOFF:
                self._busoff = True

    def on_error(self, exc: Exception) -> None:  # receive errors are the notifier's business
        pass

    def stop(self) -> None:
        pass

    def check(self, now: float | None = None) -> BusAlert | None:
        """A :class:`BusAlert` if the bus is in trouble (each episode reported once), else ``None``."""
        now = self.clock.now() if now is None else now
        with self._lock:
            if self._busoff:
                self._busoff = False
                self._times.clear()
                return BusAlert(BusAlertKind.BUS_OFF, self.count, self.window, now)
            if len(self._times) >= self.limit and now - self._times[0] <= self.window + CLOCK_EPS:
                self._times.clear()
                return BusAlert(BusAlertKind.ERROR_FRAMES, self.limit, self.window, now)
        if now >= self._next_state_poll:
            self._next_state_poll = now + self.state_poll
            try:
                state = self.bus.state
            except (NotImplementedError, can.CanError, OSError):
                return None
            if state is can.BusState.ERROR:
                return BusAlert(BusAlertKind.BUS_OFF, self.count, self.window, now)
        return None


@dataclass
class SafeStopReport:
    """What :meth:`Master.safe_stop` did.

    ``cycles``: SYNCs it sent; ``duration_s``: wall time (s); ``states``: node ID -> last
    CiA 402 state seen (``"no answer"`` if none); ``silent``: drives that gave no
    statusword for ``silent_cycles`` in a row (not waited for; their last command
    is the quick stop); ``coasted``: drives still in QUICK STOP ACTIVE (or OPERATION
    ENABLED) at the quick-stop limit, disabled (torque off) without the end of the
    ramp; ``send_errors``: frames the bus refused; ``complete``: every drive
    confirmed a state without torque after disable voltage; ``controlwords``: node ID
    -> the last controlword sent.
    """

    cycles: int = 0
    duration_s: float = 0.0
    states: dict = field(default_factory=dict)
    silent: list = field(default_factory=list)
    coasted: list = field(default_factory=list)
    send_errors: int = 0
    complete: bool = False
    controlwords: dict = field(default_factory=dict)

    def problems(self) -> list[tuple[int | None, str]]:
        """(node, one line) per drive the stop could not confirm, (None, line) for the bus; empty when all is
        well."""
        names = {CW_QUICK_STOP: "quick stop", CW_DISABLE_VOLTAGE: "disable voltage"}
        out: list[tuple[int | None, str]] = [
            (n, f"node {n}: no answer during the safe stop (its last command: "
                f"{names.get(self.controlwords.get(n, CW_QUICK_STOP), 'quick stop')})") for n in self.silent]
        out += [(n, f"node {n}: quick stop not finished within the limit; disabled (torque off)")
                for n in self.coasted]
        if self.send_errors:
            out.append((None, f"bus: {self.send_errors} frames of the safe stop not sent"))
        return out


class _SafeStop:
    """One safe stop's bookkeeping (:meth:`Master.safe_stop`), per drive in joint order: the controlword sent,
    the stop cycle whose RPDO first carried 0x0000, whether it is done, the SYNCs in a row without its
    statusword; and the RPDO sends that failed in a row.  Fills ``rep`` as it goes."""

    def __init__(self, io: CyclicIO, nodes: list[int], rep: SafeStopReport):
        n = len(nodes)
        self.io, self.nodes, self.rep, self.n = io, nodes, rep, n
        self.zero = np.zeros(n)                        # N*m, every RPDO of the stop
        self.cw = [CW_QUICK_STOP] * n
        self.disabled_at: list[int | None] = [None] * n
        self.done = [False] * n
        self.quiet = [0] * n
        self.coasted: set[int] = set()
        self.failures = 0
        rep.states = {node: "no answer" for node in nodes}

    def send(self, i: int) -> None:
        """The RPDOs of stop cycle ``i`` (zero torque, the controlwords); a refused send counts as a failure."""
        try:
            self.io.send_commands(self.zero, self.cw)
        except can.CanError:
            self.rep.send_errors += self.n
            self.failures += 1
            return
        self.failures = 0
        for j in range(self.n):
            if self.cw[j] == CW_DISABLE_VOLTAGE and self.disabled_at[j] is None:
                self.disabled_at[j] = i

    def sync(self, budget: float) -> tuple[float, Feedback | None]:
        """SYNC, then the feedback (waiting ``budget`` s at most, from the SYNC or, following a SYNC producer, from
        when it was taken): (SYNC time, monotonic s; the feedback, None when the SYNC was refused: then the time
        is now)."""
        try:
            t_sync = self.io.send_sync()
        except can.CanError:
            self.rep.send_errors += 1
            self.failures += 1
            return time.monotonic(), None
        self.rep.cycles += 1
        start = max(t_sync, time.monotonic()) if self.io.sync.external is not None else t_sync
        return t_sync, self.io.wait_feedback(start + budget)

    def observe(self, i: int, fb: Feedback | None, max_qs: int) -> None:
        """Stop cycle ``i``'s statuswords: a drive in a state without torque is sent 0x0000 (done once it shows
        a stopped state after 0x0000 went out); one still ramping at cycle ``max_qs`` is disabled (coasted)."""
        rep, nodes = self.rep, self.nodes
        for j in range(self.n):
            sw = fb.statusword_of(j) if fb is not None else None
            if sw is None:
                self.quiet[j] += 1
                continue
            self.quiet[j] = 0
            state = decode_statusword(sw)
            rep.states[nodes[j]] = state.value
            at = self.disabled_at[j]
            if at is not None and at < i and state in _STOPPED_STATES:
                self.done[j] = True
            elif state in NO_TORQUE_STATES:
                self.cw[j] = CW_DISABLE_VOLTAGE
            elif i >= max_qs:                # still ramping at the limit: torque off
                self.cw[j] = CW_DISABLE_VOLTAGE
                self.coasted.add(nodes[j])

    def settled(self, silent_cycles: int) -> bool:
        """Every drive done or silent for ``silent_cycles`` SYNCs in a row."""
        return all(self.done[j] or self.quiet[j] >= silent_cycles for j in range(self.n))

    def finish(self, silent_cycles: int) -> None:
        """The report's silent and coasted drives, last controlwords and completeness."""
        rep, nodes = self.rep, self.nodes
        rep.silent = [nodes[j] for j in range(self.n) if not self.done[j] and self.quiet[j] >= silent_cycles]
        rep.coasted = sorted(self.coasted)
        rep.controlwords = dict(zip(nodes, self.cw, strict=False))
        rep.complete = all(self.done)


@dataclass(frozen=True)
class MasterSetup:
    """What the master runs: the drives (joint order) and the gauge (``None``: none), the cycle and heartbeats.

    ``period_s``: the SYNC period (s); ``master_node_id``: node ID of the
    master's heartbeat (``heartbeat_ms``, ms, also the devices' producer time);
    ``heartbeat_consumer_ms``: how long a device's heartbeat may be missing (ms).
    """

    drives: tuple[DriveSetup, ...]
    gauge: GaugeSetup | None
    period_s: float
    master_node_id: int = 127
    heartbeat_ms: int = 100
    heartbeat_consumer_ms: int = 300

    def __post_init__(self) -> None:
        if not self.drives:
            raise ValueError("a master needs at least one drive")
        if not self.period_s > 0:
            raise ValueError(f"period {self.period_s!r} s: must be > 0")


class Master:
    """All devices of ``setup`` (a :class:`MasterSetup`) on ``network``.

    ``transition_timeout`` (s) per CiA 402 transition; ``sync_counter`` the
    SYNC counter overflow (0: no counter).  ``lockstep``: the devices advance one
    period per SYNC (the embedded plant): every timer counts SYNC periods
    (:attr:`clock` is a :class:`~drivers.clock.SyncClock`) and the master heartbeat
    goes out on the SYNC count once SYNCs flow.
    """

    def __init__(self, network: canopen.Network, setup: MasterSetup, options: StartupOptions = StartupOptions(), *,
                 transition_timeout: float = 0.5, sync_counter: int = 0, lockstep: bool = False,
                 producer: CyclicProducer | None = None):
        if not isinstance(setup, MasterSetup):
            raise TypeError(f"Master needs a MasterSetup, not {type(setup).__name__}")
        self.network = network
        self.setup = setup
        self.options = options
        self.drives = [Cia402Drive(network, d, options) for d in setup.drives]
        self.gauge = StrainGauge(network, setup.gauge, options) if setup.gauge is not None else None
        self.devices: list[CanopenDevice] = [*self.drives, *([self.gauge] if self.gauge else [])]
        bus = bus_of(network)
        self.period = setup.period_s
        self.lockstep = lockstep
        problem = heartbeat_times_problem(setup.heartbeat_ms, setup.heartbeat_consumer_ms, self.period)
        if problem:        # both ways: the master consumes the devices' heartbeats, the drives the master's
            raise ConfigurationError(setup.master_node_id, f"heartbeat times: {problem}")
        self.sync = SyncProducer(bus, counter_overflow=sync_counter)
        #: what every timer of the master reads (the SYNC clock in lockstep)
        self.clock: Clock = SyncClock(self.sync, self.period) if lockstep else WALL
        self.heartbeat = HeartbeatProducer(bus, setup.master_node_id, setup.heartbeat_ms / 1000.0)
        if lockstep:
            self.heartbeat.beat_on_syncs(self.period)
            self.sync.before_send.append(self.heartbeat.before_sync)
        self.peers = HeartbeatConsumer.for_nodes(network, [d.node_id for d in self.devices],
                                                 setup.heartbeat_consumer_ms / 1000.0, self.clock)
        self.emcy = EmcyMonitor(network, [d.node_id for d in self.devices])
        self.power = [PowerControl(d.node_id, transition_timeout) for d in self.drives]
        self._alerts: deque[Any] = deque(maxlen=256)
        self._alerts_lock = threading.Lock()
        self.peers.add_callback(self._alert)
        self.emcy.add_callback(self._alert)
        self.bus_errors = BusErrorMonitor(bus, clock=self.clock)
        self._bus_listening = False
        self.io: CyclicIO | None = None
        #: the SYNC producer of its own (real-time runs; None: the loop sends the SYNC)
        self.producer = None if lockstep else producer
        #: who sends the master heartbeat: "producer", or the :class:`HeartbeatProducer`'s mode
        self.heartbeat_source = ""
        #: drives the last safe stop left in a state without torque (node IDs)
        self._stopped: set[int] = set()
        #: what leaving did (one line each): consumer heartbeat entries written back, or why not
        self.leave_notes: list[str] = []

    @property
    def n_joints(self) -> int:
        return len(self.drives)

    # ------------------------------------------------------------ start-up
    def startup(self) -> list[DeviceReport]:
        """Bring every device to OPERATIONAL with the cyclic path ready; returns the devices' reports.

        See :meth:`begin_cycles` for the receive path of the cyclic run."""
        rx = receiver_of(self.network)
        self._start_heartbeat(rx)
        self.peers.start()
        self.emcy.start()
        if not self._bus_listening and self.network.notifier is not None:
            self.network.notifier.add_listener(self.bus_errors)
            self._bus_listening = True
        self.peers.unmonitor()
        before = [d.request_reset() for d in self.devices]
        deadline = time.monotonic() + self.options.bootup_timeout
        for d, b in zip(self.devices, before, strict=False):
            d.wait_bootup(b, deadline)
        for d in self.devices:
            d.configure()
        if self.io is not None:
            self.io.close()
        self.io = CyclicIO(self.network, self.drives, self.gauge, self.sync, period=self.period)
        for d in self.devices:
            d.nmt_start(self.setup.heartbeat_ms / 1000.0)
        self.peers.monitor()
        return [d.report for d in self.devices]

    def _start_heartbeat(self, rx) -> None:
        """The master heartbeat: the kernel's on SocketCAN, else the producer's when there is one, else a timer."""
        p = self.producer
        if p is not None:
            try:
                p.start()
                if type(bus_of(self.network)).__name__ != "SocketcanBus":
                    p.heartbeat(True)
                    self.heartbeat_source = "producer"
                    return
            except ProducerError as e:
                raise ConfigurationError(self.setup.master_node_id, str(e)) from None
        self.heartbeat.start(rx)
        self.heartbeat_source = self.heartbeat.mode

    def _follow_producer(self) -> None:
        """The producer's SYNC from now on (the power sequence's first cycle): a one-line error when its first
        SYNC does not reach the master's bus handle."""
        p, io = self.producer, self._cyclic_io()
        if p is None or io.sync.external is not None:
            return
        try:
            p.start_sync(time.monotonic() + self.period)
        except ProducerError as e:
            raise ConfigurationError(self.setup.master_node_id, str(e)) from None
        io.follow_sync(p)
        try:
            io.send_sync()
        except can.CanError:
            raise ConfigurationError(self.setup.master_node_id, f"the SYNC producer ({p.kind.value}) sends, but its "
                                     f"SYNC does not reach the master's bus handle within {io.sync_timeout:g} s: this "
                                     "interface does not show one handle's frames to another; set [bus] "
                                     "sync_producer = \"loop\"") from None

    @property
    def following(self) -> bool:
        """The cycles follow the SYNC producer's SYNCs."""
        return self.io is not None and self.io.sync.external is not None

    def stop_sync(self) -> None:
        """No more SYNC from the producer (after the safe stop); the cycles' SYNC is the master's again."""
        p = self.producer
        if p is not None and p.syncing:
            try:
                p.stop_sync()
            except ProducerError:
                pass
        if self.io is not None and self.io.sync.external is not None:
            self.io.follow_sync(None)

    def begin_cycles(self) -> None:
        """From now on the calling thread reads the bus (call :meth:`idle` instead of sleeping between cycles)."""
        rx = self.receiver
        if rx is not None:
            rx.drive()

    def end_cycles(self) -> None:
        """Reception back to the receiver's thread (after the cyclic run)."""
        rx = self.receiver
        if rx is not None and rx.driven:
            rx.flush()
            rx.release()

    @property
    def receiver(self):
        """The network's :class:`~drivers.network.BusReceiver` (``None`` on a python-can Notifier)."""
        return receiver_of(self.network)

    def idle(self, until: float) -> None:
        """Between cycles (the loop's thread, driven receiver): hand the trace its frames, then serve the
        bus (SDO, EMCY, heartbeats, the master heartbeat) until ``until`` (monotonic s); else sleep."""
        rx = self.receiver
        if rx is not None and rx.reads_here():
            rx.flush()
            rx.poll(until)
        else:
            delay = until - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    # ------------------------------------------------------------ cycles
    def request_power(self, target: State) -> None:
        """Set every drive's power-state target (see :class:`~drivers.cia402.PowerControl`)."""
        now = self.clock.now()
        for p in self.power:
            p.request(target, now)

    def controlwords(self, fb: Feedback) -> list[int]:
        """This cycle's controlwords from the feedback's statuswords (one power-state step per cycle)."""
        now = self.clock.now()
        return [p.update(fb.statusword_of(j), now) for j, p in enumerate(self.power)]

    def _cyclic_io(self) -> CyclicIO:
        if self.io is None:
            raise RuntimeError("the master's cycles before startup()")
        return self.io

    def send_sync(self) -> float:
        """A cycle's first step: the SYNC; its send time (monotonic s)."""
        return self._cyclic_io().send_sync()

    def wait_feedback(self, deadline: float, timers: bool = True, busy_until: float | None = None) -> Feedback:
        """A cycle's second step: its TPDOs decoded (SI), waiting until ``deadline`` (monotonic s) at most.

        ``timers``: the bus's timers (the master heartbeat) may run in the wait; ``busy_until``: poll
        without sleeping until then (see :meth:`drivers.cyclic_io.CyclicIO.wait_feedback`)."""
        return self._cyclic_io().wait_feedback(deadline, timers=timers, busy_until=busy_until)

    def send_commands(self, torque_nm: np.ndarray | Sequence[float], fb: Feedback,
                      torque_when_enabled: bool = False) -> float:
        """A cycle's last step: the RPDOs with ``torque_nm`` (N*m, joint order) and the controlwords the power
        controllers give for ``fb``'s statuswords; the time the last RPDO was sent (monotonic s).

        ``torque_when_enabled``: zero torque unless every drive is OPERATION ENABLED (the loop's cycles; the
        power sequence sends its holding torque before, so that it acts from the SYNC a drive is enabled)."""
        io = self._cyclic_io()
        cws = self.controlwords(fb)
        if torque_when_enabled and not all(p.operation_enabled for p in self.power):
            torque_nm = np.zeros(self.n_joints)
        return io.send_commands(torque_nm, cws)

    def cycle(self, torque_nm: np.ndarray | Sequence[float], feedback_budget: float | None = None) -> Feedback:
        """One cycle: SYNC, feedback (waiting at most ``feedback_budget`` s, default half a period),
        controlwords from the power controllers, RPDOs with ``torque_nm`` (N*m)."""
        budget = 0.5 * self.period if feedback_budget is None else feedback_budget
        fb = self.wait_feedback(self.taken(self.send_sync()) + budget)
        self.send_commands(torque_nm, fb)
        return fb

    def taken(self, t_sync: float) -> float:
        """Where a feedback budget counts from for a SYNC sent at ``t_sync`` (monotonic s): the SYNC itself, or,
        following the producer, the moment this thread took it if that was later (a slow machine: the power
        sequence and the safe stop wait for the TPDOs of a SYNC they took late; the real-time loop's deadlines
        stay on the SYNC)."""
        return max(t_sync, time.monotonic()) if self.following else t_sync

    def run_power_sequence(self, target: State = State.OPERATION_ENABLED, timeout: float = 2.0,
                           feedback_budget: float | None = None, torque_fn=None) -> Feedback:
        """Cycle at the configured rate until every drive shows ``target``; returns the last feedback.

        ``feedback_budget``: as in :meth:`cycle`.  The torque sent is zero, or
        ``torque_fn(feedback)`` (N*m, joint order) from the previous cycle's feedback: a
        holding torque (gravity) that a drive applies from the SYNC it becomes enabled, so
        an arm whose brake releases at enable does not drop before the loop takes over.

        Raises :class:`~drivers.errors.StateTimeout` (from a drive's transition
        timeout, or after ``timeout`` s overall; both on :attr:`clock`).
        """
        self.request_power(target)
        self._follow_producer()
        cleared = [p.faults_cleared for p in self.power]
        try:
            fb = self._power_cycles(target, timeout, feedback_budget, torque_fn)
            self._forget_cleared_faults([p.node_id for p, c in zip(self.power, cleared, strict=True)
                                         if p.faults_cleared > c])
            return fb
        except StateTimeout as e:
            stuck = [j for j, p in enumerate(self.power) if p.node_id == e.node_id
                     and p.state in (State.FAULT, State.FAULT_REACTION_ACTIVE)]
            if stuck:
                raise self._fault_refusal(stuck[0]) from None
            raise

    def _forget_cleared_faults(self, nodes: list[int]) -> None:
        """Drives the power sequence brought out of FAULT (a drive that booted in FAULT and took the fault reset):
        their earlier EMCYs are no alert once the error register 0x1001 reads 0 (a drive that sends no error-reset
        EMCY of its own)."""
        for d in self.drives:
            if d.node_id not in nodes:
                continue
            try:
                if d.read(Obj.ERROR_REGISTER) != 0:
                    continue
            except DeviceError:
                continue
            with self._alerts_lock:
                kept = [a for a in self._alerts if not (isinstance(a, EmcyRecord) and a.node == d.node_id)]
                self._alerts.clear()
                self._alerts.extend(kept)

    def _fault_refusal(self, j: int) -> DriveFault:
        """Drive ``j`` (0-based) stays in FAULT through the power sequence's fault reset: one line with its error
        code (0x603F, else its last EMCY)."""
        drive, node = self.drives[j], self.drives[j].node_id
        code: int | None = None
        if drive.has(Obj.ERROR_CODE):
            try:
                code = drive.read(Obj.ERROR_CODE)
            except DeviceError:
                code = None
        where = "error code 0x603F"
        if not code:                   # not readable, or 0 (a drive that keeps its code elsewhere): its EMCY
            active = self.emcy.active(node)
            if active:
                code, where = active[-1].code, "last EMCY"
        shown = f"{where} = 0x{code:04X} ({emcy_meaning(code)})" if code is not None else \
            "error code unknown (0x603F not readable, no EMCY)"
        return DriveFault(node, f"CiA 402: in FAULT and the fault reset (controlword bit 7) does not clear it: "
                                f"{shown}; the drive is not run")

    def _power_cycles(self, target: State, timeout: float, feedback_budget: float | None, torque_fn) -> Feedback:
        """The power sequence's cycles (see :meth:`run_power_sequence`)."""
        zero = np.zeros(self.n_joints)
        t_next = time.monotonic()
        end = self.clock.now() + timeout
        fb = None
        while True:
            tau = zero if torque_fn is None or fb is None else torque_fn(fb)
            fb = self.cycle(tau, feedback_budget)
            if all(p.reached for p in self.power):
                return fb
            if self.clock.now() > end + CLOCK_EPS:
                lagging = [p for p in self.power if not p.reached][0]
                raise StateTimeout(lagging.node_id, f"CiA 402: not {target.value} within {timeout:g} s "
                                                    f"(state {lagging.state.value if lagging.state else 'unknown'})")
            if self.following:
                continue               # the producer's next SYNC paces the sequence
            t_next += self.period
            if t_next > time.monotonic():
                self.idle(t_next)
            else:
                t_next = time.monotonic()

    def _alert(self, event: Any) -> None:
        if isinstance(event, HeartbeatEvent):
            leaving = event.kind is HeartbeatEventKind.STATE and event.previous == NmtState.OPERATIONAL
            if not (event.monitored and (event.kind in (HeartbeatEventKind.BOOTUP, HeartbeatEventKind.EXPIRED)
                                         or leaving)):
                return
        with self._alerts_lock:
            if isinstance(event, EmcyRecord) and event.is_reset:
                # the node's earlier errors are cleared (a drive that booted in FAULT and was reset)
                kept = [a for a in self._alerts if not (isinstance(a, EmcyRecord) and a.node == event.node)]
                if len(kept) != len(self._alerts):
                    self._alerts.clear()
                    self._alerts.extend(kept)
                return
            self._alerts.append(event)

    def poll_alerts(self, now: float | None = None) -> list[Any]:
        """Supervision events since the last call, oldest first: :class:`~drivers.heartbeat.HeartbeatEvent`
        (heartbeat lost, boot-up = device reset, NMT state leaving OPERATIONAL; monitored devices),
        :class:`~drivers.emcy.EmcyRecord` (every EMCY but error resets) and :class:`BusAlert`.
        Polls the heartbeat consumer for expiries and the bus monitor (call once a cycle)."""
        rx = self.receiver
        if rx is not None and rx.reads_here():
            rx.drain()                 # what came in since this thread last read the bus
        if now is None:
            now = self.clock.now()     # one reading for both checks
        self.peers.poll(now)
        bus = self.bus_errors.check(now)
        with self._alerts_lock:
            if bus is not None:
                self._alerts.append(bus)
            out = list(self._alerts)
            self._alerts.clear()
        return out

    def check(self, now: float | None = None) -> list[str]:
        """:meth:`poll_alerts` as one line each (node, and for an EMCY its code and meaning)."""
        return [str(e) for e in self.poll_alerts(now)]

    # ------------------------------------------------------------ safe stop
    def safe_stop(self, quick_stop_timeout: float = 0.1, silent_cycles: int = 3, confirm_cycles: int = 3,
                  pace: bool = True, feedback_budget: float | None = None) -> SafeStopReport:
        """Stop every drive: quick stop with zero torque, then disable voltage; returns what happened.

        The first quick-stop RPDOs go out at once (before the next SYNC).  Then, once
        per period: SYNC, feedback (waiting at most one period), and per drive the
        controlword: 0x0002 (quick stop) while it shows OPERATION ENABLED or QUICK STOP
        ACTIVE (the drive ramps its torque down), 0x0000 (disable voltage) from the
        cycle it shows a state without torque; the drive is done when, after 0x0000
        was sent, it shows SWITCH ON DISABLED, NOT READY TO SWITCH ON or FAULT (no
        fault reset here: a fault stays for the operator to see).  Torque is zero in
        every RPDO.  A drive without statusword for ``silent_cycles`` SYNCs in a row is
        given up on (it keeps the last command it was sent, the quick stop unless it had
        already reported a state without torque; when the master's heartbeat stops,
        its abort connection option 0x6007 applies too).  A drive
        still ramping after ``quick_stop_timeout`` s is disabled.

        Bound, in cycles after the call: ``R + 2`` SYNCs with every drive answering,
        ``R`` being the SYNCs a drive's quick-stop ramp takes to reach zero torque
        (its own parameter); at most ``ceil(quick_stop_timeout / period) +
        confirm_cycles`` whatever happens.  A drive whose statusword misses a cycle's
        feedback wait (``feedback_budget`` s after the SYNC, default one period) costs
        one more cycle.  ``pace``: one SYNC per period (as the drives expect), else
        back to back.
        """
        rep = SafeStopReport()
        io = self.io
        t0 = time.monotonic()
        if io is None:
            rep.complete = True
            return rep
        if self.producer is not None and io.sync.external is not None and not self.producer.alive:
            io.follow_sync(None)       # the producer is gone: the safe stop sends its own SYNCs
        run = _SafeStop(io, [d.node_id for d in self.drives], rep)
        budget = self.period if feedback_budget is None else feedback_budget
        run.send(0)
        max_qs = max(1, math.ceil(quick_stop_timeout / self.period - 1e-9))
        for i in range(1, max_qs + confirm_cycles + 1):
            if run.failures >= 3:
                break      # the bus takes nothing: the drives' own heartbeat reaction is all that is left
            t_sync, fb = run.sync(budget)
            run.observe(i, fb, max_qs)
            if run.settled(silent_cycles):
                break
            run.send(i)
            if pace:
                self.idle(t_sync + self.period)
        rx = self.receiver
        if rx is not None:
            rx.flush()
        run.finish(silent_cycles)
        self.stop_sync()
        self._stopped = {n for n, st in rep.states.items() if st in {s.value for s in NO_TORQUE_STATES}}
        rep.duration_s = time.monotonic() - t0
        return rep

    def close(self) -> None:
        """Stop the cyclic path, heartbeats and supervision (devices are left as they are: a drive that
        loses the master heartbeat reacts with its abort connection option)."""
        if self.io is not None:
            self.io.close()
        rx = self.receiver
        if rx is not None:
            rx.flush()
            rx.release()
        if self._bus_listening and self.network.notifier is not None:
            try:
                self.network.notifier.remove_listener(self.bus_errors)
            except ValueError:
                pass
            self._bus_listening = False
        self.stop_sync()
        self.release_consumers()
        self.heartbeat.stop()
        if self.producer is not None:
            self.producer.close()
        self.peers.stop()
        self.emcy.stop()

    def release_consumers(self) -> None:
        """Write each device's consumer heartbeat entry of the master (0x1016, written at start-up) back to 0, so
        that it does not raise a heartbeat error once the master heartbeat stops: every device but a drive the
        last safe stop did not leave without torque (that one keeps supervising: its 0x6007 reaction stays armed).
        What was done goes to :attr:`leave_notes`."""
        for d in self.devices:
            sub = d.consumer_sub
            if sub is None:
                continue
            if d in self.drives and d.node_id not in self._stopped:
                self.leave_notes.append(f"node {d.node_id}: consumer heartbeat 0x1016:{sub:02X} left armed (the "
                                        "safe stop did not confirm it without torque)")
                continue
            try:
                try:
                    d.write_verified(Obj.CONSUMER_HEARTBEAT, sub, 0, "0x{:08X}")
                except DeviceError as e:
                    if e.abort_code not in _STATE_ABORTS:
                        raise
                    d.nmt_send(Nmt.PRE_OPERATIONAL)   # a device that takes 0x1016 only in PRE-OPERATIONAL
                    d.write_verified(Obj.CONSUMER_HEARTBEAT, sub, 0, "0x{:08X}")
                d.consumer_sub = None
            except DeviceError as e:
                self.leave_notes.append(f"consumer heartbeat not released: {e}")
