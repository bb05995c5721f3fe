"""The cyclic path: SYNC out, TPDOs in (decoded to SI), RPDOs out (encoded from SI), once per cycle.

Receiving: each cyclic TPDO's COB-ID has a handler that only stores the
frame's bytes and receive time in this cycle's slot and counts it.  On a
network received by a :class:`~drivers.network.BusReceiver` (``open_network``)
the handler is the receiver's fast path: while the receiver is driven by the
loop's thread (:meth:`~drivers.network.BusReceiver.drive`, for the cyclic run),
:meth:`wait_feedback` reads the bus itself until every expected TPDO of the
cycle is in, so the cycle's frames never cross a thread; otherwise (start-up,
power sequence, safe stop) the receiver's thread stores them and wakes the
waiting thread.  On a network with python-can's
``Notifier`` the handler is a listener in the notifier thread, which sets a
:class:`threading.Event` when the cycle is complete.  The handler sees the
whole :class:`can.Message`, so a remote frame, a 29-bit frame with the same
number or a wrong length on a TPDO COB-ID is counted as bad and its value left
missing for the cycle (canopen's subscription interface would hide the RTR and
29-bit flags).  Decoding (``struct`` codecs precompiled from the mappings read
back from the devices) and scaling to SI happen in the loop's thread, in
:meth:`CyclicIO.wait_feedback`.

Event-driven TPDOs (transmission type 254/255, e.g. the compact layout's
statusword) are not waited for: the last one received counts until a newer one
comes.  Its value is taken as current while the drive's cyclic TPDOs arrive and
the frame is not older than its event timer allows (``period`` given: the event
timer plus the inhibit time plus two cycles, counted in cycles); an older one
is reported missing, like a cyclic TPDO.

The loop, each cycle::

    t_sync = io.send_sync()
    fb = io.wait_feedback(t_sync + budget)      # Feedback in SI
    ...control law...
    io.send_commands(torque_nm, controlwords)   # within the sync window

Times are :func:`time.monotonic` seconds.  Missing values are held from the
last cycle that had them (NaN / -1 before the first) and flagged.

With a SYNC producer of its own (:meth:`CyclicIO.follow_sync`, :mod:`drivers.producer`) the master does not
send the SYNC: each SYNC frame received opens a new cycle (the slots cleared, in bus order, so the TPDOs after
it are that SYNC's), :meth:`CyclicIO.send_sync` waits for the next SYNC not yet taken (or takes the newest at
once when the loop comes late: the SYNCs it missed are counted in :attr:`CyclicIO.syncs_skipped`) and returns
its send time as the producer recorded it, and :meth:`CyclicIO.send_commands` publishes the synchronous RPDOs to
the producer just before it sends them, so that the producer repeats them at a SYNC the loop does not answer.
"""
from __future__ import annotations

import math
import operator
import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

import can
import canopen
import numpy as np

from .cia402 import FIXED_COMMAND_VALUES
from .errors import MappingError
from .network import bus_of, receiver_of
from .objects import SYNC_COB_ID, Obj, PdoSpec
from .pdo_codec import PdoCodec, is_dummy, struct_code
from .sync import SyncProducer
from .units import GaugeScaling, JointScaling

# quantity codes of decoded values
_SW, _Q, _QD, _TQ, _STRAIN = range(5)
_FEEDBACK_CODES = {(Obj.STATUSWORD, 0): _SW, (Obj.POSITION_ACTUAL, 0): _Q, (Obj.VELOCITY_ACTUAL, 0): _QD,
                   (Obj.TORQUE_ACTUAL, 0): _TQ}


class DriveLike(Protocol):
    node_id: int
    scaling: JointScaling
    tpdos: tuple[PdoSpec, ...]
    rpdos: tuple[PdoSpec, ...]


class GaugeLike(Protocol):
    node_id: int
    scaling: GaugeScaling
    tpdos: tuple[PdoSpec, ...]


class FrameId(NamedTuple):
    """A cyclic TPDO of the feedback: its node and its name on that node (``str``: ``node3.TPDO1``)."""

    node: int
    pdo: str

    def __str__(self) -> str:
        return f"node{self.node}.{self.pdo}"


