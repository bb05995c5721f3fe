"""Heartbeats (CiA 301): the master's producer and a consumer supervising the devices.

The producer sends ``0x700 + master node ID`` with the master's NMT state
(0x05 operational) every ``period`` seconds where load cannot starve it: on
SocketCAN through the kernel's broadcast manager (``bus.send_periodic``, timed
by the kernel), elsewhere as a timer of the network's
:class:`~drivers.network.BusReceiver`, i.e. from the thread that reads the bus
(during the cyclic run: the loop's own thread, on its schedule, SCHED_FIFO when
the loop has it).  Only without either does it fall back to python-can's
sender thread.

In a lockstep run (:meth:`HeartbeatProducer.beat_on_syncs`) the producer
sends instead just before every n-th SYNC (n = period / cycle period): its
period is counted in SYNCs, as the plant counts its time.

The consumer records each device's last heartbeat (NMT state, receive time
on its clock, :mod:`drivers.clock`: :func:`time.monotonic`, or the SYNC clock
in a lockstep run), reports the nodes whose heartbeat is older than
their consumer time (``expired``), and raises events on expiry, on a
heartbeat coming back, on an NMT state change and on a boot-up message (a
device that reset itself).  Expiry needs someone to look at the clock: the
control loop calls :meth:`HeartbeatConsumer.poll` each cycle, or
:meth:`HeartbeatConsumer.start_watchdog` runs a thread that does.
"""
from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from enum import StrEnum

import can
import canopen

from .clock import CLOCK_EPS, WALL, Clock
from .objects import HEARTBEAT_BASE, NmtState

_STATE_NAMES = {0x00: "BOOT-UP", 0x04: "STOPPED", 0x05: "OPERATIONAL", 0x7F: "PRE-OPERATIONAL"}


def nmt_state_name(state: int | None) -> str:
    """Name of an NMT state as carried in the heartbeat (``None``: never heard)."""
    if state is None:
        return "NO HEARTBEAT"
    return _STATE_NAMES.get(state, f"UNKNOWN STATE 0x{state:02X}")


def heartbeat_times_problem(producer_ms: float, consumer_ms: float, period_s: float) -> str | None:
    """Why a consumer time ``consumer_ms`` cannot supervise a producer every ``producer_ms``, or ``None``.

    A producer timed by the loop's thread sends up to one cycle (``period_s``) late, and a consumer
    that reads the bus between cycles sees it up to one cycle late again: the consumer time must
    exceed the producer time by two cycles (CiA 301 only requires it to be longer).
    """
    margin_ms = 2e3 * period_s
    if consumer_ms <= producer_ms + margin_ms:
        return (f"heartbeat consumer time {consumer_ms:g} ms must exceed the producer time {producer_ms:g} ms by "
                f"more than two cycles ({margin_ms:g} ms): a heartbeat a little late would count as lost")
    return None


