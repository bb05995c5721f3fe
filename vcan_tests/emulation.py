"""What the suite allows for when it runs inside the emulated VM of ``vcan_tests/vm/run`` (``FIVEBAR_VM=1``).

The VM is a TCG emulator: Python runs about 20x slower in it than on the host, and a virtual CPU can
stand still for a second or more while the other runs on (on 2026-12-21 the master's kernel-timed
heartbeat stopped for 0.84 s and its SYNCs for 1.66 s while the plant on the other CPU ran on time).
Those are conditions of the emulator, not of the harness: a real machine's wall-clock supervision is
tested on the host.  Every wall-clock allowance the bus tests make for the VM comes from here.
"""
from __future__ import annotations

import math
import os

#: running inside the emulated VM
EMULATED = bool(os.environ.get("FIVEBAR_VM"))

#: how long a virtual CPU of the emulator may stand still (s): the longest seen, with margin; 0 on the host
STALL_S = 4.0 if EMULATED else 0.0

#: how much slower Python runs in the emulator than on the host (start-up timeouts are scaled by it)
SLOWDOWN = 20.0 if EMULATED else 1.0


def consumer_ms(default_ms: int | None = None) -> int | None:
    """Heartbeat consumer time (ms) for a real-time run: ``default_ms`` on the host, the stall in the VM."""
    return int(STALL_S * 1000) if EMULATED else default_ms


def late_rpdo_limit(rate_hz: float) -> int | None:
    """The drives' late-RPDO limit (RPDOs in a row after the sync window) for a real-time run at ``rate_hz``:
    None (the plant's default) on the host; in the VM as many periods as a stall lasts."""
    return math.ceil(STALL_S * rate_hz) if EMULATED else None


def timeout_s(host_s: float) -> float:
    """A start-up or answer timeout (s): ``host_s`` on the host, scaled by the emulator's slowdown in the VM."""
    return host_s * SLOWDOWN if EMULATED else host_s


def answer_timeout_s(host_s: float) -> float:
    """How long to wait for a device's answer (s): ``host_s`` on the host; in the VM one stall longer."""
    return host_s + STALL_S
