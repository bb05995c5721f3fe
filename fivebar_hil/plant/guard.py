"""Reception of CAN frames for the simulated devices: filtering and fault containment.

The plant's :class:`canopen.Network` dispatches frames with :class:`GuardedListener`
instead of canopen's own listener.  It

* ignores what a classic CANopen device never acts on: error frames, remote (RTR)
  frames, frames with 29-bit identifiers and CAN FD frames (counted as ``ignored``);
* counts frames nobody subscribed to (``unhandled``; this includes the plant's own
  frames when the interface echoes them back, as ``udp_multicast`` does);
* calls every subscriber inside ``try``/``except``: an exception in a device's
  handler is counted (``callback_errors``) and logged, never propagated into the
  notifier thread, so one bad frame cannot stop the bus;
* handles receive errors of the bus (``on_error``) the same way and clears the
  notifier's stored exception, which canopen would otherwise re-raise on every send.
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable

import can
import canopen

log = logging.getLogger(__name__)

Callback = Callable[[int, bytearray, float], None]


@dataclass
class FrameCounters:
    """Frame statistics of the plant's receiver (all counts since start)."""

    frames: int = 0
    ignored: int = 0
    unhandled: int = 0
    callback_errors: int = 0
    receive_errors: int = 0


class GuardedListener(can.Listener):
    """Feeds received frames to a :class:`canopen.Network`'s subscribers, under a lock, guarded.

    ``lock`` serialises the devices' handlers with the plant's other threads
    (heartbeat supervision, the harness reading the true state).
    """

    def __init__(self, network: canopen.Network, lock: threading.RLock) -> None:
        self.network = network
        self.lock = lock
        self.counters = FrameCounters()

    def on_message_received(self, msg: can.Message) -> None:
        c = self.counters
        c.frames += 1
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id or msg.is_fd:
            c.ignored += 1
            return
        callbacks = self.network.subscribers.get(msg.arbitration_id)
        if not callbacks:
            c.unhandled += 1
            return
        with self.lock:
            for cb in tuple(callbacks):
                try:
                    cb(msg.arbitration_id, msg.data, msg.timestamp)
                except Exception:  # noqa: BLE001 - a device handler must never stop the bus
                    c.callback_errors += 1
                    log.exception("handler of COB-ID 0x%03X failed on data %s", msg.arbitration_id,
                                  bytes(msg.data).hex())

    def on_error(self, exc: Exception) -> None:
        """A receive error of the bus: counted, logged, and the notifier kept running."""
        self.counters.receive_errors += 1
        notifier = self.network.notifier
        if notifier is not None:
            notifier.exception = None
        log.warning("CAN receive error: %s", exc)
        time.sleep(0.001)  # a bus that keeps failing must not spin the thread

    def stop(self) -> None:  # can.Listener API
        pass
