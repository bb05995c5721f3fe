"""What the suite allows for when it runs inside the emulated VM of ``vcan_tests/vm/run`` (``FIVEBAR_VM=1``).

The VM is a TCG emulator: Python runs about 20x slower in it than on the host, and a virtual CPU can
stand still for a second or more while the other runs on (on 2026-12-21 the master's kernel-timed
heartbeat stopped for 0.84 s and its SYNCs for 1.66 s while the plant on the other CPU ran on time).
Those are conditions of the emulator, not of the harness: a real machine's wall-clock supervision is
tested on the host.  Every wall-clock allowance the bus tests make for the VM comes from here.
"""
from __future__ import annotations

import contextlib
import math
import os
from collections.abc import Iterator

#: running inside the emulated VM
EMULATED = bool(os.environ.get("FIVEBAR_VM"))

#: how long a virtual CPU of the emulator may stand still (s): the longest seen, with margin; 0 on the host
STALL_S = 4.0 if EMULATED else 0.0

#: how much slower Python runs in the emulator than on the host (start-up timeouts are scaled by it)
SLOWDOWN = 20.0 if EMULATED else 1.0


def consumer_ms(default_ms: int | None = None) -> int | None:
    """Heartbeat consumer time (ms) for a real-time run: ``default_ms`` on the host, the stall in the VM."""
    return int(STALL_S * 1000) if EMULATED else default_ms


def transition_ms(host_ms: int | None = None) -> int | None:
    """``[bus] transition_timeout_ms`` for a run against drives in another process: ``host_ms`` on the host (None:
    the harness's default); in the VM the default 500 ms and one stall of the drive's virtual CPU (a drive
    written in Python, starved beside a CPU hog, answered a transition after more than 0.5 s there)."""
    return int(500 + STALL_S * 1000) if EMULATED else host_ms


def late_rpdo_limit(rate_hz: float) -> int | None:
    """The drives' late-RPDO limit (RPDOs in a row after the sync window) for a real-time run at ``rate_hz``:
    None (the plant's default) on the host; in the VM as many periods as a stall lasts."""
    return math.ceil(STALL_S * rate_hz) if EMULATED else None


def missing_cycles(rate_hz: float, host_cycles: int) -> int:
    """How many cycles in a row a real-time run at ``rate_hz`` may go without usable feedback
    (``--max-missing-cycles``): ``host_cycles`` on the host; in the VM one stall of the loop's virtual CPU more."""
    return host_cycles + math.ceil(STALL_S * rate_hz) if EMULATED else host_cycles


def timeout_s(host_s: float) -> float:
    """A start-up or answer timeout (s): ``host_s`` on the host, scaled by the emulator's slowdown in the VM."""
    return host_s * SLOWDOWN if EMULATED else host_s


def answer_timeout_s(host_s: float) -> float:
    """How long to wait for a device's answer (s): ``host_s`` on the host; in the VM one stall longer."""
    return host_s + STALL_S


def outlast_s(consumer_ms: int, host_s: float) -> float:
    """How long to watch for a heartbeat consumer time of ``consumer_ms`` to run out (s): ``host_s`` (longer than
    it) on the host; in the VM at least the consumer time and one stall."""
    return max(host_s, consumer_ms / 1000 + STALL_S)


def window_us(host_us: int) -> int:
    """A time window a frame sent at once must fall inside (us): ``host_us`` on the host, in the VM one stall
    longer."""
    return host_us + int(STALL_S * 1e6)


#: SCHED_FIFO priority of the test's fake devices in the VM (None on the host): above the real-time run's (the
#: loop 80, its SYNC producer 85), as drives are hardware of their own that a master's process never takes the
#: CPU from; under emulation a fake drive beside a real-time run made no progress for 10 s (statusword unchanged
#: while the master sent its controlword)
DEVICE_PRIORITY = 90 if EMULATED else None


@contextlib.contextmanager
def device_threads() -> Iterator[None]:
    """Threads started inside the block (a fake device's receive and heartbeat threads) get SCHED_FIFO at
    :data:`DEVICE_PRIORITY` in the VM (they inherit the starting thread's policy); the calling thread gets its
    own back after.  Nothing on the host."""
    if DEVICE_PRIORITY is None:
        yield
        return
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(DEVICE_PRIORITY))
    try:
        yield
    finally:
        os.sched_setscheduler(0, policy, param)
