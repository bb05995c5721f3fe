"""The CAN bus of a command, as python-can's own tools choose it, and the embedded plant when there is none.

Every command that opens a bus takes ``-i/--interface``, ``-c/--channel`` and
``-b/--bitrate`` (:func:`drivers.network.add_bus_arguments`); what is not given
comes from python-can's configuration (:func:`drivers.network.resolve_bus`, i.e.
:func:`can.util.load_config`): the ``CAN_INTERFACE``, ``CAN_CHANNEL``,
``CAN_BITRATE`` environment variables, then its configuration files.

``run`` and ``timing`` use the embedded plant (an in-process python-can
``virtual`` bus that python-can's configuration never touches) when no
interface is named anywhere, or with ``--embedded``.  An interface named by
the environment or a configuration file is a bus the user means: those commands
then talk to it, and say so on stderr (``bus: socketcan:can0 (environment
(CAN_INTERFACE))``) before anything is sent.  ``check`` and ``plant`` need a
named bus.

The bitrate the bus budget is checked at is the bus's: ``-b``, else
``CAN_BITRATE`` or the configuration file's, else the robot description's
``[bus] bitrate``.
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from drivers.bus_options import add_bus_arguments
from fivebar_hil.errors import UserError

if TYPE_CHECKING:
    from drivers.network import BusChoice

EMBEDDED_NOTE = ("With no interface named anywhere (or with --embedded) the embedded plant simulator runs on an "
                 "in-process virtual bus.")


def add_arguments(parser: argparse.ArgumentParser, embedded: bool = False) -> None:
    """``-i/-c/-b`` (and ``--embedded`` for the commands that can run the embedded plant)."""
    add_bus_arguments(parser, EMBEDDED_NOTE if embedded else "")
    if embedded:
        parser.add_argument("--embedded", action="store_true",
                            help="the embedded plant even if python-can's configuration names a bus")


def open_command_bus(bus: CommandBus) -> Any:
    """Open ``bus`` (a named one); a bus that does not open is a one-line UserError saying where the setting came
    from."""
    from drivers.errors import BusError
    from drivers.network import open_bus

    try:
        return open_bus(bus.interface, bus.channel, bus.bitrate)
    except BusError as e:
        raise UserError(f"{e} [the bus: {bus.describe()}]") from None


@dataclass(frozen=True)
class CommandBus:
    """A command's bus: ``interface``/``channel``/``bitrate`` to open (both ``None``: the embedded plant)."""

    interface: str | None
    channel: Any
    bitrate: int | None
    choice: BusChoice | None

    @property
    def embedded(self) -> bool:
        return self.interface is None and self.channel is None

    def describe(self, plant_process: bool = False) -> str:
        """Where the command runs; ``plant_process``: the embedded plant runs as its own process."""
        if not self.embedded and self.choice is not None:
            return self.choice.describe()
        return "embedded plant (its own process, local bus)" if plant_process else \
            "embedded plant (in-process virtual bus)"


def command_bus(args: argparse.Namespace, allow_embedded: bool = False, joins: bool = True) -> CommandBus:
    """The bus of a command from its ``-i/-c/-b`` (and ``--embedded``) and python-can's configuration.

    Raises :class:`~drivers.errors.BusError` for bad bus options and, without
    ``allow_embedded``, when no interface is named anywhere.  ``joins``: the command joins a bus others are on
    (the master's commands): a local bus whose directory does not exist is refused (nobody is there; the plant,
    which starts one, passes False).
    """
    interface, channel, bitrate = (getattr(args, k, None) for k in ("interface", "channel", "bitrate"))
    if getattr(args, "embedded", False):
        if interface is not None or channel is not None:
            raise UserError("--embedded runs the embedded plant: leave out -i/--interface and -c/--channel")
        if bitrate is not None and bitrate <= 0:
            raise UserError(f"--bitrate {bitrate}: must be a whole number of bit/s > 0")
        return CommandBus(None, None, bitrate, None)
    from drivers.network import resolve_bus

    choice = resolve_bus(interface, channel, bitrate)
    if not choice.named:
        if not allow_embedded:
            raise UserError("no CAN interface given: use -i/--interface and -c/--channel, CAN_INTERFACE/CAN_CHANNEL "
                            "or a python-can configuration file")
        return CommandBus(None, None, choice.bitrate, choice)
    bus = CommandBus(choice.interface, choice.channel, choice.bitrate, choice)
    if joins and choice.interface == "local" and choice.channel is not None and not Path(str(choice.channel)).is_dir():
        raise UserError(f"no local bus at {choice.channel} (the directory does not exist; its other members create it: "
                        f"start them first, e.g. fivebar-hil plant -i local -c {choice.channel}) "
                        f"[the bus: {bus.describe()}]")
    return bus
