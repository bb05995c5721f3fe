"""Opening the CAN bus (python-can conventions) and the CANopen network on it.

``open_bus`` passes to :func:`can.Bus` only the arguments actually given, so
whatever is left out comes from python-can's own configuration
(:func:`can.util.load_config`): the ``CAN_INTERFACE``, ``CAN_CHANNEL``,
``CAN_BITRATE`` (and ``CAN_CONFIG``) environment variables, then its
configuration files (``~/can.conf``, ``/etc/can.conf``, ``~/.can``,
``~/.canrc``).  :func:`resolve_bus` asks python-can the same question without
opening anything: which interface, channel and bitrate a command would get, and
from where.  The command-line flags follow python-can's tools:
``-i/--interface``, ``-c/--channel``, ``-b/--bitrate`` (:func:`drivers.bus_options.add_bus_arguments`).

``open_network`` puts a :class:`canopen.Network` on the bus.  CANopen uses
11-bit identifiers only; the network's listener here drops 29-bit frames so
an extended frame whose number equals a COB-ID (0x181, 0x701, ...) is never
taken for that service.

The network's receive path is a :class:`BusReceiver` (in the place of
python-can's ``Notifier``, with the same listener interface).  It runs in one
of two ways:

* **threaded** (start-up, SDO configuration): a thread of its own reads the bus
  and hands every frame to the listeners, as a ``Notifier`` does;
* **driven** (the cyclic run): :meth:`BusReceiver.drive` stops that thread and
  the thread that runs the loop reads the bus itself (:meth:`BusReceiver.poll`),
  so the frames of a cycle never cross a thread: a cyclic frame goes to its
  handler (:meth:`BusReceiver.set_fast`, the cyclic I/O's slot store) at once,
  every other frame (SDO, EMCY, heartbeat, NMT, error frames) to the listeners
  at once, and the *deferred* listeners (the run's CAN trace) get every frame, in
  bus order, when the loop calls :meth:`BusReceiver.flush` (after the cycle's
  commands are out, or while it waits for the next slot).

Timers (:meth:`BusReceiver.add_timer`, e.g. the master heartbeat) are run by
whichever thread reads the bus, on their own schedule: the receiver thread, or
the loop's thread while it waits for frames or for its next slot.  A real-time
loop keeps them out of the wait for a cycle's feedback (``poll(..., timers=False)``)
and runs them once its commands are out (:meth:`BusReceiver.run_timers`).

A real-time loop may also wait for a cycle's feedback without sleeping
(``poll(..., busy_until=t)``): up to ``t`` it asks the bus for a frame without
blocking, again and again, so each frame is taken as soon as the kernel has it
instead of after the wake-up of a thread that slept in ``select``; after ``t`` it
blocks as usual.  It costs the loop's CPU for that stretch, so it is for a loop
with a CPU of its own, never for one that shares its interpreter with the frames'
sender (an in-process plant on python-can's ``virtual`` bus).
"""
from __future__ import annotations

import argparse
import errno
import gc
import logging
import os
import queue
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import can
import canopen
from canopen.network import MessageListener

from .errors import BusError


def bus_kwargs(interface: str | None = None, channel: str | int | None = None,
               bitrate: int | None = None, **extra: Any) -> dict[str, Any]:
    """The keyword arguments for :func:`can.Bus`: only those given (not ``None``)."""
    kw: dict[str, Any] = {}
    if interface is not None:
        kw["interface"] = interface
    if channel is not None:
        kw["channel"] = channel
    if bitrate is not None:
        kw["bitrate"] = int(bitrate)
    kw.update({k: v for k, v in extra.items() if v is not None})
    return kw


#: python-can's environment variables (:func:`can.util.load_environment_config`)
CAN_ENVIRONMENT = ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG")