class HeartbeatProducer:
    """The master's heartbeat: ``0x700 + node_id``, one byte NMT state, every ``period`` s."""

    def __init__(self, bus: can.BusABC, node_id: int, period: float, state: int = NmtState.OPERATIONAL):
        if not period > 0:
            raise ValueError(f"heartbeat period {period!r} s must be > 0")
        self.bus = bus
        self.node_id = node_id
        self.period = period
        self._msg = can.Message(arbitration_id=HEARTBEAT_BASE + node_id, is_extended_id=False,
                                data=bytes([int(state)]))
        self._task: can.broadcastmanager.CyclicSendTaskABC | None = None
        self._every: int | None = None      # lockstep: one heartbeat every n SYNCs (None: the timer)
        self._sync_every: int | None = None  # set by beat_on_syncs: n, taking over at the next SYNC
        self._first = 1                     # the SYNC the count started at
        self._started = False
        self._remove_timer = None
        #: how the heartbeat is timed: "kernel" (SocketCAN broadcast manager), "receiver" (the thread reading
        #: the bus), "thread" (python-can's sender thread), "syncs" (lockstep: every n-th SYNC), "" (stopped)
        self.mode = ""
        #: heartbeats sent by the receiver timer; frames the bus refused
        self.sent = 0
        self.send_errors = 0

    @property
    def running(self) -> bool:
        return self._started

    @property
    def state(self) -> int:
        return self._msg.data[0]

    def start(self, receiver=None) -> None:
        """Start sending every ``period`` s (until :meth:`before_sync` takes over): kernel-timed on SocketCAN,
        else a timer of ``receiver`` (a :class:`~drivers.network.BusReceiver`), else python-can's sender thread."""
        self._started = True
        if self._task is not None or self._remove_timer is not None or self._every is not None:
            return
        kernel = type(self.bus).__name__ == "SocketcanBus"
        if receiver is not None and not kernel:
            self._send(0.0)
            self._remove_timer = receiver.add_timer(self.period, self._send)
            self.mode = "receiver"
            return
        self._task = self.bus.send_periodic(self._msg, self.period)
        self.mode = "kernel" if kernel else "thread"

    def _send(self, now: float) -> None:
        try:
            self.bus.send(self._msg)
            self.sent += 1
        except (can.CanError, OSError):
            self.send_errors += 1

    def _stop_timers(self) -> None:
        if self._task is not None:
            self._task.stop()
            self._task = None
        if self._remove_timer is not None:
            self._remove_timer()
            self._remove_timer = None

    def beat_on_syncs(self, cycle_period: float) -> None:
        """Lockstep: from the first SYNC on, the heartbeat goes out just before every n-th SYNC,
        n = ``period / cycle_period`` (rounded, >= 1), called by the SYNC producer through
        :meth:`before_sync`; the wall-clock timer runs only until then (the start-up)."""
        if not cycle_period > 0:
            raise ValueError(f"cycle period {cycle_period!r} s must be > 0")
        self._sync_every = max(1, round(self.period / cycle_period))

    def before_sync(self, number: int) -> None:
        """SYNC number ``number`` (1-based) is about to go out: send the heartbeat if it is due."""
        if self._sync_every is None or not self._started:
            return
        if self._every is None:             # first SYNC: the SYNC count takes over from the timer
            self._every = self._sync_every
            self._first = number
            self._stop_timers()
            self.mode = "syncs"
        if (number - self._first) % self._every == 0:
            self.bus.send(self._msg)

    def set_state(self, state: int) -> None:
        """Change the NMT state carried from the next heartbeat on."""
        self._msg = can.Message(arbitration_id=self._msg.arbitration_id, is_extended_id=False,
                                data=bytes([int(state)]))
        if self._task is not None and isinstance(self._task, can.broadcastmanager.ModifiableCyclicTaskABC):
            self._task.modify_data(self._msg)
        elif self._task is not None:
            self.stop()
            self.start()

    def stop(self) -> None:
        self._started = False
        self._every = None
        self._stop_timers()
        self.mode = ""


class HeartbeatEventKind(StrEnum):
    """What a :class:`HeartbeatEvent` reports (the values are the names in JSON and logs)."""

    BOOTUP = "bootup"        #: boot-up message: the device reset
    EXPIRED = "expired"      #: no heartbeat within the consumer time
    RESUMED = "resumed"      #: a heartbeat after an expiry
    STATE = "state"          #: the NMT state changed


@dataclass(frozen=True)
class HeartbeatEvent:
    """Something the consumer saw.

    ``kind``: a :class:`HeartbeatEventKind`.  ``monitored``: the node was
    under supervision (a boot-up of a monitored node is an unexpected reset).
    ``time`` on the consumer's clock (s).
    """

    node: int
    kind: HeartbeatEventKind
    state: int | None
    previous: int | None
    time: float
    monitored: bool

    def __str__(self) -> str:
        if self.kind is HeartbeatEventKind.EXPIRED:
            return f"node {self.node}: heartbeat lost (last state {nmt_state_name(self.state)})"
        if self.kind is HeartbeatEventKind.BOOTUP:
            return f"node {self.node}: boot-up message (the device reset)"
        if self.kind is HeartbeatEventKind.RESUMED:
            return f"node {self.node}: heartbeat back, state {nmt_state_name(self.state)}"
        return f"node {self.node}: NMT state {nmt_state_name(self.previous)} -> {nmt_state_name(self.state)}"


