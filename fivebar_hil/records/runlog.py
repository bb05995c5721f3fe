"""The run directory's records: per-cycle rows streamed to ``cycles.csv``, the CAN trace to ``can.log``.

* ``cycles.csv``: one row per cycle, a ``t`` column (s, the run's clock: SYNC k at k*P),
  ``t_epoch`` (s since 1970, the SYNC's wall-clock time: the time base of can.log)
  and the measurements, estimates, commands and time stamps of that cycle (every
  column and its unit: ``docs/run-files.md``);
* ``can.log``: the CAN trace in candump format through python-can's
  ``CanutilsLogWriter`` (python-can's ``LogReader`` reads it back);
* ``summary.json``: the run summary, written at the end (atomically: a temporary
  file renamed), with the faults detected and injected;
* ``error.txt``: the traceback of an exception that stopped the run (if any);
* PNG plots at the end (joint angles and references, tip deflection true vs
  estimated, torques).

Bounded memory.  Nothing grows with the run's length: the loop stores a row in a
ring of :data:`RING_ROWS` rows; the writer thread takes the new rows every
``flush_interval``, writes them and feeds them to what the end of the run needs --
the exact running statistics of the summary (:class:`RunStats`: sums of squares,
counts, peaks), a decimated copy for the plots (:class:`Decimator`: at most
``2 * plot_points`` rows, every ``stride``-th cycle, the stride doubling as the run
grows), and only the columns a caller asks to ``keep`` in full (the timing suite's
four latency columns).  The CAN trace's lines wait in a list for the same writer,
which also wakes as soon as :data:`WAKE_LINES` of them wait (a lockstep run logs
frames many times faster than real time).  A writer that falls :data:`RING_ROWS` rows behind (a disk
stalled that long) drops the rows it cannot take rather than stall the loop, and
says so (``dropped``).

Real-time runs (``by_loop``).  A writer thread shares the interpreter with the loop: while it
formats a flush interval's rows (about 15 us a row), the loop's thread gets the interpreter
only every other switch interval, and the cycles of that stretch run late.  So in a real-time
run the loop's own thread does the writer's work between cycles (:meth:`CycleLog.background`,
called while the loop waits for its next slot), in slices sized by their measured cost so
that each ends before the next SYNC is due.  The writer thread then only writes when the loop
has fallen :data:`RING_ROWS` / 2 rows (or :data:`BY_LOOP_WAKE_LINES` trace lines) behind, or when
rows or lines have waited a whole flush interval with no write by the loop (after its last cycle, or
a loop with no time to spare).

Data safety.  Each drain goes to the file as whole lines with one ``os.write``
per file (unbuffered file descriptors; the loop repeats a short write), so the
files only ever hold whole lines: python-can's ``CanutilsLogReader`` raises
``ValueError`` on a truncated line such as ``(1700000000.000100) can0 18`` and
silently shortens the data of one cut inside its data field, so a partial line
must never reach the file.  :meth:`CycleLog.close` (after SIGINT, SIGTERM, an
exception or the end of the run) writes everything still buffered and fsyncs
both files; a process killed outright (SIGKILL) loses at most the frames and
rows of the last flush interval.
"""
from __future__ import annotations

import collections
import itertools
import json
import math
import os
import sys
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import TextIO, cast

import can
import numpy as np

from fivebar_hil.errors import UserError

#: rows the loop can record ahead of the writer (16384 rows: 33 s at 500 Hz, 4.3 MB at 33 columns)
RING_ROWS = 16384
#: rows formatted and written at a time (a writer that fell behind catches up in blocks of this size)
DRAIN_ROWS = 1024
#: blocks the plots' copy and the residual window's tail keep before they are joined into one array
MAX_BLOCKS = 16
#: CAN trace lines that wake the writer before its interval (a lockstep run logs frames much faster than real time)
WAKE_LINES = 1024
#: CAN trace lines at which a producer that may wait (a lockstep run's) waits for the writer: its memory stays
#: bounded however late the machine's load lets the writer run
TRACE_LINES_MAX = WAKE_LINES + WAKE_LINES // 4
#: CAN trace lines that wake the writer thread of a log the loop writes itself (``by_loop``: it fell behind)
BY_LOOP_WAKE_LINES = 16384
#: rows a log the loop writes itself gathers before they go to the statistics and the plots' copy in one block
FEED_ROWS = 256
#: first guesses of the loop's slices (s): formatting and writing one row; one feed of :data:`FEED_ROWS` rows
ROW_COST_S = 30e-6
FEED_COST_S = 400e-6
#: a CAN trace line's share of a slice (s: the lines are formatted already, they are joined and written)
LINE_COST_S = 1e-6
#: time a slice leaves before its end (s)
SLICE_MARGIN_S = 20e-6
#: the plots keep at most twice this many rows (every stride-th cycle)
PLOT_POINTS = 10000
#: columns written with a fixed number of decimals instead of 9 significant digits
FIXED_FORMATS = {"t_epoch": "{:.6f}"}


