"""Parameter sweeps of the closed loop: the plant varies, the controller keeps the description it was designed for.

A point is a set of plant parameters (:data:`PARAMETERS`) and a seed; it is run by
:func:`run_point` on the bus-less lockstep path (:func:`fivebar_hil.runners.sim.simulate`, the same
records and summary as ``fivebar-hil run --plant-config ... --json``: ``vcan_tests/sim``), once
with the damping controller and, for the reduction, once with ``--no-damping`` on the same plant
and seed.  Points run in a local process pool (:mod:`concurrent.futures`) or on a Dask
distributed cluster (:mod:`dask.distributed`); a point's result depends only on its parameters and
seed, so both give the same numbers.

Parameters (``--param NAME=LO:HI[:N]``): with ``:N`` a grid of N values from LO to HI (the grids
of all such parameters are crossed); without, a uniform draw per run from ``--runs N`` Monte Carlo
draws (seeded by ``--seed``).  Point ``i`` (in order) runs with plant seed ``seed + i``.
"""
from __future__ import annotations

import dataclasses
import itertools
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fivebar_hil.config import RobotConfig, load_config
from fivebar_hil.errors import UserError
from fivebar_hil.machine.blas import with_one_blas_thread

#: sweepable parameters: name -> (unit, what it does to the plant's description)
PARAMETERS = {
    "payload_mass": ("kg", "tip payload [beam] payload_mass (absolute)"),
    "ei_scale": ("-", "bending stiffness: [beam] youngs_modulus times this"),
    "hub_inertia_scale": ("-", "every [[joints]] hub_inertia times this"),
    "friction_scale": ("-", "every [[joints]] viscous and coulomb times this"),
    "noise_scale": ("-", "[gauge] noise_std times this"),
    "rate_hz": ("Hz", "loop = SYNC rate of controller and plant (the controller is designed at it)"),
    "pick_mass": ("kg", "the pick-and-place grips a part of this mass at its start pose, releases it at its place "
                        "pose"),
}


@dataclass(frozen=True)
class ParamSpec:
    """``NAME=LO:HI[:N]``: a grid of ``n`` values, or a uniform draw (``n`` None)."""

    name: str
    lo: float
    hi: float
    n: int | None

    def values(self) -> np.ndarray:
        assert self.n is not None
        return np.linspace(self.lo, self.hi, self.n) if self.n > 1 else np.array([self.lo])


def parse_param(text: str) -> ParamSpec:
    """``NAME=LO:HI[:N]`` -> :class:`ParamSpec`; a :class:`UserError` naming what is wrong."""
    if "=" not in text:
        raise UserError(f"--param {text!r}: expected NAME=LO:HI[:N]")
    name, rng = (s.strip() for s in text.split("=", 1))
    if name not in PARAMETERS:
        raise UserError(f"--param {text!r}: unknown parameter {name!r}; parameters: {', '.join(PARAMETERS)}")
    parts = rng.split(":")
    if len(parts) not in (2, 3):
        raise UserError(f"--param {text!r}: expected NAME=LO:HI[:N]")
    try:
        lo, hi = float(parts[0]), float(parts[1])
    except ValueError:
        raise UserError(f"--param {text!r}: LO and HI must be numbers") from None
    n = None
    if len(parts) == 3:
        try:
            n = int(parts[2])
        except ValueError:
            raise UserError(f"--param {text!r}: N must be a whole number") from None
        if not 1 <= n <= 1000:
            raise UserError(f"--param {text!r}: N must be in [1, 1000]")
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
        raise UserError(f"--param {text!r}: needs finite LO <= HI")
    minimum = {"payload_mass": 0.0, "rate_hz": 1.0, "pick_mass": 0.0}.get(name)
    if minimum is not None and lo < minimum:
        raise UserError(f"--param {text!r}: {name} must be >= {minimum:g} {PARAMETERS[name][0]}")
    if minimum is None and lo <= 0:
        raise UserError(f"--param {text!r}: a scale must be > 0")
    return ParamSpec(name, lo, hi, n)


