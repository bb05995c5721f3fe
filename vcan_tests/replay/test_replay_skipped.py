"""Replay of a real-time run the loop came late for: the SYNC producer held the last commands over SYNCs the loop
never took (``cycles.csv`` rows without a measurement), and the replay follows the trace over them as the live
loop followed the producer, instead of ending at the first one.

The loop's process is stopped (SIGSTOP) for a while in the middle of a run against the plant as its own process
(``late_run.py``); SYNC, heartbeat and held RPDOs go on from the producer.  The bus crosses processes: kernel
SocketCAN in the VM stage; on the host, udp_multicast inside a private network namespace (loopback only), whose
kernel delivers a frame to every member within one send, as a CAN bus does (the harness's ``local`` bus sends to
its members one after the other, and a fast answer can overtake the SYNC on the way to a third member).
"""
from __future__ import annotations

import csv
import json
import math
import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from fivebar_hil.cli import main
from vcan_tests.emulation import consumer_ms, missing_cycles, timeout_s

HERE = Path(__file__).resolve().parent
SCRIPT = HERE / "late_run.py"
GROUP = "239.74.163.5"
RATE, SECONDS = 20, 3
#: how long the loop's process stands still (s): 8 SYNCs of the producer it never takes
STOPPED_S = 0.4


def _robot(tmp_path: Path, controller: str = "") -> str:
    p = tmp_path / "robot.toml"
    p.write_text(f'base = "fivebar"\n[bus]\nheartbeat_consumer_ms = {consumer_ms(1000)}\n{controller}')
    return str(p)


def _late_run(can_interface: str, can_channel: str, cross_process: bool, *run_args: str,
              stop_for: float = STOPPED_S) -> dict:
    py = [sys.executable, str(SCRIPT), "--stop-after", "0.5", "--stop-for", str(stop_for),
          "--timeout", str(timeout_s(60)), *run_args]
    if cross_process:
        cmd = py + ["--interface", can_interface, "--channel", can_channel]
    else:
        inner = " ".join(shlex.quote(a) for a in py + ["--interface", "udp_multicast", "--channel", GROUP])
        cmd = ["unshare", "-n", "sh", "-c", f"ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec {inner}"]
    env = {**os.environ, "PYTHONPATH": str(HERE.parents[1]) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s(300), env=env)
    assert r.returncode == 0 and r.stdout.strip(), (r.stdout[-1000:], r.stderr[-2000:])
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert "error" not in out, out
    return out


def _cross_process_bus(cross_process: bool) -> None:
    if not cross_process:
        sys.path.insert(0, str(HERE.parent / "loop"))
        from test_external_plant import _namespace_problem
        problem = _namespace_problem()
        if problem:
            pytest.skip(f"no cross-process bus: {problem}")


#: the cycles at which the slow controller's step returns late, and by how much (s): 2.4 periods (the commands go
#: out after the next two SYNCs: the producer repeats the commands before, the loop skips a SYNC) and 1.3 periods
#: (after the next SYNC, which the loop then takes late)
SLOW_AT, SLOW_BY = (20, 40), (2.4 / RATE, 1.3 / RATE)


def test_commands_sent_after_later_syncs_are_replayed_in_their_own_cycle(can_interface, can_channel, cross_process,
                                                                        tmp_path, capsys) -> None:
    """A controller late with its commands at two cycles (the SYNC producer's SYNCs went on meanwhile): in can.log
    those commands follow later SYNCs, and the producer's repeat of the commands before sits among them.  The
    replay takes each of the loop's commands for its own cycle (the send times of cycles.csv), the repeat for the
    skipped cycle, and is the run on every cycle (before: it ended at the first late cycle)."""
    _cross_process_bus(cross_process)
    run_dir = tmp_path / "run"
    controller = ('[controller]\nname = "vcan_tests.replay.slow_controller:SlowAt"\n'
                  f"at = {list(SLOW_AT)}\ndelay_s = {list(SLOW_BY)}\n")
    out = _late_run(can_interface, can_channel, cross_process, "--config", _robot(tmp_path, controller),
                    "--rate", str(RATE), "--duration", str(SECONDS), "--trajectory", "hold", "--log-dir",
                    str(run_dir), "--max-missing-cycles", str(missing_cycles(RATE, 6)), stop_for=0)
    s = out["summary"]
    assert out["run_rc"] == 0 and s["stopped_by"] == "completed", out
    # the premise: those cycles' commands went out after the next SYNC (the next two for the first)
    rows = list(csv.DictReader(open(run_dir / "cycles.csv")))
    for k, by in zip(SLOW_AT, SLOW_BY, strict=True):
        assert float(rows[k]["command_latency_us"]) > by * 1e6 > 1e6 / RATE, rows[k]
    assert s["skipped_syncs"] >= 1, s

    capsys.readouterr()
    assert main(["replay", str(run_dir), "--json", "--no-plot"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["cycles"] == s["cycles"] and not any("the trace holds" in n for n in res.get("notes", [])), res
    first, unsure = res["first_exceed_cycle"], res["first_ambiguous_cycle"]
    assert first is None or (unsure is not None and first >= unsure), res
    assert len(res["ambiguous_cycles"]) <= max(2, res["cycles"] // 10), res
    if unsure is None:
        assert res["max_abs_diff_nm"] == 0.0 and res["csv_max_abs_diff_nm"] < 1e-6, res


def test_a_run_the_loop_came_late_for_is_replayed_over_the_held_cycles(can_interface, can_channel, cross_process,
                                                                       tmp_path, capsys) -> None:
    _cross_process_bus(cross_process)
    run_dir = tmp_path / "run"
    out = _late_run(can_interface, can_channel, cross_process, "--config", _robot(tmp_path), "--rate", str(RATE),
                    "--duration", str(SECONDS), "--trajectory", "hold", "--log-dir", str(run_dir),
                    "--max-missing-cycles", str(missing_cycles(RATE, 3 * int(STOPPED_S * RATE))))
    s = out["summary"]
    assert out["run_rc"] == 0 and s["stopped_by"] == "completed", out
    assert s["cycles"] == RATE * SECONDS
    # the premise: the loop missed SYNCs while it stood still, and recorded a held row for each
    rows = list(csv.DictReader(open(run_dir / "cycles.csv")))
    skipped = [int(r["cycle"]) for r in rows if r["held"] == "1" and not r["sync_lateness_us"]]
    assert s["skipped_syncs"] >= 0.5 * STOPPED_S * RATE and len(skipped) == s["skipped_syncs"], (s, skipped)

    capsys.readouterr()
    assert main(["replay", str(run_dir), "--json", "--no-plot"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    # every cycle of the run, the skipped ones as held rows (before: the replay ended at the first skipped one)
    assert res["cycles"] == s["cycles"] and res["held_cycles"] >= len(skipped), res
    assert not any("the trace holds" in n for n in res.get("notes", [])), res
    # exact before the first cycle whose feedback the trace holds otherwise than the loop saw it (a backlog read
    # after the loop resumed), and such cycles are few
    first, unsure = res["first_exceed_cycle"], res["first_ambiguous_cycle"]
    assert first is None or (unsure is not None and first >= unsure), res
    assert len(res["ambiguous_cycles"]) <= max(2, res["cycles"] // 10), res
    assert math.isfinite(res["csv_max_abs_diff_nm"])
