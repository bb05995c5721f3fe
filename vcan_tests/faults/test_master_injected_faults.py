"""The master against the plant's own fault injection (`fivebar-hil run --fault SPEC`), and the loop's limits.

Faults start at ``at=`` on the run clock (SYNC n at (n - 1) * P, the start-up's SYNCs
included); ``stop_time_s`` is on the same clock, so ``stop_time_s - at`` is the detection
time and ``(stop_time_s - at) / P`` the detection bound in cycles.  The reactions' bounds:

* EMCY, drive FAULT, error frames: stopped at the SYNC the fault happened at (0 cycles);
* unusable feedback (TPDOs missing, gauge saturated, a crashed node's silence): ``N - 1``
  cycles holding the last command, stopped at the N-th (``--max-missing-cycles N``);
* heartbeat lost: lockstep counts the consumer time (0.3 s) in SYNC periods, so the stop comes
  at exactly the first cycle more than the consumer time after the last heartbeat's SYNC;
* torque at the drive's limit: stopped after exactly 0.2 s in a row (100 cycles at 500 Hz).
"""
from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import re

import master_fault_rig as rig
import numpy as np
import pytest
from master_fault_rig import hook_session, read_trace, run_cli, stop_trace

from drivers.objects import emcy_meaning
from fivebar_hil.cli import main
from fivebar_hil.config import load_config
from fivebar_hil.devices import joint_scaling
from fivebar_hil.plant.drive import QUICK_STOP_SLOPE

CFG = load_config("fivebar_classic")
P = CFG.bus.period
STEP = math.ceil(QUICK_STOP_SLOPE * P)
AT = 0.3
TAU_MAX = [joint_scaling(d).max_torque for d in CFG.drives]


def check_safe_stop(msgs, s, answering=rig.DRIVES) -> rig.StopTrace:
    st = stop_trace(msgs, STEP, answering)
    assert st.torques_after == {0}, st.torques_after
    for n in answering:
        cws = st.controlwords_after[n]
        assert cws[0] == rig.CW_QUICK_STOP and cws[-1] == rig.CW_DISABLE_VOLTAGE, (n, cws)
        assert st.last_states[n] == "SWITCH ON DISABLED", st.last_states
    assert 0 < st.syncs_after <= st.ramp + 2, (st.syncs_after, st.ramp)
    assert s["safe_stop"]["cycles"] == sum(1 for m in msgs[st.first_qs:] if rig.is_sync(m))
    return st


def plant_fault(s: dict, kind: str) -> dict:
    return next(f for f in s["faults"] if f["source"] == "plant" and f["kind"] == kind)


def cycle_of(s: dict, t_run: float) -> int:
    """Loop cycle index of the SYNC at run time ``t_run``."""
    return round((t_run - s["loop_start_s"]) / P)


@pytest.mark.parametrize("spec, node, code", [("emcy:node=3:code=0x7121", 3, 0x7121),
                                              ("fault-state:node=1", 1, 0x1000)])
def test_drive_fault_with_emcy_stops_at_that_sync(tmp_path, spec, node, code):
    rc, s, _ = run_cli(tmp_path / "r", "--duration", "1", "--fault", f"{spec}:at={AT}")
    assert rc == 1
    assert s["stopped_by"] == f"node {node}: EMCY 0x{code:04X} {emcy_meaning(code)}, error register 0x01"
    m = s["faults"][0]
    assert (m["kind"], m["node"], m["code"], m["meaning"]) == ("emcy", node, f"0x{code:04X}", emcy_meaning(code))
    assert plant_fault(s, spec.split(":")[0])["t"] == AT
    assert s["stop_time_s"] == pytest.approx(AT, abs=1e-9)            # detected at the SYNC it happened
    msgs = read_trace(tmp_path / "r")
    # the faulted drive is in FAULT (no torque); the others are quick-stopped
    st = check_safe_stop(msgs, s, tuple(n for n in rig.DRIVES if n != node))
    assert st.last_states[node] == "FAULT"


