"""Runs that share a machine: one real-time run at a time; any other run says it will disturb it."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from fivebar_hil.cli import main
from fivebar_hil.machine.sharing import RealtimeLock, active_realtime_run, lock_path
from vcan_tests.emulation import timeout_s

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def held_lock():
    """The machine's real-time lock held by this test process (as a real-time run holds it)."""
    lock = RealtimeLock()
    lock.acquire()
    yield lock
    lock.release()


def test_the_lock_names_its_holder_and_is_free_after(held_lock):
    holder = active_realtime_run()
    assert holder is not None and holder.pid == os.getpid()
    held_lock.release()
    assert active_realtime_run() is None


def test_a_second_realtime_run_is_refused_naming_the_first(held_lock, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc = main(["run", "--realtime", "--trajectory", "hold", "--duration", "0.1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert err[0].startswith("fivebar-hil run: error: a real-time run is active (pid ") and str(os.getpid()) in err[0]
    assert not (tmp_path / "runs").exists()                      # refused before anything was created


@pytest.mark.parametrize("argv", [["timing", "--duration", "0.1"],
                                  ["run", "-i", "virtual", "-c", "lock-test", "--duration", "0.1"]])
def test_every_realtime_kind_of_run_is_refused(held_lock, capsys, tmp_path, monkeypatch, argv):
    """timing, and a run against a bus (real time: paced by the wall clock), are real-time runs too."""
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert "a real-time run is active" in capsys.readouterr().err


def test_a_lockstep_run_beside_it_says_so_on_its_first_line(held_lock, capsys, tmp_path):
    rc = main(["run", "--trajectory", "hold", "--duration", "0.1", "--no-plots", "--log-dir", str(tmp_path / "r")])
    err = capsys.readouterr().err.splitlines()
    assert rc == 0
    assert err[0].startswith("note: a real-time run is active (pid ") and "will disturb its timing" in err[0]


def test_other_commands_say_so_too(held_lock, capsys):
    assert main(["busload", "--json"]) == 0
    assert capsys.readouterr().err.startswith("note: a real-time run is active")


def test_without_a_realtime_run_nothing_is_said(capsys, tmp_path):
    assert active_realtime_run() is None
    assert main(["busload", "--json"]) == 0
    assert "real-time run" not in capsys.readouterr().err


def test_a_realtime_run_holds_the_lock_while_it_runs_and_lets_go(tmp_path):
    """Seen from another process: while a real-time run runs, the lock names it; after it, nobody."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "fivebar_hil.cli", "run", "--realtime", "--trajectory", "hold",
                             "--duration", "30", "--no-plots", "--log-dir", str(tmp_path / "r")], cwd=tmp_path,
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        for line in proc.stderr:
            if "loop started" in line:
                break
        holder = active_realtime_run()
        assert holder is not None and holder.pid == proc.pid and "--realtime" in holder.command
    finally:
        proc.terminate()
        proc.wait(timeout_s(60))
    assert proc.returncode == 143
    assert active_realtime_run() is None
    assert lock_path().parent == Path(os.environ["FIVEBAR_HIL_LOCK_DIR"])     # the suite's own, not the machine's