def points_of(specs: list[ParamSpec], runs: int | None, seed: int) -> list[dict[str, float]]:
    """The sweep's points: the crossed grids, each with ``runs`` Monte Carlo draws of the other parameters."""
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise UserError("--param: a parameter is given twice")
    grid = [s for s in specs if s.n is not None]
    mc = [s for s in specs if s.n is None]
    if runs is not None and runs < 1:
        raise UserError(f"--runs {runs}: must be >= 1")
    n_mc = runs if runs is not None else (20 if mc else 1)
    rng = np.random.default_rng(seed)
    out = []
    for combo in itertools.product(*[s.values() for s in grid]) if grid else [()]:
        for _ in range(n_mc):
            p = {s.name: float(v) for s, v in zip(grid, combo, strict=False)}
            for s in mc:
                p[s.name] = float(rng.uniform(s.lo, s.hi))
            out.append(p)
    return out


def plant_for(base: RobotConfig, params: dict[str, float]) -> RobotConfig:
    """The plant's description: ``base`` with the point's parameters applied (see :data:`PARAMETERS`)."""
    beam, joints, gauge = base.beam, base.joints, base.gauge
    if "payload_mass" in params:
        beam = dataclasses.replace(beam, payload_mass=params["payload_mass"])
    if "ei_scale" in params:
        beam = dataclasses.replace(beam, youngs_modulus=beam.youngs_modulus * params["ei_scale"])
    if "hub_inertia_scale" in params:
        joints = tuple(dataclasses.replace(j, hub_inertia=j.hub_inertia * params["hub_inertia_scale"]) for j in joints)
    if "friction_scale" in params:
        f = params["friction_scale"]
        joints = tuple(dataclasses.replace(j, viscous=j.viscous * f, coulomb=j.coulomb * f) for j in joints)
    if "noise_scale" in params:
        gauge = dataclasses.replace(gauge, noise_std=gauge.noise_std * params["noise_scale"])
    return dataclasses.replace(base, beam=beam, joints=joints, gauge=gauge)


@dataclass(frozen=True)
class PointOptions:
    """What every point of a sweep shares: the controller's description (``config``), the move, the baseline
    runs, ``matched`` (the controller designed on each point's plant), the ``controller`` (default: the
    description's, else the default) and the stability certificate's (q2, q3) grid (0: none)."""

    config: str | None = None
    trajectory: str = "pick-and-place"
    duration: float | None = None
    baseline: bool = True
    matched: bool = False
    controller: str | None = None
    certificate_grid: int = 7


@with_one_blas_thread
def run_point(params: dict[str, float], seed: int, opts: PointOptions | None = None) -> dict[str, Any]:
    """One point: the summary with damping (as ``run --json``), the ``--no-damping`` baseline, the reduction,
    and the stability certificate of the linear part on the point's plant (:func:`certificate`).

    ``opts.matched``: the controller is designed on the point's plant description (the simplified-model design
    for that plant: what is left is the effect of the terms the design model drops), else on ``opts.config``.
    """
    from fivebar_hil.control.registry import DEFAULT_CONTROLLER, has_damping_option
    from fivebar_hil.runners.sim import simulate

    o = opts or PointOptions()
    cfg = load_config(o.config)
    plant = plant_for(cfg, params)
    name = o.controller or cfg.controller.name or DEFAULT_CONTROLLER
    # a controller without a damping option has no --no-damping run to compare with
    baseline = o.baseline and has_damping_option(name)
    if o.matched:
        cfg = plant
    rate = params.get("rate_hz")
    pick = params.get("pick_mass") or None
    kw: dict[str, Any] = {"plant_config": plant, "rate": rate, "trajectory": o.trajectory, "duration": o.duration,
                          "seed": seed, "controller": o.controller, "pick_mass": pick}
    t0 = time.process_time()
    on = simulate(cfg, **kw)
    out: dict[str, Any] = {"params": dict(params), "seed": int(seed), "summary": on.summary}
    runs = 1
    moves = on.summary["cycles"] / on.planned_cycles
    if baseline:
        off = simulate(cfg, damping=False, **kw)
        out["baseline"] = off.summary
        a, b = on.summary.get("residual_vibration_rms_m"), off.summary.get("residual_vibration_rms_m")
        out["reduction"] = (b / a) if a and b and on.summary["stopped_by"] == "completed" else None
        runs = 2
        moves += off.summary["cycles"] / off.planned_cycles
    out["runs"] = runs
    out["moves"] = moves        # whole moves simulated: a run a check stopped counts its share of the move
    if o.certificate_grid:
        out["stability"] = point_certificate(cfg, plant, rate, o.controller, o.certificate_grid)
    out["cpu_s"] = time.process_time() - t0
    out["pid"] = os.getpid()
    return out


