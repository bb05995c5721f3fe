"""The master's SYNC, heartbeat and held RPDOs from a producer of their own, which a stall of the loop cannot stop.

In a real-time run the drives watch the master: its heartbeat (0x1016, typically 300 ms), and many also
its SYNC and their RPDOs in a cyclic mode (sync-loss and RPDO-timeout errors).  A Python loop can stall
(a garbage collection, a page fault storm under mlockall, another thread holding the interpreter, the
machine's load), so none of that is produced by the loop's thread here.  A :class:`CyclicProducer` is

* ``process`` (:attr:`ProducerKind.PROCESS`, the default for a named bus): a process of its own
  (``python -m drivers.producer``), SCHED_FIFO at ``priority`` where permitted, memory locked, on the CPUs
  given, with a bus handle of its own on the same interface and channel (the interface must let two handles
  see each other's frames: SocketCAN, the harness's ``local`` bus, udp_multicast, adapters that allow
  several handles per channel);
* ``thread`` (:attr:`ProducerKind.THREAD`): the same schedule in a thread of the master's process with a
  bus handle of its own (python-can's in-process ``virtual`` bus, which no other process can reach; it
  shares the loop's interpreter, so it is only as good as the interpreter lets it be).

What it produces, on the absolute schedule ``t0 + n * period`` (never re-based; a late producer sends once
and goes on at the next slot, no burst):

* the **SYNC** (0x080), from :meth:`CyclicProducer.start_sync` until :meth:`CyclicProducer.stop_sync`;
* the **held RPDOs**: ``fallback`` s after each SYNC, if the master has published the commands
  (:meth:`CyclicProducer.publish`, called just before the master sends its RPDOs) of neither this SYNC nor the
  one before, the last
  synchronous RPDOs published are sent again: the drives go at most one SYNC without the last torques and
  controlwords whatever the loop does, and a loop merely late with its commands is never overtaken by old ones
  (event-driven RPDOs are not repeated: a drive keeps those);
* the master's **heartbeat** (0x700 + node), every ``heartbeat_s`` from :meth:`CyclicProducer.heartbeat`.

The master learns of each SYNC from the bus (the SYNC frame opens the cycle in
:class:`~drivers.cyclic_io.CyclicIO`) and of its number and send time from a block of shared memory
(:meth:`CyclicProducer.sync_count`, :meth:`CyclicProducer.sync_time`), where the producer also counts
what it did (:meth:`CyclicProducer.stats`).  Times are :func:`time.monotonic` seconds (one clock for every
process of the machine).  Commands (start and stop of SYNC and heartbeat, exit) go to the process over its
standard input, one line each, acknowledged on its standard output; the process ends when its standard input
closes (the master's process died) or when its parent is gone (``PR_SET_PDEATHSIG``).
"""
from __future__ import annotations

import ctypes
import gc
import json
import mmap
import os
import queue
import select
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from enum import StrEnum
from typing import Any

import can

from .objects import HEARTBEAT_BASE, SYNC_COB_ID, NmtState

__all__ = ["ProducerKind", "ProducerSetup", "CyclicProducer", "ProducerError"]


class ProducerKind(StrEnum):
    """Who sends the master's SYNC and heartbeat in a real-time run."""

    LOOP = "loop"          #: the loop's thread (SYNC when it starts a cycle; heartbeat by the kernel or a timer)
    PROCESS = "process"    #: a process of its own (:class:`CyclicProducer`)
    THREAD = "thread"      #: a thread of the master's process with its own bus handle


class ProducerError(Exception):
    """The producer could not be started or does not answer (one line)."""