@dataclass(frozen=True)
class BusChoice:
    """The bus a command would open: the options given and python-can's answer for the rest.

    ``given``: the keyword arguments from the command line (only those set);
    ``config``: :func:`can.util.load_config` of them (environment variables, then
    configuration files), or ``None`` when no interface is named anywhere;
    ``source``: where the interface came from, for messages ("command line",
    "environment (CAN_INTERFACE ...)", "python-can configuration").
    """

    given: dict[str, Any] = field(default_factory=dict)
    config: dict[str, Any] | None = None
    source: str = "none"
    #: the bitrate python-can's configuration sets when no interface is named (bit/s), else ``None``
    configured_bitrate: int | None = None

    @property
    def named(self) -> bool:
        """An interface is named (command line, environment or configuration file)."""
        return self.config is not None

    @property
    def interface(self) -> str | None:
        return None if self.config is None else self.config.get("interface")

    @property
    def channel(self) -> Any:
        return (self.config or self.given).get("channel")

    @property
    def bitrate(self) -> int | None:
        """The bitrate (bit/s) python-can would pass to the interface, ``None`` if none is set anywhere."""
        b = (self.config or self.given).get("bitrate")
        if b is None and self.config is None:
            b = self.configured_bitrate
        return None if b is None else int(b)

    def describe(self) -> str:
        """'socketcan:can0 (environment (CAN_INTERFACE, CAN_CHANNEL))'."""
        return f"{self.interface}:{self.channel} ({self.source})"


def resolve_bus(interface: str | None = None, channel: str | int | None = None,
                bitrate: int | None = None) -> BusChoice:
    """Which bus :func:`open_bus` would open with these options, asked of python-can (nothing is opened).

    Raises :class:`~drivers.errors.BusError` for an interface name python-can
    does not know, a bitrate that is not a positive whole number, or a channel
    named without any interface.
    """
    if bitrate is not None and (isinstance(bitrate, bool) or int(bitrate) != bitrate or int(bitrate) <= 0):
        raise BusError(f"bitrate {bitrate!r}: must be a whole number of bit/s > 0")
    given = bus_kwargs(interface, channel, bitrate)
    source = _bus_source(given)
    config = _load_bus_config(given, source)
    if config is None and given.get("channel") is not None:
        raise BusError(f"channel {given['channel']} given without an interface: add -i/--interface, "
                       "CAN_INTERFACE or a python-can configuration file")
    configured = None
    if config is None:
        # no interface anywhere: python-can's configuration may still set a bitrate (CAN_BITRATE, a file)
        probe = dict(can.util.load_config(config={**given, "interface": "virtual"}))
        configured = probe.get("bitrate")
    for b in (config or {}).get("bitrate"), configured:
        _check_configured_bitrate(b, source)
    return BusChoice(given, config, source if config is not None else "none",
                     None if configured is None else int(configured))


def _bus_source(given: dict[str, Any]) -> str:
    """Where the bus settings come from: the command line (an interface given), the environment, python-can's
    configuration."""
    env = [k for k in CAN_ENVIRONMENT if os.environ.get(k)]
    if "interface" in given:
        return "command line"
    if env:
        return f"environment ({', '.join(env)})"
    return "python-can configuration"


def _load_bus_config(given: dict[str, Any], source: str) -> dict | None:
    """python-can's configuration for ``given`` (None when no interface is set anywhere); BusError for an unknown
    interface or a configuration python-can rejects (``source``: where the settings come from, for the message)."""
    try:
        return dict(can.util.load_config(config=dict(given)))
    except can.CanInterfaceNotImplementedError as e:
        if "None" not in str(e):
            raise BusError(f"unknown CAN interface ({source}): {e}; python-can knows: "
                           + ", ".join(sorted(can.VALID_INTERFACES))) from None
        return None
    except (ValueError, TypeError) as e:
        raise BusError(f"python-can configuration ({source}): {e}") from None


def _check_configured_bitrate(b: Any, source: str) -> None:
    """BusError unless a bitrate from python-can's configuration (``b``, bit/s; None: not set) is a whole number
    > 0."""
    if b is None:
        return
    try:
        ok = int(b) > 0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise BusError(f"bitrate {b!r} ({source}): must be a whole number of bit/s > 0")


