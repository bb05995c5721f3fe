"""A simulated CANopen slave: a canopen ``LocalNode`` from an EDS, behaving as a device does.

canopen's ``LocalNode`` provides the object dictionary (from the EDS in
``drivers/eds/``), the SDO server, the EMCY producer and the heartbeat producer.
What a device needs beyond that is here:

* **NMT slave** (CiA 301): boot-up message after power-on and after *reset node* /
  *reset communication*, which really restore the object dictionary (reset node:
  every object; reset communication: 0x1000-0x1FFF) to the device's defaults = the
  EDS defaults overlaid with its *commissioning* values (what a real device keeps in
  non-volatile memory: node-specific limits, cycle period, heartbeat time);
  PRE-OPERATIONAL -> OPERATIONAL on *start*; SDO disabled in STOPPED; PDOs and
  EMCY only where CiA 301 allows them.  canopen's own ``NmtSlave.on_command`` is
  replaced (it neither sends the boot-up on a reset nor resets the dictionary) but
  its heartbeat producer is used: it restarts when 0x1017 is written.
* **PDO engine**: canopen's ``PdoMap`` does not write received RPDOs into a local
  dictionary, so the RPDO COB-IDs are read from 0x14xx/0x16xx, subscribed, and
  decoded with :class:`drivers.pdo_codec.PdoCodec` compiled from the current
  mapping (recompiled when the mapping is written).  Synchronous RPDOs (transmission
  type 0-240) are latched and take effect at the next SYNC; event-driven ones
  (254/255) at once.  A frame whose length differs from the mapping is ignored and
  answered with EMCY 0x8210.  A synchronous RPDO that arrives later than the sync
  window 0x1007 after the last SYNC is counted (``late_rpdos``, and in a row
  ``late_in_row``) and still used.  TPDOs are built from 0x18xx/0x1Axx on SYNC:
  type 1-240 every n-th SYNC, types 0/254/255 when their data changed since the
  last transmission, or when their event timer 0x18xx:05 (ms) ran out, but never
  sooner than their inhibit time 0x18xx:03 (100 us) after the last one (a change
  within the inhibit time goes out at the first SYNC after it).  The device
  evaluates them at SYNC, on the plant's clock (the SYNCs it has processed), so a
  change reaches the master with that SYNC's TPDOs and a lockstep run stays
  deterministic.
* **mapping rules** (as CANopenNode implements CiA 301): mapping entries may be
  written only while the mapping's sub-index 0 is 0, sub-index 0 only while the PDO
  is invalid (COB-ID bit 31); the COB-ID of a valid PDO cannot change; unmappable
  objects, lengths over 64 bits and unsupported transmission types are refused with
  the CiA 301 abort codes.
* **late RPDOs**: after ``late_rpdo_limit`` late synchronous RPDOs in a row (0 = never)
  :meth:`SimulatedNode.on_late_rpdos` is called (a drive faults, see :mod:`.drive`).
* **faults** (:mod:`.faults`): the heartbeat producer can be held silent
  (:meth:`SimulatedNode.mute_heartbeat`), and the node can crash (:meth:`SimulatedNode.crash`:
  silent and deaf) and reboot (:meth:`SimulatedNode.restart`).
* **heartbeat consumer** 0x1016 (``node << 16 | ms``, 0 = off): supervision starts
  with the first heartbeat received; a timeout sets the communication bit of 0x1001
  and calls :meth:`SimulatedNode.on_heartbeat_lost` once per loss (EMCY 0x8130 and
  the device's reaction); the next heartbeat re-arms the supervision.  Heartbeats are
  timed by their arrival on the bus (the frame's stamp), not by when the receive thread
  got to them, so a plant process that is behind on its frames loses no heartbeat.
* **lockstep** (:attr:`SimulatedNode.run_clock` set, :meth:`SimulatedNode.sync_heartbeat`
  called on every SYNC): heartbeats are produced and supervised on the plant's run
  clock (SYNCs times the period) instead of the wall clock, so a lockstep run loses
  and notices heartbeats at the same SYNC however loaded the machine is.

All handlers run under the plant's lock (see :mod:`.guard`).  Device classes
override :meth:`reset_application`, :meth:`check_value`, :meth:`on_value`,
:meth:`on_sync` and :meth:`on_heartbeat_lost`.
"""
from __future__ import annotations

import collections
import logging
import threading
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from importlib import resources
from typing import ClassVar

import canopen
from canopen import objectdictionary as odict
from canopen.nmt import NmtSlave
from canopen.node import LocalNode
from canopen.objectdictionary import datatypes
from canopen.sdo import SdoAbortedError
from canopen.sdo.constants import (
    ABORT_INVALID_VALUE,
    ABORT_PDO_CANNOT_MAP,
    ABORT_PDO_LENGTH_EXCEEDED,
    ABORT_UNSUPPORTED_ACCESS,
)