class _LineBuffer:
    """The text sink of python-can's log writer: keeps whole lines until the writer thread takes them."""

    def __init__(self, wake: threading.Event | None = None, wake_at: int = WAKE_LINES) -> None:
        self.lines: list[str] = []
        self.closed = False
        #: set when ``wake_at`` lines are waiting
        self.wake = wake
        self.wake_at = wake_at

    def write(self, text: str) -> int:
        self.lines.append(text)
        if len(self.lines) == self.wake_at and self.wake is not None:
            self.wake.set()
        return len(text)

    def take(self) -> list[str]:
        lines, self.lines = self.lines, []
        return lines

    def __len__(self) -> int:
        """Lines waiting for the writer."""
        return len(self.lines)

    def flush(self) -> None:
        pass

    def tell(self) -> int:
        return 0

    def close(self) -> None:
        self.closed = True


def _mean_of(estimate: float, measured: float) -> float:
    """A slice's cost estimate after one more measurement (s): the mean of the two, the measurement taken at most
    4x the estimate (a slice the machine stalled says little of the next one)."""
    return 0.5 * (estimate + min(measured, 4.0 * estimate))


def _decayed(estimate: float) -> float:
    """A slice's cost estimate after a call it did not fit in (s): 5 % less, so that a cost measured in a stalled
    slice cannot keep its work out of the loop's waits for good."""
    return 0.95 * estimate


def _write_all(fd: int, data: bytes) -> None:
    """``os.write`` until all of ``data`` is written (a regular file takes it in one call but on a full disk)."""
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


class ExactSum:
    """A sum of floats kept exactly, whatever the blocks it comes in; :attr:`value` is its correctly rounded value.

    The exact sum is held as a few floats whose exact sum it is: adding a block takes
    ``s = fsum(partials + block)`` (correctly rounded, :func:`math.fsum`), then the correctly
    rounded value of what is left (the same numbers with ``-s`` added), and so on until
    nothing is left.  A float sum is a whole multiple of the smallest subnormal, so a
    remainder that rounds to zero is zero; each round leaves at most half an ulp of the
    last, so a block takes a few rounds (about 40 at the very most).  A sum that leaves the
    float range on the way is +-inf (or nan) from then on.  A run's statistics
    then do not depend on how the writer thread happened to cut its rows into blocks.
    """

    __slots__ = ("partials",)

    def __init__(self) -> None:
        self.partials: list[float] = []

    def add_many(self, values: Iterable[float]) -> None:
        block = values if isinstance(values, list) else list(values)    # read a few times, not copied
        old = self.partials
        parts: list[float] = []
        negs: list[float] = []
        while True:
            try:
                s = math.fsum(itertools.chain(old, block, negs))
            except OverflowError:               # beyond the float range on the way: +-inf from now on
                s = math.copysign(math.inf, sum(itertools.chain(old, block, negs)))
            if s == 0.0:
                break
            parts.append(s)
            if not math.isfinite(s):            # inf or nan: the sum is that from now on
                parts = [s]
                break
            negs.append(-s)
        self.partials = parts

    @property
    def value(self) -> float:
        return math.fsum(self.partials)