@dataclass(frozen=True)
class ProducerSetup:
    """What the producer sends: ``period_s`` the SYNC period (s), ``fallback_s`` how long after each SYNC the
    last RPDOs are sent again when the master published none for it (s), ``heartbeat_s`` the master heartbeat's
    period (s) from node ``master_node_id``; ``priority`` (SCHED_FIFO, 1-99) and ``cpus`` (empty: any) of the
    process; ``bus``: the keyword arguments of :func:`can.Bus` for the producer's own handle."""

    period_s: float
    heartbeat_s: float
    master_node_id: int = 127
    fallback_s: float | None = None
    priority: int = 85
    cpus: tuple[int, ...] = ()
    bus: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.period_s > 0 or not self.heartbeat_s > 0:
            raise ValueError(f"producer periods {self.period_s!r} s, {self.heartbeat_s!r} s: must be > 0")
        if self.fallback_s is None:
            object.__setattr__(self, "fallback_s", 0.75 * self.period_s)
        elif not 0 < self.fallback_s < self.period_s:
            raise ValueError(f"RPDO fallback {self.fallback_s!r} s after SYNC: must be within the period")


# ----------------------------------------------------------------- the shared block
#: SYNC send times kept (by SYNC number modulo this)
_RING = 64
#: RPDO frames the block holds (one cycle's synchronous RPDOs)
MAX_FRAMES = 16
_Q = struct.Struct("<q")
_D = struct.Struct("<d")
_FRAME = struct.Struct("<IB3x8s")
_OFF_COUNT, _OFF_ANSWERED, _OFF_RSEQ, _OFF_NFRAMES = 0, 8, 16, 24
_OFF_REPEATS, _OFF_HB, _OFF_LATE, _OFF_GAP, _OFF_ERRORS, _OFF_DUE = 32, 40, 48, 56, 64, 72
_OFF_FRAMES = 128
_OFF_TIMES = _OFF_FRAMES + MAX_FRAMES * _FRAME.size
_OFF_SLOTS = _OFF_TIMES + _RING * _D.size
SHARED_BYTES = _OFF_SLOTS + _RING * _D.size


class _Shared:
    """The producer's shared block over a buffer (an ``mmap`` of a file both processes map, or a bytearray)."""

    def __init__(self, buf: Any):
        self.buf = buf

    def q(self, off: int) -> int:
        return _Q.unpack_from(self.buf, off)[0]

    def set_q(self, off: int, v: int) -> None:
        _Q.pack_into(self.buf, off, v)

    def d(self, off: int) -> float:
        return _D.unpack_from(self.buf, off)[0]

    def set_d(self, off: int, v: float) -> None:
        _D.pack_into(self.buf, off, v)

    def time_of(self, n: int) -> float:
        return _D.unpack_from(self.buf, _OFF_TIMES + (n % _RING) * _D.size)[0]

    def set_time(self, n: int, t: float) -> None:
        _D.pack_into(self.buf, _OFF_TIMES + (n % _RING) * _D.size, t)

    def slot_of(self, n: int) -> float:
        return _D.unpack_from(self.buf, _OFF_SLOTS + (n % _RING) * _D.size)[0]

    def sent_sync(self, n: int, t: float, due: float) -> None:
        """SYNC number ``n`` of the slot ``due`` goes out at ``t``: its times first, then the count (readers take
        the count first)."""
        _D.pack_into(self.buf, _OFF_TIMES + (n % _RING) * _D.size, t)
        _D.pack_into(self.buf, _OFF_SLOTS + (n % _RING) * _D.size, due)
        _Q.pack_into(self.buf, _OFF_COUNT, n)

    def write_frames(self, frames: Sequence[tuple[int, bytes]], answered: int) -> None:
        """The master's RPDOs for SYNC ``answered`` (a sequence lock around them: odd while writing)."""
        buf = self.buf
        seq = _Q.unpack_from(buf, _OFF_RSEQ)[0] + 1
        _Q.pack_into(buf, _OFF_RSEQ, seq)
        for i, (cob, data) in enumerate(frames):
            _FRAME.pack_into(buf, _OFF_FRAMES + i * _FRAME.size, cob, len(data), data)
        _Q.pack_into(buf, _OFF_NFRAMES, len(frames))
        _Q.pack_into(buf, _OFF_RSEQ, seq + 1)
        _Q.pack_into(buf, _OFF_ANSWERED, answered)

    def read_frames(self) -> list[tuple[int, bytes]] | None:
        """The RPDOs last published (None while they are being written)."""
        buf = self.buf
        seq = _Q.unpack_from(buf, _OFF_RSEQ)[0]
        if seq & 1:
            return None
        n = min(_Q.unpack_from(buf, _OFF_NFRAMES)[0], MAX_FRAMES)
        out = []
        for i in range(n):
            cob, dlc, data = _FRAME.unpack_from(buf, _OFF_FRAMES + i * _FRAME.size)
            out.append((cob, bytes(data[:dlc])))
        return out if _Q.unpack_from(buf, _OFF_RSEQ)[0] == seq else None