def test_heartbeat_lost_after_the_consumer_time(tmp_path):
    rc, s, _ = run_cli(tmp_path / "r", "--duration", "3", "--fault", f"heartbeat-stop:node=2:at={AT}")
    assert rc == 1 and s["stopped_by"] == "node 2: heartbeat lost (last state OPERATIONAL)"
    assert s["faults"][0]["kind"] == "heartbeat" and s["faults"][0]["node"] == 2
    msgs = read_trace(tmp_path / "r")
    st = check_safe_stop(msgs, s)
    # the last heartbeat of node 2 answered a SYNC: the stop comes in the cycle of the first SYNC more than
    # the consumer time of run time after that one (never earlier, never later: the timer counts periods)
    i_hb = max(i for i, m in enumerate(msgs[:st.first_qs]) if rig.data_frame(m, rig.HEARTBEAT + 2))
    syncs_after = sum(1 for m in msgs[i_hb:st.first_qs] if rig.is_sync(m))
    consumer_syncs = round(CFG.bus.heartbeat_consumer_ms / 1000.0 / P)
    assert syncs_after == consumer_syncs + 1, (syncs_after, consumer_syncs)
    # the heartbeat went out on the SYNC count: the last one is at most one producer period before the fault
    hb_period = CFG.bus.heartbeat_ms / 1000.0
    t_last_hb = s["stop_time_s"] - (consumer_syncs + 1) * P
    assert AT - hb_period - 1e-9 <= t_last_hb < AT, s["stop_time_s"]


def test_node_crash_stops_and_the_safe_stop_does_not_wait_for_it(tmp_path):
    rc, s, _ = run_cli(tmp_path / "r", "--duration", "1", "--fault", f"node-crash:node=2:at={AT}")
    assert rc == 1
    # its TPDOs stop at the SYNC it crashed at: held twice, stopped at the third cycle (long before the
    # consumer time of its heartbeat, counted in SYNC periods, is up)
    assert s["stopped_by"] == "feedback unusable for 3 cycle(s) in a row: node2.tpdo1, node2.tpdo2 missing"
    assert s["stop_time_s"] == pytest.approx(AT + 2 * P, abs=1e-9)
    msgs = read_trace(tmp_path / "r")
    st = check_safe_stop(msgs, s, answering=(1, 3))
    ss = s["safe_stop"]
    assert ss["silent"] == [2] and ss["complete"] is False and ss["states"]["2"] == "no answer"
    assert ss["cycles"] <= max(st.ramp + 2, 3)
    assert any(f["kind"] == "safe-stop" and f["node"] == 2 and "no answer" in f["detail"] for f in s["faults"])
    assert st.controlwords_after[2] and set(st.controlwords_after[2]) == {rig.CW_QUICK_STOP}  # its last command


@pytest.mark.parametrize("n_allowed", [1, 3])
def test_missing_tpdos_hold_the_last_command_then_stop(tmp_path, n_allowed):
    rc, s, _ = run_cli(tmp_path / "r", "--duration", "1", "--max-missing-cycles", str(n_allowed),
                       "--fault", f"tpdo-drop:node=3:rate=1:at={AT}")
    assert rc == 1
    assert s["stopped_by"] == (f"feedback unusable for {n_allowed} cycle(s) in a row: node3.tpdo1, node3.tpdo2 "
                               "missing")
    assert s["faults"][0]["kind"] == "feedback" and s["faults"][0]["node"] == 3
    assert s["held_cycles"] == n_allowed - 1
    assert s["stop_time_s"] == pytest.approx(AT + (n_allowed - 1) * P, abs=1e-9)
    msgs = read_trace(tmp_path / "r")
    check_safe_stop(msgs, s, answering=(1, 2))
    # the RPDOs of the held cycles repeat the last command computed from good feedback, byte for byte
    k_fault = cycle_of(s, AT)
    s0 = round(s["loop_start_s"] / P)
    syncs = [i for i, m in enumerate(msgs) if rig.is_sync(m)]
    per_cycle = []
    for k in range(k_fault - 1, k_fault + n_allowed - 1):
        i0, i1 = syncs[s0 + k], syncs[s0 + k + 1]
        per_cycle.append(sorted(rig.rpdo(m) for m in msgs[i0:i1] if rig.rpdo(m) is not None))
    assert all(len(c) == 3 for c in per_cycle)
    assert all(c == per_cycle[0] for c in per_cycle[1:])
    rows = list(map(str.split, open(tmp_path / "r" / "cycles.csv").read().splitlines()))
    assert len(rows) - 1 == s["cycles"] == k_fault + n_allowed - 1


