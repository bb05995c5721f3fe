"""``fivebar-hil sweep``: closed-loop lockstep simulations over plant parameters, on a process pool or a Dask cluster.

``--param NAME=LO:HI[:N]`` (repeatable; names: payload_mass, ei_scale, hub_inertia_scale, friction_scale,
noise_scale, rate_hz, pick_mass) gives a grid of N values, or without ``:N`` a uniform Monte Carlo draw per run
(``--runs N``, seeded by ``--seed``).  The plant varies; the controller keeps the description it was designed
for (``--config``).  Each point runs the default move (or ``--trajectory``) with damping -- its summary is the
one ``fivebar-hil run --plant-config PLANT --seed S --json`` gives -- and without (the baseline of the
reduction) on the bus-less lockstep path (:mod:`fivebar_hil.runners.sim`).  A local process pool by default
(``--workers``); ``--scheduler tcp://HOST:PORT`` runs the same points on a Dask distributed cluster (its
workers need this package importable).  Every point also gets the stability certificate of the linear part on
its plant (the largest closed-loop spectral radius over an N x N grid of the workspace, ``--stability-grid``).
Writes ``points.csv`` (or ``.parquet`` with pyarrow), ``sweep.json`` (with ``summary``: runs stopped, the
smallest and median reduction, the shares >= 3x and >= 10x, the largest radius), ``reductions.md`` and
``reductions.png`` (the reductions and the certificates over the first two grid parameters),
``vibration.png`` and ``stability.png`` (spectral radius over the workspace and payload) to ``--out``.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from fivebar_hil.commands import values
from fivebar_hil.errors import UserError


def configure(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options of ``fivebar-hil sweep`` on its parser ``p``."""
    p.description = __doc__.splitlines()[0].split(": ", 1)[1]
    p.add_argument("--param", action="append", default=[], metavar="NAME=LO:HI[:N]",
                   help="a swept plant parameter (repeatable); without :N a Monte Carlo draw per run")
    p.add_argument("--runs", type=int, default=None, metavar="N",
                   help="Monte Carlo draws per grid point (default 20 when a parameter has no :N, else 1)")
    p.add_argument("--seed", type=values.whole("--seed", 0),
                   default=0, help="seed of the draws; point i runs with plant seed SEED + i")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT", help="a Dask distributed scheduler")
    p.add_argument("--workers", type=values.whole("--workers", 1),
                   default=None, help="local pool size (default: the CPU count)")
    p.add_argument("--config", default=None, help="the controller's robot description (default: fivebar)")
    p.add_argument("--trajectory", default="pick-and-place", help="the move of every point")
    p.add_argument("--duration", type=values.number("--duration", 0, unit="seconds"),
                   default=None, help="run length in s (default: the trajectory's)")
    p.add_argument("--no-baseline", action="store_true", help="skip the runs without damping (no reduction)")
    p.add_argument("--controller", default=None, metavar="NAME|MODULE:CLASS",
                   help="the controller of every point (default: the description's, else 'default'; its "
                        "--no-damping is the baseline)")
    p.add_argument("--pick-mass", type=values.number("--pick-mass", 0, unit="kg", open_lo=False), default=None,
                   metavar="KG", help="every point's pick-and-place carries a part of KG kg (as --param "
                                      "pick_mass=KG:KG:1)")
    p.add_argument("--matched", action="store_true",
                   help="design the controller on each point's plant (the design error left: the dropped terms)")
    p.add_argument("--stability-grid", type=int, default=7, metavar="N",
                   help="N x N (q2, q3) points of each point's stability certificate and of the stability map "
                        "(0: neither)")
    p.add_argument("--out", default=None, metavar="DIR", help="output directory (default runs/sweep-<date-time>)")
    p.add_argument("--no-plots", action="store_true", help="no PNG plots")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    return p