# ----------------------------------------------------------------- the schedule (process or thread)
#: the last stretch before a SYNC is due that the producer spins instead of sleeping (s)
SPIN_S = 50e-6
#: s before a SYNC the heartbeat due by then is sent: its frame (about 55 us at 1 Mbit/s) is off the bus by the SYNC
HB_LEAD_S = 150e-6
#: the SYNC without counter (the harness's 0x1019 = 0)
_SYNC = can.Message(arbitration_id=SYNC_COB_ID, is_extended_id=False, data=b"")


class _Producer:
    """The producer's schedule on ``bus``, commands from ``commands(timeout)`` (lines), answers through ``ack``."""

    def __init__(self, bus: can.BusABC, shared: _Shared, setup: ProducerSetup,
                 commands: Callable[[float], list[str]], ack: Callable[[str], None]):
        self.bus, self.shared, self.setup = bus, shared, setup
        self.commands, self.ack = commands, ack
        self.period = setup.period_s
        self.fallback = float(setup.fallback_s or 0.75 * setup.period_s)
        self.sync_on = False
        self.t0 = 0.0
        self.n = 0                   # slot of the next SYNC (due at t0 + n * period)
        self.count = 0               # SYNCs sent
        self.last_sync = 0.0         # when the last SYNC went out (monotonic s)
        self.fallback_due = float("inf")
        self.hb_on = False
        self.hb_due = float("inf")
        self.hb_msg = can.Message(arbitration_id=HEARTBEAT_BASE + setup.master_node_id, is_extended_id=False,
                                  data=bytes([NmtState.OPERATIONAL]))
        self.running = True
        #: its handle gets the bus's frames (no filter in the kernel or adapter): they are dropped as they come
        self.needs_drain = setup.bus.get("interface") not in ("local", "socketcan")

    def sync_due(self) -> float:
        return self.t0 + self.n * self.period if self.sync_on else float("inf")

    def run(self) -> None:
        mono = time.monotonic
        while self.running:
            due_sync = self.sync_due()
            # with SYNCs going, the heartbeat goes out HB_LEAD_S before the SYNC it falls due before (one
            # wake-up; after the last cycle's RPDOs, never between a SYNC and its TPDOs and RPDOs)
            hb = self.hb_due if not self.sync_on else float("inf")
            lead = HB_LEAD_S if self.hb_on and self.hb_due <= due_sync else SPIN_S
            nxt = min(due_sync, self.fallback_due, hb)
            now = mono()
            wait = nxt - now - (lead if nxt == due_sync else 0.0)
            for line in self.commands(max(0.0, min(wait, 1.0))):
                self.command(line)
            if not self.running:
                break
            now = mono()
            if self.sync_on and now >= self.sync_due() - lead:
                due = self.sync_due()
                if self.hb_on and self.hb_due <= due:
                    self.beat(mono())
                while mono() < due:
                    pass
                self.send_sync(due)
            now = mono()
            if now >= self.fallback_due:
                self.repeat()
            if not self.sync_on and now >= self.hb_due:
                self.beat(now)
            if self.needs_drain:
                self.drain()

    def _send(self, msg: can.Message) -> bool:
        try:
            self.bus.send(msg)
            return True
        except (can.CanError, OSError):
            self.shared.set_q(_OFF_ERRORS, self.shared.q(_OFF_ERRORS) + 1)
            return False

    def send_sync(self, due: float) -> None:
        self.count += 1
        sh = self.shared
        sh.sent_sync(self.count, time.monotonic(), due)     # the count before the frame reaches anyone
        self._send(_SYNC)
        now = time.monotonic()                              # its time: once the bus took it (as the loop had it)
        sh.set_time(self.count, now)
        if now - due > sh.d(_OFF_LATE):
            sh.set_d(_OFF_LATE, now - due)
        if self.last_sync and now - self.last_sync > sh.d(_OFF_GAP):
            sh.set_d(_OFF_GAP, now - self.last_sync)
        self.last_sync = now
        # the next slot: the one after this, or after now when this one went out more than a period late
        self.n = max(self.n + 1, int((now - self.t0) / self.period) + 1)
        sh.set_d(_OFF_DUE, self.sync_due())
        self.fallback_due = due + self.fallback

    def repeat(self) -> None:
        """The fallback of the last SYNC: the last RPDOs again when the master has answered neither this SYNC nor
        the one before (it stalls: a master only late with its commands is never overtaken by old ones, and the
        drives go at most one SYNC without an RPDO)."""
        self.fallback_due = float("inf")
        sh = self.shared
        if sh.q(_OFF_ANSWERED) >= self.count - 1:
            return
        frames = sh.read_frames()
        if not frames:
            return
        for cob, data in frames:
            self._send(can.Message(arbitration_id=cob, is_extended_id=False, data=data))
        sh.set_q(_OFF_REPEATS, sh.q(_OFF_REPEATS) + 1)

    def beat(self, now: float) -> None:
        self.hb_due += self.setup.heartbeat_s
        if self.hb_due <= now:
            self.hb_due = now + self.setup.heartbeat_s
        if self._send(self.hb_msg):
            self.shared.set_q(_OFF_HB, self.shared.q(_OFF_HB) + 1)

    def drain(self) -> None:
        """Frames the own handle received (interfaces that deliver everything): dropped, a few at a time."""
        for _ in range(64):
            try:
                if self.bus.recv(0.0) is None:
                    return
            except (can.CanError, OSError, ValueError):
                return

    def command(self, line: str) -> None:
        words = line.split()
        if not words:
            return
        op = words[0]
        if op == "sync":                       # sync T0: SYNCs from T0 on
            self.t0, self.n, self.sync_on = float(words[1]), 0, True
            self.shared.set_d(_OFF_DUE, self.t0)
        elif op == "nosync":
            self.sync_on, self.fallback_due = False, float("inf")
        elif op == "hb":                       # hb STATE: the heartbeat on (or its state changed)
            self.hb_msg = can.Message(arbitration_id=self.hb_msg.arbitration_id, is_extended_id=False,
                                      data=bytes([int(words[1])]))
            if not self.hb_on:
                self.hb_on, self.hb_due = True, time.monotonic()
        elif op == "nohb":
            self.hb_on, self.hb_due = False, float("inf")
        elif op == "exit":
            self.running = False
        self.ack(f"ack {op}")


