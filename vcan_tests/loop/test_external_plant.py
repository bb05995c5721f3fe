"""The main use case on a real bus: `fivebar-hil run -i/-c` against `fivebar-hil plant` running as its own process.

With ``--can-interface socketcan --can-channel vcan0`` (the VM stage) both processes use kernel SocketCAN.
On the default virtual interface, which does not reach other processes, both run inside a private network
namespace (loopback only) on python-can's udp_multicast interface.
"""
import json
import os
import shlex
import shutil
import subprocess
import sys

import pytest

from vcan_tests.emulation import EMULATED, consumer_ms, late_rpdo_limit, timeout_s

HERE = os.path.dirname(os.path.abspath(__file__))
SCRIPT = os.path.join(HERE, "external_run.py")
GROUP = "239.74.163.3"


def _namespace_problem() -> str | None:
    if sys.platform != "linux":
        return "network namespaces need Linux"
    for tool in ("unshare", "ip"):
        if shutil.which(tool) is None:
            return f"'{tool}' is not installed"
    r = subprocess.run(["unshare", "-n", "true"], capture_output=True, text=True, timeout=20)
    if r.returncode != 0:
        return f"unshare -n is not permitted here: {r.stderr.strip() or r.returncode}"
    return None


#: how long the plant process may take to be ready, and the command to run (s): generous on the host; under the
#: emulator a 4 s run took ~4 min in all (2026-12-22), so there the allowances are its slowdown times the
#: host's start-up, within the VM's own timeout
READY_S, RUN_S = (timeout_s(60.0), timeout_s(75.0)) if EMULATED else (240.0, 600.0)


def _external_run(can_interface, can_channel, cross_process, *run_args):
    """The command (``--command run|timing``, default run) against the plant as its own process; without the run
    directory's extra files (MDF4, MCAP, DBC: their own tests), which under emulation cost a process of their own
    beside the real-time run."""
    run_args = (*run_args, "--no-extra-files")
    py = [sys.executable, SCRIPT, "--ready-timeout", str(READY_S), "--run-timeout", str(RUN_S)]
    if cross_process:
        cmd = py + ["--interface", can_interface, "--channel", can_channel, *run_args]
    else:
        problem = _namespace_problem()
        if problem:
            pytest.skip(f"no cross-process bus: {problem}")
        inner = " ".join(shlex.quote(a) for a in py + ["--interface", "udp_multicast", "--channel", GROUP, *run_args])
        cmd = ["unshare", "-n", "sh", "-c", f"ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec {inner}"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=READY_S + RUN_S + 120, cwd=HERE)
    lines = r.stdout.strip().splitlines()
    out = json.loads(lines[-1]) if lines else {}
    assert "error" not in out, f"{out.pop('error')}: {json.dumps(out)[-2000:]}"
    assert r.returncode == 0, r.stderr[-2000:]
    print(f"plant ready after {out['plant_ready_s']:.1f} s, the command ran {out['wall_s']:.1f} s")
    return out


#: the emulated VM (vcan_tests/emulation.py) runs Python ~20x slower: a slower loop there (20 Hz: the slowest
#: rate the loop accepts on the default robot is 4 x its first mode, 16.6 Hz)
RATE, SECONDS, MISSING = (20, 4, 10) if EMULATED else (100, 2, 3)
#: heartbeat consumer time of master and drives (ms): the default 300 ms supervises a real machine; in the VM
#: as long as a virtual CPU of the emulator may stand still while the other runs on
CONSUMER_MS = consumer_ms()
#: the bound of the hold's tracking RMS (rad): about 25 and 10 times what a hold gives at RATE on the host and in
#: the VM (test_run_against_plant_process)
HOLD_RMS_RAD = 2e-3 if EMULATED else 5e-4


def plant_args(rate_hz: float) -> list[str]:
    """``--plant-args`` for a real-time run at ``rate_hz``: in the VM the drives' late-RPDO fault waits out a
    stall of the emulator (the sync window is checked on the host and in the fault tests)."""
    limit = late_rpdo_limit(rate_hz)
    return [] if limit is None else ["--plant-args", f"--late-rpdo-limit {limit}"]


def _config_args(tmp_path) -> list[str]:
    """``--config FILE`` for the run: the default robot with the consumer time above (none: the default)."""
    if CONSUMER_MS is None:
        return []
    p = tmp_path / "robot.toml"
    p.write_text(f'base = "fivebar"\n[bus]\nheartbeat_consumer_ms = {CONSUMER_MS}\n')
    return ["--config", str(p)]


#: the timing suite measures what a loaded machine does to the loop: its run stops only after a whole second
#: of missing feedback (with 3, a full host beside a running VM stopped it: 2026-12-21), and the report counts
#: every miss
TIMING_MISSING = RATE


