"""The run directory: per-cycle records in preallocated buffers, written incrementally.

* ``cycles.csv``: one row per cycle, a ``t`` column (s, the run's clock: SYNC k at k*P)
  and the measurements, estimates, commands and time stamps of that cycle;
* ``can.log``: the CAN trace in candump format through python-can's
  ``CanutilsLogWriter`` (python-can's ``LogReader`` reads it back);
* ``summary.json``: the run summary, written at the end;
* PNG plots at the end (joint angles and references, tip deflection true vs
  estimated, torques).

A writer thread (I/O only) drains the buffers and flushes both files every
``flush_interval`` (default 50 ms), so a killed process loses at most that much.
"""
from __future__ import annotations

import json
import math
import threading
from pathlib import Path
from typing import Sequence

import can
import numpy as np


class CycleLog:
    """Preallocated per-cycle table with an incremental CSV writer."""

    def __init__(self, directory: Path, columns: Sequence[str], capacity: int, flush_interval: float = 0.05):
        self.dir = Path(directory)
        self.columns = list(columns)
        self.index = {c: i for i, c in enumerate(self.columns)}
        self.data = np.full((capacity, len(self.columns)), np.nan)
        self.n = 0
        self._written = 0
        self._csv = open(self.dir / "cycles.csv", "w", encoding="utf-8", newline="")
        self._csv.write(",".join(self.columns) + "\n")
        self._csv.flush()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.flush_interval = flush_interval
        self._can_file = open(self.dir / "can.log", "w", encoding="utf-8")
        self.can_writer = can.CanutilsLogWriter(self._can_file, channel="can0")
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
            if not self._can_file.closed:
                self.can_writer.on_message_received(msg)

    # ---------------------------------------------------------------- writer
    def _drain(self) -> None:
        end = self.n
        if end > self._written:
            rows = self.data[self._written:end]
            lines = "\n".join(",".join(_fmt(v) for v in r) for r in rows) + "\n"
            self._csv.write(lines)
            self._written = end
        self._csv.flush()
        with self._lock:
            self._can_file.flush()

    def _writer(self) -> None:
        while not self._stop.wait(self.flush_interval):
            try:
                self._drain()
            except ValueError:  # file closed under us at shutdown
                return

    def close(self) -> None:
        """Write everything still buffered and close the files (idempotent)."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._drain()
        self._csv.close()
        with self._lock:
            self.can_writer.stop()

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
    ax.set_xlabel("t (s)")
    ax.set_ylabel("tip deflection (mm)")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    p = Path(directory) / "tip.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    out.append(p)

    fig, ax = plt.subplots(figsize=(8, 3))
    for j in range(n_joints):
        ax.plot(t, log.column(f"tau{j + 1}"), label=f"tau{j + 1}")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("commanded torque (N*m)")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    p = Path(directory) / "torques.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    out.append(p)
    return out