class _Peer:
    __slots__ = ("timeout", "state", "last", "bus_time", "monitored", "since", "expired", "bootups", "bad", "count")

    def __init__(self, timeout: float):
        self.timeout = timeout
        self.state: int | None = None
        self.last: float | None = None
        self.bus_time: float | None = None
        self.monitored = False
        self.since = 0.0
        self.expired = False
        self.bootups = 0
        self.bad = 0
        self.count = 0


class HeartbeatConsumer:
    """Supervises the heartbeats of ``timeouts`` = {node ID: consumer time (s)}.

    Supervision of a node starts with :meth:`monitor` (after its start-up:
    the device is silent while it resets).  Events go to the callbacks added
    with :meth:`add_callback` (called from the receiving thread for boot-up,
    resumed and state events, from :meth:`poll`'s caller for expiries), to
    :attr:`events` (the latest 256) and set :attr:`alarm` for expiries and for
    boot-ups of monitored nodes.  ``clock``: where the receive times and expiries
    are read (:mod:`drivers.clock`; the wall clock by default, the SYNC clock in a
    lockstep run: a node then expires at the first poll more than its consumer
    time of run time after its last heartbeat, however slow the machine).
    """

    def __init__(self, network: canopen.Network, timeouts: Mapping[int, float], clock: Clock = WALL):
        self.network = network
        self.clock = clock
        self._peers = {int(n): _Peer(float(t)) for n, t in timeouts.items()}
        self._lock = threading.Lock()
        self._callbacks: list[Callable[[HeartbeatEvent], None]] = []
        self.events: deque[HeartbeatEvent] = deque(maxlen=256)
        #: set on an expiry or on a boot-up of a monitored node; the owner clears it
        self.alarm = threading.Event()
        self._subscribed = False
        self._watchdog: threading.Thread | None = None
        self._stop_watchdog = threading.Event()

    @classmethod
    def for_nodes(cls, network: canopen.Network, nodes: Iterable[int], timeout: float,
                  clock: Clock = WALL) -> HeartbeatConsumer:
        """A consumer with the same consumer time ``timeout`` (s) for all ``nodes``."""
        return cls(network, {n: timeout for n in nodes}, clock)

    @property
    def nodes(self) -> list[int]:
        return list(self._peers)

    # ------------------------------------------------------------ receiving
    def start(self) -> None:
        """Subscribe to the heartbeat COB-IDs (recording starts; supervision needs :meth:`monitor`)."""
        if not self._subscribed:
            for n in self._peers:
                self.network.subscribe(HEARTBEAT_BASE + n, self._on_heartbeat)
            self._subscribed = True

    def stop(self) -> None:
        """Unsubscribe and stop the watchdog thread."""
        self.stop_watchdog()
        if self._subscribed:
            for n in self._peers:
                try:
                    self.network.unsubscribe(HEARTBEAT_BASE + n, self._on_heartbeat)
                except (KeyError, ValueError):
                    pass
            self._subscribed = False

    def _on_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        now = self.clock.now()
        peer = self._peers.get(can_id - HEARTBEAT_BASE)
        if peer is None:
            return
        events = []
        with self._lock:
            if len(data) != 1:
                peer.bad += 1
                return
            state = data[0] & 0x7F
            node = can_id - HEARTBEAT_BASE
            prev = peer.state
            peer.count += 1
            peer.last, peer.bus_time = now, timestamp
            if peer.expired:
                peer.expired = False
                events.append(HeartbeatEvent(node, HeartbeatEventKind.RESUMED, state, prev, now, peer.monitored))
            if state == NmtState.BOOTUP:
                peer.bootups += 1
                events.append(HeartbeatEvent(node, HeartbeatEventKind.BOOTUP, state, prev, now, peer.monitored))
                if peer.monitored:
                    self.alarm.set()
            elif prev is not None and state != prev:
                events.append(HeartbeatEvent(node, HeartbeatEventKind.STATE, state, prev, now, peer.monitored))
            peer.state = state
            self.events.extend(events)
        for ev in events:
            self._fire(ev)

    def _fire(self, ev: HeartbeatEvent) -> None:
        for cb in list(self._callbacks):
            try:
                cb(ev)
            except Exception:  # a faulty callback must not stop the supervision
                pass

    def add_callback(self, callback: Callable[[HeartbeatEvent], None]) -> None:
        """Call ``callback(event)`` for every :class:`HeartbeatEvent`."""
        self._callbacks.append(callback)

    # ------------------------------------------------------------ queries
    def state(self, node: int) -> int | None:
        """Last NMT state heard from ``node`` (0x00 boot-up, 0x04, 0x05, 0x7F), ``None`` if none."""
        return self._peers[node].state

    def last_time(self, node: int) -> float | None:
        """Time of the last heartbeat from ``node`` on the consumer's clock (s), ``None`` if none."""
        return self._peers[node].last

    def bootups(self, node: int) -> int:
        """Number of boot-up messages received from ``node``."""
        return self._peers[node].bootups

    def bad_frames(self, node: int) -> int:
        """Heartbeat frames from ``node`` with a wrong length (not 1 byte)."""
        return self._peers[node].bad

    def monitor(self, nodes: Iterable[int] | None = None, now: float | None = None) -> None:
        """Start supervising ``nodes`` (default all): expiry counts from ``now`` or their last heartbeat."""
        now = self.clock.now() if now is None else now
        with self._lock:
            for n in (self._peers if nodes is None else nodes):
                p = self._peers[n]
                p.monitored, p.since, p.expired = True, now, False

    def unmonitor(self, nodes: Iterable[int] | None = None) -> None:
        """Stop supervising ``nodes`` (default all), e.g. before resetting them on purpose."""
        with self._lock:
            for n in (self._peers if nodes is None else nodes):
                self._peers[n].monitored = False

    def expired(self, now: float | None = None) -> list[int]:
        """Monitored nodes whose last heartbeat (or the start of supervision) is older than their consumer time."""
        now = self.clock.now() if now is None else now
        out = []
        for n, p in self._peers.items():
            if p.monitored:
                ref = p.since if p.last is None or p.last < p.since else p.last
                if now - ref > p.timeout + CLOCK_EPS:
                    out.append(n)
        return out

    def poll(self, now: float | None = None) -> list[HeartbeatEvent]:
        """Report nodes that expired since the last poll (fires callbacks, sets :attr:`alarm`)."""
        now = self.clock.now() if now is None else now
        events = []
        with self._lock:
            for n in self.expired(now):
                p = self._peers[n]
                if not p.expired:
                    p.expired = True
                    events.append(HeartbeatEvent(n, HeartbeatEventKind.EXPIRED, p.state, p.state, now, True))
            self.events.extend(events)
        if events:
            self.alarm.set()
        for ev in events:
            self._fire(ev)
        return events

    # ------------------------------------------------------------ watchdog thread
    def start_watchdog(self, period: float | None = None) -> None:
        """Poll for expiries in a daemon thread every ``period`` s (default: a quarter of the shortest consumer
        time)."""
        if self._watchdog is not None:
            return
        if period is None:
            period = min((p.timeout for p in self._peers.values()), default=1.0) / 4.0
        self._stop_watchdog.clear()

        def run() -> None:
            while not self._stop_watchdog.wait(period):
                self.poll()

        self._watchdog = threading.Thread(target=run, name="heartbeat-watchdog", daemon=True)
        self._watchdog.start()

    def stop_watchdog(self) -> None:
        if self._watchdog is not None:
            self._stop_watchdog.set()
            self._watchdog.join()
            self._watchdog = None