@dataclass(eq=False)
class Feedback:
    """One cycle's measurements, SI, joint order (index j = joint j+1).

    ``q`` rad, ``qd`` rad/s, ``torque`` N*m (joint side), ``statusword`` raw
    (-1 before the first), ``strain`` surface strain (NaN without gauge).
    ``stale[j]``: some value of joint j is held from an earlier cycle;
    ``statusword_stale[j]`` likewise for the statusword alone.  Per frame
    (order of ``frames``): ``received`` this cycle, ``rx_time`` (monotonic s,
    NaN if not received); ``last_rx``: the latest of those (s, NaN if none
    came).  ``missing``: names of frames not received.
    ``bad``: malformed frames on cyclic COB-IDs this cycle.  ``complete``:
    every expected frame arrived well-formed.  Arrays are new each cycle
    (``q``, ``qd``, ``torque`` are the rows of one (3, n_joints) array).
    """

    __slots__ = ("cycle", "sync_time", "q", "qd", "torque", "statusword", "strain", "strain_counts",
                 "strain_saturated", "stale", "statusword_stale", "strain_stale", "frames", "received", "rx_time",
                 "last_rx", "missing", "bad", "complete")

    cycle: int
    sync_time: float
    q: np.ndarray
    qd: np.ndarray
    torque: np.ndarray
    statusword: np.ndarray
    strain: float
    strain_counts: int
    strain_saturated: bool
    stale: np.ndarray
    statusword_stale: np.ndarray
    strain_stale: bool
    frames: tuple[FrameId, ...]
    received: np.ndarray
    rx_time: np.ndarray
    last_rx: float
    missing: tuple[FrameId, ...]
    bad: int
    complete: bool

    def missing_node(self) -> int | None:
        """The node of the missing frames when they are all one node's, else None."""
        nodes = {f.node for f in self.missing}
        return nodes.pop() if len(nodes) == 1 else None

    def statusword_of(self, joint: int) -> int | None:
        """This cycle's statusword of ``joint`` (0-based), ``None`` if its frame is missing."""
        return None if self.statusword_stale[joint] else int(self.statusword[joint])


@dataclass
class _TxFrame:
    cob_id: int
    struct: struct.Struct
    sources: tuple[int, ...]
    event: bool
    msg: can.Message
    last: bytes | None = None

    def __post_init__(self) -> None:
        # values for the frame's fields, picked from the cycle's value vector as a tuple
        if len(self.sources) == 1:
            s0 = self.sources[0]
            self.pick = lambda v: (v[s0],)
        else:
            self.pick = operator.itemgetter(*self.sources)


@dataclass
class _StatusFrame:
    """An event-driven TPDO: the last one received and when (cycle number, monotonic s)."""

    name: FrameId
    cob_id: int
    unpack: Callable[[bytes], tuple]
    slots: tuple
    ops: tuple
    joint: int
    dlc: int
    limit: int | None               # cycles after which the last one no longer counts (None: never)
    data: bytes | None = None
    rx: float = math.nan
    cycle: int = -1
    new: bool = False
    have: bool = False
    count: int = 0


class _Listener(can.Listener):
    """Stores cyclic TPDO frames into the current cycle's slots (python-can Notifier networks)."""

    def __init__(self, io: CyclicIO):
        self.io = io

    def on_message_received(self, msg: can.Message) -> None:
        io = self.io
        if msg.is_error_frame:
            return
        if msg.arbitration_id in io._index or msg.arbitration_id in io._status_index:
            io._on_frame(msg, time.monotonic())
        elif msg.arbitration_id == SYNC_COB_ID and io.sync.external is not None:
            io._on_sync_frame(msg, time.monotonic())

    def on_error(self, exc: Exception) -> None:  # keep the notifier alive
        pass

    def stop(self) -> None:
        pass