def test_missing_tpdos_at_the_first_cycle_hold_the_start_ups_torque(tmp_path):
    """Feedback missing from the loop's very first cycle on: the held cycles repeat the torques the start-up left
    the drives acting on (the holding torque against gravity), never zero, and the arm stays where it is.  Zero
    was held before: at 20 Hz the arm dropped 32 mrad in that period and left joint 2's range while the feedback
    stayed missing (first seen as a run against the plant process under emulation)."""
    rate, held = 20, 3
    common = ("--config", "fivebar", "--rate", str(rate), "--trajectory", "hold", "--max-missing-cycles", "10")
    rc, s, _ = run_cli(tmp_path / "probe", *common, "--duration", "0.2")
    assert rc == 0, s
    t0, period = s["loop_start_s"], 1.0 / rate
    rc, s, err = run_cli(tmp_path / "r", *common, "--duration", "2", "--fault",
                         f"tpdo-drop:node=2:rate=1:at={t0}:until={t0 + (held - 0.5) * period}")
    assert rc == 0 and s["stopped_by"] == "completed", (s.get("stopped_by"), err[-500:])
    rows = list(csv.DictReader(open(tmp_path / "r" / "cycles.csv")))
    assert [int(r["held"]) for r in rows[:held + 1]] == [1] * held + [0]
    cfg = load_config("fivebar")
    quantum = np.array([joint_scaling(d).nm_per_permille for d in cfg.drives])
    acting = np.array([float(rows[0][f"tau{j}_plant"]) for j in (1, 2, 3)])   # the start-up's last torques
    assert abs(acting[1]) > 1.0, acting                                        # joint 2 holds the arm up
    for r in rows[:held + 1]:
        sent = np.array([float(r[f"tau{j}"]) for j in (1, 2, 3)])
        applied = np.array([float(r[f"tau{j}_plant"]) for j in (1, 2, 3)])
        assert np.all(np.abs(applied - acting) <= quantum), (r["cycle"], applied, acting)
        if int(r["held"]):
            assert np.all(np.abs(sent - acting) <= quantum), (r["cycle"], sent, acting)
    drift = max(abs(float(r[f"q{j}_true"]) - float(r[f"q{j}_ref"])) for r in rows for j in (1, 2, 3))
    assert drift < 1e-3, drift
    # the replay of the run holds the same torques in the same cycles: every RPDO as recorded
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
        assert main(["replay", str(tmp_path / "r"), "--json", "--no-plot"]) == 0
    rep = json.loads(out.getvalue().strip().splitlines()[-1])
    assert rep["cycles"] == s["cycles"] and rep["max_abs_diff_nm"] <= 1e-9, rep