def point_certificate(cfg: RobotConfig, plant: RobotConfig, rate: float | None, controller: str | None,
                      n: int) -> dict[str, Any] | None:
    """The stability certificate (:func:`fivebar_hil.analysis.stability.certificate`, ``n x n``) of the
    controller designed on ``cfg`` closed around ``plant``; None for a controller the analysis does not cover
    (not a built-in damping controller) or the single-link rig."""
    from fivebar_hil.analysis.stability import certificate, default_controller
    from fivebar_hil.config import RobotKind
    from fivebar_hil.control.host import build_host
    from fivebar_hil.runners.sim import _setup, resolve

    if cfg.kind is not RobotKind.FIVEBAR:
        return None
    c = resolve(cfg, rate)
    setup = _setup(c, "hold", None)
    host = build_host(c, setup.design, setup.trajectory, controller or c.controller.name or None)
    try:
        default_controller(host)
    except TypeError:
        return None
    return certificate(dataclasses.replace(plant, bus=c.bus), setup.design, host, n, n)


def reduction_summary(points: list[dict[str, Any]]) -> dict[str, Any]:
    """The figures the damping is judged by: runs a check stopped, the smallest reduction, the share of points
    at >= 3x and >= 10x, the median (a stopped run or one without a reduction counts as 0), and the largest
    stability radius of the certificates (None without them)."""
    reds = sorted(float(p["reduction"]) if p["summary"]["stopped_by"] == "completed" and p.get("reduction")
                  else 0.0 for p in points)
    n = len(reds)
    radii = [p["stability"]["max_radius"] for p in points if p.get("stability")]
    return {"points": n, "stopped": sum(p["summary"]["stopped_by"] != "completed" for p in points),
            "min": reds[0] if n else None, "median": float(np.median(reds)) if n else None,
            "share_ge_3": sum(r >= 3 for r in reds) / n if n else None,
            "share_ge_10": sum(r >= 10 for r in reds) / n if n else None,
            "max_radius": max(radii) if radii else None,
            "certificate_holds": all(r < 1.0 for r in radii) if radii else None}


def reduction_markdown(points: list[dict[str, Any]], rows: str, cols: str) -> str:
    """The reductions as a Markdown table, ``rows`` x ``cols`` parameters (``X``: a run a check stopped).  Where
    several points share a cell (a third swept parameter, Monte Carlo draws) the cell is the worst of them (``X``
    if any stopped, else the smallest reduction), and a line above the table says so."""
    cells: dict[tuple[float, float], list[dict[str, Any]]] = {}
    for p in points:
        cells.setdefault((round(p["params"][rows], 6), round(p["params"][cols], 6)), []).append(p)
    rv, cv = sorted({k[0] for k in cells}), sorted({k[1] for k in cells})
    out = []
    if any(len(v) > 1 for v in cells.values()):
        others = sorted({k for p in points for k in p["params"]} - {rows, cols})
        over = ", ".join(others) if others else "the draws"
        out += [f"Each cell: the worst of its {max(len(v) for v in cells.values())} points (over {over}).", ""]
    out += [f"| {rows} \\ {cols} | " + " | ".join(f"{c:g}" for c in cv) + " |", "|---" * (len(cv) + 1) + "|"]
    for r in rv:
        line = []
        for c in cv:
            group = cells.get((r, c))
            if not group:
                line.append("")
            elif any(p["summary"]["stopped_by"] != "completed" or p.get("reduction") is None for p in group):
                line.append("X")
            else:
                line.append(f"{min(p['reduction'] for p in group):.1f}")
        out.append(f"| {r:g} | " + " | ".join(line) + " |")
    return "\n".join(out) + "\n"


