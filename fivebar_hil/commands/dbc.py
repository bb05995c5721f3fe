"""``fivebar-hil dbc``: the CAN database (DBC) of the bus a robot description sets up.

The DBC has every PDO of the harness's layout for the description (``[bus] tpdo_layout``, ``shared_rpdo``, the
drives' PDO numbers and COB-IDs) with its signals scaled to SI (rad, rad/s, N*m, strain), and SYNC, NMT, the
nodes' EMCY, heartbeats and SDO (:mod:`fivebar_hil.records.bus_dbc`).  A run directory's ``bus.dbc`` is written
from the layout read back from the devices instead (``run.json``; ``fivebar-hil export RUN_DIR --formats dbc``).
Exit status 0; 2 for bad input.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from fivebar_hil.errors import UserError


def configure(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options of ``fivebar-hil dbc`` on its parser ``p``."""
    p.description = __doc__.splitlines()[0]
    p.add_argument("--config", metavar="FILE", default=None,
                   help="robot description (TOML file, or 'fivebar' / 'single_link'; default: fivebar)")
    p.add_argument("-o", "--output", metavar="FILE", default=None,
                   help="write the DBC to FILE (default: standard output)")
    return p


def run(args: argparse.Namespace) -> int:
    from fivebar_hil.config import load_config
    from fivebar_hil.records.bus_dbc import bus_database, write_dbc

    cfg = load_config(args.config)
    if args.output is None:
        sys.stdout.write(bus_database(cfg).as_dbc_string())
        return 0
    out = Path(args.output)
    if out.is_dir():
        raise UserError(f"-o {args.output}: a directory; give a file name")
    if not out.parent.is_dir():
        raise UserError(f"-o {args.output}: no directory {out.parent}")
    try:
        write_dbc(out, cfg)
    except OSError as e:
        raise UserError(f"-o {args.output}: {e.strerror}") from None
    print(f"wrote {out}", file=sys.stderr)
    return 0
