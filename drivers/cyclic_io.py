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
"""
from __future__ import annotations

import math
import operator
import struct
import threading
import time
from dataclasses import dataclass
from typing import Callable, Protocol, Sequence

import can
import canopen
import numpy as np

from .cia402 import FIXED_COMMAND_VALUES
from .errors import MappingError
from .network import bus_of, receiver_of
from .objects import Obj, PdoSpec
from .pdo_codec import PdoCodec, is_dummy, struct_code
from .sync import SyncProducer
from .units import GaugeScaling, JointScaling

# quantity codes of decoded values
_SW, _Q, _QD, _TQ, _STRAIN = range(5)
_FEEDBACK_CODES = {(Obj.STATUSWORD, 0): _SW, (Obj.POSITION_ACTUAL, 0): _Q, (Obj.VELOCITY_ACTUAL, 0): _QD,
                   (Obj.TORQUE_ACTUAL, 0): _TQ}
_GAUGE_CODES = {(Obj.ANALOG_INPUT_16, 1): _STRAIN}


class DriveLike(Protocol):
    node_id: int
    scaling: JointScaling
    tpdos: tuple[PdoSpec, ...]
    rpdos: tuple[PdoSpec, ...]


class GaugeLike(Protocol):
    node_id: int
    scaling: GaugeScaling
    tpdos: tuple[PdoSpec, ...]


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
    frames: tuple[str, ...]
    received: np.ndarray
    rx_time: np.ndarray
    last_rx: float
    missing: tuple[str, ...]
    bad: int
    complete: bool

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

    name: str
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

    def __init__(self, io: "CyclicIO"):
        self.io = io

    def on_message_received(self, msg: can.Message) -> None:
        io = self.io
        if not msg.is_error_frame and (msg.arbitration_id in io._index or msg.arbitration_id in io._status_index):
            io._on_frame(msg, time.monotonic())

    def on_error(self, exc: Exception) -> None:  # keep the notifier alive
        pass

    def stop(self) -> None:
        pass


def _store(io: "CyclicIO", msg: can.Message, now: float) -> None:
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
        # held values (last received), python lists: cheap element access
        self._vals: list[list[float]] = [[-1] * n, [math.nan] * n, [math.nan] * n, [math.nan] * n]  # sw, q, qd, torque
        self._strain_counts = 0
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
        frames: list[str] = []
        cob_ids: list[int] = []
        codecs: list[PdoCodec] = []
        ops: list[tuple] = []
        owner: dict[int, str] = {}
        frame_joint: list[int] = []  # joint of each frame, -1 for the gauge

        status: list[_StatusFrame] = []

        def add(node: int, spec: PdoSpec, codes: dict, joint: int) -> None:
            name = f"node{node}.{spec.name}"
            if spec.cob_id in owner:
                raise MappingError(node, f"{spec.name} COB-ID 0x{spec.cob_id:03X} is also {owner[spec.cob_id]}")
            owner[spec.cob_id] = name
            codec = PdoCodec.compile(spec)
            my = tuple((pos, codes[key], joint) for pos, key in enumerate(codec.keys) if key in codes)
            if not spec.synchronous:
                limit = None
                if self.period and spec.event_timer_ms:
                    limit = math.ceil((spec.event_timer_ms * 1e-3 + spec.inhibit_100us * 1e-4) / self.period
                                      - 1e-9) + 2
                status.append(_StatusFrame(name, spec.cob_id, codec.struct.unpack, codec.value_slots, my, joint,
                                           codec.size, limit))
                return
            frames.append(name)
            frame_joint.append(joint)
            cob_ids.append(spec.cob_id)
            codecs.append(codec)
            ops.append(my)

        for j, d in enumerate(self.drives):
            for spec in d.tpdos:
                add(d.node_id, spec, _FEEDBACK_CODES, j)
        if self.gauge is not None:
            for spec in self.gauge.tpdos:
                add(self.gauge.node_id, spec, _GAUGE_CODES, -1)
        self.frames = tuple(frames)
        self.cob_ids = tuple(cob_ids)
        self._status = status
        self._status_index = {st.cob_id: i for i, st in enumerate(status)}
        self._codecs = codecs
        self._unpack = [c.struct.unpack for c in codecs]
        self._value_slots = [c.value_slots for c in codecs]
        self._ops = ops
        self._index = {cid: k for k, cid in enumerate(cob_ids)}
        self._dlc = [c.size for c in codecs]
        self._expected = len(frames)
        # per frame: which joint goes stale if it is missing, and whether it carries that joint's statusword
        n = len(self.drives)
        self._frame_joint = frame_joint
        self._frame_has_sw = [any(c == _SW for (_, c, _) in op) for op in ops]
        self._gauge_frames = [k for k, jj in enumerate(frame_joint) if jj == -1]
        self._sw_missing = [not any(self._frame_has_sw[k] for k, jj in enumerate(frame_joint) if jj == j)
                            and not any(st.joint == j and any(c == _SW for (_, c, _) in st.ops) for st in status)
                            for j in range(n)]
        self._sw_by_status = [any(st.joint == j and any(c == _SW for (_, c, _) in st.ops) for st in status)
                              for j in range(n)]
        self._scale = [[1.0] * n,  # statusword: raw
                       [d.scaling.rad_per_increment for d in self.drives],
                       [d.scaling.velocity_divisor * d.scaling.rad_per_increment for d in self.drives],
                       [d.scaling.nm_per_permille for d in self.drives]]
        # per frame, per value: (position in the unpacked tuple, code, joint, SI per device unit)
        self._frame_ops = [tuple((slots[pos], code, j, 1.0 if code in (_SW, _STRAIN) else self._scale[code][j])
                                 for pos, code, j in op) for op, slots in zip(ops, self._value_slots)]

    def _build_tx(self) -> None:
        n = self.n_joints
        fixed_keys = list(FIXED_COMMAND_VALUES)
        # value vector each cycle: [cw_0..cw_n-1, tq_0..tq_n-1, fixed values...]
        src = {(Obj.CONTROLWORD, 0): 0, (Obj.TARGET_TORQUE, 0): n}
        frames: dict[int, dict] = {}
        for j, d in enumerate(self.drives):
            for spec in d.rpdos:
                f = frames.setdefault(spec.cob_id, {"dlc": spec.dlc, "fields": [], "types": set(), "nodes": []})
                if f["dlc"] != spec.dlc:
                    raise MappingError(d.node_id, f"{spec.name} maps {spec.dlc} bytes on COB-ID 0x{spec.cob_id:03X}; "
                                                  f"node(s) {f['nodes']} map {f['dlc']} bytes there")
                f["types"].add(spec.transmission_type <= 240)
                f["nodes"].append(d.node_id)
                offset = 0
                for e in spec.entries:
                    code = struct_code(e)
                    if not is_dummy(e):
                        key = (e.index, e.subindex)
                        if key in src:
                            s = src[key] + j
                        else:
                            s = 2 * n + fixed_keys.index(key)
                        for (o2, b2, _, node2) in f["fields"]:
                            if offset < o2 + b2 and o2 < offset + e.bits // 8:
                                raise MappingError(d.node_id, f"{spec.name} entry 0x{e.index:04X}:{e.subindex:02X} "
                                                              f"overlaps node {node2}'s data in COB-ID "
                                                              f"0x{spec.cob_id:03X}")
                        f["fields"].append((offset, e.bits // 8, (code, s), d.node_id))
                    offset += e.bits // 8
        self._fixed = [FIXED_COMMAND_VALUES[k] for k in fixed_keys]
        tx: list[_TxFrame] = []
        for cob_id in sorted(frames):
            f = frames[cob_id]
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
            tx.append(_TxFrame(cob_id, st, tuple(sources), event=not f["types"].pop(), msg=msg))
        self._tx = tx
        self._torque_to_device = [d.scaling.torque_to_device for d in self.drives]

    # ------------------------------------------------------------ cycle
    @property
    def sync_time(self) -> float:
        """When the current cycle's SYNC was sent (monotonic s; NaN before the first)."""
        return self._sync_time

    @property
    def arrived(self) -> int:
        """Well-formed cyclic frames received so far in the current cycle (of ``len(frames)``)."""
        return self._count

    def send_sync(self) -> float:
        """Open a new cycle (clear the slots) and send SYNC; returns the send time (monotonic s)."""
        rx = self.receiver
        self._driven = rx is not None and rx.reads_here()
        m = len(self.frames)
        with self._lock:
            self._got = [False] * m
            self._data = [None] * m
            self._rx = [math.nan] * m
            self._count = 0
            self._bad_cycle = 0
            self._snapped = False
            self._event.clear()
            self.cycle += 1
        t = self.sync.send()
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

    def decode(self, got: list[bool], data: list, rx: list[float], bad: int = 0) -> Feedback:
        """Decode one cycle's frames (``data[k]`` for frame k where ``got[k]``) into a :class:`Feedback`."""
        vals = self._vals
        scale = self._scale
        n = self.n_joints
        stale = [False] * n
        sw_stale = list(self._sw_missing)
        gauge_fresh = gauge_stale = False
        missing = []
        unpack, frame_ops = self._unpack, self._frame_ops
        for k in range(len(got)):
            if got[k]:
                raw = unpack[k](data[k])
                for slot, code, j, si in frame_ops[k]:
                    v = raw[slot]
                    if code == _SW:
                        vals[_SW][j] = v
                    elif code == _STRAIN:
                        self._strain_counts = v
                        gauge_fresh = True
                    else:
                        vals[code][j] = v * si
            else:
                missing.append(self.frames[k])
                j = self._frame_joint[k]
                if j < 0:
                    gauge_stale = True
                else:
                    stale[j] = True
                    if self._frame_has_sw[k]:
                        sw_stale[j] = True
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
        gauge = self.gauge
        counts = self._strain_counts
        if gauge is not None:
            if gauge_fresh:
                self._strain = gauge.scaling.strain_to_si(counts)
            saturated = gauge.scaling.is_saturated(counts)
        else:
            gauge_stale, saturated = True, False
        complete = not missing and bad == 0
        if not complete:
            self.incomplete_cycles += 1
        a = np.array(vals[1:])
        flags = np.array((stale, sw_stale))
        return Feedback(self.cycle, self._sync_time, a[0], a[1], a[2], np.array(vals[0], dtype=np.int32),
                        self._strain, counts, saturated, flags[0], flags[1], gauge_stale, self.frames,
                        np.array(got), np.array(rx), max((t for t in rx if t == t), default=math.nan),
                        tuple(missing), bad, complete)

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
        send = self.bus.send
        for f, data in zip(self._tx, payloads):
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
            return
        notifier = self.network.notifier
        if notifier is not None and self._listener is not None:
            try:
                notifier.remove_listener(self._listener)
            except ValueError:
                pass
