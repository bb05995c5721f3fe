"""The clocks the master's timers read: the wall clock, or the SYNC clock of a lockstep run.

Every timeout, supervision window and saturation timer of the master takes its
``now`` from one clock object:

* :class:`WallClock` -- :func:`time.monotonic` seconds: the real bus, real time;
* :class:`SyncClock` -- the *run clock* of a lockstep run: the SYNCs the master has
  sent times the cycle period, ``now() = (syncs - 1) * period`` (s; 0 before the
  first SYNC), i.e. the run time of the last SYNC sent.  The plant advances one
  period per SYNC, so a timer on this clock expires at the same SYNC however
  long the machine took to get there: the same seed and faults give the same
  stop every time.

:data:`CLOCK_EPS` absorbs the rounding of sums of periods when comparing an
elapsed time on the SYNC clock with a limit.
"""
from __future__ import annotations

import time
from typing import Protocol

__all__ = ["Clock", "WallClock", "SyncClock", "CLOCK_EPS", "WALL"]

#: tolerance of comparisons of elapsed run time with a limit (s): sums of periods round
CLOCK_EPS = 1e-9


class Clock(Protocol):
    """What the timers read: ``now()`` in seconds; ``counts_syncs`` tells the SYNC clock apart."""

    counts_syncs: bool

    def now(self) -> float: ...


class WallClock:
    """:func:`time.monotonic` (s)."""

    counts_syncs = False

    def now(self) -> float:
        return time.monotonic()

    def __repr__(self) -> str:
        return "WallClock()"


#: the wall clock (stateless: one instance serves everyone)
WALL = WallClock()


class _Counter(Protocol):
    count: int


class SyncClock:
    """Run time counted in SYNC periods: ``(source.count - 1) * period`` (s), 0 before the first SYNC.

    ``source``: anything with a ``count`` of SYNCs sent or received (the master's
    :class:`~drivers.sync.SyncProducer`); ``period``: the cycle period (s).
    """

    counts_syncs = True

    def __init__(self, source: _Counter, period: float):
        if not period > 0:
            raise ValueError(f"SYNC clock period {period!r} s must be > 0")
        self.source = source
        self.period = float(period)

    @property
    def syncs(self) -> int:
        return int(self.source.count)

    def now(self) -> float:
        return round(max(self.syncs - 1, 0) * self.period, 9)

    def __repr__(self) -> str:
        return f"SyncClock(period={self.period:g}, syncs={self.syncs})"