from drivers.clock import CLOCK_EPS as _CLOCK_EPS
from drivers.objects import HEARTBEAT_BASE, MapEntry, Nmt, NmtState, Obj, PdoSpec
from drivers.pdo_codec import PdoCodec, PdoLayoutError, entry_from_word, is_dummy

log = logging.getLogger(__name__)

Key = tuple[int, int]
Callback = Callable[[int, bytearray, float], None]

#: EMCY error codes the simulated devices send (meanings in ``drivers.objects.EMCY_MEANINGS``)
EMCY_ERROR_RESET = 0x0000
EMCY_HEARTBEAT = 0x8130
EMCY_PDO_LENGTH = 0x8210
EMCY_SYNC_LENGTH = 0x8240
#: synchronous RPDO arrival times a drive keeps for the timing suite (the most recent ones)
RPDO_ARRIVALS = 65536

#: error register 0x1001 bits (CiA 301)
ERR_GENERIC = 0x01
ERR_COMMUNICATION = 0x10

#: PDO COB-ID bits (CiA 301)
COB_INVALID = 1 << 31
COB_EXTENDED = 1 << 29
#: number of PDO parameter objects per direction (0x1400-0x15FF etc.)
PDO_SPAN = 0x200
MAX_MAPPED = 8
#: first index of the application (manufacturer and profile) area: values held by the device
APPLICATION_AREA = 0x2000
#: first index after the communication profile area (reset communication restores below it)
COMM_AREA_END = 0x2000

#: 11-bit COB-IDs a PDO may not use (CiA 301 table of restricted identifiers)
_RESTRICTED = ((0x000, 0x000), (0x001, 0x07F), (0x101, 0x180), (0x581, 0x5FF), (0x601, 0x67F),
               (0x6E0, 0x6FF), (0x701, 0x77F), (0x780, 0x7FF))

_NMT_NAMES = {NmtState.BOOTUP: "INITIALISING", NmtState.STOPPED: "STOPPED",
              NmtState.OPERATIONAL: "OPERATIONAL", NmtState.PRE_OPERATIONAL: "PRE-OPERATIONAL"}


def eds_path(name: str) -> str:
    """File path of one of the EDS files shipped in ``drivers/eds``."""
    p = resources.files("drivers").joinpath("eds", name)
    return str(p)


def _abort(code: int) -> SdoAbortedError:
    return SdoAbortedError(code)


@dataclass
class NodeCounters:
    """What one simulated node has seen and done since power-on (counts)."""

    syncs: int = 0
    rpdos: int = 0
    tpdos: int = 0
    late_rpdos: int = 0
    late_in_row: int = 0
    bad_frames: int = 0
    emcys: int = 0
    bootups: int = 0
    heartbeat_losses: int = 0


@dataclass
class _Pdo:
    """The current configuration of one PDO, read from its 0x14xx/0x18xx and 0x16xx/0x1Axx objects."""

    number: int                     # 1-based
    cob_id: int
    valid: bool
    trans_type: int
    codec: PdoCodec
    sync_count: int = 0
    last_data: bytes | None = None
    inhibit_s: float = 0.0          # event-driven TPDOs: 0x18xx:03 (s)
    event_s: float = 0.0            # event-driven TPDOs: 0x18xx:05 (s, 0 = none)
    last_sent: float | None = None  # plant clock of the last transmission (s)

    @property
    def synchronous(self) -> bool:
        return self.trans_type <= 240


@dataclass
class _Consumer:
    """One heartbeat supervised by 0x1016:sub."""

    node: int
    time_ms: int
    last: float | None = None       # arrival of the last heartbeat (s: the bus clock, or the run clock)
    lost: bool = False


class MutableNmtSlave(NmtSlave):
    """canopen's NMT slave whose heartbeat producer can be held silent (``muted``): it then never starts,
    whatever restarts it (a write of 0x1017, the boot into PRE-OPERATIONAL).

    In a lockstep plant the producer moves onto the SYNC count at the first SYNC
    (:meth:`beat_on_sync`, ``on_syncs``): a heartbeat every ``round(0x1017 / period)``
    SYNCs, the first at the SYNC it (re)started on, instead of canopen's wall-clock timer.
    """

    muted = False
    #: the heartbeat is produced on the SYNC count (lockstep), not by a timer
    on_syncs = False
    _beating = False
    _beat_in = 0

    def start_heartbeat(self, heartbeat_time_ms: int) -> None:
        if self.muted:
            self._heartbeat_time_ms = heartbeat_time_ms
            self.stop_heartbeat()
            return
        if self.on_syncs:
            self._heartbeat_time_ms = heartbeat_time_ms
            super().stop_heartbeat()
            self._beating, self._beat_in = heartbeat_time_ms > 0, 0
            return
        super().start_heartbeat(heartbeat_time_ms)

    def stop_heartbeat(self) -> None:
        self._beating = False
        super().stop_heartbeat()

    def beat_on_sync(self, period: float) -> None:
        """A SYNC of a lockstep plant (``period`` s per SYNC): send the heartbeat if due."""
        if not self.on_syncs:                 # the first SYNC: the SYNC count takes over from the timer
            self.on_syncs = True
            running = self._send_task is not None
            super().stop_heartbeat()
            self._beating, self._beat_in = running, 0
        if not self._beating:
            return
        if self._beat_in <= 0:
            self.network.send_message(HEARTBEAT_BASE + self.id, bytes([self._state]))
            self._beat_in = max(1, round(self._heartbeat_time_ms / 1000.0 / period))
        self._beat_in -= 1


