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
  notifier's stored exception, which canopen would otherwise re-raise on every send;
* keeps the **bus clock** of the heartbeat supervision (:meth:`GuardedListener.bus_now`):
  the arrival time of the last frame it processed (``msg.timestamp``: the kernel's receive
  time on SocketCAN, the send time on python-can's virtual bus; :func:`time.time` where an
  interface gives no plausible stamp).  That clock runs on with the wall clock only while
  the receive thread waits for a frame (:class:`WatchedReceive`) and no frame waits for it
  (:func:`frames_waiting`); otherwise it stands still.  A receive thread that is behind, a
  frame whose handler runs or waits for the plant's lock, a thread that was woken but has
  not run yet: a heartbeat that is on its way to the devices is never judged missing, and
  a silent bus (the master gone) still is.
"""
from __future__ import annotations

import logging
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import can
import canopen

log = logging.getLogger(__name__)

Callback = Callable[[int, bytearray, float], None]

#: a frame's stamp further than this from the wall clock (s) is not taken as its arrival time
_PLAUSIBLE_STAMP_S = 60.0


def frame_time(msg: can.Message) -> float:
    """A received frame's arrival time (s since the epoch): its ``timestamp`` when the interface gives one on
    the wall clock's base, else :func:`time.time` now."""
    now = time.time()
    ts = msg.timestamp
    return ts if abs(ts - now) < _PLAUSIBLE_STAMP_S else now


def _reader_fd(bus: can.BusABC) -> int:
    """The file descriptor received frames wait on, or -1 (an interface without one)."""
    try:
        return bus.fileno()
    except (NotImplementedError, OSError, ValueError):
        return -1


def frames_waiting(bus: can.BusABC, fd: int | None = None) -> bool:
    """Whether received frames wait on ``bus`` for its reader now: its socket is readable (interfaces with a
    file descriptor: SocketCAN, udp_multicast; ``fd``: that descriptor if known) or its queue is not empty
    (python-can's virtual bus).  False where the interface shows neither."""
    if fd is None:
        fd = _reader_fd(bus)
    if fd >= 0:
        try:
            return bool(select.select([fd], [], [], 0)[0])
        except (OSError, ValueError):
            return False
    q = getattr(bus, "queue", None)
    empty = getattr(q, "empty", None)
    return callable(empty) and not empty()


class WatchedReceive:
    """``bus`` as the receive thread of a :class:`can.Notifier` reads it, recording whether that thread is
    waiting in :meth:`recv` now (``waiting``).  Sending goes to the bus itself, not through this."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.waiting = False
        self._fd = _reader_fd(bus)          # looked up once, not at every supervision wake-up

    @property
    def channel_info(self) -> str:
        return self.bus.channel_info

    def recv(self, timeout: float | None = None) -> can.Message | None:
        self.waiting = True
        try:
            return self.bus.recv(timeout)
        finally:
            self.waiting = False

    def fileno(self) -> int:
        raise NotImplementedError("read by the notifier's thread")     # so that can.Notifier uses one

    def idle(self) -> bool:
        """The receive thread waits for a frame and none waits for it: every frame that has arrived was handled
        (but one being taken off the socket in this instant)."""
        return self.waiting and not frames_waiting(self.bus, self._fd)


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
    (heartbeat supervision, the harness reading the true state).  ``receiver`` is how the
    notifier's thread reads the bus (None: the bus clock never runs on by itself).
    """

    def __init__(self, network: canopen.Network, lock: threading.RLock,
                 receiver: WatchedReceive | None = None) -> None:
        self.network = network
        self.lock = lock
        self.receiver = receiver
        self.counters = FrameCounters()
        #: arrival (s, the bus clock: see the module docstring) of the latest frame processed; None before
        self.bus_time: float | None = None
        #: when that frame's processing ended (s, time.monotonic())
        self.processed_at = 0.0

    def on_message_received(self, msg: can.Message) -> None:
        c = self.counters
        c.frames += 1
        ts = frame_time(msg)
        try:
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
                        cb(msg.arbitration_id, msg.data, ts)
                    except Exception:  # noqa: BLE001 - a device handler must never stop the bus
                        c.callback_errors += 1
                        log.exception("handler of COB-ID 0x%03X failed on data %s", msg.arbitration_id,
                                      bytes(msg.data).hex())
        finally:
            # after the handlers: a supervisor (under the lock) never sees a frame's time before its effect
            if self.bus_time is None or ts > self.bus_time:
                self.bus_time = ts
            self.processed_at = time.monotonic()

    def bus_now(self, mono: float) -> float | None:
        """The bus clock at ``mono`` (s, :func:`time.monotonic`, a moment just passed): the last processed frame's
        arrival, plus the time since its processing while the receive thread is idle (:meth:`WatchedReceive.idle`);
        None before the first frame."""
        if self.bus_time is None or self.receiver is None or not self.receiver.idle():
            return self.bus_time
        return self.bus_time + max(0.0, mono - self.processed_at)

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
