"""The log-replay port: the frames of a recorded ``can.log`` as the loop's hardware, no plant and no bus.

The CAN trace (candump format) is read with python-can's :class:`can.LogReader` (:func:`read_cycles_from_log`).
A SYNC (COB-ID 0x080, 0 or 1 data bytes) opens a cycle; the cycle's TPDOs are the frames on the layout's TPDO
COB-IDs after it and before the first RPDO the master sent in that cycle (what the master had when it
computed); the RPDOs are the first frame on each RPDO COB-ID after the SYNC (the safe stop's quick-stop frames
that may follow in the same cycle are not commands of the loop).  Where ``cycles.csv`` says when the live loop
sent each cycle's commands (``t_epoch`` + ``command_latency_us``, put on can.log's clock), a loop cycle's torque
RPDOs are the last frames sent by then instead, in the loop's order (:func:`_loop_commands`): a command the loop
sent after a later SYNC (it came late) belongs to its own cycle, a SYNC producer's repeat of older commands to
the cycle of the SYNC it follows.

:class:`ReplayHardware` hands each cycle's frames to the drivers' :class:`~drivers.cyclic_io.CyclicIO` built from
the run's own PDO layout, as the bus would (:meth:`~drivers.cyclic_io.CyclicIO.receive`), so the feedback is
what the live loop decoded, bit for bit; :meth:`~ReplayHardware.write` encodes the replayed torques with the same
drivers' encoder and keeps them beside the recorded RPDOs' torques (per mille of the rated torque, converted to
N*m).
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

from drivers.cia402_states import CW_ENABLE_OPERATION, State, decode_statusword
from drivers.cyclic_io import CyclicIO, Feedback
from drivers.objects import SYNC_COB_ID
from fivebar_hil.config import RobotConfig
from fivebar_hil.cycle.codecs import CONTROLWORD, RpdoField, SyncTime, cyclic_io_for, rpdo_fields, torque_fields
from fivebar_hil.cycle.port import HardwarePort, RunMode
from fivebar_hil.errors import UserError

#: what a frame's stamp in the trace may be later than the loop's clock put on the trace's (s)
CLOCK_SLACK_S = 50e-6


@dataclass(frozen=True)
class LoopTimes:
    """When the live loop took each SYNC (``sync``) and had sent that cycle's commands (``sent``): SYNC number ->
    s since 1970 on the loop's clock (``cycles.csv``'s ``t_epoch`` and ``t_epoch + command_latency_us``)."""

    sync: dict[int, float]
    sent: dict[int, float]


@dataclass
class LoggedCycle:
    """One SYNC's frames of a trace: its time, the TPDOs the master had, its RPDOs and what came after."""

    sync_time: float = math.nan
    tpdo: dict[int, can.Message] = field(default_factory=dict)
    rpdo: dict[int, can.Message] = field(default_factory=dict)
    #: malformed frames on the cyclic TPDOs' COB-IDs, in order
    malformed: list = field(default_factory=list)
    #: event-driven TPDOs (a statusword sent on change) received in the cycle, in order
    status: list = field(default_factory=list)
    #: RPDOs after the cycle's commands (the safe stop's first frames), in order
    after: list = field(default_factory=list)


def _read_frames(path: Path) -> list[can.Message]:
    """The trace's standard data frames (one-line UserError for a file python-can does not read)."""
    try:
        reader = can.LogReader(str(path))
    except (ValueError, OSError) as e:
        raise UserError(f"{path}: not a CAN log python-can reads: {e}") from None
    msgs: list[can.Message] = []
    try:
        for msg in reader:
            if not msg.is_error_frame and not msg.is_extended_id and not msg.is_remote_frame:
                msgs.append(msg)
    except ValueError as e:       # python-can's reader on a malformed line
        raise UserError(f"{path}: malformed candump line: {e}") from None
    finally:
        stop = getattr(reader, "stop", None)
        if stop is not None:
            stop()
    return msgs