# ----------------------------------------------------------------- the master's side
@dataclass
class ProducerStats:
    """What the producer did: SYNCs sent, the RPDO repeats (SYNCs the master did not answer in time), heartbeats,
    sends the bus refused, its worst SYNC lateness against the schedule and its longest SYNC interval (s)."""

    syncs: int = 0
    repeats: int = 0
    heartbeats: int = 0
    send_errors: int = 0
    worst_lateness_s: float = 0.0
    longest_interval_s: float = 0.0


class CyclicProducer:
    """The master's side of a producer of ``kind`` (:class:`ProducerKind`: process or thread) for ``setup``.

    :meth:`start` starts it (a one-line :class:`ProducerError` when it cannot open the bus or does not answer
    within ``start_timeout`` s; :meth:`spawn` starts the process early, so that it gets ready while the caller
    does other work); then :meth:`heartbeat`, :meth:`start_sync`, :meth:`publish`,
    :meth:`stop_sync`, and :meth:`close`.  :attr:`conditions` says what it obtained (scheduling, CPUs).
    """

    def __init__(self, kind: ProducerKind | str, setup: ProducerSetup, start_timeout: float = 60.0):
        self.kind = ProducerKind(kind)
        if self.kind is ProducerKind.LOOP:
            raise ValueError("the loop produces its own SYNC: no CyclicProducer for it")
        self.setup = setup
        self.start_timeout = start_timeout
        self.conditions = ""
        self._proc: subprocess.Popen | None = None
        self._shm_path: str | None = None
        self._closed = False
        self._thread: threading.Thread | None = None
        self._cmds: queue.Queue[str] = queue.Queue()
        self._acks: queue.Queue[str] = queue.Queue()
        self._file: Any = None
        self._mmap: mmap.mmap | None = None
        self.shared = _Shared(bytearray(SHARED_BYTES))
        self.started = False
        self.syncing = False
        #: the figures when it was closed
        self.stats_at_close: ProducerStats | None = None

    # ------------------------------------------------------------ life
    def spawn(self) -> None:
        """Start the process (a thread: nothing yet); :meth:`start` then waits for it to be ready."""
        if self.kind is ProducerKind.PROCESS and self._proc is None:
            self._spawn_process()

    def start(self) -> None:
        if self.started:
            return
        if self.kind is ProducerKind.PROCESS:
            self.spawn()
            self._wait_ready()
        else:
            self._start_thread()
        self.started = True

    def _start_thread(self) -> None:
        try:
            bus = can.Bus(**self.setup.bus)
        except Exception as e:  # noqa: BLE001 - any failure to open is one line
            raise ProducerError(f"SYNC producer (thread): cannot open its bus handle ({_shown(self.setup.bus)}): "
                                f"{type(e).__name__}: {e}") from None

        def commands(timeout: float) -> list[str]:
            out = []
            try:
                out.append(self._cmds.get(timeout=timeout) if timeout > 0 else self._cmds.get_nowait())
                while True:
                    out.append(self._cmds.get_nowait())
            except queue.Empty:
                return out

        prod = _Producer(bus, self.shared, self.setup, commands, self._acks.put)

        def run() -> None:
            try:
                prod.run()
            finally:
                bus.shutdown()

        self._thread = threading.Thread(target=run, name="sync-producer", daemon=True)
        self._thread.start()
        self.conditions = "a thread of the master's process"

    def _spawn_process(self) -> None:
        fd, path = tempfile.mkstemp(prefix="fivebar-producer-", dir="/dev/shm" if os.path.isdir("/dev/shm") else None)
        try:
            os.ftruncate(fd, SHARED_BYTES)
            self._mmap = mmap.mmap(fd, SHARED_BYTES)
        finally:
            os.close(fd)
        self._shm_path = path
        self.shared = _Shared(self._mmap)
        args = {**asdict(self.setup), "shared": path}
        env = dict(os.environ)
        here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        env["PYTHONPATH"] = here + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        try:
            self._proc = subprocess.Popen([sys.executable, "-m", "drivers.producer", json.dumps(args)],
                                          stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, bufsize=1,
                                          env=env, close_fds=True)
        except OSError as e:
            self._unlink()
            raise ProducerError(f"SYNC producer (process): cannot start it: {e}") from None
        self._spawned = time.monotonic()
        threading.Thread(target=self._read_acks, name="producer-acks", daemon=True).start()

    def _unlink(self) -> None:
        path, self._shm_path = self._shm_path, None
        if path:
            try:
                os.unlink(path)
            except OSError:
                pass

    def _wait_ready(self) -> None:
        try:
            line = self._ack(self.start_timeout, "ready")
        except ProducerError:
            self.started = True        # close() ends the process
            self.close()
            raise
        finally:
            self._unlink()             # mapped by both: the name is no longer needed
        self.conditions = line.partition(" ")[2]

    def _read_acks(self) -> None:
        proc = self._proc
        if proc is None or proc.stdout is None:
            return
        for line in proc.stdout:
            self._acks.put(line.strip())
        self._acks.put("gone")

    def _ack(self, timeout: float, want: str) -> str:
        end = time.monotonic() + timeout
        while True:
            try:
                line = self._acks.get(timeout=max(0.0, end - time.monotonic()))
            except queue.Empty:
                raise ProducerError(f"SYNC producer ({self.kind.value}): no answer to '{want}' within "
                                    f"{timeout:g} s") from None
            if line.startswith("error"):
                raise ProducerError(f"SYNC producer ({self.kind.value}): {line.partition(' ')[2]}")
            if line == "gone":
                raise ProducerError(f"SYNC producer ({self.kind.value}): the process ended")
            if line.split()[:2] in ([want], ["ack", want]) or line.startswith(want + " "):
                return line

    def _send(self, line: str, wait: bool = True) -> None:
        if not self.started:
            return
        op = line.split()[0]
        if self._proc is not None:
            if self._proc.stdin is None or self._proc.poll() is not None:
                raise ProducerError(f"SYNC producer (process): ended (status {self._proc.returncode})")
            try:
                self._proc.stdin.write(line + "\n")
                self._proc.stdin.flush()
            except (BrokenPipeError, OSError) as e:
                raise ProducerError(f"SYNC producer (process): cannot reach it ({e})") from None
        else:
            self._cmds.put(line)
        if wait:
            self._ack(5.0, op)

    @property
    def alive(self) -> bool:
        if self._proc is not None:
            return self._proc.poll() is None
        return self._thread is not None and self._thread.is_alive()

    def close(self) -> None:
        """Stop everything it sends and end it (also a process spawned but never started)."""
        if self._closed or (not self.started and self._proc is None):
            return
        self._closed = True
        self.started = True
        try:
            self._send("exit", wait=False)
        except ProducerError:
            pass
        self.started = self.syncing = False
        if self._proc is not None:
            try:
                if self._proc.stdin is not None:
                    self._proc.stdin.close()
                self._proc.wait(5.0)
            except (subprocess.TimeoutExpired, OSError):
                self._proc.kill()
                self._proc.wait()
        if self._thread is not None:
            self._thread.join(5.0)
        self._unlink()
        self.stats_at_close = self.stats()
        if self._mmap is not None:
            self.shared = _Shared(bytearray(self._mmap))      # the figures stay readable
            self._mmap.close()
            self._mmap = None

    # ------------------------------------------------------------ what it sends
    def heartbeat(self, on: bool, state: int = NmtState.OPERATIONAL) -> None:
        """The master heartbeat on (with NMT ``state``) or off."""
        self._send(f"hb {int(state)}" if on else "nohb")

    def start_sync(self, first_due: float) -> None:
        """SYNCs every period from ``first_due`` (monotonic s) on."""
        self._send(f"sync {first_due!r}")
        self.syncing = True

    def stop_sync(self) -> None:
        """No more SYNCs (nor RPDO repeats) once this returns."""
        if self.syncing:
            self._send("nosync")
        self.syncing = False

    def publish(self, frames: Sequence[tuple[int, bytes]], answered: int) -> None:
        """The synchronous RPDOs the master sends now for SYNC number ``answered`` (the ones repeated later)."""
        self.shared.write_frames(frames[:MAX_FRAMES], answered)

    def sync_count(self) -> int:
        """SYNCs sent so far."""
        return self.shared.q(_OFF_COUNT)

    def sync_time(self, n: int) -> float:
        """When SYNC number ``n`` (one of the last 64) went out (monotonic s)."""
        return self.shared.time_of(n)

    def sync_slot(self, n: int) -> float:
        """The slot SYNC number ``n`` (one of the last 64) was due in (monotonic s): a late producer sends once and
        goes on at the next slot, so SYNC numbers and slots part after a late one."""
        return self.shared.slot_of(n)

    def next_due(self) -> float:
        """When the next SYNC is due (monotonic s)."""
        return self.shared.d(_OFF_DUE)

    def stats(self) -> ProducerStats:
        sh = self.shared
        return ProducerStats(sh.q(_OFF_COUNT), sh.q(_OFF_REPEATS), sh.q(_OFF_HB), sh.q(_OFF_ERRORS),
                             sh.d(_OFF_LATE), sh.d(_OFF_GAP))


