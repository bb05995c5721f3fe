"""A child process that never outlives the process that started it, whatever kills the parent.

Two independent means, either enough:

* a **pipe**: the parent keeps the write end (it is not inherited by any other child), the child gets the read
  end and a thread of its own blocks on it; the kernel closes the parent's end however the parent ends (exit,
  crash, SIGKILL), and the read returns end-of-file;
* **PR_SET_PDEATHSIG** (Linux): the kernel sends the child SIGTERM when the parent's thread that started it
  ends.  The child sets it itself at start-up and then checks that its parent is still the one it was given (a
  parent that died before that is seen too).

Either way the child runs its ``on_parent_gone`` (the plant: stop, remove the run's temporary folder) and
exits.  :class:`Lifeline` is the parent's side, :func:`watch_parent` the child's.
"""
from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
from collections.abc import Callable

#: prctl option: the signal a child gets when its parent dies (linux/prctl.h)
PR_SET_PDEATHSIG = 1


class Lifeline:
    """The parent's side: a pipe whose read end the child inherits (``fd``: pass it in ``pass_fds``)."""

    def __init__(self) -> None:
        self.fd, self._write = os.pipe()           # both non-inheritable; the child gets ``fd`` by pass_fds
        self.parent_pid = os.getpid()

    def child_args(self) -> list[str]:
        """The child's options that name its lifeline (``--lifeline FD:PID``)."""
        return ["--lifeline", f"{self.fd}:{self.parent_pid}"]

    def started(self) -> None:
        """The child has its copy of the read end: the parent's is closed (only the write end stays here)."""
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1

    def close(self) -> None:
        """The parent lets go: the child sees end-of-file (as when the parent dies)."""
        self.started()
        if self._write >= 0:
            os.close(self._write)
            self._write = -1


def parse_lifeline(text: str) -> tuple[int, int]:
    """``FD:PID`` of ``--lifeline`` (ValueError for anything else)."""
    fd, _, pid = text.partition(":")
    return int(fd), int(pid)


def _set_pdeathsig(sig: int) -> bool:
    """Ask the kernel for ``sig`` when the parent dies (Linux); False where prctl is not to be had."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def watch_parent(fd: int, parent_pid: int, on_parent_gone: Callable[[], None]) -> None:
    """The child's side: call ``on_parent_gone`` (from a thread) once the parent is gone.

    ``fd``: the lifeline's read end; ``parent_pid``: the parent as the child was told it.  SIGTERM arrives too
    (PR_SET_PDEATHSIG): the child's own SIGTERM handling applies to it.
    """
    _set_pdeathsig(signal.SIGTERM)
    if os.getppid() != parent_pid:        # the parent died before the request took effect
        on_parent_gone()
        return

    def wait() -> None:
        try:
            while os.read(fd, 64):
                pass
        except OSError:
            pass
        on_parent_gone()

    threading.Thread(target=wait, name="parent-lifeline", daemon=True).start()