def read_cycles_from_log(path: Path, tpdo_ids: set[int], rpdo_ids: set[int], sizes: dict[int, int],
                         strict_order: bool = True, status_ids: set[int] | None = None,
                         commands: tuple[LoopTimes, set[int]] | None = None) -> list[LoggedCycle]:
    """The trace's cycles, one per SYNC (see the module docstring).

    ``strict_order``: a cycle's TPDOs are the frames before its first RPDO; else every TPDO up to the
    next SYNC (when ``cycles.csv`` says which frames were late, and a bus that echoes the master's own
    frames through the network may put them before the devices' answers).  ``commands``: (when the live loop
    took its SYNCs and sent its commands, the loop's torque RPDO COB-IDs): those cycles' RPDOs on those
    COB-IDs are taken by :func:`_loop_commands`.
    """
    msgs = _read_frames(path)
    # a frame belongs to the cycle of the last SYNC sent before it (by time stamp: a bus that echoes
    # the master's own frames may log a SYNC after the first answers to it)
    syncs = [m.timestamp for m in msgs if m.arbitration_id == SYNC_COB_ID and len(m.data) <= 1]
    cycles = [LoggedCycle(t) for t in syncs]
    frames: list[tuple[int, can.Message]] = []
    status_ids = status_ids or set()
    for m in msgs:
        cid = m.arbitration_id
        if cid in rpdo_ids or cid in tpdo_ids:
            k = bisect.bisect_right(syncs, m.timestamp) - 1
            if k >= 0:
                frames.append((k, m))
        elif cid in status_ids and cycles:
            # an event-driven TPDO counts from when it arrived; before the first SYNC: for the first cycle
            cycles[max(bisect.bisect_right(syncs, m.timestamp) - 1, 0)].status.append(m)
    if commands is not None:
        own = _loop_commands(frames, syncs, *commands)
        frames = [(own.get(i, k), m) for i, (k, m) in enumerate(frames)]
        _assign_rpdos(cycles, [frames[i] for i in sorted(own)], rpdo_ids)   # the loop's own first
        frames = [f for i, f in enumerate(frames) if i not in own]
    _assign_rpdos(cycles, frames, rpdo_ids)
    _assign_tpdos(cycles, frames, tpdo_ids, sizes, strict_order)
    return cycles


def _loop_commands(frames: list[tuple[int, can.Message]], syncs: list[float], loop: LoopTimes,
                   ids: set[int]) -> dict[int, int]:
    """Which frames are the live loop's commands: frame index -> SYNC number.  ``loop``: when the live loop took
    its SYNCs and sent its commands; ``ids``: the COB-IDs of its torque RPDOs.

    The loop sends its cycles' commands in order, each after its own SYNC, and takes the send time once they
    are out (before it takes the next SYNC): on each COB-ID, cycle by cycle, the last frame sent by then that
    comes after both the cycle's SYNC and the frame taken for the cycle before.  The loop's clock is put on the
    trace's by :func:`_clock_offset`; a cycle without such a frame keeps the frames of its SYNC's window.  A SYNC
    producer's repeat of older commands (sent at a fixed time after a later SYNC, before the late commands) is
    left to the cycle of the SYNC it follows, and the safe stop's first frames (after the last send time) to the
    last cycle's ``after``."""
    order = sorted(k for k in loop.sent if 0 <= k < len(syncs) and math.isfinite(loop.sent[k])
                   and math.isfinite(loop.sync.get(k, math.nan)))
    if not order:
        return {}
    offset = _clock_offset([syncs[k] - loop.sync[k] for k in order], syncs) + CLOCK_SLACK_S
    positions: dict[int, list[int]] = {}
    for i, (_, m) in enumerate(frames):
        if m.arbitration_id in ids:
            positions.setdefault(m.arbitration_id, []).append(i)
    own: dict[int, int] = {}
    for idx in positions.values():
        ts = [frames[i][1].timestamp for i in idx]
        lo = 0
        for k in order:
            a = max(lo, bisect.bisect_left(ts, syncs[k]))
            c = bisect.bisect_right(ts, loop.sent[k] + offset, a) - 1
            if c < a:
                continue
            own[idx[c]] = k
            lo = c + 1
    return own