def _shown(kw: dict[str, Any]) -> str:
    return ", ".join(f"{k}={v}" for k, v in kw.items() if k not in ("receive", "can_filters"))


# ----------------------------------------------------------------- the process
_PR_SET_PDEATHSIG = 1


def _realtime(priority: int, cpus: Sequence[int]) -> str:
    """SCHED_FIFO, CPU affinity, locked memory where permitted; what was obtained (one line)."""
    got = []
    if cpus and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, set(cpus))
        except OSError:
            pass
    if hasattr(os, "sched_getaffinity"):
        got.append("CPUs " + ",".join(map(str, sorted(os.sched_getaffinity(0)))))
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        got.insert(0, f"SCHED_FIFO {priority}")
    except (OSError, AttributeError) as e:
        got.insert(0, f"SCHED_OTHER (SCHED_FIFO not granted: {getattr(e, 'strerror', None) or e})")
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, 15, 0, 0, 0)
        if libc.mlockall(3) == 0:
            got.append("memory locked")
    except (OSError, AttributeError):
        pass
    return ", ".join(got)


def _stdin_commands(buf: list[str]) -> Callable[[float], list[str]]:
    fd = sys.stdin.fileno()
    pending = [""]

    def commands(timeout: float) -> list[str]:
        ready, _, _ = select.select([fd], [], [], timeout)
        if not ready:
            return []
        chunk = os.read(fd, 4096).decode()
        if not chunk:
            return ["exit"]                   # the master's process is gone
        pending[0] += chunk
        *lines, pending[0] = pending[0].split("\n")
        return lines
    return commands


