"""The live view's feed: decimated rows handed to a server process of their own, never waited for.

``run --live [HOST:]PORT`` (and ``plant --live``) start :mod:`fivebar_hil.records.live_server` as a
child process: it serves the run's Foxglove topics (:mod:`fivebar_hil.records.foxglove_topics`) over the
Foxglove WebSocket protocol.  This side only hands it rows:

* fed from where the run log is fed (:class:`~fivebar_hil.records.runlog.CycleLog` passes each block
  of rows it has written to :meth:`LiveFeed.rows`: between cycles, by the loop's thread in a
  real-time run, by the log's writer thread in lockstep), nothing between a SYNC and its RPDOs;
* decimated: every ``every``-th cycle (the loop's rate over the live rate, rounded), so the server
  gets ``rate_hz`` rows a second of the run's clock;
* through a pipe with a non-blocking write: each row is one write of ``8 * columns`` bytes (at most
  ``PIPE_BUF``: whole or nothing); when the pipe is full (the server is behind) the row is dropped and
  counted (:attr:`LiveFeed.dropped`), never waited for.  No lock is shared with the server: it is
  another process, with its own interpreter.

The server keeps a bounded queue per client and drops a slow client's oldest messages
(:mod:`.live_server`).
"""
from __future__ import annotations

import ipaddress
import json
import math
import os
import select
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fivebar_hil.errors import UserError

#: the live view's default rate (rows a second of the run's clock)
LIVE_RATE_HZ = 50.0
#: how long the server process may take to listen (s)
READY_TIMEOUT_S = 20.0
#: how long the server process may take to end once its feed is closed (s)
STOP_TIMEOUT_S = 5.0
#: the most columns a row may have: a row is one atomic pipe write (PIPE_BUF bytes, 4096 on Linux)
MAX_COLUMNS = 512


def parse_address(text: str, option: str = "--live") -> tuple[str, int]:
    """``[HOST:]PORT`` (``[::1]:PORT`` for IPv6) as (host, port); host 127.0.0.1 when not given; a one-line
    UserError naming ``option`` for anything else.  Port 0: a free port, chosen by the system."""
    host, sep, port_text = text.rpartition(":")
    if not sep:
        host, port_text = "127.0.0.1", text
    host = host.strip("[]") or "127.0.0.1"
    try:
        port = int(port_text)
    except ValueError:
        port = -1
    if not 0 <= port <= 65535:
        raise UserError(f"{option} {text}: [HOST:]PORT with a port number in 0-65535")
    if host != "localhost":
        try:
            ipaddress.ip_address(host)
        except ValueError:
            raise UserError(f"{option} {text}: {host!r} is not an IP address (or localhost)") from None
    return host, port


def decimation(loop_rate_hz: float, live_rate_hz: float) -> int:
    """Cycles per live row: the loop's rate over the live rate, rounded, at least 1."""
    return max(1, int(round(loop_rate_hz / live_rate_hz)))


