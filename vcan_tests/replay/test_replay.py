"""Replay of recorded runs: the run's own controller reproduces the RPDO torques on every cycle; another differs.

Logs: an embedded lockstep run, the same trace rewritten by python-can's own candump writer and as
hand-written ``candump -l`` lines (no ``run.json``: start found from the statuswords), and a run
against the plant as its own process (udp_multicast in a private network namespace).
"""
from __future__ import annotations

import json
import os
import sys

import can
import numpy as np
import pytest

from fivebar_hil.cli import main
from fivebar_hil.config import load_config
from vcan_tests.emulation import EMULATED

HERE = os.path.dirname(os.path.abspath(__file__))


def _robot(tmp_path) -> str:
    """The default robot with long heartbeat consumer times (a loaded machine may starve the heartbeat threads)."""
    p = tmp_path / "robot.toml"
    p.write_text('base = "fivebar"\n[bus]\nheartbeat_consumer_ms = 10000\n')
    return str(p)


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("replay")
    run_dir = d / "run"
    assert main(["run", "--config", _robot(d), "--seed", "4", "--duration", "1.5", "--log-dir", str(run_dir),
                 "--no-plots", "--json"]) == 0
    return run_dir, d


def _replay(capsys, *args) -> tuple[int, dict]:
    capsys.readouterr()
    rc = main(["replay", *map(str, args), "--json"])
    return rc, json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_same_controller_reproduces_every_cycle(lockstep_run, capsys) -> None:
    run_dir, _ = lockstep_run
    summary = json.loads((run_dir / "summary.json").read_text())
    rc, out = _replay(capsys, run_dir)
    assert rc == 0
    assert out["cycles"] == summary["cycles"] == 750
    assert out["max_abs_diff_nm"] <= 1e-9 and out["first_exceed_cycle"] is None
    assert all(j["max_abs_diff_nm"] <= 1e-9 for j in out["joints"])
    # the unquantised commands in cycles.csv agree to their 9 printed digits
    assert out["csv_max_abs_diff_nm"] < 1e-8
    assert (run_dir / "replay.png").stat().st_size > 0


def test_another_controller_differs_per_joint(lockstep_run, capsys, tmp_path) -> None:
    run_dir, _ = lockstep_run
    plot = tmp_path / "pd.png"
    rc, out = _replay(capsys, run_dir, "--controller", "pd-gravity", "--plot", plot, "--tolerance", "1e-3")
    assert rc == 1
    assert out["controller"] == "pd-gravity" and out["first_exceed_cycle"] is not None
    j1 = out["joints"][0]
    # joint 1: the rigid PD instead of the vibration damping, at once off by many per-mille steps
    assert j1["first_exceed_cycle"] == out["first_exceed_cycle"] and j1["max_abs_diff_nm"] > 0.05
    assert plot.stat().st_size > 0
    # --no-damping changes joint 1; joints 2-3 run the same rigid controller, less the default's feed-forward of
    # the estimated payload (the description's payload here: a few per-mille steps at most)
    rc, out = _replay(capsys, run_dir, "--no-damping", "--no-plot")
    assert rc == 1
    assert out["joints"][0]["first_exceed_cycle"] is not None
    assert out["joints"][1]["max_abs_diff_nm"] <= 0.02 and out["joints"][2]["max_abs_diff_nm"] <= 0.02
    assert out["joints"][0]["max_abs_diff_nm"] > 10 * max(out["joints"][1]["max_abs_diff_nm"],
                                                         out["joints"][2]["max_abs_diff_nm"])


@pytest.mark.parametrize("other", ["pd-gravity", "lqi"])
def test_another_controller_on_the_readmes_chirp_run(capsys, tmp_path, other) -> None:
    """``replay --controller X`` on the README's chirp run (``run --trajectory chirp``): every other built-in
    controller replays it to the end (exit 1: the torques differ; never exit 2 on a parameter it lacks), and the
    run's own controller reproduces it."""
    run_dir = tmp_path / "chirp"
    assert main(["run", "--config", _robot(tmp_path), "--trajectory", "chirp", "--duration", "1.0", "--seed", "5",
                 "--log-dir", str(run_dir), "--no-plots", "--json"]) == 0
    cycles = json.loads((run_dir / "summary.json").read_text())["cycles"]
    rc, out = _replay(capsys, run_dir, "--no-plot")
    assert rc == 0 and out["cycles"] == cycles and out["max_abs_diff_nm"] <= 1e-9
    rc, out = _replay(capsys, run_dir, "--controller", other, "--no-plot", "--tolerance", "1e-3")
    assert rc == 1, out
    assert out["controller"] == other and out["cycles"] == cycles
    assert out["first_exceed_cycle"] is not None and out["joints"][0]["max_abs_diff_nm"] > 1e-3
    capsys.readouterr()
    rc = main(["replay", str(run_dir), "--controller", other, "--no-damping", "--no-plot", "--json"])
    err = capsys.readouterr().err.strip().splitlines()
    if other == "pd-gravity":  # no damping option: refused in one line naming the option and the controller
        assert rc == 2 and len(err) == 1 and "--no-damping" in err[0] and "pd-gravity" in err[0], err
    else:
        assert rc == 1, err


