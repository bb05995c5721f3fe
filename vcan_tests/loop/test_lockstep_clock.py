"""Lockstep runs are on the SYNC clock throughout: the same seed and faults stop at the same SYNC every time.

Each case runs `fivebar-hil run` three times on the embedded plant in lockstep and
compares ``stop_time_s``, the stop reason and ``cycles.csv`` byte for byte, apart
from the columns that time the machine.  A lost heartbeat must be acted on within
the consumer time plus one producer period of run time after the fault.
"""
import contextlib
import csv
import io
import json
import subprocess
import sys

import pytest

from fivebar_hil.cli import main
from fivebar_hil.config import load_config

#: the columns of cycles.csv that time the machine (not the run): left out of the comparison
#: (``t_epoch``: the SYNC's wall-clock time, the time base of can.log)
MACHINE_COLUMNS = {"sync_lateness_us", "feedback_latency_us", "compute_us", "command_latency_us", "t_epoch"}


def _machine_column(name: str) -> bool:
    return name in MACHINE_COLUMNS or "wall" in name or name.endswith("_epoch") or name.startswith("t_unix")


def _run(tmp_path, name, *args):
    d = tmp_path / name
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(io.StringIO()):
        rc = main(["run", "--log-dir", str(d), "--json", "--no-plots", "--seed", "7", *args])
    summary = json.loads(buf.getvalue().strip().splitlines()[-1])
    with open(d / "cycles.csv", newline="") as f:
        rows = list(csv.reader(f))
    keep = [i for i, c in enumerate(rows[0]) if not _machine_column(c)]
    table = "\n".join(",".join(r[i] for i in keep) for r in rows)
    return rc, summary, table


def _three(tmp_path, *args, load=False):
    """Three identical runs; with ``load`` the second and third have a CPU-bound process beside them."""
    out = []
    for i in range(3):
        hog = (subprocess.Popen([sys.executable, "-c", "while True: pass"]) if load and i else None)
        try:
            out.append(_run(tmp_path, f"run{i}", *args))
        finally:
            if hog is not None:
                hog.kill()
                hog.wait()
    return out


def _same(runs):
    (rc0, s0, t0) = runs[0]
    for rc, s, t in runs[1:]:
        assert rc == rc0
        assert (s["stop_time_s"], s["stopped_by"], s["cycles"]) == (s0["stop_time_s"], s0["stopped_by"], s0["cycles"])
        assert t == t0, "cycles.csv differs between identical lockstep runs"


def test_heartbeat_stop_stops_at_the_same_sync_within_consumer_time_plus_one_period(tmp_path):
    at = 1.5
    runs = _three(tmp_path, "--duration", "3", "--fault", f"heartbeat-stop:node=2:at={at}", load=True)
    _same(runs)
    rc, s, _ = runs[0]
    assert rc == 1 and s["stopped_by"] == "node 2: heartbeat lost (last state OPERATIONAL)"
    bus = load_config("fivebar").bus
    consumer, producer = bus.heartbeat_consumer_ms / 1000.0, bus.heartbeat_ms / 1000.0
    # the last heartbeat came at most one producer period before the fault, so it is noticed
    # after more than consumer - producer and at most consumer + one producer period of run time
    assert at + consumer - producer < s["stop_time_s"] <= at + consumer + producer + 1e-9, s
    injected = [f for f in s["faults"] if f["source"] == "plant"]
    assert injected[0]["kind"] == "heartbeat-stop" and injected[0]["t"] == pytest.approx(at, abs=1e-9)


#: period of the default robot's loop (s)
PERIOD = 0.002


@pytest.mark.parametrize("fault, reason, stop_s", [
    # a silent node: its TPDOs miss from the cycle at 0.8 s on; the third missing cycle in a row (the default
    # --max-missing-cycles) stops the run, two periods later
    ("node-crash:node=3:at=0.8", "feedback unusable for 3 cycle(s) in a row: node3.", 0.8 + 2 * PERIOD),
    # the master stops at the EMCY, in the cycle it is sent in
    ("emcy:node=1:code=0x2310:at=0.5",
     "node 1: EMCY 0x2310 continuous over-current (device output side), error register 0x01", 0.5),
])
def test_other_faults_repeat_exactly(tmp_path, fault, reason, stop_s):
    runs = _three(tmp_path, "--duration", "1.5", "--fault", fault)
    _same(runs)
    rc, s, _ = runs[0]
    # the stop's reason and its SYNC (stop time and cycle count on the SYNC clock), not only that it stopped:
    # catches a fault acted on late or early, or taken for another
    assert rc == 1 and s["stopped_by"].startswith(reason), s["stopped_by"]
    assert s["stop_time_s"] == pytest.approx(stop_s, abs=1e-9), s
    assert s["cycles"] == round((stop_s - s["loop_start_s"]) / PERIOD), s


def test_fault_free_run_repeats_exactly_with_the_heartbeats_on_the_sync_count(tmp_path):
    # 1 s at 500 Hz: ten master and device heartbeat periods go by on the SYNC clock
    runs = _three(tmp_path, "--duration", "1", load=True)
    _same(runs)
    assert runs[0][0] == 0 and runs[0][1]["stopped_by"] == "completed"