class RunStats:
    """Exact running statistics of a run's rows, for its summary (fed block by block by the writer).

    Per joint: the sum of squares and count of the tracking error ``q{j} - q{j}_ref``
    where both are recorded; tip: the peak of ``|tip_true|``, the sum of squares of the
    estimation error ``tip_est - tip_true``, and the sum of squares of ``tip_true`` over
    the residual window ``[window_start, window_start + window_s)`` (s, the ``t`` column);
    for a run that ended before the window, the last ``window_s`` of ``tip_true``
    (kept as the few blocks that cover it).
    """

    def __init__(self, index: dict, n_joints: int, window_start: float | None = None, window_s: float = 1.0):
        self.n_joints = n_joints
        self.window_start = window_start
        self.window_s = window_s
        self._t = index["t"]
        self._q = [(index[f"q{j}"], index[f"q{j}_ref"]) for j in range(1, n_joints + 1)]
        self._tip_true = index.get("tip_true")
        self._tip_est = index.get("tip_est")
        self.rows = 0
        self.track_ss = [ExactSum() for _ in range(n_joints)]
        self.track_n = [0] * n_joints
        self.track_last: list[float | None] = [None] * n_joints
        self.truth_n = 0
        self.peak_tip = 0.0
        self.est_ss, self.est_n = ExactSum(), 0
        self.win_ss, self.win_n = ExactSum(), 0
        self.t_last = math.nan
        self._tail: collections.deque = collections.deque()   # (t, tip_true) blocks covering the last window_s

    def update(self, block: np.ndarray) -> None:
        if not len(block):
            return
        self.rows += len(block)
        t = block[:, self._t]
        for j, (iq, ir) in enumerate(self._q):
            e = block[:, iq] - block[:, ir]
            e = e[np.isfinite(e)]
            self.track_ss[j].add_many((e * e).tolist())
            self.track_n[j] += int(e.size)
            if e.size:
                self.track_last[j] = float(e[-1])
        self.t_last = float(t[-1])
        if self._tip_true is None:
            return
        tt = block[:, self._tip_true]
        fin = np.isfinite(tt)
        if fin.any():
            self.truth_n += int(fin.sum())
            self.peak_tip = max(self.peak_tip, float(np.max(np.abs(tt[fin]))))
            if self._tip_est is not None:
                e = block[:, self._tip_est] - tt
                e = e[np.isfinite(e)]
                self.est_ss.add_many((e * e).tolist())
                self.est_n += int(e.size)
            if self.window_start is not None:
                w = (t >= self.window_start) & (t < self.window_start + self.window_s) & fin
                self.win_ss.add_many((tt[w] * tt[w]).tolist())
                self.win_n += int(w.sum())
        self._tail.append((t.copy(), tt.copy()))
        if len(self._tail) > MAX_BLOCKS:        # many small blocks: one array of what the window needs
            ts = np.concatenate([b[0] for b in self._tail])
            xs = np.concatenate([b[1] for b in self._tail])
            keep = ts >= self.t_last - self.window_s
            self._tail = collections.deque([(ts[keep], xs[keep])])
        while len(self._tail) > 1 and self._tail[1][0][0] <= self.t_last - self.window_s:
            self._tail.popleft()

    @staticmethod
    def _rms(ss: ExactSum, n: int) -> float | None:
        return math.sqrt(ss.value / n) if n else None

    def tracking_rms(self) -> list[float | None]:
        """RMS tracking error of each joint (rad; None without a recorded pair)."""
        return [self._rms(ss, n) for ss, n in zip(self.track_ss, self.track_n, strict=False)]

    def final_errors(self) -> list[float | None]:
        """Tracking error of each joint at the last cycle that recorded it (rad; None if none did)."""
        return list(self.track_last)

    @property
    def have_truth(self) -> bool:
        return self.truth_n > 0

    def tip(self) -> dict:
        """Peak, residual RMS and estimation-error RMS of the tip deflection (m); {} without the plant's truth."""
        if not self.have_truth:
            return {}
        if self.win_n:
            residual = self._rms(self.win_ss, self.win_n)
        else:                                  # the run ended before the window: its last window_s
            ts = np.concatenate([b[0] for b in self._tail]) if self._tail else np.empty(0)
            xs = np.concatenate([b[1] for b in self._tail]) if self._tail else np.empty(0)
            x = xs[(ts >= self.t_last - self.window_s) & np.isfinite(xs)]
            tail = ExactSum()
            tail.add_many((x * x).tolist())
            residual = self._rms(tail, int(x.size))
        return {"residual_vibration_rms_m": residual, "peak_vibration_m": self.peak_tip,
                "estimation_rms_m": self._rms(self.est_ss, self.est_n)}


