"""The run directory: per-cycle records in preallocated buffers, written incrementally.

* ``cycles.csv``: one row per cycle, a ``t`` column (s, the run's clock: SYNC k at k*P)
  and the measurements, estimates, commands and time stamps of that cycle;
* ``can.log``: the CAN trace in candump format through python-can's
  ``CanutilsLogWriter`` (python-can's ``LogReader`` reads it back);
* ``summary.json``: the run summary, written at the end (atomically: a temporary
  file renamed), with the faults detected and injected;
* ``error.txt``: the traceback of an exception that stopped the run (if any);
* PNG plots at the end (joint angles and references, tip deflection true vs
  estimated, torques).

Data safety.  A writer thread (I/O only) drains the buffers every
``flush_interval`` (default 50 ms): the rows recorded since the last drain, and
the candump lines of the frames received since then.  Each drain goes to the
file as whole lines with one ``os.write`` per file (unbuffered file
descriptors; the loop repeats a short write), so the files only ever hold whole
lines: python-can's ``CanutilsLogReader`` raises ``ValueError`` on a truncated
line such as ``(1700000000.000100) can0 18`` and silently shortens the data of
one cut inside its data field, so a partial line must never reach the file.
:meth:`CycleLog.close` (after SIGINT, SIGTERM, an exception or the end of the
run) writes everything still buffered and fsyncs both files; a process killed
outright (SIGKILL) loses at most the frames and rows of the last flush interval.
"""
from __future__ import annotations

import json
import math
import os
import sys
import threading
from pathlib import Path
from typing import Sequence, TextIO, cast

import can
import numpy as np


class _LineBuffer:
    """The text sink of python-can's log writer: keeps whole lines until the writer thread takes them."""

    def __init__(self) -> None:
        self.lines: list[str] = []
        self.closed = False

    def write(self, text: str) -> int:
        self.lines.append(text)
        return len(text)

    def take(self) -> list[str]:
        lines, self.lines = self.lines, []
        return lines

    def flush(self) -> None:
        pass

    def tell(self) -> int:
        return 0

    def close(self) -> None:
        self.closed = True


def _write_all(fd: int, data: bytes) -> None:
    """``os.write`` until all of ``data`` is written (a regular file takes it in one call but on a full disk)."""
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


class CycleLog:
    """Preallocated per-cycle table with incremental, line-atomic CSV and candump writers."""

    def __init__(self, directory: Path, columns: Sequence[str], capacity: int, flush_interval: float = 0.05):
        self.dir = Path(directory)
        self.columns = list(columns)
        self.index = {c: i for i, c in enumerate(self.columns)}
        self.data = np.full((capacity, len(self.columns)), np.nan)
        self.n = 0
        self._written = 0
        flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_CLOEXEC", 0)
        self._csv = os.open(self.dir / "cycles.csv", flags, 0o644)
        _write_all(self._csv, (",".join(self.columns) + "\n").encode())
        self._lock = threading.Lock()
        self._io_lock = threading.Lock()
        self._stop = threading.Event()
        self._closed = False
        self.flush_interval = flush_interval
        self._can = os.open(self.dir / "can.log", flags, 0o644)
        self._lines = _LineBuffer()
        self.can_writer = can.CanutilsLogWriter(cast(TextIO, self._lines), channel="can0")
        #: frames written to can.log
        self.frames = 0
        self._thread = threading.Thread(target=self._writer, name="runlog-writer", daemon=True)
        self._thread.start()

    # ---------------------------------------------------------------- hot path
    def record(self, row: np.ndarray) -> None:
        """Store one cycle's row (a float array in column order). Drops rows past capacity."""
        if self.n < self.data.shape[0]:
            self.data[self.n] = row
            self.n += 1

    def on_message(self, msg: can.Message) -> None:
        """CAN trace listener (called from the bus notifier thread)."""
        with self._lock:
            if not self._lines.closed:
                self.can_writer.on_message_received(msg)

    # ---------------------------------------------------------------- writer
    def _drain(self) -> None:
        with self._io_lock:
            if self._closed:
                return
            end = self.n
            if end > self._written:
                rows = self.data[self._written:end]
                lines = "".join(",".join(_fmt(v) for v in r) + "\n" for r in rows)
                _write_all(self._csv, lines.encode())
                self._written = end
            with self._lock:
                frames = self._lines.take()
            if frames:
                _write_all(self._can, "".join(frames).encode())
                self.frames += len(frames)

    def _writer(self) -> None:
        while not self._stop.wait(self.flush_interval):
            try:
                self._drain()
            except OSError as e:  # a full disk: say so once, keep the records in memory
                print(f"warning: run log not written: {e.strerror}", file=sys.stderr)
                return

    def close(self) -> None:
        """Write everything still buffered, fsync and close the files (idempotent)."""
        if self._stop.is_set():
            return
        self._stop.set()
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

    @property
    def written(self) -> int:
        """Rows already in cycles.csv."""
        return self._written

    def column(self, name: str) -> np.ndarray:
        return self.data[: self.n, self.index[name]]


def _fmt(v: float) -> str:
    if math.isnan(v):
        return ""
    return f"{v:.9g}"


def write_summary(directory: Path, summary: dict) -> None:
    tmp = Path(directory) / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    tmp.replace(Path(directory) / "summary.json")


def plot_run(log: CycleLog, n_joints: int, directory: Path) -> list[Path]:
    """Joint angles vs references, tip deflection true vs estimated, torques: PNG files."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = log.column("t")
    out = []
    fig, axes = plt.subplots(n_joints, 1, figsize=(8, 2.4 * n_joints), sharex=True, squeeze=False)
    for j in range(n_joints):
        ax = axes[j, 0]
        ax.plot(t, log.column(f"q{j + 1}"), label=f"q{j + 1} measured")
        ax.plot(t, log.column(f"q{j + 1}_ref"), "--", label=f"q{j + 1} reference")
        ax.set_ylabel("rad")
        ax.legend(loc="best", fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("t (s)")
    fig.suptitle("Joint angles")
    fig.tight_layout()
    p = Path(directory) / "joints.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    out.append(p)

    fig, ax = plt.subplots(figsize=(8, 3))
    if "tip_true" in log.index and not np.all(np.isnan(log.column("tip_true"))):
        ax.plot(t, 1e3 * log.column("tip_true"), label="true (plant)")
    ax.plot(t, 1e3 * log.column("tip_est"), "--", label="estimated (Kalman filter)")
    out.append(_save_time_plot(plt, fig, ax, "tip deflection (mm)", Path(directory) / "tip.png"))

    fig, ax = plt.subplots(figsize=(8, 3))
    for j in range(n_joints):
        ax.plot(t, log.column(f"tau{j + 1}"), label=f"tau{j + 1}")
    out.append(_save_time_plot(plt, fig, ax, "commanded torque (N*m)", Path(directory) / "torques.png"))
    return out


def _save_time_plot(plt, fig, ax, ylabel: str, path: Path) -> Path:
    """Label, grid, legend and write one figure with time on the x axis."""
    ax.set_xlabel("t (s)")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