def _store(io: CyclicIO, msg: can.Message, now: float) -> None:
        k = io._index.get(msg.arbitration_id)
        if k is None:
            st = io._status[io._status_index[msg.arbitration_id]]
            with io._lock:
                if msg.is_extended_id or msg.is_remote_frame or len(msg.data) != st.dlc:
                    io.bad_status_frames += 1
                    return
                st.data, st.rx, st.cycle, st.new = bytes(msg.data), now, io.cycle, True
                st.count += 1
            return
        with io._lock:
            if msg.is_extended_id or msg.is_remote_frame or len(msg.data) != io._dlc[k]:
                io.bad_frames[k] += 1
                io._bad_cycle += 1
                return
            if io._snapped:
                io.late_frames += 1
            if io._got[k]:
                io.duplicate_frames += 1
            else:
                io._got[k] = True
                io._count += 1
            io._data[k] = msg.data
            io._rx[k] = now
            if io._count == io._expected and not io._driven:
                io._event.set()


#: the RPDO values that come from the control law, by object: their block in the cycle's value vector
#: (0: controlwords, 1: target torques; a block holds one value per joint)
_COMMAND_SOURCES = {(Obj.CONTROLWORD, 0): 0, (Obj.TARGET_TORQUE, 0): 1}


def _tx_frame(cob_id: int, f: dict[str, Any]) -> _TxFrame:
    """The packing struct of RPDO COB-ID ``cob_id`` from its collected fields (``CyclicIO._add_rpdo``): the
    fields in byte order, pad bytes between them and up to the frame's length (``dlc`` bytes)."""
    if len(f["types"]) != 1:
        raise MappingError(f["nodes"][0], f"COB-ID 0x{cob_id:03X} is synchronous on some drives and "
                                          f"event-driven on others (nodes {f['nodes']})")
    fmt, pos, sources = "<", 0, []
    for (off, size, (code, s), _) in sorted(f["fields"]):
        if off > pos:
            fmt += f"{off - pos}x"
        fmt += code
        sources.append(s)
        pos = off + size
    if pos < f["dlc"]:
        fmt += f"{f['dlc'] - pos}x"
    st = struct.Struct(fmt)
    msg = can.Message(arbitration_id=cob_id, is_extended_id=False, data=bytes(st.size))
    return _TxFrame(cob_id, st, tuple(sources), event=not f["types"].pop(), msg=msg)