def open_bus(interface: str | None = None, channel: str | int | None = None,
             bitrate: int | None = None, **extra: Any) -> can.BusABC:
    """Open a python-can bus; missing arguments come from python-can's config file / environment.

    ``bitrate`` in bit/s.  Raises :class:`~drivers.errors.BusError` with a
    one-line message when the interface is unknown or the channel cannot be opened.
    """
    kw = bus_kwargs(interface, channel, bitrate, **extra)
    shown = ", ".join(f"{k}={v}" for k, v in kw.items()) or "python-can's configuration"
    try:
        return can.Bus(**kw)
    except can.CanInterfaceNotImplementedError as e:
        if "interface" not in kw and "None" in str(e):
            why = ("no CAN interface given: use -i/--interface and -c/--channel, CAN_INTERFACE/CAN_CHANNEL "
                   "or a python-can configuration file")
        else:
            why = f"cannot open the CAN bus ({shown}): {e}"
    except (can.CanError, OSError, ValueError, TypeError, ImportError) as e:
        why = f"cannot open the CAN bus ({shown}): {type(e).__name__}: {e}" + _hint(e)
    _collect_quietly()
    raise BusError(why)


def _hint(e: BaseException) -> str:
    """What to do about an error opening a bus, where the error says it (one clause, or empty)."""
    if isinstance(e, OSError) and e.errno == errno.EAFNOSUPPORT:
        return ("; this kernel has no SocketCAN (load it: modprobe can-raw vcan; or use the harness's local bus, "
                "-i local -c DIR, or the embedded plant)")
    if isinstance(e, OSError) and e.errno == errno.ENODEV:
        return "; no such CAN device (ip link show; for a virtual one: ip link add dev vcan0 type vcan)"
    return ""


def _collect_quietly() -> None:
    """Collect a half-built bus now, without python-can's "not properly shut down" warning."""
    logger = logging.getLogger("can")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        gc.collect()
    finally:
        logger.setLevel(level)


class StandardFrameListener(MessageListener):
    """canopen's listener, restricted to data frames with 11-bit identifiers (CiA 301)."""

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_extended_id:
            return
        super().on_message_received(msg)


def bus_of(network: canopen.Network) -> can.BusABC:
    """The bus a connected network sends on (``ValueError`` when it has none)."""
    if network.bus is None:
        raise ValueError("the CANopen network is not connected to a bus")
    return network.bus


class _Timer:
    __slots__ = ("period", "callback", "due")

    def __init__(self, period: float, callback: Callable[[float], None], due: float):
        self.period, self.callback, self.due = period, callback, due