def run(args: argparse.Namespace) -> int:
    from fivebar_hil.runners import sweep as sw

    _check(args)
    params = list(args.param)
    if args.pick_mass is not None:
        if any(t.split("=", 1)[0].strip() == "pick_mass" for t in params):
            raise UserError("--pick-mass and --param pick_mass=...: give one of them")
        params.append(f"pick_mass={args.pick_mass!r}:{args.pick_mass!r}:1")
    specs = [sw.parse_param(t) for t in params]
    names = [s.name for s in specs]
    from fivebar_hil.config import load_config

    load_config(args.config)          # a bad description: one line before anything runs
    points = sw.points_of(specs, args.runs, args.seed)
    out = Path(args.out) if args.out else Path("runs") / time.strftime("sweep-%Y%m%d-%H%M%S")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"--out {out}: cannot create the directory: {e.strerror}") from None
    bar = sw.Progress(len(points))          # on stderr: the JSON goes to stdout
    if args.controller is not None:
        from fivebar_hil.control.registry import resolve_controller

        resolve_controller(args.controller)     # a name that does not resolve: one line before anything runs
    opts = sw.PointOptions(args.config, args.trajectory, args.duration, not args.no_baseline, args.matched,
                        args.controller, args.stability_grid)
    res = sw.run_sweep(points, args.seed, opts, scheduler=args.scheduler, workers=args.workers, progress=bar.step)
    files = {"table": str(sw.write_table(res, names, out))}
    grid = [s.name for s in specs if s.n is not None and s.n > 1]
    if len(grid) >= 2:
        md = out / "reductions.md"
        md.write_text(sw.reduction_markdown(res.points, grid[0], grid[1]))
        files["reductions"] = str(md)
        if not args.no_plots:
            try:
                title = f"controller {args.controller or 'default'}, seed {args.seed}"
                files["reductions_plot"] = str(sw.plot_reductions(res.points, grid[0], grid[1],
                                                                  out / "reductions.png", title))
            except Exception as e:  # noqa: BLE001 - the table is written; a plot is not worth a traceback
                print(f"warning: reductions plot not written: {e}", file=sys.stderr)
    doc: dict[str, Any] = {"runs": res.runs, "wall_s": round(res.wall_s, 3), "runs_per_min": res.runs_per_min,
                           "moves_per_min": res.moves_per_min,
                           "points_count": len(res.points), "where": res.where, "workers": res.workers,
                           "params": [vars(s) for s in specs], "seed": args.seed, "matched": args.matched,
                           "controller": args.controller, "summary": sw.reduction_summary(res.points),
                           "points": [{"params": p["params"], "seed": p["seed"], "summary": p["summary"],
                                       **({"baseline": p["baseline"], "reduction": p["reduction"]}
                                          if "baseline" in p else {}),
                                       **({"stability": p["stability"]} if "stability" in p else {})}
                                      for p in res.points]}
    if not args.no_plots:
        _plots(args, res, names, out, doc, files)
    doc["files"] = files
    (out / "sweep.json").write_text(json.dumps(doc, indent=1) + "\n")
    if args.json:
        print(json.dumps(doc))
    else:
        _print(res, files, doc["summary"])
    return 0


def _check(args: argparse.Namespace) -> None:
    """The options on their own (one-line UserError)."""
    from fivebar_hil.runners.session import check_seed

    check_seed(args.seed)                       # the same rule and message as run, timing and plant
    if args.workers is not None and args.workers < 1:
        raise UserError(f"--workers {args.workers}: must be >= 1")
    if args.scheduler is not None and not args.scheduler.startswith(("tcp://", "tls://", "inproc://", "ucx://")):
        raise UserError(f"--scheduler {args.scheduler!r}: expected an address like tcp://HOST:PORT")
    if not 0 <= args.stability_grid <= 50:
        raise UserError(f"--stability-grid {args.stability_grid}: must be in [0, 50]")


def _plots(args: argparse.Namespace, res, names: list[str], out: Path, doc: dict, files: dict) -> None:
    """vibration.png and, with ``--stability-grid``, the stability map (a plot that fails: a warning)."""
    from fivebar_hil.runners.sweep import plot_parameters, plot_stability, stability_map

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
            smap = stability_map(args.config, pay, eis, n2=args.stability_grid, n3=args.stability_grid,
                                 controller=args.controller)
            doc["stability"] = smap
            files["stability_plot"] = str(plot_stability(smap, out / "stability.png"))
    except Exception as e:  # noqa: BLE001 - the table is written; a plot is not worth a traceback
        print(f"warning: plots not written: {e}", file=sys.stderr)


def _print(res, files: dict, summary: dict) -> None:
    print(f"sweep: {len(res.points)} points, {res.runs} simulations in {res.wall_s:.1f} s "
          f"({res.runs_per_min:.0f} per minute, {res.moves_per_min:.0f} whole moves a minute, {res.where})")
    print(f"completed: {summary['points'] - summary['stopped']} of {summary['points']} ({summary['stopped']} "
          "stopped by a check)")
    ok = [p for p in res.points if p["summary"]["stopped_by"] == "completed"]
    red = [p["reduction"] for p in ok if p.get("reduction")]
    if red:
        print(f"reduction (no damping / damping, residual RMS; a stopped run counts 0): min {summary['min']:.1f}x, "
              f"median {summary['median']:.1f}x, max {max(red):.1f}x; >= 3x at {100 * summary['share_ge_3']:.0f} %, "
              f">= 10x at {100 * summary['share_ge_10']:.0f} % of the points")
    if summary["max_radius"] is not None:
        verdict = "holds" if summary["certificate_holds"] else "FAILS"
        print(f"stability certificate: largest closed-loop spectral radius {summary['max_radius']:.5f} over every "
              f"point's plant and the workspace: {verdict} (< 1)")
    print("files: " + ", ".join(files.values()))