def stats_of(columns: Sequence[str], data: np.ndarray, n_joints: int, window_start: float | None) -> RunStats:
    """:class:`RunStats` of a whole table at once (the same numbers as streamed: the sums are exact)."""
    st = RunStats({c: i for i, c in enumerate(columns)}, n_joints, window_start)
    st.update(np.asarray(data, dtype=float).reshape(-1, len(columns)))
    return st


class Decimator:
    """A bounded copy of some columns for plots: every ``stride``-th row, the stride doubling when full."""

    def __init__(self, index: dict, columns: Iterable[str], points: int = PLOT_POINTS):
        self.names = [c for c in columns if c in index]
        self._idx = [index[c] for c in self.names]
        self.points = points
        self.stride = 1
        self._blocks: list[np.ndarray] = []
        self._count = 0
        self._seen = 0

    def update(self, block: np.ndarray) -> None:
        g = self._seen + np.arange(len(block))
        self._seen += len(block)
        take = block[g % self.stride == 0][:, self._idx]
        if len(take):
            self._blocks.append(take)
            self._count += len(take)
            if len(self._blocks) > MAX_BLOCKS:      # many small blocks: one array (memory not by block count)
                self._blocks = [np.concatenate(self._blocks)]
        if self._count >= 2 * self.points:
            data = np.concatenate(self._blocks)[::2]
            self._blocks, self._count = [data], len(data)
            self.stride *= 2

    def data(self) -> dict[str, np.ndarray]:
        """The kept rows by column name."""
        d = np.concatenate(self._blocks) if self._blocks else np.empty((0, len(self.names)))
        if len(self._blocks) > 1:
            self._blocks = [d]
        return {c: d[:, i] for i, c in enumerate(self.names)}