def prepare_worker(config: str | None = None, trajectory: str = "pick-and-place") -> int:
    """Make this process ready for sweep points: the controller's design, the trajectory and the compiled plant
    kernel (a one-cycle simulation); returns the process id.  Run on every Dask worker with ``client.run``."""
    from fivebar_hil.runners.sim import simulate

    simulate(load_config(config), trajectory=trajectory, duration=1e-9, damping=True)
    return os.getpid()


def _point_task(args: tuple) -> dict[str, Any]:
    return run_point(*args)


@dataclass
class SweepResult:
    points: list[dict[str, Any]]
    wall_s: float
    runs: int
    workers: int
    where: str

    @property
    def runs_per_min(self) -> float:
        """Simulations a minute (each run counts one, also one that a check stopped early)."""
        return 60.0 * self.runs / self.wall_s if self.wall_s > 0 else math.nan

    @property
    def moves_per_min(self) -> float:
        """Whole moves simulated a minute: simulated cycles over the cycles of the move (a run stopped halfway
        counts one half)."""
        moves = sum(float(p["moves"]) for p in self.points)
        return 60.0 * moves / self.wall_s if self.wall_s > 0 else math.nan


class Progress:
    """A progress bar on stderr (one line rewritten on a terminal, a line every 10 % otherwise)."""

    def __init__(self, total: int, quiet: bool = False, label: str = "sweep"):
        self.total, self.done, self.t0 = total, 0, time.monotonic()
        self.tty = sys.stderr.isatty()
        self.quiet = quiet and not self.tty
        self.label = label
        self.next_pct = 10

    def step(self, n: int = 1) -> None:
        self.done += n
        if self.quiet:
            return
        el = time.monotonic() - self.t0
        width = 30
        fill = int(width * self.done / max(self.total, 1))
        rate = self.done / el * 60 if el > 0 else 0.0
        eta = (self.total - self.done) / (self.done / el) if self.done and el > 0 else math.nan
        line = (f"{self.label}: [{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total} points  "
                f"{rate:.0f} points/min  eta {eta:.0f} s")
        if self.tty:
            sys.stderr.write("\r" + line + ("\n" if self.done >= self.total else ""))
            sys.stderr.flush()
        elif 100 * self.done >= self.next_pct * self.total:
            sys.stderr.write(line + "\n")
            self.next_pct += 10


def run_sweep(points: list[dict[str, float]], seed: int, opts: PointOptions | None = None, *,
              scheduler: str | None = None, workers: int | None = None,
              progress: Callable[[int], None] | None = None) -> SweepResult:
    """Run every point (plant seed ``seed + i``) in a local process pool, or on the Dask cluster at ``scheduler``."""
    o = opts or PointOptions()
    tasks = [(p, seed + i, o) for i, p in enumerate(points)]
    results: list[dict[str, Any] | None] = [None] * len(tasks)
    t0 = time.monotonic()
    if scheduler is not None:
        from dask.distributed import Client, as_completed

        try:
            client = Client(scheduler, timeout=30)
        except (OSError, TimeoutError) as e:
            raise UserError(f"--scheduler {scheduler}: cannot connect: {e}") from None
        try:
            n_workers = len(client.scheduler_info().get("workers", {}))
            t0 = time.monotonic()
            futs = client.map(_point_task, tasks, pure=False)
            index = {f.key: i for i, f in enumerate(futs)}
            for fut in as_completed(futs):
                results[index[fut.key]] = fut.result()
                if progress:
                    progress(1)
        finally:
            client.close()
        where = f"dask {scheduler}"
    else:
        from concurrent.futures import ProcessPoolExecutor
        from concurrent.futures import as_completed as cf_completed

        n_workers = workers or os.cpu_count() or 1
        if n_workers == 1:
            for i, t in enumerate(tasks):
                results[i] = _point_task(t)
                if progress:
                    progress(1)
        else:
            import multiprocessing

            ctx = multiprocessing.get_context("spawn" if sys.platform == "darwin" else "fork")
            with ProcessPoolExecutor(max_workers=n_workers, mp_context=ctx) as pool:
                pending = {pool.submit(_point_task, t): i for i, t in enumerate(tasks)}
                for done_fut in cf_completed(pending):
                    results[pending[done_fut]] = done_fut.result()
                    if progress:
                        progress(1)
        where = f"local pool of {n_workers}"
    wall = time.monotonic() - t0
    done = [r for r in results if r is not None]
    return SweepResult(done, wall, sum(int(r["runs"]) for r in done), n_workers, where)