class LiveFeed:
    """A live view server process for rows of ``columns`` and the feed into it (see the module docstring).

    ``address``: (host, port) to listen on; ``loop_rate_hz``: the rate of the rows given to :meth:`rows` (the
    loop's), None when the rows come decimated already (:meth:`put`: the plant's, one every 1/``rate_hz`` s of
    its clock); ``rate_hz``: the live rate; ``option``: the command-line option, for messages.
    :meth:`start` spawns the server, :meth:`wait_ready` waits until it listens (a port in use: a one-line
    UserError), :meth:`rows` / :meth:`put` feed it, :meth:`close` ends it.
    """

    def __init__(self, columns: Sequence[str], address: tuple[str, int], loop_rate_hz: float | None,
                 rate_hz: float = LIVE_RATE_HZ, *, name: str = "fivebar-hil", option: str = "--live"):
        if len(columns) > MAX_COLUMNS:
            raise ValueError(f"{len(columns)} columns: at most {MAX_COLUMNS} fit one pipe write")
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise UserError(f"--live-rate {rate_hz:g}: must be a number of Hz > 0")
        self.columns = list(columns)
        self.host, self.port = address
        self.option = option
        self.name = name
        self.every = decimation(loop_rate_hz, rate_hz) if loop_rate_hz is not None else 1
        #: the rate the server gets rows at, on the run's clock (Hz)
        self.rate_hz = loop_rate_hz / self.every if loop_rate_hz is not None else rate_hz
        self._decimated = loop_rate_hz is not None
        self._cycle = self.columns.index("cycle") if "cycle" in self.columns else None
        self._proc: subprocess.Popen | None = None
        self._fd: int | None = None
        #: rows handed to the server; rows dropped because its pipe was full
        self.sent = 0
        self.dropped = 0
        self.url: str | None = None
        self.report: dict = {}

    # ------------------------------------------------------------------ life
    def start(self) -> None:
        """Spawn the server process (it imports and binds while the caller goes on)."""
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        argv = [sys.executable, "-m", "fivebar_hil.records.live_server", "--host", self.host, "--port",
                str(self.port), "--rate", repr(self.rate_hz), "--name", self.name, "--columns", ",".join(self.columns)]
        if self._decimated:
            argv += ["--every", str(self.every)]
        # its own session: a Ctrl-C at the terminal is the run's to handle; the end of its input (this
        # process closed the pipe or is gone) ends it
        self._proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=None, env=env,
                                      start_new_session=True)
        assert self._proc.stdin is not None
        self._fd = self._proc.stdin.fileno()
        os.set_blocking(self._fd, False)

    def wait_ready(self) -> str:
        """Wait until the server listens; its URL.  A server that cannot listen: a one-line UserError."""
        proc = self._proc
        if proc is None or proc.stdout is None:
            raise RuntimeError("wait_ready() before start()")
        end = time.monotonic() + READY_TIMEOUT_S
        line = ""
        while time.monotonic() < end:
            ready, _, _ = select.select([proc.stdout], [], [], 0.1)
            if ready:
                line = proc.stdout.readline().decode(errors="replace").strip()
                break
            if proc.poll() is not None:
                break
        if line.startswith("listening "):
            self.url = line.split(" ", 1)[1]
            self.port = int(self.url.rsplit(":", 1)[1])
            return self.url
        self._kill()
        why = line.removeprefix("error: ") if line else "the live view's server did not start"
        raise UserError(f"{self.option} {self._given()}: {why}")

    def _given(self) -> str:
        return f"[{self.host}]:{self.port}" if ":" in self.host else f"{self.host}:{self.port}"

    def close(self) -> dict:
        """End the feed: the server sends what it has, stops; returns its report (clients, messages, drops)."""
        proc, fd = self._proc, self._fd
        self._fd = None
        if proc is None:
            return self.report
        if fd is not None and proc.stdin is not None:
            try:
                proc.stdin.close()
            except OSError:
                pass
            proc.stdin = None
        try:
            out, _ = proc.communicate(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self._kill()
            out = b""
        for line in (out or b"").decode(errors="replace").splitlines():
            if line.startswith("{"):
                try:
                    self.report = json.loads(line)
                except ValueError:
                    pass
        self.report.update({"url": self.url, "rate_hz": self.rate_hz, "rows_sent": self.sent,
                            "rows_dropped": self.dropped})
        self._proc = None
        return self.report

    def _kill(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait()

    # ------------------------------------------------------------------ the feed (never blocks)
    def put(self, row: Sequence[float] | np.ndarray) -> None:
        """Hand one row to the server (a float per column); dropped when its pipe is full."""
        fd = self._fd
        if fd is None:
            return
        try:
            os.write(fd, np.asarray(row, dtype="<f8").tobytes())
            self.sent += 1
        except BlockingIOError:
            self.dropped += 1
        except OSError:                 # the server is gone: the run goes on without it
            self._fd = None

    def rows(self, block: np.ndarray) -> None:
        """The rows of ``block`` (the run log's, in cycle order) whose cycle is a multiple of :attr:`every`."""
        if self._fd is None or not len(block):
            return
        c = self._cycle
        if c is None:
            for row in block[::self.every]:
                self.put(row)
            return
        first = block[0, c]
        if not math.isfinite(first):
            return
        every = self.every
        for i in range((-int(first)) % every, len(block), every):
            self.put(block[i])


def plant_columns(n_joints: int) -> list[str]:
    """The columns of the plant's live rows (:func:`plant_row`): its true state, named as in cycles.csv."""
    cols = ["t", "cycle"]
    for j in range(1, n_joints + 1):
        cols += [f"q{j}_true", f"qd{j}_true", f"tau{j}_plant"]
    return cols + ["tip_true", "strain_true", "t_epoch"]


def plant_row(truth) -> list[float]:
    """A plant's true state (a :class:`~fivebar_hil.plant.simulator.PlantTruth`: ``t``, ``syncs``, ``q``, ``qd``,
    ``torque``, ``tip_deflection``, ``strain``) as a row of :func:`plant_columns`, stamped with the wall clock now."""
    row = [float(truth.t), float(truth.syncs)]
    for q, qd, tau in zip(truth.q.tolist(), truth.qd.tolist(), truth.torque.tolist(), strict=False):
        row += (q, qd, tau)
    return row + [float(truth.tip_deflection), float(truth.strain), time.time()]
