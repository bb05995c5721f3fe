"""Wall-clock pacing for the loop against an external bus: absolute schedule, sleep then spin.

The k-th cycle is due at t0 + k*P on ``time.monotonic``'s clock and is
never rescheduled after an overrun (a late cycle is late against its own slot,
so the timing statistics carry no coordinated omission).  Inside the loop the
garbage collector is frozen and disabled; SCHED_FIFO, mlockall and CPU
affinity are requested when the process is permitted, and what was obtained
is reported.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from fivebar_hil.machine.blas import one_blas_thread


@dataclass
class RealtimeConditions:
    """What the process obtained (reported by ``run`` and ``timing``)."""

    policy: str = "SCHED_OTHER"
    priority: int = 0
    affinity: list[int] = field(default_factory=list)
    mlockall: bool = False
    gc_frozen: bool = False
    notes: list[str] = field(default_factory=list)
    switch_interval: float = 0.0
    #: native IDs of the process's other threads given SCHED_FIFO one priority below (the embedded plant's)
    other_threads: list[int] = field(default_factory=list)
    #: the CPUs the thread could use before it was pinned (restored by :func:`leave_realtime`)
    previous_affinity: list[int] = field(default_factory=list)
    #: the BLAS libraries held at one thread for the loop (:mod:`.blas`), released by :func:`leave_realtime`
    blas: Any = None

    def as_dict(self) -> dict:
        return {"policy": self.policy, "priority": self.priority, "affinity": self.affinity,
                "mlockall": self.mlockall, "gc_frozen": self.gc_frozen, "notes": self.notes,
                "switch_interval_s": SWITCH_INTERVAL_S if self.gc_frozen else None}


MCL_CURRENT, MCL_FUTURE = 1, 2
#: interpreter thread switch interval inside the real-time loop (s)
SWITCH_INTERVAL_S = 5e-5


def enter_realtime(priority: int = 80, cpu: int | None = None, lock_memory: bool = True) -> RealtimeConditions:
    """Ask for SCHED_FIFO at ``priority``, pin to ``cpu`` (default: the last CPU), lock memory, freeze the GC."""
    rc = RealtimeConditions()
    if hasattr(os, "sched_setaffinity"):
        _pin(rc, cpu)
    if hasattr(os, "sched_setscheduler"):
        _ask_fifo(rc, priority)
    if lock_memory:
        _lock_memory(rc)
    if gc.isenabled():
        # a full collection holds the interpreter (in a large process, for longer than a heartbeat
        # consumer time): a caller with heartbeats going does it before they start (:func:`collect_now`)
        gc.collect()
    gc.freeze()
    gc.disable()
    rc.gc_frozen = True
    # the loop shares the interpreter with the bus threads (and the embedded plant): a thread that
    # wakes up waits for the GIL up to the switch interval (5 ms by default) -- make that 50 us
    rc.switch_interval = sys.getswitchinterval()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    # the estimator's small products must not wake BLAS threads that then spin beside the loop
    rc.blas = one_blas_thread()
    rc.blas.__enter__()
    return rc


def _pin(rc: RealtimeConditions, cpu: int | None) -> None:
    """Pin the calling thread to ``cpu`` (default: the last CPU it may use); the CPUs before and after in ``rc``."""
    try:
        cpus = sorted(os.sched_getaffinity(0))
        rc.previous_affinity = cpus
        target = cpus[-1] if cpu is None else cpu       # see loop_cpu()
        os.sched_setaffinity(0, {target})
    except (OSError, ValueError) as e:
        rc.notes.append(f"CPU affinity not set: {e}")
    rc.affinity = sorted(os.sched_getaffinity(0))


def _ask_fifo(rc: RealtimeConditions, priority: int) -> None:
    """Ask for SCHED_FIFO at ``priority``; the policy and priority obtained in ``rc``.  Granted, the process's
    other threads (the embedded plant answering SYNC, its heartbeats) get SCHED_FIFO one below too, so that they
    do not lose their CPU to the machine's other processes either (they block between frames, so they never
    hold a CPU)."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, PermissionError) as e:
        rc.notes.append(f"SCHED_FIFO not granted: {e.strerror or e}")
    pol = os.sched_getscheduler(0)
    rc.policy = {os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_RR: "SCHED_RR"}.get(pol, "SCHED_OTHER")
    rc.priority = os.sched_getparam(0).sched_priority
    if rc.policy != "SCHED_FIFO":
        return
    me = threading.get_native_id()
    for t in threading.enumerate():
        tid = t.native_id
        if tid is None or tid == me:
            continue
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(max(1, priority - 10)))
            rc.other_threads.append(tid)
        except OSError:
            pass


