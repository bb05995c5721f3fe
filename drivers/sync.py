"""The SYNC producer: one prebuilt frame per counter value, sent with ``bus.send`` from the control loop.

Or, in a real-time run with a producer of its own (:mod:`drivers.producer`), followed: :meth:`SyncProducer.follow`
hands the SYNC to that producer, and the cycle's "send" becomes a wait for its next SYNC
(:meth:`drivers.cyclic_io.CyclicIO.send_sync`); :attr:`SyncProducer.count` is then the producer's count.

All harness timestamps use :func:`time.monotonic` (seconds).
"""
from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import can

from .objects import SYNC_COB_ID


class SyncProducer:
    """Sends the SYNC object (COB-ID 0x080) when the loop calls :meth:`send`.

    ``counter_overflow`` 0: SYNC without data.  2-240: SYNC with a 1-byte
    counter running 1..overflow (CiA 301; devices then need 0x1019 set alike).
    """

    def __init__(self, bus: can.BusABC, cob_id: int = SYNC_COB_ID, counter_overflow: int = 0):
        if counter_overflow and not 2 <= counter_overflow <= 240:
            raise ValueError(f"SYNC counter overflow {counter_overflow}: must be 0 or 2..240")
        self.bus = bus
        self.cob_id = cob_id
        self.counter_overflow = counter_overflow
        if counter_overflow:
            self._msgs = [can.Message(arbitration_id=cob_id, is_extended_id=False, data=bytes([c]))
                          for c in range(1, counter_overflow + 1)]
        else:
            self._msgs = [can.Message(arbitration_id=cob_id, is_extended_id=False, data=b"")]
        self._next = 0
        #: number of SYNCs sent
        self.count = 0
        #: called with the number (1-based) of each SYNC just before it goes out (the lockstep heartbeat)
        self.before_send: list[Callable[[int], None]] = []
        #: the producer that sends the SYNC instead (:class:`drivers.producer.CyclicProducer`), or None
        self.external: Any = None

    def follow(self, producer: Any) -> None:
        """From now on ``producer`` sends the SYNC (None: this one again); :attr:`count` follows its count."""
        self.external = producer

    @property
    def counter(self) -> int | None:
        """Counter value of the last SYNC sent (``None`` without counter or before the first)."""
        if not self.counter_overflow or self.count == 0:
            return None
        return (self.count - 1) % self.counter_overflow + 1

    def send(self) -> float:
        """Send one SYNC; returns ``time.monotonic()`` taken just after ``bus.send`` returned (s)."""
        msg = self._msgs[self._next]
        for hook in self.before_send:
            hook(self.count + 1)
        self.bus.send(msg)
        t = time.monotonic()
        self._next = (self._next + 1) % len(self._msgs)
        self.count += 1
        return t