class BusReceiver:
    """The receive path of a bus: threaded or driven by the loop's thread (see the module docstring).

    Offers python-can ``Notifier``'s interface (``add_listener``, ``remove_listener``,
    ``stop``, ``exception``), so canopen's ``Network`` uses it as its notifier.
    ``timeout`` (s): longest wait of the receiver thread in one ``recv`` (bounds how
    long :meth:`drive` and :meth:`stop` take).
    """

    def __init__(self, bus: can.BusABC, listeners: Sequence[can.Listener] | None = None, timeout: float = 0.1):
        self.bus = bus
        self.listeners: list[can.Listener] = list(listeners or [])
        self.deferred: list[can.Listener] = []
        #: listeners that also see the fast path's frames (all added with add_listener; not the network's own)
        self._all_frames: list[can.Listener] = []
        self.timeout = timeout
        self.exception: BaseException | None = None
        self._fast: dict[int, Callable[[can.Message, float], None]] = {}
        self._backlog: list[can.Message] = []
        self._timers: list[_Timer] = []
        self._lock = threading.Lock()          # one reader at a time
        self._thread: threading.Thread | None = None
        self._running = False
        self.driven = False
        #: the thread that reads the bus while driven
        self.owner: threading.Thread | None = None
        #: frames received (all kinds)
        self.frames = 0

    # ------------------------------------------------------------ Notifier interface
    def add_listener(self, listener: can.Listener, deferred: bool = False) -> None:
        """Hand every frame to ``listener``; ``deferred``: at :meth:`flush` (bus order kept), not at once.

        (The listeners given to the constructor, canopen's own, do not see the fast path's frames.)"""
        if deferred:
            self.deferred.append(listener)
        else:
            self.listeners.append(listener)
            self._all_frames.append(listener)

    def remove_listener(self, listener: can.Listener) -> None:
        if listener in self.deferred:
            self.deferred.remove(listener)
        else:
            self.listeners.remove(listener)
            if listener in self._all_frames:
                self._all_frames.remove(listener)

    def stop(self, timeout: float = 5.0) -> None:
        """Stop receiving (either way); the listeners' ``stop`` is called."""
        self._stop_thread(timeout)
        self.driven = False
        self.flush()
        for li in (*self.listeners, *self.deferred):
            try:
                li.stop()
            except Exception:  # noqa: BLE001 - stopping must go on
                pass

    # ------------------------------------------------------------ fast path, timers
    def set_fast(self, cob_id: int, handler: Callable[[can.Message, float], None] | None) -> None:
        """Frames with identifier ``cob_id`` (11- or 29-bit: the handler tells them apart) go to
        ``handler(msg, receive time)`` instead of the listeners (the deferred listeners still get them);
        ``None`` removes it."""
        if handler is None:
            self._fast.pop(cob_id, None)
        else:
            self._fast[cob_id] = handler

    def add_timer(self, period: float, callback: Callable[[float], None]) -> Callable[[], None]:
        """Call ``callback(now)`` every ``period`` s (from the first reception on); returns a remover."""
        t = _Timer(period, callback, time.monotonic())
        self._timers.append(t)
        return lambda: self._timers.remove(t) if t in self._timers else None

    def run_timers(self, now: float) -> float:
        """Run the timers that are due; returns the time the next one is due (inf without timers)."""
        nxt = float("inf")
        for t in list(self._timers):
            if now >= t.due:
                t.due += t.period
                if t.due <= now:           # far behind (the process was stopped): no burst to catch up
                    t.due = now + t.period
                try:
                    t.callback(now)
                except Exception as e:  # noqa: BLE001 - a timer must not stop the reception
                    self.exception = e
            nxt = min(nxt, t.due)
        return nxt

    # ------------------------------------------------------------ receiving
    def dispatch(self, msg: can.Message, now: float) -> None:
        """One received frame: the fast handler or the listeners at once, the deferred listeners later."""
        self.frames += 1
        if self.deferred:
            self._backlog.append(msg)
        h = None if msg.is_error_frame else self._fast.get(msg.arbitration_id)
        if h is not None:
            h(msg, now)
            targets = self._all_frames
        else:
            targets = self.listeners
        for li in targets:
            try:
                li.on_message_received(msg)
            except Exception as e:  # noqa: BLE001 - as python-can's Notifier: report, carry on
                try:
                    li.on_error(e)
                except Exception:  # noqa: BLE001
                    pass

    def flush(self) -> None:
        """Hand the frames received since the last flush to the deferred listeners (bus order)."""
        if not self._backlog:
            return
        backlog, self._backlog = self._backlog, []
        for li in self.deferred:
            for msg in backlog:
                try:
                    li.on_message_received(msg)
                except Exception:  # noqa: BLE001 - the trace must not stop the loop
                    pass

    def poll(self, deadline: float, until: Callable[[], bool] | None = None, timers: bool = True,
             busy_until: float | None = None) -> bool:
        """Receive and dispatch frames until ``until()`` is true or ``deadline`` (monotonic s) passed.

        Runs the timers on the way (``timers``; else the caller runs them).  ``busy_until``
        (monotonic s): until then, ask the bus without blocking instead of sleeping in it (see the
        module docstring).  Returns ``until()`` (True without it when the deadline came).
        """
        recv = self.bus.recv
        dispatch = self.dispatch
        mono = time.monotonic
        busy = -1.0 if busy_until is None else busy_until
        while True:
            if until is not None and until():
                return True
            now = mono()
            nxt = self.run_timers(now) if timers and self._timers else float("inf")
            left = min(deadline, nxt) - now
            if left <= 0 and now >= deadline:
                return until is None or until()
            try:
                msg = recv(0.0 if now < busy else max(0.0, left))
            except (can.CanError, OSError, ValueError) as e:
                self.exception = e
                return until is None or until()
            if msg is not None:
                dispatch(msg, mono())

    def drain(self) -> int:
        """Dispatch whatever is waiting on the bus now, without waiting; returns how many frames."""
        n0 = self.frames
        recv = self.bus.recv
        while True:
            try:
                msg = recv(0.0)
            except (can.CanError, OSError, ValueError) as e:
                self.exception = e
                break
            if msg is None:
                break
            self.dispatch(msg, time.monotonic())
        return self.frames - n0

    # ------------------------------------------------------------ threaded / driven
    def start_thread(self) -> None:
        """Receive in a thread of its own (the default after :func:`open_network`)."""
        if self._thread is not None:
            return
        self.driven = False
        self._running = True
        self._thread = threading.Thread(target=self._run, name="can-receiver", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while self._running:
            self.poll(time.monotonic() + self.timeout, None)
            self.flush()

    def _stop_thread(self, timeout: float = 5.0) -> None:
        t = self._thread
        if t is None:
            return
        self._running = False
        if t is not threading.current_thread():
            t.join(timeout)
        self._thread = None

    def drive(self) -> None:
        """From now on the calling thread reads the bus (:meth:`poll`, :meth:`drain`): the thread stops."""
        self._stop_thread()
        self.flush()
        self.owner = threading.current_thread()
        self.driven = True

    def reads_here(self) -> bool:
        """True when the calling thread is the one that must read the bus (driven by it)."""
        return self.driven and self.owner is threading.current_thread()

    def release(self) -> None:
        """Back to the receiver thread (after the cyclic run)."""
        if self.driven:
            self.driven = False
            self.start_thread()


class PollingQueue(queue.Queue):
    """A queue whose ``get`` reads the bus itself when its caller is the thread driving the receiver.

    canopen's SDO client waits for its responses on a queue filled by the receiving
    thread; once the loop's thread reads the bus, an SDO transfer made from that
    thread would wait for itself.  With this queue it receives while it waits.
    """

    def __init__(self, receiver: BusReceiver):
        super().__init__()
        self.receiver = receiver

    def get(self, block: bool = True, timeout: float | None = None):
        rx = self.receiver
        if not (block and rx.reads_here()):
            return super().get(block, timeout)
        deadline = time.monotonic() + (timeout if timeout is not None else 1e9)
        while True:
            try:
                return super().get(False)
            except queue.Empty:
                pass
            if not rx.poll(deadline, lambda: not self.empty()):
                raise queue.Empty


def receiver_of(network: canopen.Network) -> BusReceiver | None:
    """The network's :class:`BusReceiver` (``None`` for a network connected with python-can's Notifier)."""
    n = network.notifier
    return n if isinstance(n, BusReceiver) else None


def open_network(bus: can.BusABC, notifier_cycle: float = 0.1) -> canopen.Network:
    """A connected :class:`canopen.Network` on ``bus``, received by a threaded :class:`BusReceiver`.

    ``notifier_cycle`` (s) bounds how long ``network.disconnect()`` and
    :meth:`BusReceiver.drive` wait for the receiver thread (it does not delay
    reception).  ``disconnect()`` stops the receiver and shuts the bus down.
    """
    network = canopen.Network(bus)
    network.NOTIFIER_CYCLE = notifier_cycle
    network.listeners[0] = StandardFrameListener(network)
    rx = BusReceiver(bus, network.listeners, notifier_cycle)
    network.notifier = rx  # type: ignore[assignment]  # the Notifier interface canopen uses
    rx.start_thread()
    return network


def open_bus_from_args(args: argparse.Namespace) -> can.BusABC:
    """``open_bus`` with the options added by :func:`drivers.bus_options.add_bus_arguments`."""
    return open_bus(getattr(args, "interface", None), getattr(args, "channel", None),
                    getattr(args, "bitrate", None))