def test_a_candump_trace_from_another_writer(lockstep_run, capsys, tmp_path) -> None:
    """python-can's own writer (can.Logger) and hand-written ``candump -l`` lines, without run.json."""
    run_dir, d = lockstep_run
    msgs = list(can.LogReader(str(run_dir / "can.log")))
    other = tmp_path / "python-can"
    other.mkdir()
    with can.Logger(str(other / "can.log")) as w:
        for m in msgs:
            m.channel = "vcan0"
            w.on_message_received(m)
    rc, out = _replay(capsys, other, "--config", _robot(d), "--no-plot")
    start = json.loads((run_dir / "run.json").read_text())["loop_start_sync"]
    assert rc == 0 and out["max_abs_diff_nm"] == 0.0 and out["loop_start_sync"] == start
    # candump -l style: "(epoch) iface ID#DATA", no direction, written by hand
    hand = tmp_path / "candump"
    hand.mkdir()
    lines = [f"({m.timestamp:.6f}) can0 {m.arbitration_id:03X}#{m.data.hex().upper()}" for m in msgs]
    (hand / "can.log").write_text("\n".join(lines) + "\n")
    rc, out2 = _replay(capsys, hand, "--config", _robot(d), "--no-plot")
    assert rc == 0 and out2["max_abs_diff_nm"] == 0.0
    # the loop's cycles end where the safe stop's controlwords begin: the same count as the run's
    assert out["cycles"] == out2["cycles"] == 750


#: one ADC count of the default gauge (strain)
STRAIN_COUNT = load_config("fivebar").gauge.strain_per_unit


@pytest.mark.parametrize("column, step", [("q2", 1e-4),              # about two encoder counts
                                          ("strain", STRAIN_COUNT)])  # the gauge's answer one count off
def test_a_cycle_whose_feedback_is_not_the_recorded_one_is_named(lockstep_run, capsys, tmp_path, column,
                                                                 step) -> None:
    """cycles.csv holds the feedback the loop decoded: a trace frame with other values marks its cycle ambiguous
    (a joint's or the gauge's: a gauge answer of the cycle before changes the filter's correction as much)."""
    import shutil
    run_dir, _ = lockstep_run
    other = tmp_path / "run"
    shutil.copytree(run_dir, other)
    lines = (other / "cycles.csv").read_text().splitlines()
    cols = lines[0].split(",")
    row = lines[1 + 300].split(",")
    i = cols.index(column)
    assert row[i], row                              # a value to change
    row[i] = f"{float(row[i]) + step:.9g}"
    lines[1 + 300] = ",".join(row)
    (other / "cycles.csv").write_text("\n".join(lines) + "\n")
    rc, out = _replay(capsys, other, "--no-plot")
    assert out["ambiguous_cycles"] == [300] and out["first_ambiguous_cycle"] == 300
    # the trace itself still replays exactly: the torques are the recorded ones
    assert rc == 0 and out["max_abs_diff_nm"] == 0.0
    assert any("cycle 300" in n for n in out["notes"])


def test_bad_inputs_are_one_line_errors(tmp_path, capsys) -> None:
    assert main(["replay", str(tmp_path / "none")]) == 2
    (tmp_path / "can.log").write_text("(1.0) can0 080#\n(1.1) can0 1\n")
    assert main(["replay", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("fivebar-hil replay: error:") for line in err)


@pytest.mark.skipif(EMULATED, reason="under emulation the replay of this run covered 4 of 67 cycles in 1 of 2 "
                                      "VM runs after the fixes of 2da164b (2026-12-25); not yet understood")
def test_a_run_against_the_plant_process(tmp_path, capsys, can_interface, can_channel, cross_process) -> None:
    """The trace of `run -i/-c` against `fivebar-hil plant` as its own process (real-time paced)."""
    sys.path.insert(0, os.path.join(HERE, "..", "loop"))
    from test_external_plant import _external_run, plant_args

    run_dir = tmp_path / "run"
    out = _external_run(can_interface, can_channel, cross_process, "--rate", "50", "--duration", "2",
                        "--trajectory", "hold", "--config", _robot(tmp_path), "--log-dir", str(run_dir),
                        "--max-missing-cycles", "10", *plant_args(50))
    s = out["summary"]
    assert s is not None and s["cycles"] > 0, out
    rc, res = _replay(capsys, run_dir, "--no-plot")
    # the trace is read, decoded with the run's layout and the loop found in it
    start = json.loads((run_dir / "run.json").read_text())["loop_start_sync"]
    assert res["loop_start_sync"] == start and res["cycles"] >= 0.8 * s["cycles"], res
    # real-time over udp_multicast on a loaded machine: the devices' late answers and the master's own frames
    # echoed through the network can reach the trace in another order than the loop saw them, so that a
    # cycle's feedback is not always the loop's
    # cycle, and replay says which (the feedback decoded from the trace is not what cycles.csv recorded);
    # exact on every cycle before the first such cycle
    first, unsure = res["first_exceed_cycle"], res["first_ambiguous_cycle"]
    assert first is None or (unsure is not None and first >= unsure), res
    # the loop's reorderings are rare: at most a tenth of the cycles (was half, which let through a replay that
    # put the frames of up to half the cycles into the wrong cycle)
    assert len(res["ambiguous_cycles"]) <= max(2, res["cycles"] // 10), res
    if unsure is None:
        # no ambiguous cycle: the replay is the run, to the drives' unit and to cycles.csv's print precision
        # (catches a replay that drifts by less than a per-mille step, or compares a cycle with its neighbour)
        assert res["max_abs_diff_nm"] == 0.0 and res["csv_max_abs_diff_nm"] < 1e-6, res
    assert np.isfinite(res["csv_max_abs_diff_nm"])