def test_one_cycle_encoder_glitch_is_held_over_not_acted_on(tmp_path):
    counts = 20000                                      # 0.77 rad at the joint: within the joint's limits
    rc, s, _ = run_cli(tmp_path / "r", "--duration", "1", "--fault", f"encoder-glitch:node=1:at={AT}:counts={counts}")
    assert rc == 0 and s["stopped_by"] == "completed" and s["held_cycles"] == 1
    rows = list(csv.DictReader(open(tmp_path / "r" / "cycles.csv")))
    k = cycle_of(s, AT)
    assert [int(float(r["held"])) for r in rows[k - 1:k + 2]] == [0, 1, 0]
    jump = counts * joint_scaling(CFG.drives[0]).rad_per_increment
    assert float(rows[k]["q1"]) - float(rows[k - 1]["q1"]) == pytest.approx(jump, abs=0.02)
    assert [rows[k][f"tau{j}"] for j in (1, 2, 3)] == [rows[k - 1][f"tau{j}"] for j in (1, 2, 3)]   # held
    # with no allowance the glitch stops the run at once
    rc, s, _ = run_cli(tmp_path / "r1", "--duration", "1", "--max-missing-cycles", "1",
                       "--fault", f"encoder-glitch:node=1:at={AT}:counts={counts}")
    assert rc == 1 and s["stop_time_s"] == pytest.approx(AT, abs=1e-9)
    assert re.fullmatch(r"feedback unusable for 1 cycle\(s\) in a row: joint 1 \(node 1\): position step \+0\.7\d+ "
                        r"rad in 1 cycle\(s\), over the 0\.01\d+ rad its speed limit allows \(encoder glitch\)",
                        s["stopped_by"]), s["stopped_by"]


def test_saturated_strain_gauge_is_unusable_feedback(tmp_path):
    rc, s, _ = run_cli(tmp_path / "r", "--duration", "1", "--fault", f"strain-saturate:at={AT}")
    assert rc == 1
    assert s["stopped_by"] == "feedback unusable for 3 cycle(s) in a row: strain gauge (node 4) at its ADC's full scale"
    assert s["faults"][0]["node"] == 4 and s["held_cycles"] == 2
    assert s["stop_time_s"] == pytest.approx(AT + 2 * P, abs=1e-9)
    check_safe_stop(read_trace(tmp_path / "r"), s)


def test_bus_error_burst_stops(tmp_path):
    rc, s, _ = run_cli(tmp_path / "r", "--duration", "1", "--fault", f"bus-error:at={AT}")
    assert rc == 1 and s["stopped_by"] == "bus: 10 error frames within 1 s"
    assert AT - 1e-9 <= s["stop_time_s"] <= AT + P + 1e-9
    check_safe_stop(read_trace(tmp_path / "r"), s)


def _push(joint: int, speed: float):
    """A knock on the robot: joint ``joint`` (1-based) gets ``speed`` rad/s more, at once."""
    def action(session):
        plant = session.plant
        with plant.lock:
            m = plant.mechanics
            x = m.state
            x[m.n + joint - 1] += speed
            m.set_state(x)
    return action


def test_joint_speed_over_its_bound_stops(tmp_path, monkeypatch):
    hook_session(monkeypatch, at_cycle=200, action=_push(2, 6.0))
    rc, s, _ = run_cli(tmp_path / "r", "--duration", "1", "--trajectory", "hold")
    assert rc == 1
    assert re.fullmatch(r"joint 2 \(node 2\): speed 6\.\d+ rad/s over 4\.800 rad/s \(1\.2 x velocity_max\)",
                        s["stopped_by"]), s["stopped_by"]
    assert s["cycles"] == 201                          # seen at the next SYNC
    check_safe_stop(read_trace(tmp_path / "r"), s)


def test_joint_pushed_past_its_limit_stops(tmp_path, monkeypatch):
    cfg = tmp_path / "narrow.toml"
    cfg.write_text('base = "fivebar_classic"\n[[joints]]\n[[joints]]\nposition_max = 0.79\n')   # joint 2 holds at 0.785
    hook_session(monkeypatch, at_cycle=200, action=_push(2, 4.5))     # under its speed bound (4.8 rad/s)
    rc, s, _ = run_cli(tmp_path / "r", "--duration", "1", "--trajectory", "hold", "--config", str(cfg))
    assert rc == 1
    assert re.fullmatch(r"joint 2 \(node 2\): position 0\.84\d+ rad outside \[0\.1500, 0\.8400\] \(limits \+/- 0\.05 "
                        r"rad\)", s["stopped_by"]), s["stopped_by"]
    rows = list(csv.DictReader(open(tmp_path / "r" / "cycles.csv")))
    q2 = [float(r["q2"]) for r in rows]
    assert max(q2) <= 0.84 and q2[-1] > q2[200]             # stopped at the first cycle beyond, on its way out
    check_safe_stop(read_trace(tmp_path / "r"), s)


