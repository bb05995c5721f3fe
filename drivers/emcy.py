"""EMCY consumer: records the devices' emergency messages (COB-ID 0x80 + node) with their meaning.

An EMCY frame is 8 bytes: error code (UNSIGNED16), error register 0x1001
(UNSIGNED8), 5 bytes manufacturer data.  A shorter frame is still recorded
(missing bytes read as zero) and flagged ``malformed``, since a device that
sends one is reporting *something*.  Error code 0x0000 ("error reset")
clears the node's active list.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import canopen

from .objects import EMCY_BASE, emcy_meaning


@dataclass(frozen=True)
class EmcyRecord:
    """One EMCY: ``time`` on :func:`time.monotonic` at reception (s), ``bus_time`` the frame's timestamp."""

    node: int
    code: int
    register: int
    data: bytes
    time: float
    bus_time: float
    meaning: str
    malformed: bool = False

    @property
    def is_reset(self) -> bool:
        """An "error reset / no error" message (code 0x00xx)."""
        return self.code & 0xFF00 == 0

    def __str__(self) -> str:
        extra = f", data {self.data.hex(' ')}" if any(self.data) else ""
        bad = " (malformed frame)" if self.malformed else ""
        return (f"node {self.node}: EMCY 0x{self.code:04X} {self.meaning}, "
                f"error register 0x{self.register:02X}{extra}{bad}")


class EmcyMonitor:
    """Subscribes the EMCY COB-IDs of ``nodes`` and keeps the records.

    :attr:`records` holds the latest ``maxlen`` records of all nodes;
    :meth:`active` the errors of a node since its last error reset.
    :attr:`event` is set on every non-reset EMCY (the owner clears it).
    """

    def __init__(self, network: canopen.Network, nodes: Iterable[int], maxlen: int = 1024):
        self.network = network
        self.nodes = list(nodes)
        self.records: deque[EmcyRecord] = deque(maxlen=maxlen)
        self._active: dict[int, list[EmcyRecord]] = {n: [] for n in self.nodes}
        self._callbacks: list[Callable[[EmcyRecord], None]] = []
        self._lock = threading.Lock()
        self.event = threading.Event()
        #: total records received (also those pushed out of :attr:`records`)
        self.count = 0
        self._subscribed = False

    def start(self) -> None:
        if not self._subscribed:
            for n in self.nodes:
                self.network.subscribe(EMCY_BASE + n, self._on_emcy)
            self._subscribed = True

    def stop(self) -> None:
        if self._subscribed:
            for n in self.nodes:
                try:
                    self.network.unsubscribe(EMCY_BASE + n, self._on_emcy)
                except (KeyError, ValueError):
                    pass
            self._subscribed = False

    def add_callback(self, callback: Callable[[EmcyRecord], None]) -> None:
        """Call ``callback(record)`` (from the receiving thread) for every EMCY."""
        self._callbacks.append(callback)

    def _on_emcy(self, can_id: int, data: bytearray, timestamp: float) -> None:
        now = time.monotonic()
        node = can_id - EMCY_BASE
        raw = bytes(data)
        malformed = len(raw) != 8
        raw8 = (raw + bytes(8))[:8]
        code = raw8[0] | (raw8[1] << 8)
        rec = EmcyRecord(node, code, raw8[2], raw8[3:8], now, timestamp, emcy_meaning(code), malformed)
        with self._lock:
            self.records.append(rec)
            self.count += 1
            active = self._active.setdefault(node, [])
            if rec.is_reset:
                active.clear()
            else:
                active.append(rec)
                self.event.set()
        for cb in list(self._callbacks):
            try:
                cb(rec)
            except Exception:  # a faulty callback must not stop reception
                pass

    def active(self, node: int) -> list[EmcyRecord]:
        """Errors of ``node`` since its last error-reset EMCY."""
        with self._lock:
            return list(self._active.get(node, ()))

    def since(self, count: int) -> list[EmcyRecord]:
        """Records received after the first ``count`` (pass a previous :attr:`count`)."""
        with self._lock:
            n_new = self.count - count
            if n_new <= 0:
                return []
            return list(self.records)[-min(n_new, len(self.records)):]
