"""Runs that share a machine: one real-time run at a time, and plant processes an older crash left behind.

* :class:`RealtimeLock`: a real-time run (``run --realtime``, ``timing``, a run against a bus) holds a lock on a
  file in the machine's temporary directory (``flock``: the kernel releases it however the holder ends).  A
  second real-time run is refused, naming the first (pid, start time, command); any other run started beside it
  is told on its first line that it will disturb it (:func:`active_realtime_run`).
* the plant registry: a plant process started by a run writes ``plant-<pid>.json`` (its pid, its parent's, when,
  its bus) into the user's registry folder and removes it when it ends; :func:`stale_plants` lists the ones whose
  parent is gone but which still run (named at the next start, so that nobody finds them by their CPU use).
"""
from __future__ import annotations

import errno
import fcntl
import json
import os
import shlex
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from fivebar_hil.errors import UserError

#: the lock file of the machine's real-time run (machine-wide: the CPUs are)
LOCK_NAME = "fivebar-hil-realtime.lock"


@dataclass(frozen=True)
class RunHolder:
    """Who holds the real-time lock: pid, start time (UTC, ISO 8601) and command line."""

    pid: int
    started: str
    command: str

    def __str__(self) -> str:
        return f"pid {self.pid}, started {self.started}: {self.command}"


def lock_path() -> Path:
    return Path(os.environ.get("FIVEBAR_HIL_LOCK_DIR") or tempfile.gettempdir()) / LOCK_NAME


def _holder(text: str) -> RunHolder | None:
    try:
        d = json.loads(text)
        return RunHolder(int(d["pid"]), str(d["started"]), str(d["command"]))
    except (ValueError, KeyError, TypeError):
        return None


def _utc_now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


class RealtimeLock:
    """The machine's real-time lock, taken by :meth:`acquire` (a UserError naming the holder when another run
    has it) and released by :meth:`release` or the end of the process."""

    def __init__(self, path: Path | None = None):
        self.path = path or lock_path()
        self._fd: int | None = None

    def acquire(self) -> None:
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as e:
            raise UserError(f"{self.path}: cannot open the real-time lock: {e.strerror}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            holder = _holder(os.pread(fd, 4096, 0).decode(errors="replace"))
            os.close(fd)
            if e.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise UserError(f"{self.path}: cannot lock: {e.strerror}") from None
            who = str(holder) if holder is not None else "another process"
            raise UserError(f"a real-time run is active ({who}); one real-time run at a time: wait for it or "
                            "stop it") from None
        try:
            os.fchmod(fd, 0o666)
        except OSError:
            pass                                   # another user's file: the lock works all the same
        text = json.dumps({"pid": os.getpid(), "started": _utc_now(), "command": shlex.join(sys.argv)})
        os.ftruncate(fd, 0)
        os.pwrite(fd, text.encode(), 0)
        self._fd = fd

    def release(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            os.ftruncate(fd, 0)
            os.close(fd)                           # closing releases the flock

    def __enter__(self) -> RealtimeLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def active_realtime_run(path: Path | None = None) -> RunHolder | None:
    """The real-time run that holds the lock now, None when there is none (never blocks, never takes it)."""
    p = path or lock_path()
    try:
        fd = os.open(p, os.O_RDONLY)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            return _holder(os.pread(fd, 4096, 0).decode(errors="replace")) or RunHolder(0, "?", "?")
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def note_realtime_run() -> None:
    """One line on stderr when a real-time run is active on this machine (this run will disturb its timing)."""
    holder = active_realtime_run()
    if holder is not None:
        print(f"note: a real-time run is active ({holder}): this run shares its CPUs and will disturb its timing",
              file=sys.stderr, flush=True)


# ---------------------------------------------------------------------- plant processes

def registry_dir() -> Path:
    """The user's folder of running plant processes (created on demand)."""
    base = os.environ.get("FIVEBAR_HIL_LOCK_DIR") or tempfile.gettempdir()
    d = Path(base) / f"fivebar-hil-plants-{os.getuid()}"
    d.mkdir(mode=0o700, exist_ok=True)
    return d


@dataclass(frozen=True)
class PlantEntry:
    pid: int
    parent: int
    started: str
    channel: str
    folder: str
    path: Path


def register_plant(parent: int, channel: str, folder: str) -> Path:
    """This process (a plant) in the registry; the file to remove when it ends."""
    path = registry_dir() / f"plant-{os.getpid()}.json"
    path.write_text(json.dumps({"pid": os.getpid(), "parent": parent, "started": _utc_now(), "channel": channel,
                                "folder": folder}))
    return path


def _alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def stale_plants() -> list[PlantEntry]:
    """Plant processes still running whose parent run is gone (a leftover file of a plant that ended is removed)."""
    out = []
    for f in sorted(registry_dir().glob("plant-*.json")):
        try:
            d = json.loads(f.read_text())
            e = PlantEntry(int(d["pid"]), int(d["parent"]), str(d["started"]), str(d["channel"]),
                           str(d.get("folder", "")), f)
        except (OSError, ValueError, KeyError, TypeError):
            continue
        if not _alive(e.pid):
            f.unlink(missing_ok=True)
        elif not _alive(e.parent):
            out.append(e)
    return out
