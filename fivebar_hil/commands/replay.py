"""``fivebar-hil replay RUN_DIR``: a controller on a run's recorded feedback, against the torques the run sent.

Reads ``RUN_DIR/can.log`` (candump format, python-can's reader; also a trace another tool wrote,
then ``--config``/``--trajectory`` describe the run when there is no ``run.json``), decodes each
cycle's feedback with the drivers' PDO codecs of the run's own layout, feeds it to the controller
(the run's own by default, or ``--controller NAME|module:Class``) without plant or bus, and compares
the torques it computes, quantised as on the bus, with those of the recorded RPDOs
(:mod:`fivebar_hil.runners.replay`).  Exit status 0 when every cycle is within ``--tolerance`` (N*m), 1 when
not.  ``--json``: ``{"cycles", "max_abs_diff_nm", "first_exceed_cycle", "joints": [...], ...}``;
``RUN_DIR/replay.png`` (or ``--plot FILE``) draws both and their difference.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from fivebar_hil.errors import UserError


def configure(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options of ``fivebar-hil replay`` on its parser ``p``."""
    p.description = __doc__.splitlines()[0].split(": ", 1)[1]
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory (can.log, run.json) or a candump file")
    p.add_argument("--controller", default=None, metavar="NAME|module:Class",
                   help="the controller to replay (default: the run's own)")
    p.add_argument("--controller-param", action="append", default=[], metavar="KEY=VALUE",
                   help="a parameter of --controller (repeatable; values as TOML: 2.5, true, \"text\")")
    p.add_argument("--config", default=None, help="robot description (default: the run's, from run.json)")
    p.add_argument("--trajectory", default=None, help="the run's trajectory (default: from run.json)")
    p.add_argument("--no-damping", action="store_true", help="the run was made with --no-damping (no run.json)")
    p.add_argument("--tolerance", type=float, default=1e-9, metavar="NM",
                   help="a cycle differs when a joint's torque differs by more than this (N*m, default 1e-9)")
    p.add_argument("--plot", default=None, metavar="FILE.png", help="plot file (default RUN_DIR/replay.png)")
    p.add_argument("--no-plot", action="store_true", help="no plot")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    return p


def _params(items: list[str]) -> dict | None:
    if not items:
        return None
    import tomllib

    out = {}
    for it in items:
        if "=" not in it:
            raise UserError(f"--controller-param {it!r}: expected KEY=VALUE")
        key, val = it.split("=", 1)
        try:
            out[key.strip()] = tomllib.loads(f"v = {val}")["v"]
        except tomllib.TOMLDecodeError:
            out[key.strip()] = val
    return out


def run(args: argparse.Namespace) -> int:
    from fivebar_hil.runners.replay import plot, replay

    if not (math.isfinite(args.tolerance) and args.tolerance >= 0):
        raise UserError(f"--tolerance {args.tolerance!r}: must be a number of N*m >= 0")
    d = Path(args.run_dir)
    if not d.exists():
        raise UserError(f"{d}: no such run directory or file")
    res = replay(d, controller=args.controller, controller_params=_params(args.controller_param),
                 config=args.config, trajectory=args.trajectory, tolerance=args.tolerance,
                 damping=False if args.no_damping else None)
    out = res.as_dict()
    if not args.no_plot:
        path = Path(args.plot) if args.plot else (d if d.is_dir() else d.parent) / "replay.png"
        try:
            from fivebar_hil.records.runrecord import read_record

            rec = read_record(d) if d.is_dir() else None
            rate = float(rec["rate_hz"]) if rec else 500.0
            out["plot"] = str(plot(res, rate, path))
        except Exception as e:  # noqa: BLE001 - the numbers are out; a plot is not worth a traceback
            print(f"warning: plot not written: {e}", file=sys.stderr)
    if args.json:
        print(json.dumps({**out, "files": {"plot": out["plot"]} if out.get("plot") else {}}))
    else:
        print(f"replay of {d} with {res.controller}: {res.cycles} cycles (from SYNC {res.start_sync + 1}), "
              f"{int(res.held.sum())} on the stale path")
        for jd in out["joints"]:
            first = jd["first_exceed_cycle"]
            print(f"  joint {jd['joint']}: max |diff| {jd['max_abs_diff_nm']:.3g} N*m, RMS {jd['rms_diff_nm']:.3g} N*m"
                  + (f", over {res.tolerance:g} N*m first at cycle {first}" if first is not None else
                     f", within {res.tolerance:g} N*m on every cycle"))
        if res.csv_max_abs_diff_nm is not None:
            print(f"  unquantised against cycles.csv: max |diff| {res.csv_max_abs_diff_nm:.3g} N*m")
        for note in res.notes:
            print(f"  note: {note}")
    return 0 if out["first_exceed_cycle"] is None else 1