def _heartbeat_gaps(run_dir):
    """From the run's can.log: the longest gaps between the master's heartbeats, and the EMCYs (s, bus time)."""
    import can
    log = next(run_dir.rglob("can.log"), None)
    if log is None:
        return "no can.log"
    beats, emcys, syncs = [], [], []
    for m in can.LogReader(str(log)):
        if m.arbitration_id == 0x77F:
            beats.append(m.timestamp)
        elif 0x81 <= m.arbitration_id <= 0x84:
            emcys.append((round(m.timestamp, 4), hex(m.arbitration_id), bytes(m.data).hex()))
        elif m.arbitration_id == 0x080:
            syncs.append(m.timestamp)
    gaps = sorted(((b - a, round(a, 4)) for a, b in zip(beats, beats[1:])), reverse=True)[:5]
    sync_gaps = sorted(((b - a, round(a, 4)) for a, b in zip(syncs, syncs[1:])), reverse=True)[:5]
    return {"heartbeats": len(beats), "first": beats[:1], "longest_gaps": gaps, "emcys": emcys,
            "syncs": len(syncs), "longest_sync_gaps": sync_gaps}


def _counts(summary: dict) -> dict:
    """The run's counts of cycles that did not go as planned."""
    keys = ("cycles", "stop_time_s", "loop_start_s", "deadline_misses", "held_cycles", "skipped_syncs",
            "malformed_frames", "wall_s")
    return {k: summary.get(k) for k in keys}


def _last_cycles(run_dir, n: int = 12) -> list[str]:
    """The last ``n`` rows of the run's cycles.csv (cycle, timing, joint 2 and the statuswords), for a failure."""
    import csv
    path = next(run_dir.rglob("cycles.csv"), None)
    if path is None:
        return ["no cycles.csv"]
    cols = ("cycle", "sync_lateness_us", "feedback_latency_us", "miss", "held", "q2", "qd2", "tau2", "q3", "tau3",
            "strain", "statusword2")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return [" ".join(f"{c}={r.get(c, '')}" for c in cols) for r in rows[-n:]]


def test_run_against_plant_process(can_interface, can_channel, cross_process, tmp_path):
    out = _external_run(can_interface, can_channel, cross_process, "--rate", str(RATE), "--duration", str(SECONDS),
                        "--trajectory", "hold", "--log-dir", str(tmp_path / "run"),
                        "--max-missing-cycles", str(MISSING), *_config_args(tmp_path), *plant_args(RATE))
    s = out["summary"]
    assert s is not None, out
    if out["run_rc"] != 0 or s["stopped_by"] != "completed":
        print(json.dumps({"plant_stderr": out["plant_stderr"], "run_stderr": out["run_stderr"][-600:],
                          "can.log": _heartbeat_gaps(tmp_path / "run"), "counts": _counts(s),
                          "last cycles": _last_cycles(tmp_path / "run")}, indent=1))
    assert out["run_rc"] == 0 and s["stopped_by"] == "completed", out
    assert s["cycles"] == RATE * SECONDS
    # holding still against gravity, over the bus, from another process: the hold's tracking error is about
    # 0.02 mrad at 100 Hz on the host and 0.2 mrad at 20 Hz (measured 2026-12-25); the bound, 25 and 10 times
    # that, catches a loop that holds badly (half the gravity compensation: 1 mrad), which the former 20 mrad
    # let through
    assert max(s["tracking_rms_rad"]) < HOLD_RMS_RAD, s
    # no plant truth across processes
    assert "residual_vibration_rms_m" not in s
    assert out["plant_rc"] == 0, out


def test_timing_against_plant_process(can_interface, can_channel, cross_process, tmp_path):
    """`fivebar-hil timing -i/-c` measures the loop against a plant in its own process (no embedded-only option)."""
    out = _external_run(can_interface, can_channel, cross_process, "--command", "timing",
                        "--plant-args", "--late-rpdo-limit 0", "--rate", str(RATE), "--duration", str(SECONDS),
                        "--report", str(tmp_path / "timing"), "--max-missing-cycles", str(TIMING_MISSING),
                        *_config_args(tmp_path))
    rep = out["summary"]
    assert rep is not None, out
    assert out["run_rc"] in (0, 1), out            # the verdict depends on the machine; the measurement runs
    assert rep["conditions"]["stopped_by"] == "completed", rep
    # every cycle is in the report; a SYNC the loop came too late for (an emulator stall) is a cycle without a
    # sample and a deadline miss
    assert rep["cycles"] == RATE * SECONDS and rep["samples"] + rep["skipped_syncs"] == RATE * SECONDS, rep
    assert rep["skipped_syncs"] <= rep["deadline_misses"], rep
    assert rep["conditions"]["interface"] != "virtual (embedded plant)"
    fb = rep["metrics"]["feedback_latency_us"]
    cmd = rep["metrics"]["command_latency_us"]
    assert fb["n"] > RATE * SECONDS // 2 and 0 < fb["p50"] < cmd["p50"], rep["metrics"]
    assert "rpdo_arrival_us" not in rep["metrics"]      # seen by the drives only on the embedded plant
    assert (tmp_path / "timing" / "timing.json").exists()
    assert out["plant_rc"] == 0, out