class CyclicIO:
    """The drives and the gauge as one cyclic I/O unit on ``network`` (see the module docstring).

    ``drives`` in joint order (their ``tpdos``/``rpdos`` as read back at
    start-up, ``scaling`` for units), ``gauge`` optional.  Raises
    :class:`~drivers.errors.MappingError` when the PDOs of different devices
    collide (same TPDO COB-ID, overlapping or differently sized shared RPDO).
    """

    def __init__(self, network: canopen.Network, drives: Sequence[DriveLike], gauge: GaugeLike | None,
                 sync: SyncProducer | None = None, period: float | None = None):
        self.network = network
        self.period = period
        # no bus: the codecs alone (encode/decode), e.g. for a bus-less simulation with its own ``sync``
        self.bus: can.BusABC | None = network.bus
        self.sync = sync if sync is not None else SyncProducer(bus_of(network))
        self.drives = list(drives)
        self.gauge = gauge
        self.n_joints = n = len(self.drives)
        self._build_rx()
        self._build_tx()
        # held values (last received), python lists: cheap element access; one row per quantity code:
        # statusword (raw), q (rad), qd (rad/s), torque (N*m); the last row holds the gauge's ADC counts received
        # in the cycle being decoded (None: none yet), taken over by _gauge_reading
        self._vals: list[list[Any]] = [[-1] * n, [math.nan] * n, [math.nan] * n, [math.nan] * n, [None]]
        self._strain_counts = 0         # held ADC counts of the gauge
        self._strain = math.nan
        self._lock = threading.Lock()
        self._event = threading.Event()
        m = len(self.frames)
        self._got = [False] * m
        self._data: list = [None] * m
        self._rx = [math.nan] * m
        self._count = 0
        self._bad_cycle = 0
        self._snapped = False
        self.cycle = 0
        self._sync_time = math.nan
        #: malformed frames per cyclic frame (order of :attr:`frames`), since construction
        self.bad_frames = [0] * m
        #: frames that arrived after their cycle's :meth:`wait_feedback` had returned
        self.late_frames = 0
        #: frames received twice within one cycle
        self.duplicate_frames = 0
        #: cycles whose feedback was incomplete
        self.incomplete_cycles = 0
        #: malformed frames on the event-driven TPDOs' COB-IDs
        self.bad_status_frames = 0
        self._driven = False
        self._on_frame = lambda msg, now: _store(self, msg, now)
        self._init_following(period)
        if network.notifier is None:
            raise RuntimeError("the network is not connected (no notifier)")
        self.receiver = receiver_of(network)
        self._listener: _Listener | None = None
        if self.receiver is not None:
            for cob in (*self.cob_ids, *(st.cob_id for st in self._status)):
                self.receiver.set_fast(cob, self._on_frame)
        else:
            self._listener = _Listener(self)
            network.notifier.add_listener(self._listener)

    # ------------------------------------------------------------ set-up
    def _build_rx(self) -> None:
        """The TPDO side: a codec per TPDO, the cyclic ones indexed by COB-ID, the event-driven ones as status frames.

        Raises :class:`~drivers.errors.MappingError` when two TPDOs share a COB-ID."""
        cyclic: list[tuple[FrameId, int, PdoCodec, tuple]] = []    # (name, joint, codec, ops), frame order
        status: list[_StatusFrame] = []
        owner: dict[int, FrameId] = {}
        for node, spec, codes, joint in self._tpdo_specs():
            name = FrameId(node, spec.name)
            if spec.cob_id in owner:
                raise MappingError(node, f"{spec.name} COB-ID 0x{spec.cob_id:03X} is also {owner[spec.cob_id]}")
            owner[spec.cob_id] = name
            codec = PdoCodec.compile(spec)
            my = tuple((pos, codes[key], joint) for pos, key in enumerate(codec.keys) if key in codes)
            if spec.synchronous:
                cyclic.append((name, joint, codec, my))
            else:
                status.append(_StatusFrame(name, spec.cob_id, codec.struct.unpack, codec.value_slots, my, joint,
                                           codec.size, self._status_limit(spec)))
        self._status = status
        self._status_index = {st.cob_id: i for i, st in enumerate(status)}
        self._index_cyclic(cyclic)

    def _tpdo_specs(self) -> list[tuple[int, PdoSpec, dict, int]]:
        """Every TPDO of the feedback as (node, spec, its quantity codes, joint 0-based or -1 for the gauge)."""
        specs = [(d.node_id, spec, _FEEDBACK_CODES, j) for j, d in enumerate(self.drives) for spec in d.tpdos]
        if self.gauge is not None:
            key = getattr(self.gauge, "value_key", (Obj.ANALOG_INPUT_16, 1))
            specs += [(self.gauge.node_id, spec, {key: _STRAIN}, -1) for spec in self.gauge.tpdos]
        return specs

    def _status_limit(self, spec: PdoSpec) -> int | None:
        """Cycles after which an event-driven TPDO's last frame no longer counts: its event timer plus its
        inhibit time plus two cycles (None without ``period`` or event timer: it counts until a newer one)."""
        if not (self.period and spec.event_timer_ms):
            return None
        return math.ceil((spec.event_timer_ms * 1e-3 + spec.inhibit_100us * 1e-4) / self.period - 1e-9) + 2

    def _index_cyclic(self, cyclic: list[tuple[FrameId, int, PdoCodec, tuple]]) -> None:
        """The per-frame tables :meth:`decode` reads, for the cyclic TPDOs (name, joint, codec, ops) in frame order."""
        frames = [name for name, _, _, _ in cyclic]
        frame_joint = [joint for _, joint, _, _ in cyclic]  # joint of each frame, -1 for the gauge
        codecs = [codec for _, _, codec, _ in cyclic]
        ops = [op for _, _, _, op in cyclic]
        status = self._status
        self.frames = tuple(frames)
        self.cob_ids = tuple(codec.spec.cob_id for codec in codecs)
        self._codecs = codecs
        self._unpack = [c.struct.unpack for c in codecs]
        self._value_slots = [c.value_slots for c in codecs]
        self._ops = ops
        self._index = {cid: k for k, cid in enumerate(self.cob_ids)}
        self._dlc = [c.size for c in codecs]
        self._expected = len(frames)
        # per frame: which joint goes stale if it is missing, and whether it carries that joint's statusword
        n = len(self.drives)
        self._frame_joint = frame_joint
        self._frame_has_sw = [any(c == _SW for (_, c, _) in op) for op in ops]
        self._sw_missing = [not any(self._frame_has_sw[k] for k, jj in enumerate(frame_joint) if jj == j)
                            and not any(st.joint == j and any(c == _SW for (_, c, _) in st.ops) for st in status)
                            for j in range(n)]
        self._scale = [[1.0] * n,  # statusword: raw
                       [d.scaling.rad_per_increment for d in self.drives],
                       [d.scaling.rad_s_per_velocity_unit for d in self.drives],
                       [d.scaling.nm_per_permille for d in self.drives]]
        # per frame, per value: (position in the unpacked tuple, row of _vals (the code), index in the row, factor
        # to SI); raw values (statuswords; the gauge's counts, the one entry of their row) have the int factor 1,
        # which keeps them int
        self._frame_ops = [tuple((slots[pos], code, 0, 1) if code == _STRAIN else
                                 (slots[pos], code, j, 1) if code == _SW else
                                 (slots[pos], code, j, self._scale[code][j])
                                 for pos, code, j in op) for op, slots in zip(ops, self._value_slots, strict=False)]

    def _build_tx(self) -> None:
        """The RPDO side: one packing struct per RPDO COB-ID (shared frames merged across drives), ascending.

        Raises :class:`~drivers.errors.MappingError` for a shared COB-ID mapped with different lengths, with
        overlapping data, or synchronous on some drives and event-driven on others."""
        fixed_keys = list(FIXED_COMMAND_VALUES)
        frames: dict[int, dict[str, Any]] = {}
        for j, d in enumerate(self.drives):
            for spec in d.rpdos:
                self._add_rpdo(frames, j, d.node_id, spec, fixed_keys)
        self._fixed = [FIXED_COMMAND_VALUES[k] for k in fixed_keys]
        self._tx = [_tx_frame(cob_id, frames[cob_id]) for cob_id in sorted(frames)]
        self._torque_to_device = [d.scaling.torque_to_device for d in self.drives]

    def _add_rpdo(self, frames: dict[int, dict[str, Any]], joint: int, node: int, spec: PdoSpec,
                  fixed_keys: list[tuple[int, int]]) -> None:
        """Add the fields of RPDO ``spec`` of drive ``node`` (``joint`` 0-based) to its COB-ID's entry of ``frames``.

        A field is (byte offset, bytes, (struct code, position in the cycle's value vector), node); the value
        vector each cycle is [cw_0..cw_n-1, tq_0..tq_n-1, fixed values (order of ``fixed_keys``)...]."""
        n = self.n_joints
        f = frames.setdefault(spec.cob_id, {"dlc": spec.dlc, "fields": [], "types": set(), "nodes": []})
        if f["dlc"] != spec.dlc:
            raise MappingError(node, f"{spec.name} maps {spec.dlc} bytes on COB-ID 0x{spec.cob_id:03X}; "
                                     f"node(s) {f['nodes']} map {f['dlc']} bytes there")
        f["types"].add(spec.transmission_type <= 240)
        f["nodes"].append(node)
        offset = 0
        for e in spec.entries:
            code = struct_code(e)
            if not is_dummy(e):
                key = (e.index, e.subindex)
                s = _COMMAND_SOURCES[key] * n + joint if key in _COMMAND_SOURCES else 2 * n + fixed_keys.index(key)
                for (o2, b2, _, node2) in f["fields"]:
                    if offset < o2 + b2 and o2 < offset + e.bits // 8:
                        raise MappingError(node, f"{spec.name} entry 0x{e.index:04X}:{e.subindex:02X} "
                                                 f"overlaps node {node2}'s data in COB-ID 0x{spec.cob_id:03X}")
                f["fields"].append((offset, e.bits // 8, (code, s), node))
            offset += e.bits // 8

    # ------------------------------------------------------------ cycle
    @property
    def sync_time(self) -> float:
        """When the current cycle's SYNC was sent (monotonic s; NaN before the first)."""
        return self._sync_time

    @property
    def arrived(self) -> int:
        """Well-formed cyclic frames received so far in the current cycle (of ``len(frames)``)."""
        return self._count

    def _open_cycle(self) -> None:
        """A new cycle: its slots cleared (the caller holds the lock)."""
        m = len(self.frames)
        self._got = [False] * m
        self._data = [None] * m
        self._rx = [math.nan] * m
        self._count = 0
        self._bad_cycle = 0
        self._snapped = False
        self._event.clear()
        self.cycle += 1

    def send_sync(self) -> float:
        """Open a new cycle (clear the slots) and send SYNC; returns the send time (monotonic s).

        Following a producer (:meth:`follow_sync`): wait for its next SYNC instead (see the module docstring);
        ``can.CanOperationError`` when none comes within :attr:`sync_timeout`."""
        rx = self.receiver
        self._driven = rx is not None and rx.reads_here()
        if self.sync.external is not None:
            return self._await_sync(rx)
        with self._lock:
            self._open_cycle()
        t = self.sync.send()
        self._sync_time = t
        return t

    # ------------------------------------------------------------ a SYNC producer of its own
    def _init_following(self, period: float | None) -> None:
        self._syncs_seen = 0             # SYNC frames received from a producer (follow_sync)
        self._syncs_taken = 0            # of those, the ones send_sync has returned
        self._sync_cond = threading.Condition(self._lock)
        #: SYNCs of the producer that no cycle took (the loop came late): the producer held the commands
        self.syncs_skipped = 0
        #: how long send_sync waits for the producer's SYNC (s)
        self.sync_timeout = max(0.5, 20 * (period or 0.0))
        #: a thread that reads the bus itself polls without sleeping for this long for the producer's SYNC (s; 0:
        #: it sleeps until the frame comes): a real-time loop with a CPU of its own
        self.sync_busy_s = 0.0
        self._publish: list[int] = []    # indices of the synchronous RPDO frames (the producer repeats those)

    def follow_sync(self, producer: Any) -> None:
        """The SYNC comes from ``producer`` (a :class:`~drivers.producer.CyclicProducer`) from now on; None: the
        master sends it again."""
        self.sync.follow(producer)
        self._publish = [i for i, f in enumerate(self._tx) if not f.event]
        if self.receiver is not None:
            self.receiver.set_fast(SYNC_COB_ID, self._on_sync_frame if producer is not None else None)
        with self._lock:
            self._syncs_taken = self._syncs_seen

    def _on_sync_frame(self, msg: can.Message, now: float) -> None:
        if msg.is_extended_id or msg.is_remote_frame:
            return
        with self._lock:
            self._open_cycle()
            self._syncs_seen += 1
            self._sync_cond.notify_all()

    def _new_sync(self) -> bool:
        return self._syncs_seen > self._syncs_taken

    def _await_sync(self, rx: Any) -> float:
        """The next SYNC of the producer not yet taken (the newest one when several came): its send time."""
        deadline = time.monotonic() + self.sync_timeout
        if self._driven:
            if not self._new_sync():
                busy = time.monotonic() + self.sync_busy_s if self.sync_busy_s > 0 else None
                rx.poll(deadline, self._new_sync, False, busy)
            rx.drain()                  # the loop came late: the newest SYNC and its frames
        else:
            with self._sync_cond:
                self._sync_cond.wait_for(self._new_sync, max(0.0, deadline - time.monotonic()))
        ext = self.sync.external
        with self._lock:
            if not self._new_sync():
                raise can.CanOperationError(f"no SYNC from the SYNC producer ({ext.kind.value}) within "
                                            f"{self.sync_timeout:g} s")
            self.syncs_skipped += self._syncs_seen - self._syncs_taken - 1
            self._syncs_taken = self._syncs_seen
        n = ext.sync_count()
        self.sync.count = n
        t = ext.sync_time(n)
        self._sync_time = t
        return t

    def wait_feedback(self, deadline: float, timers: bool = True, busy_until: float | None = None) -> Feedback:
        """Wait until all expected TPDOs of this cycle arrived or ``deadline`` (monotonic s) passed; decode.

        ``timers``: a receiver read by this thread runs its due timers (the master heartbeat) while it waits;
        ``False`` leaves them to the caller (after the cycle's commands).  ``busy_until`` (monotonic s): a
        receiver read by this thread polls the bus without sleeping until then
        (:meth:`~drivers.network.BusReceiver.poll`)."""
        receiver = self.receiver
        if receiver is not None and receiver.reads_here():
            receiver.poll(deadline, self._complete, timers, busy_until)
        else:
            left = deadline - time.monotonic()
            if left > 0 and not self._event.is_set():
                self._event.wait(left)
        with self._lock:
            got, data, rx, bad = list(self._got), list(self._data), list(self._rx), self._bad_cycle
            self._snapped = True
        return self.decode(got, data, rx, bad)

    def _complete(self) -> bool:
        return self._count >= self._expected

    def receive(self, msg: can.Message, t: float) -> None:
        """Take one frame of the cycle's TPDOs (cyclic or event-driven) received at ``t`` (s), as from the bus.

        For feedback that does not come off a bus (a recorded trace): :meth:`send_sync` opens the cycle,
        frames come through here, :meth:`wait_feedback` decodes them."""
        if msg.arbitration_id in self._index or msg.arbitration_id in self._status_index:
            _store(self, msg, t)

    def frame_owners(self) -> list[tuple[PdoCodec, int]]:
        """Per cyclic TPDO (order of :attr:`frames`): its codec and its joint (0-based; -1 for the gauge)."""
        return list(zip(self._codecs, self._frame_joint, strict=True))

    @property
    def event_cob_ids(self) -> tuple[int, ...]:
        """The COB-IDs of the event-driven TPDOs (statuswords sent on change)."""
        return tuple(st.cob_id for st in self._status)

    @property
    def frame_sizes(self) -> tuple[int, ...]:
        """The data length of each cyclic TPDO (order of :attr:`frames`)."""
        return tuple(self._dlc)

    def decode(self, got: list[bool], data: list, rx: list[float], bad: int = 0) -> Feedback:
        """Decode one cycle's frames (``data[k]`` for frame k where ``got[k]``) into a :class:`Feedback`.

        The hot path: each received frame's values go to their row of the held values, scaled to SI, in one
        flat loop; missing frames, the event-driven frames and the gauge are handled apart."""
        vals = self._vals
        n = self.n_joints
        stale = [False] * n
        sw_stale = list(self._sw_missing)
        gauge_stale = False
        missing: list[FrameId] = []
        unpack, frame_ops = self._unpack, self._frame_ops
        for k in range(len(got)):
            if got[k]:
                raw = unpack[k](data[k])
                for slot, row, j, si in frame_ops[k]:
                    vals[row][j] = raw[slot] * si
            elif self._frame_missing(k, missing, stale, sw_stale):
                gauge_stale = True
        if self._status:
            self._decode_status(stale, sw_stale, missing)
        counts, saturated, gauge_stale = self._gauge_reading(gauge_stale)
        complete = not missing and bad == 0
        if not complete:
            self.incomplete_cycles += 1
        a = np.array(vals[1:4])
        flags = np.array((stale, sw_stale))
        return Feedback(self.cycle, self._sync_time, a[0], a[1], a[2], np.array(vals[0], dtype=np.int32),
                        self._strain, counts, saturated, flags[0], flags[1], gauge_stale, self.frames,
                        np.array(got), np.array(rx), max((t for t in rx if t == t), default=math.nan),
                        tuple(missing), bad, complete)

    def _frame_missing(self, k: int, missing: list[FrameId], stale: list[bool], sw_stale: list[bool]) -> bool:
        """Cyclic frame ``k`` did not come this cycle: named in ``missing``, its joint's values marked stale (and
        its statusword, if the frame carries it).  True for a frame of the gauge."""
        missing.append(self.frames[k])
        j = self._frame_joint[k]
        if j < 0:
            return True
        stale[j] = True
        if self._frame_has_sw[k]:
            sw_stale[j] = True
        return False

    def _decode_status(self, stale: list[bool], sw_stale: list[bool], missing: list[FrameId]) -> None:
        """Take the event-driven TPDOs received since the last cycle into the held values (SI); mark a drive's
        statusword stale when none came yet, when the last is older than its limit (then also named in
        ``missing``) or when the drive's cyclic frames are missing (``stale``)."""
        vals, scale = self._vals, self._scale
        for st in self._status:
            j = st.joint
            if st.new:
                with self._lock:
                    raw, st.new = st.unpack(st.data if st.data is not None else b""), False
                st.have = True
                slots = st.slots
                for pos, code, jj in st.ops:
                    v = raw[slots[pos]]
                    vals[code][jj] = v if code == _SW else v * scale[code][jj]
            if not st.have:
                sw_stale[j] = True
            elif st.limit is not None and self.cycle - st.cycle > st.limit:
                sw_stale[j] = True
                missing.append(st.name)
            elif stale[j]:
                sw_stale[j] = True       # the drive's cyclic TPDOs are missing: its last statusword may be old

    def _gauge_reading(self, gauge_stale: bool) -> tuple[int, bool, bool]:
        """The gauge's held ADC counts, whether they are saturated and whether the strain is stale (no gauge, or
        a gauge frame missing: ``gauge_stale``); counts received this cycle become the held ones and update the
        strain (SI)."""
        gauge = self.gauge
        if gauge is None:
            return self._strain_counts, False, True
        fresh = self._vals[_STRAIN]
        counts = fresh[0]
        if counts is None:
            counts = self._strain_counts
        else:
            fresh[0] = None
            self._strain_counts = counts
            self._strain = gauge.scaling.strain_to_si(counts)
        return counts, gauge.scaling.is_saturated(counts), gauge_stale

    def encode(self, torque_nm: Sequence[float] | np.ndarray, controlwords: Sequence[int]) -> list[bytes]:
        """The RPDO payloads (order of :attr:`tx_cob_ids`) for joint torques (N*m) and controlwords."""
        tq = torque_nm.tolist() if isinstance(torque_nm, np.ndarray) else list(torque_nm)
        n = self.n_joints
        if len(tq) != n or len(controlwords) != n:
            raise ValueError(f"need {n} torques and {n} controlwords, got {len(tq)} and {len(controlwords)}")
        values = list(controlwords)
        conv = self._torque_to_device
        for j in range(n):
            values.append(conv[j](tq[j]))
        values.extend(self._fixed)
        return [f.struct.pack(*f.pick(values)) for f in self._tx]

    @property
    def tx_cob_ids(self) -> tuple[int, ...]:
        """COB-IDs of the RPDO frames the master sends (ascending)."""
        return tuple(f.cob_id for f in self._tx)

    def send_commands(self, torque_nm: Sequence[float] | np.ndarray, controlwords: Sequence[int]) -> float:
        """Encode and send the RPDOs: synchronous ones every call, event-driven ones when their bytes change.

        ``torque_nm`` (n_joints,) joint torques in N*m (clipped to each drive's
        max torque), ``controlwords`` (n_joints,) CiA 402 controlwords.
        Returns ``time.monotonic()`` after the last frame was handed to the bus.
        """
        payloads = self.encode(torque_nm, controlwords)
        if self.bus is None:
            raise RuntimeError("this CyclicIO has no bus to send on")
        ext = self.sync.external
        if ext is not None:              # before they go out: the producer repeats them if the next SYNC is missed
            tx = self._tx
            ext.publish([(tx[i].cob_id, payloads[i]) for i in self._publish], self.sync.count)
        send = self.bus.send
        for f, data in zip(self._tx, payloads, strict=False):
            if f.event and data == f.last:
                continue
            f.msg.data = bytearray(data)
            send(f.msg)
            f.last = data
        return time.monotonic()

    def resend_event_frames(self) -> None:
        """Make the next :meth:`send_commands` send the event-driven RPDOs even if unchanged."""
        for f in self._tx:
            f.last = None

    def close(self) -> None:
        """Stop receiving (the network and bus stay open)."""
        if self.receiver is not None:
            for cob in (*self.cob_ids, *(st.cob_id for st in self._status)):
                self.receiver.set_fast(cob, None)
            if self.sync.external is not None:
                self.receiver.set_fast(SYNC_COB_ID, None)
            return
        notifier = self.network.notifier
        if notifier is not None and self._listener is not None:
            try:
                notifier.remove_listener(self._listener)
            except ValueError:
                pass
