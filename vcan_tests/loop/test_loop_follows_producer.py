"""The master's SYNC and heartbeat in a real-time run come from a producer of their own (drivers/producer.py): with
a CPU-bound process beside the run, can.log shows no SYNC gap over 2 periods from the power sequence to the end of
the safe stop and no heartbeat gap over its period plus 2 periods, and the plant's drives lose no heartbeat, also
after the run (0x1016 written back to 0 before the heartbeat stops)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import can

from vcan_tests.emulation import STALL_S

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
RATE = 500
PERIOD = 1.0 / RATE


def _gaps(times: list[float]) -> float:
    return max((b - a for a, b in zip(times, times[1:])), default=0.0)


def test_sync_and_heartbeat_keep_their_schedule_beside_a_cpu_hog(tmp_path):
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        r = subprocess.run([sys.executable, "-m", "fivebar_hil.cli", "run", "--realtime", "--trajectory", "hold",
                            "--duration", "3", "--rate", str(RATE), "--log-dir", str(tmp_path / "run"), "--no-plots",
                            "--json"], capture_output=True, text=True, timeout=600, env=ENV, cwd=tmp_path)
    finally:
        hog.kill()
        hog.wait()
    summary = json.loads(r.stdout.splitlines()[-1])
    msgs = list(can.LogReader(str(tmp_path / "run" / "can.log")))
    syncs = [m.timestamp for m in msgs if m.arbitration_id == 0x080 and not m.is_extended_id]
    beats = [m.timestamp for m in msgs if m.arbitration_id == 0x77F]
    out = {"sync_gap_periods": _gaps(syncs) / PERIOD, "heartbeat_gap_ms": _gaps(beats) * 1e3,
           "producer": summary.get("sync_producer"), "stopped_by": summary["stopped_by"]}
    print(json.dumps(out))
    assert r.returncode == 0 and summary["stopped_by"] == "completed", (r.stderr[-2000:], out)
    assert summary["sync_producer"]["kind"] == "process"
    # every SYNC of the run came from the producer, from the power sequence to the end of the safe stop
    assert len(syncs) == summary["sync_producer"]["syncs"] >= summary["cycles"]
    assert _gaps(syncs) <= 2 * PERIOD + STALL_S, out
    assert _gaps(beats) <= 0.1 + 2 * PERIOD + STALL_S, out
    plant_log = (tmp_path / "run" / "plant.log").read_text()
    assert "heartbeat_losses=0" in plant_log and "lost" not in plant_log, plant_log[-1500:]