def _clock_offset(differences: list[float], syncs: list[float]) -> float:
    """The trace's clock minus the loop's (s), from each SYNC's time in the trace minus the loop's time of it.

    The loop's time of a SYNC is taken once the frame was out (the SYNC producer's, after its send returned),
    as the loop's send time of its commands is; a frame is stamped before either.  Each difference is thus the
    clock offset less that SYNC's delay from stamp to time, and the largest is the offset less the shortest
    delay: the send time of a command then lies after its frame's stamp, on the trace's clock, whenever the
    command's own delay is no shorter than a SYNC's shortest (the median, used before, moved the send time
    before the frame by the typical delay: a millisecond and more under an emulator).  Differences further
    than a quarter of the SYNC period from the median (a SYNC the trace lacks shifts the numbering) are left
    out."""
    mid = float(np.median(differences))
    period = float(np.median(np.diff(syncs))) if len(syncs) > 1 else math.inf
    near = [d for d in differences if abs(d - mid) <= 0.25 * period]
    return max(near) if near else mid


def _assign_rpdos(cycles: list[LoggedCycle], frames: list[tuple[int, can.Message]], rpdo_ids: set[int]) -> None:
    """The loop's commands of a cycle: its RPDOs up to the second frame on a COB-ID already seen (the safe
    stop's first quick-stop frames follow the last cycle's commands before the next SYNC)."""
    closed: set[int] = set()
    for k, m in frames:
        cid = m.arbitration_id
        if cid in rpdo_ids:
            if k in closed or cid in cycles[k].rpdo:
                closed.add(k)
                cycles[k].after.append(m)
            else:
                cycles[k].rpdo[cid] = m


def _assign_tpdos(cycles: list[LoggedCycle], frames: list[tuple[int, can.Message]], tpdo_ids: set[int],
                  sizes: dict[int, int], strict_order: bool) -> None:
    """The TPDOs the master had in each cycle, as its cyclic I/O stores them: a frame replaces an earlier one on
    its COB-ID (a late answer to the SYNC before, then this SYNC's) until every COB-ID has a frame; the master
    decodes that set, and later frames are late."""
    complete: set[int] = set()
    for k, m in frames:
        cid = m.arbitration_id
        if cid not in tpdo_ids or k in complete:
            continue
        c = cycles[k]
        if strict_order and c.rpdo and m.timestamp > min(r.timestamp for r in c.rpdo.values()):
            continue
        if len(m.data) != sizes[cid]:
            c.malformed.append(m)
            continue
        c.tpdo[cid] = m
        if len(c.tpdo) == len(tpdo_ids):
            complete.add(k)


@dataclass(frozen=True)
class TraceLayout:
    """The COB-IDs a trace is read by: the layout's TPDOs (cyclic and event-driven) and its RPDOs."""

    tpdo_ids: set[int]
    sizes: dict[int, int]
    status_ids: set[int]
    torque: list[RpdoField]
    controlword: list[RpdoField | None]

    @classmethod
    def of(cls, io: CyclicIO) -> TraceLayout:
        return cls(set(io.cob_ids), dict(zip(io.cob_ids, io.frame_sizes, strict=True)), set(io.event_cob_ids),
                   torque_fields(io), rpdo_fields(io, CONTROLWORD))

    @property
    def rpdo_ids(self) -> set[int]:
        return {f.cob_id for f in self.torque} | {f.cob_id for f in self.controlword if f is not None}