class DeviceNode(LocalNode):
    """A ``LocalNode`` that reports each stored SDO write to its device (after canopen stored it)."""

    nmt: MutableNmtSlave

    def __init__(self, node_id: int, od: odict.ObjectDictionary, after_write: Callable[[int, int, bytes], None]):
        super().__init__(node_id, od)
        self._after_write = after_write
        plain = self.nmt
        self.nmt = MutableNmtSlave(node_id, self)
        self._write_callbacks[self._write_callbacks.index(plain.on_write)] = self.nmt.on_write

    def set_data(self, index: int, subindex: int, data: bytes, check_writable: bool = False) -> None:
        super().set_data(index, subindex, data, check_writable)
        self._after_write(index, subindex, bytes(data))


def _check_comm_write(sub: int, value: int, cur_cob: int) -> None:
    """Refuse (SDO abort) a PDO communication object write, ``cur_cob`` the COB-ID entry it holds: a COB-ID
    (sub 1) must be 11-bit, not a restricted one when valid, and not change while the PDO stays valid; a
    transmission type (sub 2) 0-240, 254 or 255."""
    valid = not cur_cob & COB_INVALID
    if sub == 1:
        new_valid = not value & COB_INVALID
        cob = value & 0x1FFFFFFF
        if value & COB_EXTENDED or cob > 0x7FF:
            raise _abort(ABORT_INVALID_VALUE)
        if new_valid and any(lo <= cob <= hi for lo, hi in _RESTRICTED):
            raise _abort(ABORT_INVALID_VALUE)
        if valid and new_valid and cob != cur_cob & 0x7FF:
            raise _abort(ABORT_INVALID_VALUE)
    elif sub == 2:
        if not (value <= 240 or value in (254, 255)):
            raise _abort(ABORT_INVALID_VALUE)