class CycleLog:
    """Per-cycle rows streamed to cycles.csv, frames to can.log, with line-atomic writes (bounded memory).

    ``keep``: columns kept in full for :meth:`column` (their memory grows with the run);
    ``stats``: a :class:`RunStats` fed with every row; ``plot_columns``: columns of the
    decimated copy for plots (:meth:`plot_data`); ``wait_for_writer``: a frame that finds
    :data:`TRACE_LINES_MAX` lines waiting waits until the writer has taken them (a lockstep
    run: no deadline, and its trace then never holds more; a real-time loop does not wait);
    ``by_loop``: the loop's thread does the writer's work between cycles (:meth:`background`), the
    writer thread only when the loop falls behind or stops writing, and at :meth:`close` (a real-time run);
    ``live``: the live view's feed (:class:`~fivebar_hil.records.live_feed.LiveFeed`), handed each block of
    rows once it is in cycles.csv (it takes what it needs without waiting).
    """

    def __init__(self, directory: Path, columns: Sequence[str], capacity: int | None = None,
                 flush_interval: float = 0.05, *, keep: Sequence[str] = (), stats: RunStats | None = None,
                 plot_columns: Iterable[str] = (), plot_points: int | None = None, ring_rows: int | None = None,
                 wait_for_writer: bool = False, by_loop: bool = False, live=None):
        self.dir = Path(directory)
        self.live = live
        self.columns = list(columns)
        self.index = {c: i for i, c in enumerate(self.columns)}
        self._ring = ring_rows = RING_ROWS if ring_rows is None else ring_rows
        plot_points = PLOT_POINTS if plot_points is None else plot_points
        self.data = np.full((ring_rows, len(self.columns)), np.nan)
        self.n = 0
        #: rows the writer could not take in time (the ring was full): not in cycles.csv
        self.dropped = 0
        self._written = 0
        self._taken = 0
        self.stats = stats
        self.decimator = Decimator(self.index, plot_columns, plot_points) if plot_columns else None
        self._keep: dict[str, list[np.ndarray]] = {c: [] for c in keep if c in self.index}
        self._fmts = [FIXED_FORMATS.get(c) for c in self.columns]
        flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_CLOEXEC", 0)
        self._csv = os.open(self.dir / "cycles.csv", flags, 0o644)
        _write_all(self._csv, (",".join(self.columns) + "\n").encode())
        self._lock = threading.Lock()
        self._io_lock = threading.Lock()
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._room = threading.Event()      # set by the writer each time it has taken the trace's lines
        self._wait_for_writer = wait_for_writer
        self.by_loop = by_loop
        self._unfed: list[np.ndarray] = []     # rows in cycles.csv not yet in the statistics and the plots' copy
        self._progress = 0                      # writes so far (by_loop: the writer thread sees the loop's)
        self._row_cost = ROW_COST_S
        self._feed_cost = FEED_COST_S
        self._closed = False
        self.flush_interval = flush_interval
        self._can = os.open(self.dir / "can.log", flags, 0o644)
        self._lines = _LineBuffer(self._wake, BY_LOOP_WAKE_LINES if by_loop else WAKE_LINES)
        self.can_writer = can.CanutilsLogWriter(cast(TextIO, self._lines), channel="can0")
        #: frames written to can.log
        self.frames = 0
        self._thread = threading.Thread(target=self._writer, name="runlog-writer", daemon=True)
        self._thread.start()

    # ---------------------------------------------------------------- hot path
    def record(self, row: np.ndarray) -> None:
        """Store one cycle's row (a float array in column order); dropped if the writer is a whole ring behind."""
        if self.n - self._taken >= self._ring:
            self.dropped += 1
            return
        self.data[self.n % self._ring] = row
        self.n += 1
        if self.by_loop and self.n - self._taken == self._ring // 2:
            self._wake.set()                # the loop has had no time to write for half a ring: the thread does

    def on_message(self, msg: can.Message) -> None:
        """CAN trace listener (called from the bus notifier thread)."""
        if self._wait_for_writer and len(self._lines) >= TRACE_LINES_MAX:
            self._await_room()
        with self._lock:
            if not self._lines.closed:
                self.can_writer.on_message_received(msg)

    def _await_room(self) -> None:
        """Wait while the trace holds :data:`TRACE_LINES_MAX` lines and the writer runs (it takes them all)."""
        while len(self._lines) >= TRACE_LINES_MAX and self._thread.is_alive() and not self._stop.is_set():
            self._room.clear()
            self._wake.set()
            if len(self._lines) < TRACE_LINES_MAX:           # taken between the test and the clear
                break
            self._room.wait(0.05)

    # ---------------------------------------------------------------- writer
    def _take(self, most: int = DRAIN_ROWS) -> np.ndarray:
        """A copy of the rows recorded since the last take, at most ``most`` (frees their ring slots)."""
        end = min(self.n, self._taken + most)
        a, b = self._taken % self._ring, end % self._ring
        if end - self._taken == 0:
            return self.data[:0].copy()
        if a < b:
            block = self.data[a:b].copy()
        else:
            block = np.concatenate([self.data[a:], self.data[:b]])
        self._taken = end
        return block

    def _write_rows(self, block: np.ndarray) -> None:
        """``block``'s rows to cycles.csv; they wait in ``_unfed`` for :meth:`_feed`."""
        _write_all(self._csv, self._csv_lines(block).encode())
        if self.live is not None:
            self.live.rows(block)
        self._written += len(block)
        self._progress += 1
        self._unfed.append(block)

    def _unfed_count(self) -> int:
        """Rows written to cycles.csv and not yet fed (a few blocks: every slice of the loop's writing is one)."""
        return sum(len(b) for b in self._unfed)

    def _feed(self) -> None:
        """The rows written since the last feed to the statistics, the plots' copy and the kept columns."""
        if not self._unfed:
            return
        block = self._unfed[0] if len(self._unfed) == 1 else np.concatenate(self._unfed)
        self._unfed = []
        if self.stats is not None:
            self.stats.update(block)
        if self.decimator is not None:
            self.decimator.update(block)
        for c, parts in self._keep.items():
            parts.append(block[:, self.index[c]].copy())

    def _write_trace(self) -> None:
        with self._lock:
            frames = self._lines.take()
        self._room.set()
        if frames:
            _write_all(self._can, "".join(frames).encode())
            self.frames += len(frames)
            self._progress += 1

    def _drain(self) -> None:
        with self._io_lock:
            if self._closed:
                return
            while True:             # a block of at most DRAIN_ROWS at a time: a bounded text buffer
                block = self._take()
                if not len(block):
                    break
                self._write_rows(block)
                self._feed()
            self._feed()
            self._write_trace()

    def pending_cost(self) -> float:
        """What :meth:`background` would take now to write everything waiting (s), by the costs measured so far."""
        rows = self.n - self._taken
        feed = self._feed_cost if self._unfed_count() + rows >= FEED_ROWS else 0.0
        return rows * self._row_cost + feed + len(self._lines) * LINE_COST_S + 2 * SLICE_MARGIN_S

    def background(self, until: float) -> bool:
        """The writer's work in the calling thread, in slices that end before ``until`` (monotonic s).

        The real-time loop calls it while it waits for its next slot (``by_loop``): the CAN
        trace's waiting lines, then rows to cycles.csv, and every :data:`FEED_ROWS` rows one feed
        of the statistics and the plots' copy, each slice only when its cost as measured so far
        fits before ``until``.  Returns True when work is left (none is lost: the next call, the
        writer thread or :meth:`close` does it)."""
        mono = time.monotonic
        if not self._io_lock.acquire(blocking=False):       # the writer thread is at it
            return True
        try:
            if self._closed:
                return False
            if len(self._lines) and mono() + SLICE_MARGIN_S < until:
                self._write_trace()
            while True:
                t = mono()
                left = until - t - SLICE_MARGIN_S
                unfed = self._unfed_count()
                if unfed >= FEED_ROWS:
                    if left < self._feed_cost:
                        self._feed_cost = _decayed(self._feed_cost)
                        return True
                    self._feed()
                    self._feed_cost = _mean_of(self._feed_cost, mono() - t)
                    continue
                pending = self.n - self._taken
                if pending <= 0:
                    return bool(len(self._lines))
                rows = min(pending, DRAIN_ROWS, FEED_ROWS - unfed, int(left / self._row_cost))
                if rows < 1:
                    self._row_cost = _decayed(self._row_cost)
                    return True
                self._write_rows(self._take(rows))
                self._row_cost = _mean_of(self._row_cost, (mono() - t) / rows)
        finally:
            self._io_lock.release()

    def _csv_lines(self, block: np.ndarray) -> str:
        fmts = self._fmts
        out = []
        for r in block.tolist():
            out.append(",".join(format_cell(v) if f is None else ("" if v != v else f.format(v))
                                for v, f in zip(r, fmts, strict=False)))
        return "\n".join(out) + "\n"

    def _writer(self) -> None:
        last = -1           # by_loop: the loop's writing progress at the last wake
        while True:
            woken = self._wake.wait(self.flush_interval)  # the interval, or earlier when the trace or rows pile up
            self._wake.clear()
            if self._stop.is_set():
                return
            if self.by_loop and not woken:
                # the loop writes: only what has waited a whole interval with no progress (the run's end, a
                # loop with no time to spare) is the thread's
                before, last = last, self._progress
                if before != last or not (self.n > self._taken or len(self._lines)):
                    continue
            try:
                self._drain()
            except OSError as e:  # a full disk: say so once
                print(f"warning: run log not written: {e.strerror}", file=sys.stderr)
                return

    def close(self) -> None:
        """Write everything still buffered, fsync and close the files (idempotent)."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=2.0)
        try:
            self._drain()
        except OSError as e:
            print(f"warning: run log not written: {e.strerror}", file=sys.stderr)
        with self._lock:
            self.can_writer.stop()
        with self._io_lock:
            self._closed = True
            for fd in (self._csv, self._can):
                try:
                    os.fsync(fd)
                except OSError:
                    pass
                os.close(fd)
        if self.dropped:
            print(f"warning: {self.dropped} cycle row(s) not in cycles.csv: the writer fell "
                  f"{self._ring} rows behind", file=sys.stderr)

    @property
    def written(self) -> int:
        """Rows already in cycles.csv."""
        return self._written

    def column(self, name: str) -> np.ndarray:
        """A column over the whole run: kept in memory (``keep``), else read back from cycles.csv."""
        parts = self._keep.get(name)
        if parts is not None:
            with self._io_lock:
                self._feed()                        # rows already written, not yet fed (by_loop)
                parts = self._keep[name]
                arr = np.concatenate(parts) if parts else np.empty(0)
                self._keep[name] = [arr]
            return arr
        return read_column(self.dir / "cycles.csv", name)

    def plot_data(self) -> tuple[dict[str, np.ndarray], int]:
        """The decimated columns for plots and their stride (every stride-th cycle)."""
        if self.decimator is None:
            return {}, 1
        with self._io_lock:
            self._feed()
            return self.decimator.data(), self.decimator.stride


def read_cycles(path: Path) -> dict[str, np.ndarray]:
    """The columns of a ``cycles.csv`` (float arrays, empty cells NaN); a clear error when unreadable."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no cycles.csv (is this a run directory?)")
    try:
        with path.open() as f:
            header = f.readline().strip().split(",")
        data = np.genfromtxt(path, delimiter=",", skip_header=1, dtype=float)
    except (OSError, ValueError) as e:
        raise UserError(f"{path}: not readable: {e}") from None
    if data.ndim == 1:
        data = data.reshape(1, -1) if data.size else np.empty((0, len(header)))
    if data.shape[1] != len(header):
        raise UserError(f"{path}: {data.shape[1]} columns in the rows, {len(header)} in the header")
    return {name: data[:, i] for i, name in enumerate(header)}