class ReplayHardware(HardwarePort):
    """The cycles ``cycles`` of a trace (from its SYNC number ``start`` on) as the loop's port.

    ``cfg``/``layout``: the run's description and PDO layout (``run.json``).  :meth:`start` decodes the
    start-up's cycles (the held values the live loop had at its first cycle); each loop cycle then takes the
    next one.  :attr:`recorded` / :attr:`replayed` / :attr:`replayed_raw`: per cycle written, the torques
    (N*m) of the recorded RPDOs, of the replayed ones (quantised as on the bus) and unquantised.

    ``skipped``: the loop cycles (0 = the first) the live loop came too late for, while a SYNC producer held the
    last commands (``cycles.csv`` rows without a measurement).  The port then follows the trace's SYNCs as the
    live port followed the producer's: :meth:`sync` passes over those cycles (:attr:`syncs_sent` counts them),
    and the loop makes its held rows for them as it did live.  On the bus the producer held the last commands:
    those are the cycle's recorded and replayed torques.
    """

    clock = False

    def __init__(self, cfg: RobotConfig, layout: dict | None, cycles: list[LoggedCycle], start: int,
                 skipped: frozenset[int] = frozenset()):
        self.mode = RunMode(realtime=False, max_missing_cycles=3)
        self.skipped = skipped
        self._slot = 0.0
        self._held: list[float] = []          # the start-up's last torques (N*m), set by start()
        self._clock = SyncTime()
        self.io = io = cyclic_io_for(cfg, layout, self._clock)
        self.trace = TraceLayout.of(io)
        self.cycles = cycles
        self.start_sync = start
        self.n = cfg.n_joints
        self._next = 0
        self._scale = [d.scaling.nm_per_permille for d in io.drives]
        self._cws = [CW_ENABLE_OPERATION] * self.n
        self.recorded: list[list[float]] = []
        self.replayed: list[list[float]] = []
        self.replayed_raw: list[list[float]] = []
        #: per cycle written (not the skipped ones): when its recorded commands went out (s, the trace's time
        #: base; kept non-decreasing) and the replay's torques for it
        self._sent_at: list[float] = []
        self._sent: list[list[float]] = []

    @property
    def syncs_sent(self) -> int:
        return self._next

    def start(self) -> None:
        """The start-up's cycles decoded, as live (the held values the loop's first cycle sees)."""
        while self._next < self.start_sync:
            self.sync()
            self.read(-math.inf)
        tau = self.start_torque()
        self._held = [float(v) for v in tau] if tau is not None else [0.0] * self.n

    def start_torque(self) -> np.ndarray | None:
        """The torques (N*m) of the last start-up cycle's torque RPDOs in the log (None: it has none)."""
        for c in reversed(self.cycles[:self.start_sync]):
            if all(f.cob_id in c.rpdo for f in self.trace.torque):
                return np.array([f.value(bytes(c.rpdo[f.cob_id].data)) * s
                                 for f, s in zip(self.trace.torque, self._scale, strict=True)])
        return None

    def feed(self, c: LoggedCycle) -> Feedback:
        """One logged cycle through the codecs: its SYNC, its TPDOs and statuswords, decoded."""
        self._clock.t = c.sync_time
        io = self.io
        io.send_sync()
        for m in c.status:
            io.receive(m, m.timestamp)
        for m in c.malformed:
            io.receive(m, m.timestamp)
        for m in c.tpdo.values():
            io.receive(m, m.timestamp)
        return io.wait_feedback(-math.inf)

    def sync(self) -> float:
        while self.start_sync <= self._next < len(self.cycles) and self._next - self.start_sync in self.skipped:
            self._hold_on_the_bus(self.cycles[self._next])
            self._next += 1
        if self._next >= len(self.cycles):   # the trace ends in skipped cycles: as if the next SYNC came
            self._next += 1
            return math.nan
        c = self.cycles[self._next]
        self._current = c
        self._next += 1
        self._slot = c.sync_time
        return c.sync_time

    def sync_slot(self) -> float | None:
        """The trace's SYNC time of the cycle :meth:`sync` last took, when the port follows the trace over
        skipped cycles (else None: the loop takes every cycle)."""
        return self._slot if self.skipped else None

    def _hold_on_the_bus(self, c: LoggedCycle) -> None:
        """A cycle the live loop skipped: its recorded torques are the trace's (the producer's repeat), else the
        last ones.  The replayed ones are those the replay sent for the last cycle whose commands the live loop
        had sent before the producer's repeat (the producer repeats the last commands published: a loop late
        with a cycle's commands is repeated with the cycle's before); the unquantised ones, the last the replay
        sent (the held row of ``cycles.csv``)."""
        scale, held = self._scale, self._held
        torque = self.trace.torque
        if all(f.cob_id in c.rpdo for f in torque):
            rec = [f.value(bytes(c.rpdo[f.cob_id].data)) * scale[j] for j, f in enumerate(torque)]
            t_hold = min(c.rpdo[f.cob_id].timestamp for f in torque)
            n = bisect.bisect_left(self._sent_at, t_hold)   # cycles written whose commands went out before it
            repeated = list(self._sent[n - 1]) if n else list(held)
        else:
            rec = list(self.recorded[-1] if self.recorded else held)
            repeated = list(self.replayed[-1] if self.replayed else held)
        self.recorded.append(rec)
        self.replayed.append(repeated)
        self.replayed_raw.append(list(self.replayed_raw[-1] if self.replayed_raw else held))

    def read(self, deadline: float) -> Feedback:
        return self.feed(self._current)

    def write(self, tau: np.ndarray) -> float:
        c = self._current
        scale = self._scale
        self.recorded.append([f.value(bytes(c.rpdo[f.cob_id].data)) * scale[j]
                              for j, f in enumerate(self.trace.torque)])
        self._sent_at.append(max(self._sent_at[-1] if self._sent_at else -math.inf,
                                 min(c.rpdo[f.cob_id].timestamp for f in self.trace.torque)))
        frames = dict(zip(self.io.tx_cob_ids, self.io.encode(tau, self._cws), strict=True))
        self.replayed.append([f.value(frames[f.cob_id]) * scale[j] for j, f in enumerate(self.trace.torque)])
        self._sent.append(self.replayed[-1])
        self.replayed_raw.append([float(v) for v in tau])
        return math.nan


