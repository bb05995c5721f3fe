"""``fivebar-hil sweep``: closed-loop lockstep simulations over plant parameters, on a process pool or a Dask cluster.

``--param NAME=LO:HI[:N]`` (repeatable; names: payload_mass, ei_scale, hub_inertia_scale, friction_scale,
noise_scale, rate_hz) gives a grid of N values, or without ``:N`` a uniform Monte Carlo draw per run
(``--runs N``, seeded by ``--seed``).  The plant varies; the controller keeps the description it was designed
for (``--config``).  Each point runs the default move (or ``--trajectory``) with damping -- its summary is the
one ``fivebar-hil run --plant-config PLANT --seed S --json`` gives -- and without (the baseline of the
reduction) on the bus-less lockstep path (:mod:`fivebar_hil.sim`).  A local process pool by default
(``--workers``); ``--scheduler tcp://HOST:PORT`` runs the same points on a Dask distributed cluster (its
workers need this package importable).  Writes ``points.csv`` (or ``.parquet`` with pyarrow), ``sweep.json``,
``vibration.png`` and ``stability.png`` (spectral radius over the workspace and payload) to ``--out``.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from ..errors import UserError


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("sweep", help="closed-loop simulations over plant parameters (process pool or Dask)",
                       description=__doc__.splitlines()[0].split(": ", 1)[1])
    p.add_argument("--param", action="append", default=[], metavar="NAME=LO:HI[:N]",
                   help="a swept plant parameter (repeatable); without :N a Monte Carlo draw per run")
    p.add_argument("--runs", type=int, default=None, metavar="N",
                   help="Monte Carlo draws per grid point (default 20 when a parameter has no :N, else 1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the draws; point i runs with plant seed SEED + i")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT", help="a Dask distributed scheduler")
    p.add_argument("--workers", type=int, default=None, help="local pool size (default: the CPU count)")
    p.add_argument("--config", default=None, help="the controller's robot description (default: fivebar)")
    p.add_argument("--trajectory", default="pick-and-place", help="the move of every point")
    p.add_argument("--duration", type=float, default=None, help="run length in s (default: the trajectory's)")
    p.add_argument("--no-baseline", action="store_true", help="skip the runs without damping (no reduction)")
    p.add_argument("--matched", action="store_true",
                   help="design the controller on each point's plant (the design error left: the dropped terms)")
    p.add_argument("--stability-grid", type=int, default=7, metavar="N",
                   help="N x N (q2, q3) points of the stability map (0: no map)")
    p.add_argument("--out", default=None, metavar="DIR", help="output directory (default runs/sweep-<date-time>)")
    p.add_argument("--no-plots", action="store_true", help="no PNG plots")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    return p


def run(args: argparse.Namespace) -> int:
    from ..sweep import (Progress, parse_param, plot_parameters, plot_stability, points_of, run_sweep,
                         stability_map, write_table)

    from ..session import check_seed

    check_seed(args.seed)                       # the same rule and message as run, timing and plant
    if args.workers is not None and args.workers < 1:
        raise UserError(f"--workers {args.workers}: must be >= 1")
    if args.scheduler is not None and not args.scheduler.startswith(("tcp://", "tls://", "inproc://", "ucx://")):
        raise UserError(f"--scheduler {args.scheduler!r}: expected an address like tcp://HOST:PORT")
    if not 0 <= args.stability_grid <= 50:
        raise UserError(f"--stability-grid {args.stability_grid}: must be in [0, 50]")
    specs = [parse_param(t) for t in args.param]
    names = [s.name for s in specs]
    from ..config import load_config

    load_config(args.config)          # a bad description: one line before anything runs
    points = points_of(specs, args.runs, args.seed)
    out = Path(args.out) if args.out else Path("runs") / time.strftime("sweep-%Y%m%d-%H%M%S")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"--out {out}: cannot create the directory: {e.strerror}") from None
    bar = Progress(len(points))          # on stderr: the JSON goes to stdout
    res = run_sweep(points, args.seed, config=args.config, trajectory=args.trajectory, duration=args.duration,
                    baseline=not args.no_baseline, matched=args.matched, scheduler=args.scheduler,
                    workers=args.workers,
                    progress=bar.step)
    files = {"table": str(write_table(res, names, out))}
    doc: dict[str, Any] = {"runs": res.runs, "wall_s": round(res.wall_s, 3), "runs_per_min": res.runs_per_min,
                           "moves_per_min": res.moves_per_min,
                           "points_count": len(res.points), "where": res.where, "workers": res.workers,
                           "params": [vars(s) for s in specs], "seed": args.seed, "matched": args.matched,
                           "points": [{"params": p["params"], "seed": p["seed"], "summary": p["summary"],
                                       **({"baseline": p["baseline"], "reduction": p["reduction"]}
                                          if "baseline" in p else {})} for p in res.points]}
    if not args.no_plots:
        try:
            files["vibration_plot"] = str(plot_parameters(res, names, out))
            if args.stability_grid:
                pay = sorted({p["params"]["payload_mass"] for p in res.points if "payload_mass" in p["params"]})
                if len(pay) > 4 or not pay:
                    lo = min(pay) if pay else 0.0
                    hi = max(pay) if pay else 0.5
                    pay = [lo + (hi - lo) * i / 3 for i in range(4)] if hi > lo else [lo]
                eis = sorted({p["params"]["ei_scale"] for p in res.points if "ei_scale" in p["params"]})
                eis = sorted({min(eis), 1.0, max(eis)}) if eis else [1.0]
                smap = stability_map(args.config, pay, eis, n2=args.stability_grid, n3=args.stability_grid)
                doc["stability"] = smap
                files["stability_plot"] = str(plot_stability(smap, out / "stability.png"))
        except Exception as e:  # noqa: BLE001 - the table is written; a plot is not worth a traceback
            print(f"warning: plots not written: {e}", file=sys.stderr)
    doc["files"] = files
    (out / "sweep.json").write_text(json.dumps(doc, indent=1) + "\n")
    if args.json:
        print(json.dumps(doc))
        return 0
    print(f"sweep: {len(res.points)} points, {res.runs} simulations in {res.wall_s:.1f} s "
          f"({res.runs_per_min:.0f} per minute, {res.moves_per_min:.0f} whole moves a minute, {res.where})")
    ok = [p for p in res.points if p["summary"]["stopped_by"] == "completed"]
    print(f"completed: {len(ok)} of {len(res.points)}")
    red = [p["reduction"] for p in ok if p.get("reduction")]
    if red:
        print(f"reduction (no damping / damping, residual RMS): min {min(red):.1f}x, median "
              f"{sorted(red)[len(red) // 2]:.1f}x, max {max(red):.1f}x")
    print("files: " + ", ".join(files.values()))
    return 0