class SimulatedNode:
    """Base of the simulated devices: one ``LocalNode`` on the plant's ``canopen.Network``.

    ``commissioning`` maps ``(index, subindex)`` to the device's own default values
    (overriding the EDS defaults; restored by the NMT resets).  ``lock`` is the plant's.
    """

    EDS: ClassVar[str] = ""

    def __init__(self, node_id: int, network: canopen.Network, lock: threading.RLock,
                 commissioning: Mapping[Key, int] | None = None) -> None:
        self.id = node_id
        self.network = network
        self.lock = lock
        self.commissioning: dict[Key, int] = dict(commissioning or {})
        od = canopen.import_od(eds_path(self.EDS), node_id)
        self.node = DeviceNode(node_id, od, self._after_write)
        self.od = od
        self.counters = NodeCounters()
        self.nmt_state = NmtState.BOOTUP
        #: late synchronous RPDOs in a row that call :meth:`on_late_rpdos` (0 = never)
        self.late_rpdo_limit = 0
        #: crashed (a fault): silent and deaf until :meth:`restart`
        self.crashed = False
        #: called after a synchronous RPDO was latched (the plant integrates its pending step then)
        self.on_sync_rpdo: Callable[[], None] | None = None
        self.values: dict[Key, int] = {}
        #: 0x1006 / 0x1007, read every SYNC / RPDO (:meth:`_comm_read`), until the dictionary changes
        self._cached: dict[Key, int] = {}
        self._rpdos: list[_Pdo] = []
        self._tpdos: list[_Pdo] = []
        self._latched: dict[int, tuple[tuple[Key, ...], tuple[int, ...]]] = {}
        self._last_sync_ts: float | None = None
        #: arrival of each synchronous RPDO after the SYNC before it (us, bus time stamps), for the timing suite:
        #: the last RPDO_ARRIVALS (2 min at 500 Hz, 2 MB), so that a long run's memory does not grow with it
        self.rpdo_arrivals_us: collections.deque[float] = collections.deque(maxlen=RPDO_ARRIVALS)
        self._consumers: list[_Consumer] = []
        #: lockstep: the plant's run clock (s); heartbeats are timed on it (None: their arrival on the bus)
        self.run_clock: Callable[[], float] | None = None
        self._subs: dict[str, list[tuple[int, Callback]]] = {}
        self.node.add_write_callback(self._check_write)
        self.node.add_read_callback(self._read_value)
        network[node_id] = self.node
        # replace canopen's NMT and SDO reception by the state-aware handlers below
        network.unsubscribe(0, self.node.nmt.on_command)
        network.unsubscribe(self.node.sdo.rx_cobid, self.node.sdo.on_request)
        self._subscribe_base()

    def _subscribe_base(self) -> None:
        self._subscribe("base", 0, self._on_nmt)
        self._subscribe("base", self.node.sdo.rx_cobid, self._on_sdo)

    # ------------------------------------------------------------------ lifecycle
    def power_on(self) -> None:
        """Initialise as after switching the device on: everything reset, boot-up, PRE-OPERATIONAL."""
        self._boot(reset_application=True)

    def shutdown(self) -> None:
        """Stop producing (heartbeat) and unsubscribe from the bus."""
        self.node.nmt.stop_heartbeat()
        for tag in list(self._subs):
            self._unsubscribe(tag)

    @property
    def nmt_state_name(self) -> str:
        return _NMT_NAMES[self.nmt_state]

    # ------------------------------------------------------------------ faults
    def mute_heartbeat(self, muted: bool) -> None:
        """Hold the heartbeat producer silent (``True``) or let it run again with 0x1017 (``False``)."""
        nmt = self.node.nmt
        nmt.muted = muted
        if muted:
            nmt.stop_heartbeat()
        elif not self.crashed and self.nmt_state is not NmtState.BOOTUP:
            nmt.start_heartbeat(self._od_read(Obj.PRODUCER_HEARTBEAT))

    def crash(self) -> None:
        """The device stops dead: no heartbeat, TPDO, EMCY or SDO answer; every frame ignored."""
        if self.crashed:
            return
        self.crashed = True
        self.shutdown()

    def restart(self) -> None:
        """After a crash: the device reboots as after power-on (boot-up, PRE-OPERATIONAL, defaults)."""
        if not self.crashed:
            return
        self.crashed = False
        self._subscribe_base()
        self.power_on()

    # ------------------------------------------------------------------ values
    def value(self, index: int, subindex: int = 0) -> int:
        """Current raw value of an object (device units)."""
        key = (index, subindex)
        if key in self.values:
            return self.values[key]
        return self._od_read(index, subindex)

    def set_value(self, index: int, subindex: int, value: int) -> None:
        """Set an application value as the device itself does (no SDO checks, no hooks)."""
        self.values[(index, subindex)] = int(value)

    @property
    def error_register(self) -> int:
        return self.values.get((Obj.ERROR_REGISTER, 0), 0)

    @error_register.setter
    def error_register(self, v: int) -> None:
        self.values[(Obj.ERROR_REGISTER, 0)] = int(v) & 0xFF

    def entry(self, index: int, subindex: int = 0) -> odict.ODVariable:
        obj = self.od[index]
        return obj if isinstance(obj, odict.ODVariable) else obj[subindex]

    def _od_read(self, index: int, subindex: int = 0) -> int:
        return int(self.entry(index, subindex).decode_raw(self.node.get_data(index, subindex)))

    def _comm_read(self, index: int) -> int:
        """``_od_read(index, 0)``, kept until the next write to the dictionary (an SDO download, a store, a reset)."""
        v = self._cached.get((index, 0))
        if v is None:
            v = self._cached[(index, 0)] = self._od_read(index)
        return v

    def _store(self, index: int, subindex: int, value: int) -> None:
        """Write a communication object directly into the dictionary (no SDO rules, no hooks)."""
        self._cached.clear()
        self.node.data_store.setdefault(index, {})[subindex] = self.entry(index, subindex).encode_raw(value)

    def _read_value(self, index: int, subindex: int, od: odict.ODVariable, **_: object) -> int | None:
        return self.values.get((index, subindex))

    # ------------------------------------------------------------------ device hooks
    def reset_application(self) -> None:
        """Power-on / reset node: the device's application restarts (values already at defaults)."""

    def check_value(self, key: Key, value: int) -> None:
        """Refuse an SDO write of an application value by raising ``SdoAbortedError``."""

    def on_value(self, key: Key, value: int) -> None:
        """An application value was written (by SDO or an RPDO)."""

    def on_heartbeat_lost(self, node: int) -> None:
        """The heartbeat of ``node`` (supervised by 0x1016) timed out: EMCY 0x8130 (devices add their reaction)."""
        self.emcy(EMCY_HEARTBEAT, bytes([node]))

    def on_nmt_stopped(self) -> None:
        """The node entered NMT STOPPED."""

    def on_late_rpdos(self, in_row: int) -> None:
        """``in_row`` (>= ``late_rpdo_limit``) synchronous RPDOs in a row arrived outside the sync window."""

    def on_sync(self, timestamp: float) -> None:
        """SYNC: latched synchronous RPDOs take effect (devices extend this)."""
        self.counters.syncs += 1
        self._last_sync_ts = timestamp
        if self._latched:
            latched, self._latched = self._latched, {}
            for keys, vals in latched.values():
                self._apply(keys, vals)

    # ------------------------------------------------------------------ EMCY
    def emcy(self, code: int, data: bytes = b"") -> None:
        """Send an EMCY (where CiA 301 allows it: PRE-OPERATIONAL and OPERATIONAL; never when crashed)."""
        if not self.crashed and self.nmt_state in (NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL):
            self.node.emcy.send(code, self.error_register, data)
            self.counters.emcys += 1

    # ------------------------------------------------------------------ NMT
    def _boot(self, reset_application: bool) -> None:
        self.node.nmt.stop_heartbeat()
        self._reset_dictionary(comm_only=not reset_application)
        self._latched.clear()
        self._last_sync_ts = None
        if reset_application:
            self.reset_application()
        self._configure_pdos()
        self._configure_consumers()
        self.nmt_state = NmtState.BOOTUP
        self.node.nmt.send_command(Nmt.RESET_COMMUNICATION)   # canopen: state 0 and the boot-up frame
        self.counters.bootups += 1
        self.node.nmt.send_command(Nmt.PRE_OPERATIONAL)       # 0 -> PRE-OP: heartbeat producer from 0x1017
        self.nmt_state = NmtState.PRE_OPERATIONAL

    def _reset_dictionary(self, comm_only: bool) -> None:
        self._cached.clear()
        store = self.node.data_store
        for index in list(store):
            if not comm_only or index < COMM_AREA_END:
                del store[index]
        for (index, sub), v in self.commissioning.items():
            if index < COMM_AREA_END:
                self._store(index, sub, v)
        if not comm_only:
            self.values = {}
            for index in self.od:
                if index < APPLICATION_AREA:
                    continue
                obj = self.od[index]
                members = [obj] if isinstance(obj, odict.ODVariable) else list(obj.values())
                for var in members:
                    if var.default is not None and var.data_type in datatypes.INTEGER_TYPES:
                        self.values[(var.index, var.subindex)] = int(var.default)
            for (index, sub), v in self.commissioning.items():
                if index >= APPLICATION_AREA:
                    self.values[(index, sub)] = int(v)
            self.error_register = 0

    def _set_nmt(self, state: NmtState, command: Nmt) -> None:
        self.nmt_state = state
        self.node.nmt.send_command(command)   # keeps canopen's heartbeat data in step

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) != 2:
            self.counters.bad_frames += 1
            return
        cmd, target = data[0], data[1]
        if target not in (0, self.id):
            return
        if cmd == Nmt.START:
            if self.nmt_state in (NmtState.PRE_OPERATIONAL, NmtState.STOPPED):
                for p in self._tpdos:
                    p.sync_count, p.last_data, p.last_sent = 0, None, None
                self._set_nmt(NmtState.OPERATIONAL, Nmt.START)
        elif cmd == Nmt.STOP:
            if self.nmt_state is not NmtState.STOPPED:
                self._latched.clear()
                self._set_nmt(NmtState.STOPPED, Nmt.STOP)
                self.on_nmt_stopped()
        elif cmd == Nmt.PRE_OPERATIONAL:
            self._latched.clear()
            self._set_nmt(NmtState.PRE_OPERATIONAL, Nmt.PRE_OPERATIONAL)
        elif cmd == Nmt.RESET_NODE:
            self._boot(reset_application=True)
        elif cmd == Nmt.RESET_COMMUNICATION:
            self._boot(reset_application=False)
        else:
            self.counters.bad_frames += 1

    def _on_sdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.nmt_state is NmtState.STOPPED:
            return
        if len(data) != 8:
            self.counters.bad_frames += 1
            return
        self.node.sdo.on_request(can_id, data, timestamp)

    # ------------------------------------------------------------------ subscriptions
    def _subscribe(self, tag: str, cob_id: int, cb: Callback) -> None:
        self.network.subscribe(cob_id, cb)
        self._subs.setdefault(tag, []).append((cob_id, cb))

    def _unsubscribe(self, tag: str) -> None:
        for cob_id, cb in self._subs.pop(tag, []):
            if cb in self.network.subscribers.get(cob_id, ()):
                self.network.unsubscribe(cob_id, cb)

    # ------------------------------------------------------------------ heartbeat consumer
    def _configure_consumers(self) -> None:
        self._unsubscribe("heartbeat")
        self._consumers = []
        if Obj.CONSUMER_HEARTBEAT not in self.od:
            return
        n = self._od_read(Obj.CONSUMER_HEARTBEAT, 0)
        for sub in range(1, n + 1):
            v = self._od_read(Obj.CONSUMER_HEARTBEAT, sub)
            node, ms = (v >> 16) & 0x7F, v & 0xFFFF
            if node == 0 or ms == 0:
                continue
            c = _Consumer(node, ms)
            self._consumers.append(c)
            self._subscribe("heartbeat", HEARTBEAT_BASE + node, self._heartbeat_handler(c))

    def _heartbeat_handler(self, c: _Consumer) -> Callback:
        def on_heartbeat(can_id: int, data: bytearray, timestamp: float) -> None:
            if len(data) != 1:
                self.counters.bad_frames += 1
                return
            c.last = timestamp if self.run_clock is None else self.run_clock()
            c.lost = False
        return on_heartbeat

    def sync_heartbeat(self, period: float) -> None:
        """Lockstep: a SYNC (``period`` s of run time each): produce the heartbeat on the SYNC count."""
        self.node.nmt.beat_on_sync(period)

    def poll(self, now: float) -> None:
        """Heartbeat supervision: called periodically with ``now`` on the bus clock (the arrival times the
        heartbeats are stamped with: :meth:`.guard.GuardedListener.bus_now`), or on every SYNC with the run clock
        in lockstep."""
        if self.crashed:
            return
        for c in self._consumers:
            if c.last is not None and not c.lost and now - c.last > c.time_ms / 1000.0 + _CLOCK_EPS:
                c.lost = True
                self.counters.heartbeat_losses += 1
                log.warning("node %d: heartbeat of node %d lost: last at %.4f s, now %.4f s (consumer time %d ms)",
                            self.id, c.node, c.last, now, c.time_ms)
                self.error_register |= ERR_COMMUNICATION
                self.on_heartbeat_lost(c.node)

    # ------------------------------------------------------------------ PDO configuration
    @staticmethod
    def _pdo_kind(index: int) -> tuple[bool, bool, int] | None:
        """(transmit, mapping, number) of a PDO parameter index, or None."""
        for base, tx, is_map in ((Obj.RPDO_COMM, False, False), (Obj.RPDO_MAP, False, True),
                                 (Obj.TPDO_COMM, True, False), (Obj.TPDO_MAP, True, True)):
            if base <= index < base + PDO_SPAN:
                return tx, is_map, index - base + 1
        return None

    def _map_entry(self, word: int, tx: bool) -> MapEntry:
        """Check one mapping word against the dictionary; the entry with its signedness."""
        index, sub, bits = word >> 16, (word >> 8) & 0xFF, word & 0xFF
        try:
            var = self.entry(index, sub)
        except KeyError:
            raise _abort(ABORT_PDO_CANNOT_MAP) from None
        entry = entry_from_word(word, signed=var.data_type in datatypes.SIGNED_TYPES)
        if is_dummy(entry):
            if tx or bits != len(var):
                raise _abort(ABORT_PDO_CANNOT_MAP)
            return entry
        if not var.pdo_mappable or bits != len(var) or not (var.readable if tx else var.writable):
            raise _abort(ABORT_PDO_CANNOT_MAP)
        return entry

    def _spec(self, tx: bool, number: int, count: int | None = None) -> PdoSpec:
        comm = (Obj.TPDO_COMM if tx else Obj.RPDO_COMM) + number - 1
        mapping = (Obj.TPDO_MAP if tx else Obj.RPDO_MAP) + number - 1
        n = self._od_read(mapping, 0) if count is None else count
        entries = tuple(self._map_entry(self._od_read(mapping, k), tx) for k in range(1, n + 1))
        if sum(e.bits for e in entries) > 64:
            raise _abort(ABORT_PDO_LENGTH_EXCEEDED)
        cob = self._od_read(comm, 1)
        return PdoSpec(f"{'t' if tx else 'r'}pdo{number}", cob & 0x7FF, self._od_read(comm, 2), entries)

    def _configure_pdos(self) -> None:
        """(Re)build the PDO tables from the dictionary and re-subscribe the RPDOs."""
        self._unsubscribe("rpdo")
        for tx in (False, True):
            pdos = []
            number = 1
            while (Obj.TPDO_COMM if tx else Obj.RPDO_COMM) + number - 1 in self.od:
                comm = (Obj.TPDO_COMM if tx else Obj.RPDO_COMM) + number - 1
                cob = self._od_read(comm, 1)
                try:
                    spec = self._spec(tx, number)
                    codec = PdoCodec.compile(spec)
                except (SdoAbortedError, PdoLayoutError):   # defaults are checked in the suite; never here
                    log.error("node %d: %s %d has an unusable mapping; disabled", self.id, "TPDO" if tx else "RPDO",
                              number)
                    number += 1
                    continue
                pdo = _Pdo(number, spec.cob_id, not cob & COB_INVALID, spec.transmission_type, codec)
                if tx and not pdo.synchronous:
                    pdo.inhibit_s = self._comm_sub(comm, 3) * 1e-4
                    pdo.event_s = self._comm_sub(comm, 5) * 1e-3
                pdos.append(pdo)
                number += 1
            if tx:
                self._tpdos = pdos
            else:
                self._rpdos = pdos
        by_id: dict[int, list[_Pdo]] = {}
        for p in self._rpdos:
            if p.valid:
                by_id.setdefault(p.cob_id, []).append(p)
        for cob_id, pdos in by_id.items():
            self._subscribe("rpdo", cob_id, self._rpdo_handler(tuple(pdos)))
        self._latched = {k: v for k, v in self._latched.items() if any(p.number == k for p in self._rpdos)}

    def _comm_sub(self, comm: int, sub: int) -> int:
        """A PDO communication parameter sub-index (0 when the EDS does not have it)."""
        try:
            return self._od_read(comm, sub)
        except (KeyError, TypeError):
            return 0

    def _check_pdo_write(self, tx: bool, is_map: bool, number: int, sub: int, value: int) -> None:
        """Refuse (SDO abort) a write of ``value`` to PDO ``number``'s communication (``is_map`` False) or mapping
        object, sub-index ``sub``, as a CiA 301 device does."""
        comm = (Obj.TPDO_COMM if tx else Obj.RPDO_COMM) + number - 1
        cur_cob = self._od_read(comm, 1)
        if is_map:
            self._check_map_write(tx, number, sub, value, valid=not cur_cob & COB_INVALID)
        else:
            _check_comm_write(sub, value, cur_cob)

    def _check_map_write(self, tx: bool, number: int, sub: int, value: int, valid: bool) -> None:
        """A mapping object write: the count (sub 0) only while the PDO is invalid (``valid`` False), at most
        MAX_MAPPED and giving a mapping the codec takes; an entry only while the count is 0, and mappable."""
        mapping = (Obj.TPDO_MAP if tx else Obj.RPDO_MAP) + number - 1
        if sub == 0:
            if valid:
                raise _abort(ABORT_UNSUPPORTED_ACCESS)
            if value > MAX_MAPPED:
                raise _abort(ABORT_INVALID_VALUE)
            try:
                PdoCodec.compile(self._spec(tx, number, count=value))
            except PdoLayoutError:
                raise _abort(ABORT_PDO_CANNOT_MAP) from None
        else:
            if self._od_read(mapping, 0) != 0:
                raise _abort(ABORT_UNSUPPORTED_ACCESS)
            if value != 0:
                self._map_entry(value, tx)

    # ------------------------------------------------------------------ SDO write path
    def _check_write(self, index: int, subindex: int, od: odict.ODVariable, data: bytes, **_: object) -> None:
        """canopen write callback, before the value is stored: refuse with an SDO abort."""
        kind = self._pdo_kind(index)
        if kind is not None:
            self._check_pdo_write(*kind, subindex, int(od.decode_raw(data)))
        elif index >= APPLICATION_AREA and od.data_type in datatypes.INTEGER_TYPES:
            self.check_value((index, subindex), int(od.decode_raw(data)))

    def _after_write(self, index: int, subindex: int, data: bytes) -> None:
        """A value was stored by an SDO download: make it take effect."""
        self._cached.clear()
        if self._pdo_kind(index) is not None:
            self._configure_pdos()
        elif index == Obj.CONSUMER_HEARTBEAT:
            self._configure_consumers()
        elif index >= APPLICATION_AREA:
            var = self.entry(index, subindex)
            if var.data_type in datatypes.INTEGER_TYPES:
                self._apply(((index, subindex),), (int(var.decode_raw(data)),))

    def _apply(self, keys: Iterable[Key], vals: Iterable[int]) -> None:
        for key, v in zip(keys, vals, strict=False):
            self.values[key] = v
            self.on_value(key, v)

    # ------------------------------------------------------------------ PDO traffic
    def _rpdo_handler(self, pdos: tuple[_Pdo, ...]) -> Callback:
        def on_rpdo(can_id: int, data: bytearray, timestamp: float) -> None:
            if self.nmt_state is not NmtState.OPERATIONAL:
                return
            for p in pdos:
                if len(data) != p.codec.size:
                    self.counters.bad_frames += 1
                    self.emcy(EMCY_PDO_LENGTH, bytes([p.number]))
                    continue
                vals = p.codec.decode(data)
                self.counters.rpdos += 1
                if not p.synchronous:
                    self._apply(p.codec.keys, vals)
                    continue
                window = self.sync_window_us()
                if self._last_sync_ts is not None:
                    self.rpdo_arrivals_us.append((timestamp - self._last_sync_ts) * 1e6)
                if window and self._last_sync_ts is not None and (timestamp - self._last_sync_ts) * 1e6 > window:
                    self.counters.late_rpdos += 1
                    self.counters.late_in_row += 1
                    if self.late_rpdo_limit and self.counters.late_in_row >= self.late_rpdo_limit:
                        self.on_late_rpdos(self.counters.late_in_row)
                else:
                    self.counters.late_in_row = 0
                self._latched[p.number] = (p.codec.keys, vals)
                if self.on_sync_rpdo is not None:
                    self.on_sync_rpdo()
        return on_rpdo

    def sync_window_us(self) -> int:
        """The sync window 0x1007 (us, 0 = none)."""
        return self._comm_read(Obj.SYNC_WINDOW) if Obj.SYNC_WINDOW in self.od else 0

    def sampled_tpdos(self, sampled: dict[tuple[int, int], int]) -> list[tuple[_Pdo, int, bytes]]:
        """The TPDOs of the next SYNC that can be encoded ahead of it: sent at every SYNC (type 1) and mapping
        only objects in ``sampled`` (the raw values the next SYNC will sample), as ``(pdo, cob_id, data)``;
        none unless OPERATIONAL (or when crashed)."""
        if self.crashed or self.nmt_state is not NmtState.OPERATIONAL:
            return []
        out = []
        for p in self._tpdos:
            keys = p.codec.keys
            if p.valid and p.trans_type == 1 and all(k in sampled for k in keys):
                out.append((p, p.cob_id, p.codec.encode(*[sampled[k] for k in keys])))
        return out

    def holds(self, prepared: list[tuple[_Pdo, int, bytes]]) -> bool:
        """TPDOs encoded ahead (:meth:`sampled_tpdos`) are still this node's to send: OPERATIONAL, not crashed,
        the same PDOs (a new mapping makes new ones) with the same COB-ID and type."""
        if self.crashed or self.nmt_state is not NmtState.OPERATIONAL:
            return False
        tpdos = self._tpdos
        return all(p.valid and p.cob_id == cob and p.trans_type == 1 and any(p is t for t in tpdos)
                   for p, cob, _ in prepared)

    def tpdo_frames(self, now: float = 0.0, ahead: list[tuple[_Pdo, int, bytes]] | tuple = ()) \
            -> list[tuple[int, bytes]]:
        """The TPDOs due at this SYNC, as ``(cob_id, data)``; none unless OPERATIONAL (or when crashed).

        ``now``: the plant clock of this SYNC (s), for the inhibit time and event timer of event-driven TPDOs;
        ``ahead``: TPDOs of this SYNC encoded ahead of it (:meth:`sampled_tpdos`, checked with :meth:`holds`):
        counted as sent with their data, and not in the list.
        """
        if self.crashed or self.nmt_state is not NmtState.OPERATIONAL:
            return []
        out = []
        eps = 1e-9
        for p in self._tpdos:
            if not p.valid:
                continue
            if ahead:
                done = next((data for q, _, data in ahead if q is p), None)
                if done is not None:
                    p.sync_count = 0
                    p.last_data = done
                    self.counters.tpdos += 1
                    continue
            if 1 <= p.trans_type <= 240:
                p.sync_count += 1
                if p.sync_count < p.trans_type:
                    continue
                p.sync_count = 0
                data = p.codec.encode(*[self.value(*k) for k in p.codec.keys])
            else:
                data = p.codec.encode(*[self.value(*k) for k in p.codec.keys])
                since = None if p.last_sent is None else now - p.last_sent
                if since is not None and since < p.inhibit_s - eps:
                    continue
                timer = p.event_s > 0 and since is not None and since >= p.event_s - eps
                if data == p.last_data and not timer:
                    continue
                p.last_sent = now
            p.last_data = data
            out.append((p.cob_id, data))
        self.counters.tpdos += len(out)
        return out

    def bad_sync(self) -> None:
        """A SYNC with a length other than 0 or 1 (CiA 301): counted and reported."""
        self.counters.bad_frames += 1
        self.emcy(EMCY_SYNC_LENGTH)


def counters_sum(nodes: Iterable[SimulatedNode]) -> NodeCounters:
    """Element-wise sum of the nodes' counters."""
    total = NodeCounters()
    for n in nodes:
        for f in total.__dataclass_fields__:
            setattr(total, f, getattr(total, f) + getattr(n.counters, f))
    return total


__all__ = ["SimulatedNode", "DeviceNode", "MutableNmtSlave", "NodeCounters", "counters_sum", "eds_path",
           "EMCY_HEARTBEAT", "EMCY_PDO_LENGTH", "EMCY_SYNC_LENGTH", "EMCY_ERROR_RESET", "ERR_GENERIC",
           "ERR_COMMUNICATION"]