def read_column(path: Path, name: str, chunk_rows: int = 65536) -> np.ndarray:
    """One column of a cycles.csv (NaN where empty), read in chunks of lines."""
    out: list[np.ndarray] = []
    with open(path, newline="") as f:
        header = f.readline().rstrip("\n").split(",")
        i = header.index(name)
        buf: list[float] = []
        for line in f:
            cell = line.rstrip("\n").split(",")[i]
            buf.append(float(cell) if cell else math.nan)
            if len(buf) >= chunk_rows:
                out.append(np.array(buf))
                buf = []
        out.append(np.array(buf))
    return np.concatenate(out)


def format_cell(v: float) -> str:
    """A value as cycles.csv writes it: 9 significant digits, empty for NaN."""
    if math.isnan(v):
        return ""
    return f"{v:.9g}"


class MemoryLog:
    """A run log in memory: the rows of a bus-less or replayed run, as ``cycles.csv`` would hold them.

    ``capacity``: the most rows the run can have (its cycles); :attr:`data` is the recorded part.
    """

    by_loop = False

    def __init__(self, columns: Sequence[str], capacity: int):
        self.columns = list(columns)
        self.index = {c: i for i, c in enumerate(self.columns)}
        self._data = np.full((max(capacity, 0), len(self.columns)), np.nan)
        self.n = 0

    def record(self, row: Sequence[float]) -> None:
        self._data[self.n] = row
        self.n += 1

    @property
    def data(self) -> np.ndarray:
        return self._data[:self.n]

    def column(self, name: str) -> np.ndarray:
        return self._data[:self.n, self.index[name]]

    def background(self, until: float) -> bool:
        return False

    def pending_cost(self) -> float:
        return 0.0

    def write_csv(self, path: Path) -> None:
        """Write the rows as a ``cycles.csv`` (the run log's number format)."""
        lines = [",".join(self.columns)] + [",".join(format_cell(v) for v in row) for row in self.data.tolist()]
        Path(path).write_text("\n".join(lines) + "\n")