def loop_cycles(cycles: list[LoggedCycle], start: int, trace: TraceLayout, limit: int | None,
                skipped: frozenset[int] = frozenset()) -> int:
    """How many cycles from ``start`` on are the loop's: each with its torque RPDOs (but for the ``skipped`` ones,
    for which a SYNC producer held the commands), the controlwords (an event-driven controlword is sent on
    change: the last one sent holds) "enable operation", at most ``limit`` (the rows of ``cycles.csv``)."""
    last_cw: dict[int, int] = {}

    def note(frames) -> None:
        for m in frames:
            for f in trace.controlword:
                if f is not None and f.cob_id == m.arbitration_id:
                    last_cw[f.cob_id] = f.value(bytes(m.data))

    for c in cycles[:start]:
        note(c.rpdo.values())
        note(c.after)
    torque_ids = {f.cob_id for f in trace.torque}
    n = 0
    for c in cycles[start:start + limit if limit is not None else None]:
        note(c.rpdo.values())
        if n in skipped:
            note(c.after)
            n += 1
            continue
        if not all(cid in c.rpdo for cid in torque_ids) or \
                any((w & 0x008F) != CW_ENABLE_OPERATION for w in last_cw.values()):
            break
        note(c.after)
        n += 1
    return n


def first_enabled_cycle(port: ReplayHardware) -> int | None:
    """For a trace without ``run.json``: the SYNC after the first cycle whose statuswords show every drive
    OPERATION ENABLED (the power sequence ends there), None if there is none."""
    for s, c in enumerate(port.cycles):
        fb = port.feed(c)
        sws = [fb.statusword_of(j) for j in range(port.n)]
        if all(sw is not None and decode_statusword(sw) is State.OPERATION_ENABLED for sw in sws):
            return s + 1
    return None
