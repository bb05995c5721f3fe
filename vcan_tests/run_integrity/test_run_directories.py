"""Run directories: each run its own, claimed exclusively; a directory holding a run is refused."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from fivebar_hil.cli import main
from fivebar_hil.errors import UserError
from fivebar_hil.records.rundir import claim

ROOT = Path(__file__).resolve().parents[2]
NOW = 1_800_000_000.0          # one fixed second for every claim: the names collide on purpose


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def test_parallel_claims_in_one_second_get_distinct_directories(tmp_path):
    n = 16
    barrier = threading.Barrier(n)
    got: list = []
    errors: list = []

    def one() -> None:
        barrier.wait()
        try:
            got.append(claim(root=tmp_path / "runs", now=NOW).path)
        except Exception as e:  # noqa: BLE001 - reported below
            errors.append(e)

    threads = [threading.Thread(target=one) for _ in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert len(set(got)) == n == len(list((tmp_path / "runs").iterdir()))
    stamp = got[0].name.split("-")[0]
    names = sorted(p.name for p in got)
    assert names[0].count("-") == 1 and all(p.name.startswith(stamp) for p in got)
    for p in got:          # each holds its own claim file, created by that claim
        assert (p / "cycles.csv").is_file()


def test_parallel_claims_from_processes_get_distinct_directories(tmp_path):
    n = 6
    go = tmp_path / "go"
    code = ("import os, sys, time\n"
            "from fivebar_hil.records.rundir import claim\n"
            f"while not os.path.exists({str(go)!r}): time.sleep(0.001)\n"
            f"print(claim(root={str(tmp_path / 'runs')!r}, now={NOW}).path)\n")
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=_env())
             for _ in range(n)]
    go.touch()
    paths = [p.communicate(timeout=120)[0].strip() for p in procs]
    assert all(p.returncode == 0 for p in procs)
    assert len(set(paths)) == n == len(list((tmp_path / "runs").iterdir()))


def test_one_of_two_claims_on_the_same_empty_directory_is_refused(tmp_path):
    d = tmp_path / "d"
    d.mkdir()
    first = claim(d)
    with pytest.raises(UserError, match=r"--log-dir .*already holds a run"):
        claim(d)
    assert first.path == d


def test_released_claim_leaves_nothing(tmp_path):
    rd = claim(root=tmp_path / "a" / "runs", now=NOW)
    rd.release()
    assert list(tmp_path.iterdir()) == []
    d = tmp_path / "given" / "deeper"
    claim(d).release()
    assert list(tmp_path.iterdir()) == []


def test_two_runs_started_at_once_write_two_directories(tmp_path):
    cmd = [sys.executable, "-m", "fivebar_hil.cli", "run", "--duration", "0.1", "--no-plots", "--json"]
    procs = [subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env=_env()) for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1] for o in outs]
    dirs = [json.loads(o[0].strip().splitlines()[-1])["log_dir"] for o in outs]
    assert dirs[0] != dirs[1]
    assert sorted(str(p.relative_to(tmp_path)) for p in (tmp_path / "runs").iterdir()) == sorted(dirs)
    for d in dirs:     # each can.log holds one bus: one boot-up per node, one start-up
        lines = (tmp_path / d / "can.log").read_text().splitlines()
        assert sum(1 for ln in lines if " 704#00" in ln) == 1


def test_two_runs_on_one_log_dir_at_once_one_refused(tmp_path):
    d = tmp_path / "shared"
    cmd = [sys.executable, "-m", "fivebar_hil.cli", "run", "--duration", "0.1", "--no-plots", "--json",
           "--log-dir", str(d)]
    procs = [subprocess.Popen(cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env=_env()) for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    rcs = sorted(p.returncode for p in procs)
    assert rcs == [0, 2], outs
    refused = outs[[p.returncode for p in procs].index(2)][1].strip().splitlines()
    assert len(refused) == 1 and "--log-dir" in refused[0] and "already holds a run" in refused[0]


def test_log_dir_holding_a_run_refused_unless_overwrite(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    d = tmp_path / "r"
    assert main(["run", "--duration", "0.05", "--no-plots", "--json", "--log-dir", str(d)]) == 0
    first = (d / "summary.json").read_text()
    capsys.readouterr()
    before = {p.name: p.stat().st_mtime_ns for p in d.iterdir()}
    assert main(["run", "--duration", "0.05", "--no-plots", "--log-dir", str(d)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--log-dir {d}: already holds a run" in err[0] and "--overwrite" in err[0], err
    assert {p.name: p.stat().st_mtime_ns for p in d.iterdir()} == before      # untouched
    (d / "error.txt").write_text("left from an older run\n")
    assert main(["run", "--duration", "0.1", "--no-plots", "--json", "--log-dir", str(d), "--overwrite"]) == 0
    s = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert s["cycles"] == 50 and json.loads(first)["cycles"] == 25
    assert not (d / "error.txt").exists()                                      # the old run's files are gone
    assert not (tmp_path / "runs").exists()


def test_timing_report_holding_a_run_refused(capsys, tmp_path):
    d = tmp_path / "t"
    d.mkdir()
    (d / "timing.json").write_text("{}")
    assert main(["timing", "--duration", "0.05", "--report", str(d)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--report {d}: already holds a run (timing.json)" in err[0], err
    assert sorted(p.name for p in d.iterdir()) == ["timing.json"]


def test_log_dir_that_is_a_file_refused(capsys, tmp_path):
    f = tmp_path / "f"
    f.write_text("x")
    assert main(["run", "--duration", "0.05", "--log-dir", str(f)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a directory" in err[0]
