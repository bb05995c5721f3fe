"""Sweep throughput (benchmark marker): default-move simulations per minute, local pool and Dask 1/2 workers.

Ratios only in assertions-free output: the machine is shared; the figures go to the report with its load.
The baseline of the target (300 a minute where one lockstep run through the CAN stack took 4.9 s, about 25 a
minute: 12x) is measured in the same run: one default run through the CAN stack with the embedded plant.
Smoke mode (``--benchmark-smoke``): two points, a short move, Dask with one worker; the figures' shape only.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from fivebar_hil.runners.session import Session, SessionOptions
from fivebar_hil.runners.sweep import PointOptions, SweepResult, parse_param, points_of, prepare_worker, run_sweep
from vcan_tests import smoke

#: simulations only (no stability certificate): the throughput of the runs themselves
RUNS_ONLY = PointOptions(certificate_grid=0)
#: the smoke mode's: a short move
SMOKE_RUNS = PointOptions(certificate_grid=0, duration=0.5)


def _ran(name: str, r: SweepResult, n_points: int) -> None:
    """Smoke mode: every point ran (2 simulations each) and the throughput figures are finite and positive."""
    assert len(r.points) == n_points and r.runs == 2 * n_points, (name, len(r.points), r.runs)
    smoke.figures(f"{name}: wall s, simulations/min, moves/min", [r.wall_s, r.runs_per_min, r.moves_per_min], (3,))


@pytest.mark.benchmark
def test_sweep_throughput(tmp_path: Path, benchmark_smoke: bool) -> None:
    distributed = pytest.importorskip("distributed")
    dask_workers: tuple[int, ...]
    if benchmark_smoke:
        pts = points_of([parse_param("payload_mass=0:0.5:2")], None, 0)
        opts, duration, dask_workers = SMOKE_RUNS, 0.5, (1,)
    else:
        pts = points_of([parse_param("payload_mass=0:0.5:6"), parse_param("ei_scale=0.7:1.3:4")], None, 0)
        opts, duration, dask_workers = RUNS_ONLY, None, (1, 2)
    load = os.getloadavg()
    # this process's first simulation loads the compiled kernel, designs
    run_sweep(pts[:1], 0, opts, workers=1)
    one = run_sweep(pts, 0, opts, workers=1)      # the same points: a point stopped early by a check is cheaper
    pool = run_sweep(pts, 0, opts, workers=2)
    Session(SessionOptions(seed=0, log_dir=str(tmp_path / "warm"), duration=duration)).execute()  # imports, first bus
    t0 = time.monotonic()
    can_run = Session(SessionOptions(seed=0, log_dir=str(tmp_path / "can"), duration=duration)).execute()
    can_s = time.monotonic() - t0
    assert can_run.stopped_by == "completed"
    if benchmark_smoke:
        _ran("one process", one, len(pts))
        _ran("local pool of 2", pool, len(pts))
        smoke.figure("one run through the CAN stack (s)", can_s)
    out = [f"load average {load[0]:.1f}; {len(pts)} points x 2 simulations (damping, baseline)",
           f"one process: {one.runs_per_min:.0f} simulations/min ({one.moves_per_min:.0f} whole moves/min)",
           f"local pool of 2: {pool.runs_per_min:.0f} simulations/min ({pool.moves_per_min:.0f} whole moves/min, "
           f"{pool.runs_per_min / one.runs_per_min:.2f}x)",
           f"one default run through the CAN stack (embedded plant, lockstep): {can_s:.2f} s wall, "
           f"{60 / can_s:.0f} a minute; the local pool {pool.runs_per_min * can_s / 60:.1f}x that "
           f"(the target's 300 against 25: 12x)"]
    for n in dask_workers:
        with distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                      dashboard_address=None) as cluster:
            with distributed.Client(cluster) as client:       # every worker designs and loads the kernel first
                assert len(client.run(prepare_worker)) == n
            d = run_sweep(pts, 0, opts, scheduler=cluster.scheduler_address)
        if benchmark_smoke:
            _ran(f"dask {n} worker(s)", d, len(pts))
        out.append(f"dask {n} worker(s): {d.runs_per_min:.0f} simulations/min ({d.moves_per_min:.0f} whole moves/min, "
                   f"{d.runs_per_min / one.runs_per_min:.2f}x one process)")
    print("\n" + "\n".join(out))
