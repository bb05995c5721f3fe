"""``fivebar-hil export``: a run directory's files for other tools: ``bus.dbc``, ``cycles.mf4``, ``run.mcap``.

Writes them from the run's ``cycles.csv``, ``can.log`` and ``run.json`` (a run writes them itself unless
``--no-extra-files``: this makes them for a run that did not, or again): the bus's CAN database from the PDO
layout the run used, the cycles and the frames as ASAM MDF 4 (asammdf) and as MCAP for Foxglove
(docs/run-files.md).  Exit status 0; 1 when a file could not be written; 2 for bad input.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from fivebar_hil.errors import UserError


def configure(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options of ``fivebar-hil export`` on its parser ``p``."""
    p.description = __doc__.splitlines()[0]
    p.add_argument("run_dir", metavar="RUN_DIR", help="the run directory")
    p.add_argument("--formats", default="dbc,mf4,mcap", metavar="LIST",
                   help="which files: a comma-separated list of dbc, mf4, mcap (default: all three)")
    p.add_argument("--json", action="store_true", help="print the files written as one JSON object")
    return p


def run(args: argparse.Namespace) -> int:
    from fivebar_hil.records.extra_files import parse_formats, write_extra_files

    formats = parse_formats(args.formats)
    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        raise UserError(f"{run_dir}: no such directory")
    done = write_extra_files(run_dir, formats, for_writing=True)
    if args.json:
        print(json.dumps({"files": done}), flush=True)
    else:
        for path in done.values():
            print(f"wrote {path}", file=sys.stderr)
    return 0 if len(done) == len(formats) else 1
