"""Sweeps: each point's summary is `run --json`'s for the same plant and seed; pool and Dask give the same points."""
from __future__ import annotations

import json

import pytest

from fivebar_hil.cli import main
from fivebar_hil.config import load_config
from fivebar_hil.errors import UserError
from fivebar_hil.runners.sweep import (
    PointOptions,
    SweepResult,
    parse_param,
    plant_for,
    points_of,
    reduction_summary,
    run_point,
    run_sweep,
)

#: what only the bus path has
BUS_ONLY = {"wall_s", "log_dir", "safe_stop_s", "safe_stop",
            # what made the run and what it wrote: its own command, start time, bus handle and files
            "version", "started_utc", "command_line", "config", "config_source", "config_sha256", "seed",
            "embedded", "interface", "channel", "bitrate", "config_bitrate", "trajectory", "trajectory_sha256",
            "controller", "files",
            # the figures of a real-time run's SYNC producer (None in lockstep): the bus-less path has no SYNC
            "sync_producer"}


#: the sweeps of these tests: 1 s of the default move, the certificate on 2 x 2 points
SHORT = PointOptions(duration=1.0, certificate_grid=2)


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
    point = run_point(params, 11, PointOptions(robot, duration=2.0, certificate_grid=0))
    assert main(["run", "--config", robot, "--plant-config", str(pfile), "--rate", "250", "--seed", "11",
                 "--duration", "2", "--log-dir", str(tmp_path / "run"), "--no-plots", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    mine = {k: v for k, v in point["summary"].items() if k not in BUS_ONLY}
    theirs = {k: v for k, v in summary.items() if k not in BUS_ONLY}
    assert mine == theirs
    # 2 s of a move that lasts longer: it did not finish, so there is no residual vibration to reduce (the runs'
    # last second is there under its own name)
    assert point["baseline"]["damping"] is False and point["reduction"] is None
    assert point["summary"]["move_finished"] is False and point["summary"]["last_second_rms_m"] > 0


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
    return pts, run_sweep(pts, 5, SHORT, workers=2), d


def test_local_pool_equals_one_process(local_points) -> None:
    pts, res, _ = local_points
    assert [p["params"] for p in res.points] == pts
    for i, p in enumerate(res.points):
        one = run_point(pts[i], 5 + i, SHORT)
        assert {k: v for k, v in p["summary"].items() if k != "wall_s"} == \
            {k: v for k, v in one["summary"].items() if k != "wall_s"}
    assert res.runs == 2 * len(pts)


@pytest.mark.parametrize("n_workers", [1, 2])
def test_dask_cluster_gives_the_same_points(local_points, n_workers) -> None:
    distributed = pytest.importorskip("distributed")
    pts, res, _ = local_points
    with distributed.LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        dres = run_sweep(pts, 5, SHORT, scheduler=cluster.scheduler_address)
    assert dres.workers == n_workers
    strip = [{k: v for k, v in p["summary"].items() if k != "wall_s"} for p in res.points]
    assert [{k: v for k, v in p["summary"].items() if k != "wall_s"} for p in dres.points] == strip
    assert [p["reduction"] for p in dres.points] == [p["reduction"] for p in res.points]
    assert [p["stability"] for p in dres.points] == [p["stability"] for p in res.points]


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
    # the nominal stiffness with payloads of 0 and 0.4 kg is stable all over the grid: every spectral radius of
    # the closed loop below 1 (catches a radius that is not the discrete loop's, or a loop that lost stability)
    assert len(r) == 1 and len(r[0]) == 2 and all(0 < v < 1 for p in r[0] for row in p for v in row), r


def test_a_run_stopped_by_a_check_counts_its_share_of_the_move() -> None:
    """`moves`: simulated cycles over the move's; the throughput in whole moves counts a stopped run by its share."""
    stopped = run_point({"ei_scale": 0.03}, 1, PointOptions(duration=2.0, certificate_grid=0))  # 3 % as stiff: stops
    whole = run_point({"payload_mass": 0.1}, 1, PointOptions(duration=0.5, certificate_grid=0))
    assert stopped["summary"]["stopped_by"] != "completed" and stopped["baseline"]["stopped_by"] != "completed"
    assert stopped["moves"] == pytest.approx((stopped["summary"]["cycles"] + stopped["baseline"]["cycles"]) / 1000)
    assert 0 < stopped["moves"] < 2 and whole["moves"] == 2.0
    res = SweepResult([stopped, whole], 60.0, 4, 1, "test")
    assert res.runs_per_min == 4.0 and res.moves_per_min == pytest.approx(stopped["moves"] + 2.0)


def test_each_point_carries_the_stability_certificate_of_its_plant(local_points) -> None:
    """The certificate is the largest radius of the analysis over the workspace grid, on the point's own plant."""
    from controllers.trajectory import named_trajectory
    from fivebar_hil.analysis.stability import closed_loop_radius
    from fivebar_hil.control.design import design_loop
    from fivebar_hil.control.host import build_host

    pts, res, _ = local_points
    cfg = load_config()
    design = design_loop(cfg)
    host = build_host(cfg, design, named_trajectory("hold", cfg))
    p = res.points[-1]
    plant = plant_for(cfg, p["params"])
    j2, j3 = cfg.joints[1], cfg.joints[2]
    want = max(closed_loop_radius(plant, design, host, a, b).radius
               for a in (j2.position_min, j2.position_max) for b in (j3.position_min, j3.position_max))
    assert p["stability"]["max_radius"] == pytest.approx(want, rel=1e-9)
    assert p["stability"]["holds"] is (want < 1.0) and p["stability"]["grid"] == [2, 2]


def test_the_summary_counts_stopped_runs_as_no_reduction() -> None:
    def point(red, stopped=False, radius=0.99):
        return {"summary": {"stopped_by": "a check" if stopped else "completed"}, "reduction": red,
                "stability": {"max_radius": radius}}

    s = reduction_summary([point(20.0), point(4.0), point(None, stopped=True, radius=1.01), point(12.0)])
    assert (s["points"], s["stopped"], s["min"], s["median"]) == (4, 1, 0.0, 8.0)
    assert (s["share_ge_3"], s["share_ge_10"]) == (0.75, 0.5)
    assert s["max_radius"] == 1.01 and s["certificate_holds"] is False


def test_sweep_controller_and_pick_mass_options(tmp_path, capsys) -> None:
    out = tmp_path / "sweep"
    assert main(["sweep", "--param", "ei_scale=0.9:1.1:2", "--param", "payload_mass=0:0.2:2", "--pick-mass", "0.2",
                 "--controller", "lqi", "--duration", "1", "--workers", "1", "--stability-grid", "2",
                 "--out", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert doc["controller"] == "lqi" and all(p["params"]["pick_mass"] == 0.2 for p in doc["points"])
    assert all(p["summary"]["controller_description"].startswith("LQI vibration damping on joint 1 from the Kalman")
               for p in doc["points"])
    table = (out / "reductions.md").read_text().splitlines()
    assert table[0].startswith("| ei_scale \\ payload_mass |") and len(table) == 4
    assert (out / "reductions.png").stat().st_size > 0 and doc["files"]["reductions_plot"].endswith("reductions.png")
    assert main(["sweep", "--param", "pick_mass=0:1:2", "--pick-mass", "0.2", "--out", str(out)]) == 2
    assert main(["sweep", "--controller", "no-such", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--pick-mass and --param pick_mass" in err and "no-such" in err and "Traceback" not in err



def test_reduction_table_of_three_parameters_shows_each_cell_s_worst():
    """A third swept parameter puts several points in a cell: the cell is the smallest reduction of them, X when
    any stopped, and the table says over what (before, the last point of the cell was shown alone)."""
    from fivebar_hil.runners.sweep import reduction_markdown

    def pt(f, m, e, red, stop="completed"):
        return {"params": {"friction_scale": f, "payload_mass": m, "ei_scale": e}, "reduction": red,
                "summary": {"stopped_by": stop}}

    pts = [pt(0.5, 0.0, 0.8, 12.0), pt(0.5, 0.0, 1.2, 3.5), pt(0.5, 0.1, 0.8, 9.0), pt(0.5, 0.1, 1.2, 20.0),
           pt(1.5, 0.0, 0.8, 7.0), pt(1.5, 0.0, 1.2, 30.0, "joint speed"), pt(1.5, 0.1, 0.8, 4.0),
           pt(1.5, 0.1, 1.2, 5.0)]
    lines = reduction_markdown(pts, "friction_scale", "payload_mass").splitlines()
    assert lines[0] == "Each cell: the worst of its 2 points (over ei_scale)."
    rows = [ln for ln in lines if ln.startswith("| 0.5 ") or ln.startswith("| 1.5 ")]
    assert rows == ["| 0.5 | 3.5 | 9.0 |", "| 1.5 | X | 4.0 |"]
    two = reduction_markdown([p for p in pts if p["params"]["ei_scale"] == 0.8], "friction_scale", "payload_mass")
    assert two.splitlines()[0].startswith("| friction_scale \\ payload_mass |")   # one point a cell: no note
