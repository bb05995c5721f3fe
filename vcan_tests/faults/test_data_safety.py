"""Data safety of the run directory, and the stop signals, with `fivebar-hil run` as its own process.

The signal tests start ``fivebar-hil run --duration 60`` in lockstep (embedded
plant, every timer on the SYNC clock: nothing but the signal can end it early, however busy
the machine), wait until it has recorded a few hundred cycles, and send the signal.  The
SIGKILL test judges what is lost on the wall clock through cycles.csv's ``t_epoch`` (each
SYNC's wall-clock time).

* SIGINT / SIGTERM: exit status 130 / 143, the reason in the summary, every recorded row in
  cycles.csv (summary.json's cycles == rows), every SYNC of the run in can.log (start-up +
  one per cycle + the safe stop's), the safe stop in the trace;
* the same signals to ``run --realtime`` (the plant its own process): the same status, a safe stop, the run
  directory's files complete, the plant process gone and the machine's real-time lock free;
* SIGKILL: status -9, both files hold whole lines only (python-can's ``LogReader`` reads
  every line of can.log), the rows are consecutive cycles, and what is missing is at most
  the last 100 ms plus the run's longest cycle: the last row's ``t_epoch`` against the
  wall-clock time of the kill.
* a signal during the start-up (a bus with no devices: the start-up waits for their
  boot-up) ends the command at once, without waiting for the boot-up timeout.
* an exception in the loop (a controller double raising): safe stop, exit status 1, one
  line on stderr, the traceback in error.txt, nothing recorded lost.
"""
from __future__ import annotations

import csv
import json
import math
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import master_fault_rig as rig
import pytest
from master_fault_rig import hook_session, read_trace, run_cli

from drivers.device import StartupOptions
from fivebar_hil.config import load_config
from fivebar_hil.plant.drive import QUICK_STOP_SLOPE

P = load_config("fivebar").bus.period
STEP = math.ceil(QUICK_STOP_SLOPE * P)          # per-mille per SYNC of the plant's quick-stop ramp
TOLERANT = ("--max-missing-cycles", "1000", "--plant-late-rpdo-limit", "0")
#: the trace is decoded in the classic layout (master_fault_rig)
CLASSIC = ("--config", "fivebar_classic")


