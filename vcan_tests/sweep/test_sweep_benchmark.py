"""Sweep throughput (benchmark marker): default-move simulations per minute, local pool and Dask 1/2 workers.

Ratios only in assertions-free output: the machine is shared; the figures go to the report with its load.
The baseline of the target (300 a minute where one lockstep run through the CAN stack took 4.9 s, about 25 a
minute: 12x) is measured in the same run: one default run through the CAN stack with the embedded plant.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from fivebar_hil.session import Session, SessionOptions
from fivebar_hil.sweep import parse_param, points_of, prepare_worker, run_sweep


@pytest.mark.benchmark
def test_sweep_throughput(tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    pts = points_of([parse_param("payload_mass=0:0.5:6"), parse_param("ei_scale=0.7:1.3:4")], None, 0)
    load = os.getloadavg()
    run_sweep(pts[:1], 0, workers=1)        # this process's first simulation loads the compiled kernel, designs
    one = run_sweep(pts, 0, workers=1)      # the same points: a point stopped early by a check is cheaper
    pool = run_sweep(pts, 0, workers=2)
    Session(SessionOptions(seed=0, log_dir=str(tmp_path / "warm"))).execute()      # imports, first bus
    t0 = time.monotonic()
    can_run = Session(SessionOptions(seed=0, log_dir=str(tmp_path / "can"))).execute()
    can_s = time.monotonic() - t0
    assert can_run.stopped_by == "completed"
    out = [f"load average {load[0]:.1f}; {len(pts)} points x 2 simulations (damping, baseline)",
           f"one process: {one.runs_per_min:.0f} simulations/min ({one.moves_per_min:.0f} whole moves/min)",
           f"local pool of 2: {pool.runs_per_min:.0f} simulations/min ({pool.moves_per_min:.0f} whole moves/min, "
           f"{pool.runs_per_min / one.runs_per_min:.2f}x)",
           f"one default run through the CAN stack (embedded plant, lockstep): {can_s:.2f} s wall, "
           f"{60 / can_s:.0f} a minute; the local pool {pool.runs_per_min * can_s / 60:.1f}x that "
           f"(the target's 300 against 25: 12x)"]
    for n in (1, 2):
        with distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                      dashboard_address=None) as cluster:
            with distributed.Client(cluster) as client:       # every worker designs and loads the kernel first
                assert len(client.run(prepare_worker)) == n
            d = run_sweep(pts, 0, scheduler=cluster.scheduler_address)
        out.append(f"dask {n} worker(s): {d.runs_per_min:.0f} simulations/min ({d.moves_per_min:.0f} whole moves/min, "
                   f"{d.runs_per_min / one.runs_per_min:.2f}x one process)")
    print("\n" + "\n".join(out))
