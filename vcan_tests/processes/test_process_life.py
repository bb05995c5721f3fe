"""Nothing outlives a run: its plant process and its temporary folder go whatever ends the run.

Each case starts ``fivebar-hil run --realtime`` (the embedded plant as its own process) as a process of its own
session, waits for its loop to start, ends it -- SIGKILL, SIGTERM or SIGINT to the process or to its process
group, a crash inside the loop (a controller that ends the process at once), an exception inside the loop --
and then looks for the plant process (by its pid, read while the run ran) and its ``fivebar-plant-*`` folder.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from vcan_tests.emulation import timeout_s

ROOT = Path(__file__).resolve().parents[2]

CRASHING = '''
import os
from controllers.standard import DampedRigidController


class Crash(DampedRigidController):
    """Ends the whole process at its 50th step: no Python cleanup, no finally, no atexit."""

    def step(self, cycle):
        if cycle.k == 50:
            os._exit(3)
        return super().step(cycle)


class Raise(DampedRigidController):
    """Raises in its 50th step: the loop stops the robot safely."""

    def step(self, cycle):
        if cycle.k == 50:
            raise RuntimeError("planted")
        return super().step(cycle)
'''


def _start(tmp_path: Path, *extra: str) -> tuple[subprocess.Popen, psutil.Process, Path]:
    """A real-time run in its own session; returns it, its plant process and the plant's temporary folder."""
    (tmp_path / "crashctl.py").write_text(CRASHING)
    env = dict(os.environ, PYTHONPATH=f"{ROOT}{os.pathsep}{tmp_path}")
    proc = subprocess.Popen([sys.executable, "-m", "fivebar_hil.cli", "run", "--realtime", "--trajectory", "hold",
                             "--duration", "60", "--no-plots", "--log-dir", str(tmp_path / "run"), *extra],
                            cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    end = time.monotonic() + timeout_s(60)
    lines = []
    while time.monotonic() < end:
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
        if "loop started" in line:
            break
    try:
        assert any("loop started" in x for x in lines), "".join(lines)
        # the plant is the child given its owner's folder; the SYNC producer beside it names the plant's bus only
        plants = [c for c in psutil.Process(proc.pid).children(recursive=True) if "--owner-folder" in c.cmdline()]
        assert len(plants) == 1, [c.cmdline() for c in psutil.Process(proc.pid).children(recursive=True)]
        cmd = plants[0].cmdline()
        folder = Path(cmd[cmd.index("--owner-folder") + 1])
        assert folder.is_dir() and folder.name.startswith("fivebar-plant-")
    except BaseException:
        # a run this test cannot use still holds the machine's real-time lock for its 60 s: end it here, or every
        # real-time test after this one is refused
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        raise
    return proc, plants[0], folder


def _ended(p: psutil.Process) -> bool:
    """Whether ``p`` has ended: gone, or a zombie (it exited; its parent, the killed run, is not there to reap it,
    and the machine's init may take its time: on 2026-12-25 a plant stayed a zombie for over 15 s)."""
    try:
        return not p.is_running() or p.status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


def _still_running(procs: list[psutil.Process], timeout: float) -> list[psutil.Process]:
    """Those of ``procs`` that have not ended within ``timeout`` s."""
    end = time.monotonic() + timeout
    left = [p for p in procs if not _ended(p)]
    while left and time.monotonic() < end:
        time.sleep(0.05)
        left = [p for p in left if not _ended(p)]
    return left


def _gone(plant: psutil.Process, folder: Path) -> None:
    """The plant process ends and its folder is removed (within the plant's own reaction time)."""
    if _still_running([plant], timeout_s(15)):
        plant.kill()
        pytest.fail(f"the plant process {plant.pid} outlived its run")
    end = time.monotonic() + timeout_s(10)
    while folder.exists() and time.monotonic() < end:
        time.sleep(0.05)
    assert not folder.exists(), f"{folder} left behind"


@pytest.mark.parametrize("sig, group", [(signal.SIGKILL, False), (signal.SIGKILL, True)])
def test_a_killed_run_leaves_no_plant_and_no_folder(tmp_path, sig, group):
    proc, plant, folder = _start(tmp_path)
    kids = psutil.Process(proc.pid).children(recursive=True)      # the plant and the SYNC producer
    (os.killpg if group else os.kill)(proc.pid, sig)
    proc.wait(timeout_s(30))
    assert proc.returncode == -sig
    _gone(plant, folder)
    alive = _still_running(kids, timeout_s(15))
    assert not alive, [p.cmdline()[:4] for p in alive]


@pytest.mark.parametrize("sig, rc", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
@pytest.mark.parametrize("group", [False, True])
def test_a_run_stopped_by_a_signal_stops_its_plant(tmp_path, sig, rc, group):
    """SIGTERM or SIGINT, to the run or to its whole process group: the safe stop, then the plant's results."""
    proc, plant, folder = _start(tmp_path)
    kids = psutil.Process(proc.pid).children(recursive=True)
    (os.killpg if group else os.kill)(proc.pid, sig)
    proc.wait(timeout_s(60))
    # to the group too: the SYNC producer leaves the signal to the run, which stops safely on its SYNCs
    assert proc.returncode == rc, proc.stderr.read()
    _gone(plant, folder)
    alive = _still_running(kids, timeout_s(15))
    assert not alive, [p.cmdline()[:4] for p in alive]
    assert "stopped:" in (tmp_path / "run" / "plant.log").read_text()      # it stopped in order, results written


def test_a_crash_inside_the_loop_leaves_no_plant_and_no_folder(tmp_path):
    """The run's process ends at once in a cycle (os._exit: no cleanup of its own at all)."""
    proc, plant, folder = _start(tmp_path, "--controller", "crashctl:Crash")
    proc.wait(timeout_s(30))
    assert proc.returncode == 3
    _gone(plant, folder)


def test_an_exception_inside_the_loop_stops_safely_and_the_plant_with_it(tmp_path):
    proc, plant, folder = _start(tmp_path, "--controller", "crashctl:Raise")
    proc.wait(timeout_s(60))
    err = proc.stderr.read()
    assert proc.returncode == 1, err
    _gone(plant, folder)
    assert "planted" in (tmp_path / "run" / "summary.json").read_text()


def test_a_plant_left_by_an_older_run_is_named_at_the_next_start(tmp_path):
    """A plant whose run is gone (its registry entry names a parent that no longer runs) is named on stderr."""
    from fivebar_hil.machine.sharing import registry_dir

    stray = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    parent = subprocess.Popen([sys.executable, "-c", "pass"])
    parent.wait()                                           # a pid that ran and is gone
    entry = registry_dir() / f"plant-{stray.pid}.json"
    entry.write_text(f'{{"pid": {stray.pid}, "parent": {parent.pid}, "started": "2026-01-01T00:00:00Z", '
                     f'"channel": "local /tmp/x", "folder": ""}}')
    try:
        r = subprocess.run([sys.executable, "-m", "fivebar_hil.cli", "run", "--realtime", "--trajectory", "hold",
                            "--duration", "0.1", "--no-plots", "--log-dir", str(tmp_path / "run")],
                           cwd=tmp_path, capture_output=True, text=True, timeout=timeout_s(120))
        assert f"a plant process of an earlier run is still running: pid {stray.pid}" in r.stderr, r.stderr
        assert f"kill {stray.pid}" in r.stderr
        assert r.returncode == 0, r.stderr
    finally:
        stray.kill()
        stray.wait()
        entry.unlink(missing_ok=True)