def _lock_memory(rc: RealtimeConditions) -> None:
    """mlockall (current and future pages); whether it was granted, or why not, in ``rc``."""
    libc_name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(libc_name, use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            rc.mlockall = True
        else:
            rc.notes.append(f"mlockall refused: {os.strerror(ctypes.get_errno())}")
    except OSError as e:
        rc.notes.append(f"mlockall unavailable: {e}")


def cpu_times() -> tuple[float, float] | None:
    """(steal, total) CPU time of all CPUs since boot (s), from psutil; None where the kernel reports no steal.

    Steal is the time a hypervisor ran something else while this machine's virtual CPUs
    had work: a thread that was due then ran late whatever its priority."""
    import psutil

    t = psutil.cpu_times()
    steal = getattr(t, "steal", None)
    if steal is None:
        return None
    busy = sum(getattr(t, f, 0.0) for f in ("user", "nice", "system", "idle", "iowait", "irq", "softirq"))
    return steal, busy + steal


def steal_fraction(before: tuple[float, float] | None, after: tuple[float, float] | None) -> float | None:
    """The share of the CPUs' time stolen by the hypervisor between two :func:`cpu_times` (None if unknown)."""
    if before is None or after is None or after[1] <= before[1]:
        return None
    return max(0.0, min(1.0, (after[0] - before[0]) / (after[1] - before[1])))


def loop_cpu() -> int | None:
    """The CPU :func:`enter_realtime` pins the loop to by default (the last this process may use), or None."""
    if not hasattr(os, "sched_getaffinity"):
        return None
    return sorted(os.sched_getaffinity(0))[-1]


def other_cpus() -> list[int]:
    """The CPUs this process may use besides the loop's (:func:`loop_cpu`): where the rest of the harness
    (the plant process) goes; empty on a single CPU or where the affinity is unknown."""
    loop = loop_cpu()
    if loop is None:
        return []
    return [c for c in sorted(os.sched_getaffinity(0)) if c != loop]


def spare_cpu() -> bool:
    """True when the loop, pinned to its CPU, leaves another to the rest (:func:`other_cpus`).

    A loop that polls the bus without sleeping (``[bus] busy_wait_us``) needs that: on a single CPU it
    would hold the CPU the frames' sender needs."""
    if loop_cpu() is None:                # affinity unknown: the loop is not pinned, count the CPUs
        return (os.cpu_count() or 1) > 1
    return bool(other_cpus())


def collect_now() -> None:
    """Collect the garbage and stop the collector until :func:`leave_realtime` (or :func:`resume_collection`).

    Call it before the devices' start-up, while nothing on the bus depends on this
    process's threads: a full collection holds the interpreter for as long as it takes
    (hundreds of ms in a large process), which must not happen once heartbeats are
    produced and consumed.  :func:`enter_realtime` then only freezes what is there.
    """
    gc.collect()
    gc.disable()


def resume_collection() -> None:
    """The collector back on (after :func:`collect_now`, when the real-time loop did not run)."""
    gc.enable()


def realtime_threads(priority: int = 70) -> str:
    """SCHED_FIFO at ``priority`` for every thread of the process (a simulator answering SYNC); what was obtained."""
    if not hasattr(os, "sched_setscheduler"):
        return "SCHED_OTHER (no sched_setscheduler)"
    done = 0
    for t in threading.enumerate():
        if t.native_id is None:
            continue
        try:
            os.sched_setscheduler(t.native_id, os.SCHED_FIFO, os.sched_param(priority))
            done += 1
        except OSError as e:
            return f"SCHED_OTHER (SCHED_FIFO not granted: {e.strerror or e})"
    return f"SCHED_FIFO priority {priority} ({done} threads)"


def leave_realtime(rc: RealtimeConditions) -> None:
    """Back to normal scheduling, the CPUs of before and garbage collection (memory stays locked until exit)."""
    if rc.gc_frozen:
        gc.enable()
        gc.unfreeze()
    if rc.switch_interval:
        sys.setswitchinterval(rc.switch_interval)
    if rc.blas is not None:
        rc.blas.__exit__(None, None, None)
        rc.blas = None
    if rc.previous_affinity and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, rc.previous_affinity)
        except OSError:
            pass
    if rc.policy != "SCHED_OTHER" and hasattr(os, "sched_setscheduler"):
        for tid in [0, *rc.other_threads]:
            try:
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
            except OSError:
                pass


class Pacer:
    """Absolute schedule t0 + k*P; ``wait(k)`` sleeps until shortly before slot k, then spins.

    ``spin_s`` is the final stretch spent spinning (sleep wake-up jitter is
    typically 50-100 us on a general-purpose kernel).  The spin keeps the GIL:
    just before a SYNC the bus threads of the process have nothing to do (the
    plant, if embedded, finished its step of the previous cycle long before),
    and giving the GIL away would cost up to a switch interval to get it back.
    """

    def __init__(self, period: float, spin_s: float = 150e-6, t0: float | None = None):
        self.period = period
        self.spin_s = spin_s
        self.t0 = time.monotonic() + period if t0 is None else t0

    def due(self, k: int) -> float:
        return self.t0 + k * self.period

    def wait(self, k: int, idle=None) -> float:
        """Block until slot k is due; returns the lateness (s, >= 0 when on time or late).

        ``idle(until)``, if given, is called instead of sleeping (e.g. to serve the bus until then).
        """
        due = self.t0 + k * self.period
        now = time.monotonic()
        rest = due - now - self.spin_s
        if rest > 0:
            if idle is not None:
                idle(now + rest)
            else:
                time.sleep(rest)
        while True:
            now = time.monotonic()
            if now >= due:
                return now - due