class Child:
    """`fivebar-hil run ...` as a process; stderr lines collected with the monotonic time they were read."""

    def __init__(self, args, cwd: Path):
        self.p = subprocess.Popen([sys.executable, "-m", "fivebar_hil.cli", "run", *args], cwd=cwd,
                                  stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: list[tuple[float, str]] = []
        self.out = ""
        self._events: dict[str, threading.Event] = {}
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()
        self._o = threading.Thread(target=self._read_out, daemon=True)
        self._o.start()

    def _read(self) -> None:
        for line in self.p.stderr:
            now = time.monotonic()
            self.lines.append((now, line.rstrip("\n")))
            for key, ev in self._events.items():
                if line.startswith(key):
                    ev.set()

    def _read_out(self) -> None:
        self.out = self.p.stdout.read()

    def wait_line(self, prefix: str, timeout: float = 120.0) -> float:
        ev = self._events.setdefault(prefix, threading.Event())
        for t, line in list(self.lines):
            if line.startswith(prefix):
                return t
        if not ev.wait(timeout):
            self.p.kill()
            raise AssertionError(f"no '{prefix}' line; stderr: {self.stderr()[-2000:]}")
        return next(t for t, line in self.lines if line.startswith(prefix))

    def finish(self, timeout: float = 60.0) -> int:
        rc = self.p.wait(timeout)
        self._t.join(5)
        self._o.join(5)
        return rc

    def stderr(self) -> str:
        return "\n".join(line for _, line in self.lines)


def _start(tmp_path: Path, name: str, *extra: str, realtime: bool = True) -> tuple[Child, Path]:
    d = tmp_path / name
    pace = ["--realtime", "--duration", "5", *TOLERANT] if realtime else ["--duration", "60"]
    child = Child([*pace, "--log-dir", str(d), "--json", "--no-plots", *CLASSIC, *extra], tmp_path)
    return child, d


def _wait_rows(child: Child, d: Path, n: int, timeout: float = 120.0) -> None:
    """Until cycles.csv holds more than ``n`` rows (it is flushed in whole lines while the run goes on)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and child.p.poll() is None:
        try:
            with open(d / "cycles.csv", "rb") as f:
                if sum(1 for _ in f) > n + 1:
                    return
        except FileNotFoundError:
            pass
        time.sleep(0.05)
    raise AssertionError(f"fewer than {n} cycles recorded: {child.stderr()[-2000:]}")


def _rows(d: Path) -> list[dict]:
    with open(d / "cycles.csv", newline="") as f:
        return list(csv.DictReader(f))


def _whole_lines(path: Path) -> list[str]:
    text = path.read_text()
    assert text == "" or text.endswith("\n"), f"{path.name} ends inside a line: {text[-80:]!r}"
    return text.splitlines()


@pytest.mark.parametrize("sig, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_stops_safely_and_nothing_is_lost(tmp_path, sig, status):
    child, d = _start(tmp_path, sig.name, realtime=False)
    child.wait_line("loop started")
    _wait_rows(child, d, 300)
    child.p.send_signal(sig)
    rc = child.finish()
    assert rc == status, child.stderr()[-2000:]
    s = json.loads(child.out.strip().splitlines()[-1])
    assert s["stopped_by"] == sig.name and s["faults"][0]["kind"] == "signal"
    assert "Traceback" not in child.stderr()
    on_disk = json.loads((d / "summary.json").read_text())
    assert on_disk["stopped_by"] == sig.name
    rows = _rows(d)
    assert s["cycles"] == len(rows) == on_disk["cycles"]
    assert [int(float(r["cycle"])) for r in rows] == list(range(len(rows)))
    assert len(rows) > 200                                    # it ran for a while before the signal
    # the stop is taken at the top of the next cycle: on the run clock right after the last row
    assert s["stop_time_s"] == pytest.approx(s["loop_start_s"] + len(rows) * P, abs=1e-9)
    lines = _whole_lines(d / "can.log")
    msgs = list(can.LogReader(str(d / "can.log")))
    assert len(msgs) == len(lines)
    syncs = sum(1 for m in msgs if rig.is_sync(m))
    assert syncs == round(s["loop_start_s"] / P) + len(rows) + s["safe_stop"]["cycles"]
    st = rig.stop_trace(msgs, STEP)
    assert st.torques_after == {0} and all(v == "SWITCH ON DISABLED" for v in st.last_states.values())
    assert s["safe_stop"]["complete"] is True


@pytest.mark.parametrize("sig, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_stops_a_realtime_run_safely(tmp_path, sig, status):
    """``run --realtime``: the plant is its own process on a local bus; the signal stops the loop, the drives are
    brought down, the run directory is complete, the plant process ends and the real-time lock is free."""
    import psutil

    from fivebar_hil.machine.sharing import active_realtime_run

    child, d = _start(tmp_path, f"rt-{sig.name}", "--duration", "60", realtime=True)
    child.wait_line("loop started")
    plants = [c for c in psutil.Process(child.p.pid).children(recursive=True)
              if "--owner-folder" in c.cmdline()]            # the plant, not the SYNC producer beside it
    assert plants, "no plant process beside the real-time run"
    _wait_rows(child, d, 300)
    child.p.send_signal(sig)
    rc = child.finish()
    assert rc == status, child.stderr()[-2000:]
    assert "Traceback" not in child.stderr()
    s = json.loads(child.out.strip().splitlines()[-1])
    assert s["stopped_by"] == sig.name and s["faults"][0]["kind"] == "signal"
    assert s["safe_stop"]["complete"] is True
    for name in ("summary.json", "run.json", "cycles.csv", "can.log", "plant.log"):
        assert (d / name).is_file(), name
    on_disk = json.loads((d / "summary.json").read_text())
    assert on_disk["stopped_by"] == sig.name
    rows = _rows(d)
    assert s["cycles"] == len(rows) == on_disk["cycles"] > 300
    assert [int(float(r["cycle"])) for r in rows] == list(range(len(rows)))
    _whole_lines(d / "cycles.csv")
    lines = _whole_lines(d / "can.log")
    msgs = list(can.LogReader(str(d / "can.log")))
    assert len(msgs) == len(lines)
    st = rig.stop_trace(msgs, STEP)
    assert st.torques_after == {0} and all(v == "SWITCH ON DISABLED" for v in st.last_states.values())
    gone, alive = psutil.wait_procs(plants, timeout=10)
    assert not alive, [p.pid for p in alive]
    assert active_realtime_run() is None


@pytest.mark.timing                 # a wall-clock bound: not in the emulated VM
def test_sigkill_loses_at_most_the_last_flush_interval(tmp_path):
    # lockstep: only the kill ends the run; what is lost is judged on the wall clock through t_epoch (each
    # SYNC's wall-clock time), against the wall-clock time of the kill
    child, d = _start(tmp_path, "kill", realtime=False)
    child.wait_line("loop started")
    _wait_rows(child, d, 300)
    time.sleep(0.5)
    t_kill = time.time()
    child.p.send_signal(signal.SIGKILL)
    rc = child.finish()
    assert rc == -signal.SIGKILL
    assert not (d / "summary.json").exists()
    header, *body = _whole_lines(d / "cycles.csv")
    cols = header.split(",")
    assert all(len(line.split(",")) == len(cols) for line in body)
    rows = _rows(d)
    assert len(rows) == len(body) > 0
    assert [int(float(r["cycle"])) for r in rows] == list(range(len(rows)))
    lines = _whole_lines(d / "can.log")
    msgs = list(can.LogReader(str(d / "can.log")))
    assert len(msgs) == len(lines) > 0
    epochs = [float(r["t_epoch"]) for r in rows]
    lost = t_kill - epochs[-1]
    # a row is on disk at most one flush interval (50 ms) after its cycle; the cycle after the last recorded
    # one may itself have taken as long as the longest cycle of this run (the machine's condition, measured)
    longest = max(b - a for a, b in zip(epochs, epochs[1:]))
    print(f"SIGKILL: {len(rows)} rows on disk, {lost * 1e3:.1f} ms of the run before the kill not on disk "
          f"(longest cycle {longest * 1e3:.1f} ms)")
    assert 0 <= lost <= 0.100 + longest


@pytest.mark.timing                 # compared with the boot-up timeout on the wall clock: not in the emulated VM
@pytest.mark.parametrize("sig, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_during_startup_ends_at_once(tmp_path, sig, status):
    """No device answers on this bus: the start-up waits for boot-ups (up to its timeout); the signal ends it."""
    child = Child(["-i", "virtual", "-c", rig.fresh_channel(), "--log-dir", str(tmp_path / "r"), "--json",
                   "--no-plots"], tmp_path)
    child.wait_line("start-up:")
    time.sleep(0.3)
    t0 = time.monotonic()
    child.p.send_signal(sig)
    rc = child.finish()
    waited = time.monotonic() - t0
    assert rc == status, child.stderr()
    s = json.loads(child.out.strip().splitlines()[-1])
    assert s["stopped_by"] == sig.name and s["cycles"] == 0
    assert "Traceback" not in child.stderr()
    assert waited < StartupOptions().bootup_timeout / 2, waited      # the boot-up wait was cut short


def test_exception_in_the_loop_stops_safely_and_keeps_the_traceback(tmp_path, monkeypatch):
    def setup(session):
        update = session.manager.update

        def failing(k, q, qd, strain):
            if k == 600:
                raise RuntimeError("controller double: division by zero in the test")
            return update(k, q, qd, strain)

        session.manager.update = failing

    hook_session(monkeypatch, setup=setup)
    d = tmp_path / "r"
    rc, s, err = run_cli(d, "--duration", "2")
    assert rc == 1
    want = "error in cycle 600: RuntimeError: controller double: division by zero in the test"
    assert s["stopped_by"] == want and s["faults"][0]["kind"] == "exception"
    assert err.strip().splitlines()[-1] == f"fivebar-hil run: stopped: {want}"
    assert "Traceback" not in err
    text = (d / "error.txt").read_text()
    assert text.startswith("Traceback") and "in failing" in text and text.rstrip().endswith(
        "RuntimeError: controller double: division by zero in the test")
    rows = _rows(d)
    assert s["cycles"] == len(rows) == 600
    msgs = read_trace(d)
    st = rig.stop_trace(msgs, STEP)
    assert st.torques_after == {0} and s["safe_stop"]["complete"] is True
    assert json.loads((d / "summary.json").read_text())["faults"] == s["faults"]


def test_logreader_needs_whole_lines(tmp_path):
    """Why the writer writes whole lines only: python-can's reader fails on a line cut short, or silently reads
    a frame with fewer data bytes when the cut falls inside the data field."""
    f = tmp_path / "cut.log"
    f.write_text("(1.000000) can0 181#0102030405060708 R\n(1.000100) can0 18")
    with pytest.raises(ValueError):
        list(can.LogReader(str(f)))
    f.write_text("(1.000000) can0 181#0102030405060708 R\n(1.000100) can0 181#0102")
    assert [len(m.data) for m in can.LogReader(str(f))] == [8, 2]