def test_torque_at_the_limit_for_02_s_stops(tmp_path, monkeypatch):
    """Joint 2 against a hard stop (the plant keeps it where it is) and a controller double commanding its
    limit from cycle 201 on: the saturation is stopped after 0.2 s."""
    def block(session):
        m = session.plant.mechanics
        advance = m.advance

        def blocked(t1, t2, t3, dt, held=()):
            return advance(t1, t2, t3, dt, (*held, 1))       # joint 2 stays where it is, at rest

        m.advance = blocked
        update = session.manager.update

        def pushing(k, q, qd, strain):
            out = update(k, q, qd, strain)
            out.tau[1] = TAU_MAX[1]
            return out

        session.manager.update = pushing

    hook_session(monkeypatch, at_cycle=200, action=block)
    rc, s, _ = run_cli(tmp_path / "r", "--duration", "1", "--trajectory", "hold")
    assert rc == 1
    n_sat = round(0.2 / P)
    assert s["stopped_by"] == (f"joint 2 (node 2): torque at the drive's limit {TAU_MAX[1]:g} N*m for {n_sat} cycles "
                               f"(0.2 s) in a row")
    assert s["cycles"] == 201 + n_sat - 1             # the 100th saturated command is not sent
    msgs = read_trace(tmp_path / "r")
    st = check_safe_stop(msgs, s)
    sent = [r[2] for m in msgs[:st.first_qs] if (r := rig.rpdo(m)) is not None and r[0] == 2]
    assert sent[-(n_sat - 1):] == [2000] * (n_sat - 1) and sent[-n_sat] != 2000


def test_diverging_estimate_stops(tmp_path, monkeypatch):
    def setup(session):
        est = session.manager.estimator
        correct = est.correct
        calls = []

        def diverging(y, q2, q3):
            calls.append(1)
            x = correct(y, q2, q3)
            return x * np.nan if len(calls) > 300 else x

        est.correct = diverging

    hook_session(monkeypatch, setup=setup)
    rc, s, _ = run_cli(tmp_path / "r", "--duration", "1")
    assert rc == 1 and s["stopped_by"].startswith("estimate diverged") and s["faults"][0]["kind"] == "estimate"
    assert s["cycles"] == 300
    check_safe_stop(read_trace(tmp_path / "r"), s)


@pytest.mark.parametrize("args, needle", [
    (["--fault", "heartbeat-stop:node=9"], "--fault 'heartbeat-stop:node=9': node=9: not in the robot"),
    (["--fault", "bogus"], "--fault 'bogus': unknown kind 'bogus'"),
    (["-i", "virtual", "-c", "nobody-here", "--fault", "heartbeat-stop:node=2"],
     "--fault works on the embedded plant only; with -i/-c the faults are injected with `fivebar-hil plant --fault`"),
    (["--max-missing-cycles", "0"], "--max-missing-cycles 0: must be a whole number of cycles in [1, 1000]"),
    (["-i", "virtual", "-c", "nobody-here", "--plant-late-rpdo-limit", "0"], "--plant-late-rpdo-limit works on the "
                                                                            "embedded plant only"),
])
def test_fault_options_refused_before_the_bus(tmp_path, args, needle):
    rc, s, err = run_cli(tmp_path / "r", *args)
    lines = err.strip().splitlines()
    assert rc == 2 and s == {} and len(lines) == 1 and needle in lines[0], lines
    assert not (tmp_path / "r" / "can.log").exists()