# ---------------------------------------------------------------------- outputs

def table_rows(res: SweepResult, names: list[str]) -> tuple[list[str], list[list[Any]]]:
    cols = ["point", "seed", *names, "stopped_by", "residual_vibration_rms_m", "peak_vibration_m",
            "baseline_residual_vibration_rms_m", "reduction", "tracking_rms_q1_rad", "tracking_rms_q2_rad",
            "tracking_rms_q3_rad", "estimation_rms_m", "cpu_s"]
    rows = []
    for i, p in enumerate(res.points):
        s, b = p["summary"], p.get("baseline") or {}
        tr = s.get("tracking_rms_rad") or [None] * 3
        rows.append([i, p["seed"], *[p["params"].get(n) for n in names], s.get("stopped_by"),
                     s.get("residual_vibration_rms_m"), s.get("peak_vibration_m"),
                     b.get("residual_vibration_rms_m"), p.get("reduction"), *(list(tr) + [None] * 3)[:3],
                     s.get("estimation_rms_m"), round(p.get("cpu_s", math.nan), 4)])
    return cols, rows


def write_table(res: SweepResult, names: list[str], directory: Path) -> Path:
    """``points.parquet`` when pyarrow is installed, else ``points.csv``."""
    cols, rows = table_rows(res, names)
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq

        path = directory / "points.parquet"
        pq.write_table(pa.table({c: [r[i] for r in rows] for i, c in enumerate(cols)}), path)
        return path
    except ImportError:
        import csv

        path = directory / "points.csv"
        with path.open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(cols)
            for r in rows:
                w.writerow(["" if v is None else v for v in r])
        return path


