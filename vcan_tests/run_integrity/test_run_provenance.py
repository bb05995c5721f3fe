"""A run says what made it: summary.json's provenance, cycles.csv's t_epoch in can.log's time base, the files."""
from __future__ import annotations

import csv
import datetime
import hashlib
import json
from pathlib import Path

import can
import numpy as np
import pytest

from fivebar_hil import __version__
from fivebar_hil.cli import main
from fivebar_hil.config import load_config
from fivebar_hil.records.runrecord import config_to_dict
from fivebar_hil.runners.session import with_rate

DOC = Path(__file__).resolve().parents[2] / "docs" / "run-files.md"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("prov")
    traj = d / "move.csv"
    traj.write_text("t,q1,q2,q3\n0,0,0.785398,2.356194\n0.4,0.05,0.785398,2.356194\n0.8,0,0.785398,2.356194\n")
    argv = ["run", "--log-dir", str(d / "r"), "--json", "--seed", "5", "--rate", "250", "--trajectory", str(traj)]
    import contextlib
    import io

    before = datetime.datetime.now(datetime.timezone.utc)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(argv)
    after = datetime.datetime.now(datetime.timezone.utc)
    assert rc == 0
    return json.loads(out.getvalue().strip().splitlines()[-1]), d / "r", argv, traj, (before, after)


def test_summary_names_what_made_the_run(run):
    s, d, argv, traj, (before, after) = run
    assert s == json.loads((d / "summary.json").read_text())
    assert s["version"] == __version__
    started = datetime.datetime.fromisoformat(s["started_utc"].replace("Z", "+00:00"))
    assert s["started_utc"].endswith("Z") and before <= started <= after
    assert s["command_line"].split() == ["fivebar-hil", *argv]
    cfg = with_rate(load_config(None), 250.0)
    want = hashlib.sha256(json.dumps(config_to_dict(cfg), sort_keys=True, separators=(",", ":"),
                                     default=str).encode()).hexdigest()
    assert (s["config"], s["config_sha256"]) == (cfg.name, want)
    # the record of the run holds the same resolved description
    rec = json.loads((d / "run.json").read_text())["config"]
    assert hashlib.sha256(json.dumps(rec, sort_keys=True, separators=(",", ":"), default=str).encode()) \
        .hexdigest() == want
    assert (s["seed"], s["rate_hz"], s["embedded"], s["interface"]) == (5, 250.0, True, "virtual")
    assert s["channel"].startswith("fivebar-embedded-") and s["config_bitrate"] == 1_000_000
    assert s["trajectory"] == str(traj) and s["trajectory_sha256"] == hashlib.sha256(traj.read_bytes()).hexdigest()
    assert s["controller"] == "default"


def test_config_hash_changes_with_the_config(tmp_path, capsys):
    def sha(*extra):
        assert main(["run", "--log-dir", str(tmp_path / str(len(list(tmp_path.iterdir())))), "--json",
                     "--no-plots", "--duration", "0.05", *extra]) == 0
        return json.loads(capsys.readouterr().out.strip().splitlines()[-1])["config_sha256"]

    f = tmp_path / "robot.toml"
    f.write_text('base = "fivebar"\n[bus]\nheartbeat_consumer_ms = 400\n')
    assert sha() == sha() != sha("--config", str(f))


def test_files_of_the_run_are_named(run):
    s, d, *_ = run
    assert s["files"] == {"cycles": str(d / "cycles.csv"), "can_log": str(d / "can.log"),
                          "summary": str(d / "summary.json"), "record": str(d / "run.json"),
                          "joints_plot": str(d / "joints.png"), "tip_plot": str(d / "tip.png"),
                          "torques_plot": str(d / "torques.png"), "dbc": str(d / "bus.dbc"),
                          "mf4": str(d / "cycles.mf4"), "mcap": str(d / "run.mcap")}
    assert all(Path(p).stat().st_size > 0 for p in s["files"].values())


def test_t_epoch_is_the_sync_time_of_can_log(run):
    s, d, *_ = run
    rows = list(csv.DictReader(open(d / "cycles.csv")))
    t_epoch = np.array([float(r["t_epoch"]) for r in rows])
    syncs = np.array([m.timestamp for m in can.LogReader(str(d / "can.log"))
                      if m.arbitration_id == 0x080 and not m.is_extended_id])
    s0 = round(s["loop_start_s"] * s["rate_hz"])
    own = syncs[s0:s0 + len(rows)]
    assert len(own) == len(rows) and np.all(np.diff(t_epoch) > 0)
    # each row's t_epoch is its own SYNC's timestamp in can.log: far closer to it than to the neighbours
    spacing = np.median(np.diff(syncs[s0:s0 + len(rows)]))
    assert np.median(np.abs(t_epoch - own)) < 0.1 * spacing, (np.median(np.abs(t_epoch - own)), spacing)


def test_every_column_and_summary_key_is_documented(run):
    s, d, *_ = run
    doc = DOC.read_text()
    header = (d / "cycles.csv").read_text().splitlines()[0].split(",")
    for c in header:
        generic = c.replace("1", "{j}").replace("2", "{j}").replace("3", "{j}")
        assert f"`{c}`" in doc or f"`{generic}`" in doc, c
    for key in s:
        assert f"`{key}`" in doc, key
    for name in ("cycles.csv", "can.log", "run.json", "summary.json", "error.txt", "joints.png", "tip.png",
                 "torques.png", "timing.json", "timing.png", "bus.dbc", "cycles.mf4", "run.mcap"):
        assert f"`{name}`" in doc, name


def test_json_outputs_name_their_files(tmp_path, capsys):
    plot = tmp_path / "modes.png"
    assert main(["modes", "--json", "--plot", str(plot)]) == 0
    assert json.loads(capsys.readouterr().out)["files"] == {"plot": str(plot)} and plot.stat().st_size > 0
    assert main(["modes", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["files"] == {}
    assert main(["busload", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["files"] == {}
    rep = tmp_path / "t"
    main(["timing", "--json", "--duration", "0.2", "--rate", "100", "--report", str(rep)])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["files"] == {"report": str(rep / "timing.json"), "histograms": str(rep / "timing.png"),
                            "cycles": str(rep / "cycles.csv"), "can_log": str(rep / "can.log"),
                            "record": str(rep / "run.json"), "dbc": str(rep / "bus.dbc"),
                            "mf4": str(rep / "cycles.mf4"), "mcap": str(rep / "run.mcap")}
    assert json.loads((rep / "timing.json").read_text())["files"] == out["files"]
    assert out["run"]["version"] == __version__ and out["run"]["rate_hz"] == 100.0


def test_replay_json_names_its_plot(run, capsys):
    s, d, *_ = run
    assert main(["replay", str(d), "--json"]) in (0, 1)
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["files"] == {"plot": str(d / "replay.png")} and (d / "replay.png").stat().st_size > 0
