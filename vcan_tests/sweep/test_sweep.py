"""Sweeps: each point's summary is `run --json`'s for the same plant and seed; pool and Dask give the same points."""
from __future__ import annotations

import json

import pytest

from fivebar_hil.cli import main
from fivebar_hil.sweep import SweepResult, parse_param, plant_for, points_of, run_point, run_sweep
from fivebar_hil.config import load_config
from fivebar_hil.errors import UserError

#: what only the bus path has
BUS_ONLY = {"wall_s", "log_dir", "safe_stop_s", "safe_stop",
            # what made the run and what it wrote: its own command, start time, bus handle and files
            "version", "started_utc", "command_line", "config", "config_source", "config_sha256", "seed",
            "embedded", "interface", "channel", "bitrate", "config_bitrate", "trajectory", "trajectory_sha256",
            "controller", "files"}


def _robot(tmp_path) -> str:
    p = tmp_path / "robot.toml"
    p.write_text('base = "fivebar"\n[bus]\nheartbeat_consumer_ms = 10000\n')
    return str(p)


def test_a_point_is_the_summary_of_run_json(tmp_path, capsys) -> None:
    """Every parameter at once, against `fivebar-hil run --plant-config --rate --seed --json` on the CAN stack."""
    params = {"payload_mass": 0.3, "ei_scale": 1.2, "hub_inertia_scale": 1.5, "friction_scale": 2.0,
              "noise_scale": 3.0, "rate_hz": 250.0}
    robot = _robot(tmp_path)
    plant = plant_for(load_config(robot), params)
    beam, g = plant.beam, plant.gauge
    j = plant.joints
    text = ['base = "fivebar"', "[bus]", "heartbeat_consumer_ms = 10000", "[beam]",
            f"payload_mass = {beam.payload_mass!r}", f"youngs_modulus = {beam.youngs_modulus!r}", "[gauge]",
            f"noise_std = {g.noise_std!r}"]
    for jj in j:
        text += ["[[joints]]", f"hub_inertia = {jj.hub_inertia!r}", f"viscous = {jj.viscous!r}",
                 f"coulomb = {jj.coulomb!r}"]
    pfile = tmp_path / "plant.toml"
    pfile.write_text("\n".join(text) + "\n")
    point = run_point(params, 11, robot, duration=2.0)
    assert main(["run", "--config", robot, "--plant-config", str(pfile), "--rate", "250", "--seed", "11",
                 "--duration", "2", "--log-dir", str(tmp_path / "run"), "--no-plots", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    mine = {k: v for k, v in point["summary"].items() if k not in BUS_ONLY}
    theirs = {k: v for k, v in summary.items() if k not in BUS_ONLY}
    assert mine == theirs
    assert point["baseline"]["damping"] is False and point["reduction"] > 1.0


def test_points_grid_and_monte_carlo() -> None:
    specs = [parse_param("payload_mass=0:0.5:3"), parse_param("ei_scale=0.7:1.3")]
    pts = points_of(specs, 4, seed=3)
    assert len(pts) == 12 and [p["payload_mass"] for p in pts[::4]] == [0.0, 0.25, 0.5]
    assert all(0.7 <= p["ei_scale"] <= 1.3 for p in pts)
    assert pts == points_of(specs, 4, seed=3) and pts != points_of(specs, 4, seed=4)
    for bad, what in (("mass=0:1", "unknown parameter"), ("ei_scale=1:0.5", "LO <= HI"),
                      ("ei_scale=0:1:3", "scale must be > 0"), ("rate_hz=100:200:0", r"N must be in"),
                      ("payload_mass", "NAME=LO:HI")):
        with pytest.raises(UserError, match=what):
            parse_param(bad)


def test_sweep_command_bad_input_is_one_line(tmp_path, capsys) -> None:
    assert main(["sweep", "--param", "mass=0:1", "--out", str(tmp_path / "s")]) == 2
    assert main(["sweep", "--param", "ei_scale=0.9:1.1:2", "--scheduler", "localhost:1", "--out",
                 str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("fivebar-hil sweep: error:") for line in err)


@pytest.fixture(scope="module")
def local_points(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweep")
    pts = points_of([parse_param("payload_mass=0:0.4:2"), parse_param("ei_scale=0.8:1.2:2")], None, 0)
    return pts, run_sweep(pts, 5, duration=1.0, workers=2), d


def test_local_pool_equals_one_process(local_points) -> None:
    pts, res, _ = local_points
    assert [p["params"] for p in res.points] == pts
    for i, p in enumerate(res.points):
        one = run_point(pts[i], 5 + i, None, duration=1.0)
        assert {k: v for k, v in p["summary"].items() if k != "wall_s"} == \
            {k: v for k, v in one["summary"].items() if k != "wall_s"}
    assert res.runs == 2 * len(pts)


@pytest.mark.parametrize("n_workers", [1, 2])
def test_dask_cluster_gives_the_same_points(local_points, n_workers) -> None:
    distributed = pytest.importorskip("distributed")
    pts, res, _ = local_points
    with distributed.LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        dres = run_sweep(pts, 5, duration=1.0, scheduler=cluster.scheduler_address)
    assert dres.workers == n_workers
    strip = [{k: v for k, v in p["summary"].items() if k != "wall_s"} for p in res.points]
    assert [{k: v for k, v in p["summary"].items() if k != "wall_s"} for p in dres.points] == strip
    assert [p["reduction"] for p in dres.points] == [p["reduction"] for p in res.points]


def test_sweep_command_writes_table_plots_and_json(tmp_path, capsys) -> None:
    out = tmp_path / "sweep"
    assert main(["sweep", "--param", "payload_mass=0:0.4:2", "--runs", "1", "--duration", "1", "--workers", "2",
                 "--stability-grid", "2", "--out", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert doc["runs"] == 4 and len(doc["points"]) == 2 and doc["runs_per_min"] > 0
    assert 0 < doc["moves_per_min"] <= doc["runs_per_min"]
    assert {"params", "summary"} <= set(doc["points"][0])
    for f in ("table", "vibration_plot", "stability_plot"):
        assert (tmp_path / "sweep" / doc["files"][f].split("/")[-1]).stat().st_size > 0
    r = doc["stability"]["radius"]            # [EI scale][payload][q2][q3]
    assert len(r) == 1 and len(r[0]) == 2 and all(0 < v < 10 for p in r[0] for row in p for v in row)


def test_a_run_stopped_by_a_check_counts_its_share_of_the_move() -> None:
    """`moves`: simulated cycles over the move's; the throughput in whole moves counts a stopped run by its share."""
    stopped = run_point({"ei_scale": 0.03}, 1, duration=2.0)     # a strip 3 % as stiff: a check stops both runs
    whole = run_point({"payload_mass": 0.1}, 1, duration=0.5)
    assert stopped["summary"]["stopped_by"] != "completed" and stopped["baseline"]["stopped_by"] != "completed"
    assert stopped["moves"] == pytest.approx((stopped["summary"]["cycles"] + stopped["baseline"]["cycles"]) / 1000)
    assert 0 < stopped["moves"] < 2 and whole["moves"] == 2.0
    res = SweepResult([stopped, whole], 60.0, 4, 1, "test")
    assert res.runs_per_min == 4.0 and res.moves_per_min == pytest.approx(stopped["moves"] + 2.0)