def write_summary(directory: Path, summary: dict) -> None:
    tmp = Path(directory) / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    tmp.replace(Path(directory) / "summary.json")


def plot_columns(n_joints: int) -> list[str]:
    """The columns :func:`fivebar_hil.records.plots.plot_run` draws (what a log keeps, decimated, for the plots)."""
    cols = ["t"]
    for j in range(1, n_joints + 1):
        cols += [f"q{j}", f"q{j}_ref", f"tau{j}"]
    return cols + ["tip_true", "tip_est"]


def cycle_blocks(path: Path, rows: int = 65536) -> Iterator[tuple[list[str], np.ndarray]]:
    """The rows of a ``cycles.csv`` in blocks of at most ``rows``: (header, float array; empty cells NaN).

    Each value is the float its text denotes (numpy's loadtxt reads as :func:`float` does), so a block holds
    exactly what :func:`read_cycles` gives; the memory is a block's, whatever the run's length."""
    path = Path(path)
    with path.open() as f:
        header = f.readline().strip().split(",")
        if not header or header == [""]:
            return
        while True:
            lines = list(itertools.islice(f, rows))
            if not lines:
                return
            yield header, _parse_block(lines, len(header))


def _parse_block(lines: list[str], width: int) -> np.ndarray:
    """Lines of cycles.csv as an (n, width) float array, empty cells NaN (numpy's parser, correctly rounded)."""
    import io

    fixed = []
    for line in lines:
        cells = line.rstrip("\n").split(",")
        if len(cells) != width:
            raise ValueError(f"a row with {len(cells)} cells, {width} in the header")
        fixed.append(",".join([c or "nan" for c in cells]))
    return np.loadtxt(io.StringIO("\n".join(fixed)), delimiter=",", ndmin=2, dtype=float)
