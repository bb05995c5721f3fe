"""python-can's bus options on a command line (``-i/-c/-b``), without importing python-can (a command's help
and its refusals of bad values come at once)."""
from __future__ import annotations

import argparse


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