def plot_parameters(res: SweepResult, names: list[str], directory: Path) -> Path:
    """Residual vibration (with and without damping) and its reduction against each parameter."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = names or ["point"]
    fig, axes = plt.subplots(2, len(names), figsize=(4.2 * len(names), 6.5), squeeze=False)
    for c, name in enumerate(names):
        x = np.array([p["params"].get(name, i) if name != "point" else i for i, p in enumerate(res.points)], float)
        on = np.array([_num(p["summary"].get("residual_vibration_rms_m")) for p in res.points])
        off = np.array([_num((p.get("baseline") or {}).get("residual_vibration_rms_m")) for p in res.points])
        red = np.array([_num(p.get("reduction")) for p in res.points])
        ok = np.array([p["summary"].get("stopped_by") == "completed" for p in res.points])
        ax = axes[0, c]
        ax.semilogy(x[ok], 1e3 * on[ok], "o", ms=3, label="damping")
        if np.any(np.isfinite(off)):
            ax.semilogy(x, 1e3 * off, "x", ms=3, label="no damping")
        if np.any(~ok):
            ax.plot(x[~ok], np.full((~ok).sum(), np.nanmax(1e3 * np.concatenate([on, off])) if ok.any() else 1.0),
                    "rv", ms=5, label="stopped by a check")
        ax.set_xlabel(f"{name} ({PARAMETERS.get(name, ('-',))[0]})")
        ax.set_ylabel("residual vibration RMS (mm)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
        ax = axes[1, c]
        ax.semilogy(x[ok], red[ok], "o", ms=3)
        ax.axhline(10.0, color="k", ls="--", lw=1, label="10x")
        ax.set_xlabel(f"{name} ({PARAMETERS.get(name, ('-',))[0]})")
        ax.set_ylabel("reduction (no damping / damping)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.tight_layout()
    path = directory / "vibration.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_reductions(points: list[dict[str, Any]], rows: str, cols: str, path: Path, title: str = "") -> Path:
    """The reductions over two grid parameters as a map (log colour scale, 10x and 3x contours; a cross where a
    check stopped the run), beside the largest stability radius of each point's certificate when there is one."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm, TwoSlopeNorm

    cells = {(round(p["params"][rows], 6), round(p["params"][cols], 6)): p for p in points}
    rv, cv = sorted({k[0] for k in cells}), sorted({k[1] for k in cells})
    red = np.full((len(rv), len(cv)), np.nan)
    rad = np.full_like(red, np.nan)
    stopped = []
    for (r, c), p in cells.items():
        i, j = rv.index(r), cv.index(c)
        if p["summary"]["stopped_by"] != "completed" or not p.get("reduction"):
            stopped.append((c, r))
        else:
            red[i, j] = p["reduction"]
        if p.get("stability"):
            rad[i, j] = p["stability"]["max_radius"]
    panels = 2 if np.isfinite(rad).any() else 1
    fig, axes = plt.subplots(1, panels, figsize=(5.6 * panels, 4.4), squeeze=False)
    ax = axes[0, 0]
    im = ax.pcolormesh(cv, rv, np.clip(red, 0.1, None), norm=LogNorm(vmin=0.3, vmax=100), cmap="viridis",
                       shading="nearest")
    if np.isfinite(red).sum() > 3 and len(rv) > 1 and len(cv) > 1:
        ax.contour(cv, rv, np.nan_to_num(red, nan=0.0), levels=[3.0, 10.0], colors=["r", "w"], linewidths=1)
    if stopped:
        xs, ys = zip(*stopped, strict=True)
        ax.plot(xs, ys, "rx", ms=7, label="stopped by a check")
        ax.legend(fontsize=7, loc="upper right")
    fig.colorbar(im, ax=ax, label="reduction (no damping / damping)")
    ax.set_xlabel(f"{cols} ({PARAMETERS.get(cols, ('-',))[0]})")
    ax.set_ylabel(f"{rows} ({PARAMETERS.get(rows, ('-',))[0]})")
    ax.set_title("residual vibration reduction (white 10x, red 3x)", fontsize=9)
    if panels == 2:
        ax = axes[0, 1]
        lo, hi = min(float(np.nanmin(rad)), 1.0 - 1e-4), max(float(np.nanmax(rad)), 1.0 + 1e-4)
        im = ax.pcolormesh(cv, rv, rad, norm=TwoSlopeNorm(vcenter=1.0, vmin=lo, vmax=hi), cmap="RdBu_r",
                           shading="nearest")
        fig.colorbar(im, ax=ax, label="largest closed-loop spectral radius")
        ax.set_xlabel(f"{cols} ({PARAMETERS.get(cols, ('-',))[0]})")
        ax.set_title("stability certificate over the workspace (< 1 stable)", fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _num(v: Any) -> float:
    return float(v) if isinstance(v, (int, float)) and v is not None else math.nan


def stability_map(config: str | None, payloads: list[float], ei_scales: list[float] | None = None, n2: int = 7,
                  n3: int = 7, controller: str | None = None) -> dict[str, Any]:
    """Spectral radius of the controller (designed on ``config``) closed around the linearised full model
    of the plant with each EI scale and payload, over the joint-limit box of (q2, q3).

    ``radius[e][p][a][b]``: EI scale ``e``, payload ``p``, ``q2[a]``, ``q3[b]``; < 1 is stable.
    """
    from controllers.trajectory import trajectory_from_spec
    from fivebar_hil.analysis.stability import closed_loop_radius
    from fivebar_hil.control.design import design_loop
    from fivebar_hil.control.host import build_host
    from fivebar_hil.runners.session import rigid_torque_check

    ei_scales = ei_scales or [1.0]
    cfg = load_config(config)
    design = design_loop(cfg, cfg.bus.rate_hz)
    torque_fn, limit = rigid_torque_check(cfg)
    traj, _ = trajectory_from_spec("hold", cfg, torque_fn, limit)
    host = build_host(cfg, design, traj, controller)
    j2, j3 = cfg.joints[1], cfg.joints[2]
    q2s = np.linspace(j2.position_min, j2.position_max, n2)
    q3s = np.linspace(j3.position_min, j3.position_max, n3)
    radius = np.zeros((len(ei_scales), len(payloads), n2, n3))
    hz = np.zeros_like(radius)
    for e, es in enumerate(ei_scales):
        for i, m in enumerate(payloads):
            plant = plant_for(cfg, {"payload_mass": m, "ei_scale": es})
            for a, q2 in enumerate(q2s):
                for b, q3 in enumerate(q3s):
                    pt = closed_loop_radius(plant, design, host, float(q2), float(q3))
                    radius[e, i, a, b], hz[e, i, a, b] = pt.radius, pt.slowest_hz
    return {"payload_mass": [float(m) for m in payloads], "ei_scale": [float(v) for v in ei_scales],
            "q2": q2s.tolist(), "q3": q3s.tolist(), "radius": radius.tolist(),
            "max_radius": radius.max(axis=(2, 3)).tolist(),
            # frequency (Hz) of the eigenvalue of largest modulus: ~0 for the slow rigid/integral modes, a
            # modal frequency for a vibration that grows or decays slowest
            "dominant_hz": hz.tolist()}


def plot_stability(smap: dict[str, Any], path: Path) -> Path:
    """Per EI scale (rows) the radius over (q2, q3) for each payload, and the worst over the workspace."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import TwoSlopeNorm

    r = np.array(smap["radius"])
    ne, n = r.shape[0], r.shape[1]
    fig, axes = plt.subplots(ne, n + 1, figsize=(2.8 * (n + 1), 2.7 * ne), squeeze=False)
    # a diverging scale centred on 1: blue is stable, red grows, white is the border
    lo, hi = min(float(r.min()), 1.0 - 1e-3), max(float(r.max()), 1.0 + 1e-3)
    norm = TwoSlopeNorm(vcenter=1.0, vmin=lo, vmax=hi)
    q2, q3 = np.array(smap["q2"]), np.array(smap["q3"])
    for e in range(ne):
        im = None
        for i in range(n):
            ax = axes[e, i]
            im = ax.pcolormesh(q3, q2, r[e, i], norm=norm, shading="nearest", cmap="RdBu_r")
            if r[e, i].min() < 1.0 < r[e, i].max():
                ax.contour(q3, q2, r[e, i], levels=[1.0], colors="r")
            ax.set_title(f"EI x {smap['ei_scale'][e]:g}, payload {smap['payload_mass'][i]:g} kg", fontsize=8)
            ax.set_xlabel("q3 (rad)", fontsize=8)
            if i == 0:
                ax.set_ylabel("q2 (rad)", fontsize=8)
        if im is not None:
            fig.colorbar(im, ax=axes[e, n - 1], label="spectral radius")
        ax = axes[e, n]
        ax.plot(smap["payload_mass"], np.array(smap["max_radius"])[e], "o-")
        ax.axhline(1.0, color="r", ls="--", lw=1)
        ax.set_xlabel("payload (kg)", fontsize=8)
        ax.set_ylabel("max over workspace", fontsize=8)
        ax.grid(alpha=0.3)
    fig.suptitle("closed-loop spectral radius of the design on the linearised full model (< 1 stable)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