def _open_own_bus(kw: dict[str, Any]) -> can.BusABC:
    """The producer's handle: it sends only (the local bus is told so; other interfaces get a filter that passes
    nothing, in the kernel or the adapter where they have one; the rest is drained)."""
    kw = dict(kw)
    if kw.get("interface") == "local":
        kw["receive"] = False
    elif kw.get("interface") != "virtual":
        kw.setdefault("can_filters", [{"can_id": 0x1FFFFFFF, "can_mask": 0x1FFFFFFF, "extended": True}])
    return can.Bus(**kw)


def _group_signals_ignored() -> None:
    """SIGINT and SIGTERM sent to the master's whole process group (a terminal's Ctrl-C, ``kill -- -PGID``) are the
    master's to handle: it stops its run safely, which needs this process's SYNCs until its end, and then tells it
    to exit.  A SIGTERM after the parent is gone (``PR_SET_PDEATHSIG``) ends it."""
    parent = os.getppid()

    def on_term(signum: int, frame: object) -> None:
        if os.getppid() != parent:
            raise SystemExit(0)

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, on_term)


def main(argv: Sequence[str] | None = None) -> int:
    _group_signals_ignored()
    args = json.loads((argv or sys.argv[1:])[0])
    shared_path = args.pop("shared")
    args["cpus"] = tuple(args.get("cpus") or ())
    setup = ProducerSetup(**args)
    out = sys.stdout

    def ack(line: str) -> None:
        out.write(line + "\n")
        out.flush()

    try:
        bus = _open_own_bus(setup.bus)
    except Exception as e:  # noqa: BLE001 - any failure to open is one line
        ack(f"error cannot open its bus handle ({_shown(setup.bus)}): {type(e).__name__}: {' '.join(str(e).split())}")
        return 2
    with open(shared_path, "r+b") as f:
        mm = mmap.mmap(f.fileno(), SHARED_BYTES)
    conditions = _realtime(setup.priority, setup.cpus)
    gc.collect()
    gc.disable()
    ack(f"ready {conditions}")
    try:
        _Producer(bus, _Shared(mm), setup, _stdin_commands([]), ack).run()
    except (BrokenPipeError, KeyboardInterrupt, SystemExit):
        pass
    finally:
        bus.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
