"""Opening the CAN bus (python-can conventions) and the CANopen network on it.

``open_bus`` passes to :func:`can.Bus` only the arguments actually given, so
whatever is left out comes from python-can's own configuration: its config
file (``~/can.conf``, ``can.ini``, ...) and the ``CAN_INTERFACE``,
``CAN_CHANNEL``, ``CAN_BITRATE`` environment variables.  The command-line
flags follow python-can's tools: ``-i/--interface``, ``-c/--channel``,
``-b/--bitrate``.

``open_network`` puts a :class:`canopen.Network` on the bus.  CANopen uses
11-bit identifiers only; the network's listener here drops 29-bit frames so
an extended frame whose number equals a COB-ID (0x181, 0x701, ...) is never
taken for that service.
"""
from __future__ import annotations

import argparse
import gc
import logging
from typing import Any

import can
import canopen
from canopen.network import MessageListener

from fivebar_hil.errors import UserError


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


def open_bus(interface: str | None = None, channel: str | int | None = None,
             bitrate: int | None = None, **extra: Any) -> can.BusABC:
    """Open a python-can bus; missing arguments come from python-can's config file / environment.

    ``bitrate`` in bit/s.  Raises :class:`~fivebar_hil.errors.UserError` with a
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
    raise UserError(why)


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


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """Add python-can's ``-i/--interface``, ``-c/--channel``, ``-b/--bitrate`` options (all optional)."""
    g = parser.add_argument_group("CAN bus (python-can; unset options come from its config file or "
                                  "CAN_INTERFACE / CAN_CHANNEL / CAN_BITRATE)")
    g.add_argument("-i", "--interface", default=None,
                   help="python-can interface, e.g. socketcan, virtual, pcan, kvaser")
    g.add_argument("-c", "--channel", default=None, help="channel, e.g. can0, vcan0")
    g.add_argument("-b", "--bitrate", type=int, default=None, help="bitrate in bit/s")


def open_bus_from_args(args: argparse.Namespace) -> can.BusABC:
    """``open_bus`` with the options added by :func:`add_bus_arguments`."""
    return open_bus(getattr(args, "interface", None), getattr(args, "channel", None),
                    getattr(args, "bitrate", None))
