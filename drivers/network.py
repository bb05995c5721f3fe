"""Opening the CAN bus (python-can conventions) and the CANopen network on it.

``open_bus`` passes to :func:`can.Bus` only the arguments actually given, so
whatever is left out comes from python-can's own configuration
(:func:`can.util.load_config`): the ``CAN_INTERFACE``, ``CAN_CHANNEL``,
``CAN_BITRATE`` (and ``CAN_CONFIG``) environment variables, then its
configuration files (``~/can.conf``, ``/etc/can.conf``, ``~/.can``,
``~/.canrc``).  :func:`resolve_bus` asks python-can the same question without
opening anything: which interface, channel and bitrate a command would get, and
from where.  The command-line flags follow python-can's tools:
``-i/--interface``, ``-c/--channel``, ``-b/--bitrate`` (:func:`add_bus_arguments`).

``open_network`` puts a :class:`canopen.Network` on the bus.  CANopen uses
11-bit identifiers only; the network's listener here drops 29-bit frames so
an extended frame whose number equals a COB-ID (0x181, 0x701, ...) is never
taken for that service.
"""
from __future__ import annotations

import argparse
import gc
import logging
import os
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
    env = [k for k in CAN_ENVIRONMENT if os.environ.get(k)]
    if "interface" in given:
        source = "command line"
    elif env:
        source = f"environment ({', '.join(env)})"
    else:
        source = "python-can configuration"
    try:
        config = dict(can.util.load_config(config=dict(given)))
    except can.CanInterfaceNotImplementedError as e:
        if "None" not in str(e):
            raise BusError(f"unknown CAN interface ({source}): {e}; python-can knows: "
                           + ", ".join(sorted(can.VALID_INTERFACES))) from None
        config = None
    except (ValueError, TypeError) as e:
        raise BusError(f"python-can configuration ({source}): {e}") from None
    if config is None and given.get("channel") is not None:
        raise BusError(f"channel {given['channel']} given without an interface: add -i/--interface, "
                       "CAN_INTERFACE or a python-can configuration file")
    configured = None
    if config is None:
        # no interface anywhere: python-can's configuration may still set a bitrate (CAN_BITRATE, a file)
        probe = dict(can.util.load_config(config={**given, "interface": "virtual"}))
        configured = probe.get("bitrate")
    for b in (config or {}).get("bitrate"), configured:
        if b is None:
            continue
        try:
            ok = int(b) > 0
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise BusError(f"bitrate {b!r} ({source}): must be a whole number of bit/s > 0")
    return BusChoice(given, config, source if config is not None else "none",
                     None if configured is None else int(configured))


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
        why = f"cannot open the CAN bus ({shown}): {type(e).__name__}: {e}"
    _collect_quietly()
    raise BusError(why)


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


def open_network(bus: can.BusABC, notifier_cycle: float = 0.1) -> canopen.Network:
    """A connected :class:`canopen.Network` on ``bus`` (its notifier thread receives from the bus).

    ``notifier_cycle`` (s) bounds how long ``network.disconnect()`` waits for
    the notifier thread (it does not delay reception).  ``disconnect()``
    stops the notifier and shuts the bus down.
    """
    network = canopen.Network(bus)
    network.NOTIFIER_CYCLE = notifier_cycle
    network.listeners[0] = StandardFrameListener(network)
    network.connect()
    return network


def add_bus_arguments(parser: argparse.ArgumentParser, note: str = "") -> None:
    """Add python-can's ``-i/--interface``, ``-c/--channel``, ``-b/--bitrate`` options (all optional).

    ``note``: a sentence appended to the group's description (e.g. what happens with no bus at all).
    """
    g = parser.add_argument_group("CAN bus (python-can)",
                                  "Options not given come from python-can: the environment variables "
                                  "CAN_INTERFACE, CAN_CHANNEL, CAN_BITRATE, then its configuration file "
                                  "(~/can.conf, /etc/can.conf, ~/.can, ~/.canrc)." + (f" {note}" if note else ""))
    g.add_argument("-i", "--interface", default=None,
                   help="python-can interface, e.g. socketcan, virtual, pcan, kvaser")
    g.add_argument("-c", "--channel", default=None, help="channel, e.g. can0, vcan0")
    g.add_argument("-b", "--bitrate", type=int, default=None, help="bitrate in bit/s")


def open_bus_from_args(args: argparse.Namespace) -> can.BusABC:
    """``open_bus`` with the options added by :func:`add_bus_arguments`."""
    return open_bus(getattr(args, "interface", None), getattr(args, "channel", None),
                    getattr(args, "bitrate", None))
