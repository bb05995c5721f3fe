"""Real-time runs on the embedded plant: the plant as its own process on a local bus (fivebar_hil/plant/process.py)."""
import json
import os

import pytest

from fivebar_hil.cli import main
from fivebar_hil.config import load_config
from fivebar_hil.errors import UserError
from fivebar_hil.plant.faults import parse_fault
from fivebar_hil.plant.process import PlantProcess, plant_cpus
from fivebar_hil.runners.session import SessionOptions


def _robot(tmp_path):
    return "fivebar"


def test_which_runs_have_the_plant_process():
    assert SessionOptions(realtime=True).uses_plant_process
    assert not SessionOptions(realtime=False).uses_plant_process, "lockstep keeps its plant in-process"
    assert not SessionOptions(realtime=True, plant_process=False).uses_plant_process
    assert not SessionOptions(realtime=True, interface="socketcan", channel="vcan0").uses_plant_process
    # naming the in-process plant's channel changes only its name, not where the plant runs
    assert SessionOptions(realtime=True, embedded_channel="mine").uses_plant_process


def test_which_runs_have_their_log_written_by_the_loop():
    """Real time with the plant elsewhere (its own process, a bus): the loop's thread; lockstep and a plant in the
    loop's process: the writer thread."""
    assert SessionOptions(realtime=True).loop_writes_log
    assert SessionOptions(interface="socketcan", channel="vcan0").loop_writes_log
    assert SessionOptions(realtime=True, interface="local", channel="/tmp/bus").loop_writes_log
    assert not SessionOptions(realtime=False).loop_writes_log
    assert not SessionOptions(realtime=True, plant_process=False).loop_writes_log


def test_the_plant_process_takes_the_cpus_the_loop_does_not():
    cpus = sorted(os.sched_getaffinity(0))
    got = plant_cpus()
    if len(cpus) > 1:
        assert cpus[-1] not in got and set(got) == set(cpus[:-1])
    else:
        assert got == cpus


@pytest.mark.parametrize("allowed, other, spare", [({0, 1}, [0], True), ({1, 2, 5}, [1, 2], True), ({3}, [], False)])
def test_the_busy_wait_needs_a_cpu_besides_the_loops(monkeypatch, allowed, other, spare):
    """The loop takes the last CPU it may use; the others are the plant's, and only with one does the loop poll."""
    import fivebar_hil.machine.realtime as rt

    monkeypatch.setattr(rt.os, "sched_getaffinity", lambda pid: set(allowed))
    assert rt.other_cpus() == other and rt.spare_cpu() is spare
    assert plant_cpus() == (other or sorted(allowed))


def test_argv_carries_the_plants_description_and_options(tmp_path):
    cfg = load_config("single_link")
    fault = parse_fault("heartbeat-stop:node=1:at=0.5", cfg)
    p = PlantProcess(cfg, seed=7, tpdo_delay_us=250.0, faults=(fault,), late_rpdo_limit=0,
                     log_path=tmp_path / "plant.log")
    argv = p.argv()
    i = argv.index("--config-record")
    from fivebar_hil.records.runrecord import config_from_record

    rec = config_from_record(json.loads(open(argv[i + 1]).read()), "x")
    assert rec.kind == cfg.kind and rec.bus == cfg.bus and rec.links == cfg.links
    assert argv[argv.index("--seed") + 1] == "7"
    assert float(argv[argv.index("--tpdo-delay-us") + 1]) == 250.0
    assert argv[argv.index("--late-rpdo-limit") + 1] == "0"
    assert argv[argv.index("--fault") + 1] == "heartbeat-stop:node=1:at=0.5"
    assert argv[argv.index("-i") + 1] == "local" and argv[argv.index("-c") + 1] == p.channel
    p.stop()
    from fivebar_hil.plant.events import TipChange, parse_event

    change = TipChange(1.25, 0.3, 2e-6)
    q = PlantProcess(load_config(), tip_changes=(change,), log_path=tmp_path / "e.log")
    argv = q.argv()
    q.stop()
    assert parse_event(argv[argv.index("--event") + 1]) == TipChange(1.25, 0.3, 2e-6, argv[argv.index("--event") + 1])
    other = PlantProcess(cfg, interface="udp_multicast", channel="239.74.163.9", log_path=tmp_path / "o.log")
    argv = other.argv()
    assert (argv[argv.index("-i") + 1], argv[argv.index("-c") + 1]) == ("udp_multicast", "239.74.163.9")
    assert other.channel == "239.74.163.9"
    other.stop()


def test_a_plant_process_that_ends_at_start_up_is_reported_in_one_line(tmp_path, monkeypatch):
    p = PlantProcess(load_config(), log_path=tmp_path / "plant.log")
    monkeypatch.setattr(p, "argv", lambda: [*PlantProcess.argv(p), "--cpus", "99999"])
    with pytest.raises(UserError, match=r"ended at start-up: .*--cpus"):
        p.start()
    p.stop()


def test_timing_runs_against_the_plant_process(capsys, tmp_path):
    rc = main(["timing", "--config", _robot(tmp_path), "--rate", "100", "--duration", "1", "--json",
               "--report", str(tmp_path / "t")])
    out = capsys.readouterr()
    assert out.out.strip(), (rc, out.err[-2000:])
    rep = json.loads(out.out.strip().splitlines()[-1])
    assert rc in (0, 1)
    c = rep["conditions"]
    assert c["stopped_by"] == "completed" and c["interface"] == "local (embedded plant process)"
    # every cycle is in the report; one the loop came too late for (a busy machine) has no sample
    assert rep["cycles"] == 100 and rep["samples"] + rep["skipped_syncs"] == 100, rep
    assert rep["skipped_syncs"] <= rep["deadline_misses"], rep
    # the plant in another process: the loop polls for its feedback without sleeping (the config's 300 us),
    # given a CPU to spare
    assert c["feedback_busy_wait_us"] == (300 if len(os.sched_getaffinity(0)) > 1 else 0)
    # the RPDO arrivals come back from the other process: every drive's, every cycle
    assert rep["metrics"]["rpdo_arrival_us"]["n"] >= 3 * 100
    log = (tmp_path / "t" / "plant.log").read_text()
    assert ": ready:" in log and ": stopped:" in log
    assert rep["run"]["interface"] == "local"


def test_run_realtime_faults_go_to_the_plant_process(capsys, tmp_path):
    """A --fault reaches the plant process; the run stops on it and the summary lists the plant's injection."""
    rc = main(["run", "--config", _robot(tmp_path), "--realtime", "--rate", "100", "--trajectory", "hold",
               "--duration", "3", "--fault", "emcy:node=2:code=0x5530:at=1.0", "--log-dir", str(tmp_path / "r"),
               "--json", "--no-plots"])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 1
    assert "node 2" in out["stopped_by"], out["stopped_by"]
    plant = [f for f in out["faults"] if f.get("source") == "plant"]
    assert plant and plant[0]["kind"] == "emcy" and plant[0]["node"] == 2 and plant[0]["t"] == pytest.approx(1.0)
    # the plant's clock runs from its first SYNC: the start-up's SYNCs (loop_start_s) and the loop's cycles until
    # the stop come to the fault's 1.0 s, within a few cycles' reaction
    assert 0.98 <= (out["loop_start_s"] * 100 + out["cycles"]) / 100 <= 1.1, (out["loop_start_s"], out["cycles"])


def test_run_realtime_tip_changes_go_to_the_plant_process(capsys, tmp_path):
    """A --event reaches the plant process: it changes its tip body at the time given, reports it, and the arm
    holds the part (joint 3's torque rises by the part's gravity torque)."""
    import math

    import numpy as np

    rc = main(["run", "--config", _robot(tmp_path), "--realtime", "--rate", "100", "--trajectory", "hold",
               "--duration", "3", "--event", "payload:mass=0.35:at=1.0", "--log-dir", str(tmp_path / "r"),
               "--json", "--no-plots"])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 0, out["stopped_by"]
    assert [(c["t"], c["mass"]) for c in out["tip_changes"]] == [(pytest.approx(1.0), 0.35)]
    data = np.genfromtxt(tmp_path / "r" / "cycles.csv", delimiter=",", names=True)
    t, tau3 = data["t"], data["tau3"]
    start = json.loads((tmp_path / "r" / "run.json").read_text())["loop_start_sync"] / 100
    before, after = tau3[t < 0.9 - start].mean(), tau3[t > 2.5 - start].mean()
    cfg = load_config(_robot(tmp_path))
    want = 0.3 * cfg.gravity * cfg.beam.length * abs(math.cos(cfg.joints[2].initial_position))
    assert after - before == pytest.approx(want, rel=0.1)


@pytest.mark.parametrize("args, spare, expect", [
    (["--plant-in-process"], True, 0),      # the plant needs the loop's interpreter to answer
    ([], False, 0),                         # one CPU: the loop would hold the CPU the plant needs
    ([], True, 120)])
def test_which_realtime_runs_busy_wait_for_their_feedback(capsys, tmp_path, monkeypatch, args, spare, expect):
    import fivebar_hil.machine.realtime as rt

    monkeypatch.setattr(rt, "spare_cpu", lambda: spare)
    cfg = tmp_path / "busy.toml"
    cfg.write_text('base = "fivebar"\n[bus]\nbusy_wait_us = 120\n')
    rc = main(["timing", "--config", str(cfg), "--rate", "100", "--duration", "0.3", "--json", *args,
               "--report", str(tmp_path / "t")])
    out = capsys.readouterr()
    assert out.out.strip(), (rc, out.err[-2000:])
    rep = json.loads(out.out.strip().splitlines()[-1])
    assert rc in (0, 1) and rep["conditions"]["stopped_by"] == "completed"
    assert rep["conditions"]["feedback_busy_wait_us"] == expect


def test_plant_in_process_option_rules(capsys, tmp_path):
    assert main(["run", "--plant-in-process", "--log-dir", str(tmp_path / "a")]) == 2
    assert "--plant-in-process goes with --realtime" in capsys.readouterr().err
    assert main(["timing", "--plant-in-process", "-i", "virtual", "-c", "x", "--report", str(tmp_path / "b")]) == 2
    assert "embedded plant only" in capsys.readouterr().err


def test_a_realtime_start_in_a_large_process_loses_no_heartbeat(capsys, tmp_path):
    """A full garbage collection in a large process holds the interpreter longer than the heartbeat consumer
    time (``[bus] heartbeat_consumer_ms``): the session collects before the devices' start-up, never at the loop's
    start."""
    import gc
    import time

    # the premise, measured: the heap grows until one full collection takes twice the consumer time the run's
    # devices get (from the configuration, not assumed), measured on this machine in this process, so that a
    # collection at the loop's start would lose heartbeats however fast or slow the machine is
    need = 2 * load_config("fivebar").bus.heartbeat_consumer_ms / 1000
    t0 = time.perf_counter()
    gc.collect()
    empty = time.perf_counter() - t0                  # the same collection before the heap was grown
    junk = []
    took = 0.0
    while (took < need or took < 2 * empty) and len(junk) < 300:
        junk.append([[i] for i in range(100_000)])
        t0 = time.perf_counter()
        gc.collect()
        took = time.perf_counter() - t0
    assert took >= need and took >= 2 * empty, (f"a collection of this heap takes only {took:.3f} s (before it "
                                                f"was grown {empty:.3f} s; the run's consumer time needs {need} s)")
    try:
        rc = main(["run", "--realtime", "--rate", "100", "--trajectory", "hold", "--duration", "1.5",
                   "--log-dir", str(tmp_path / "r"), "--json", "--no-plots"])
        out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    finally:
        del junk
    assert out["stopped_by"] == "completed", out["stopped_by"]
    assert rc == 0


def test_a_cycle_is_one_deadline_miss_however_many_deadlines_it_missed(capsys, tmp_path):
    """Dropped TPDOs in real time: the loop waits out the cycle for them (feedback missing) and so also sends its
    commands after the next SYNC was due; each such cycle counts once, as its ``miss`` column in cycles.csv."""
    import csv

    rc = main(["run", "--config", _robot(tmp_path), "--realtime", "--rate", "100", "--trajectory", "hold",
               "--duration", "1.5", "--max-missing-cycles", "10",
               "--fault", "tpdo-drop:node=2:rate=1:at=0.6:until=0.65",
               "--log-dir", str(tmp_path / "r"), "--json", "--no-plots"])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 0 and out["stopped_by"] == "completed", out
    with open(tmp_path / "r" / "cycles.csv") as f:
        rows = list(csv.DictReader(f))
    missing = [r for r in rows if r["feedback_latency_us"] == "" or r["held"] == "1"]
    assert len(missing) >= 4, len(missing)                 # 5 SYNCs of dropped TPDOs (a late answer may fill one)
    assert out["deadline_misses"] == sum(int(r["miss"]) for r in rows) <= len(rows)
    assert all(r["miss"] == "1" for r in missing)


def test_the_master_heartbeat_goes_out_after_a_cycles_rpdos_never_inside_it(capsys, tmp_path):
    """In a real-time run the master's heartbeat (0x700 + master node) is sent after the cycle's RPDOs or while
    the loop waits for its next slot, never between a SYNC and its RPDOs: bus order in can.log (the master's
    own frames as it sent them).  It still goes out every heartbeat period."""
    import can

    cfg = load_config()
    rate = 1000                                        # the feedback wait is a large share of the period
    rc = main(["run", "--realtime", "--rate", str(rate), "--trajectory", "hold", "--duration", "2",
               "--max-missing-cycles", "1000", "--plant-late-rpdo-limit", "0", "--log-dir", str(tmp_path / "r"),
               "--json", "--no-plots"])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 0 and out["stopped_by"] == "completed", out
    msgs = list(can.LogReader(str(tmp_path / "r" / "can.log")))
    hb_id = 0x700 + cfg.bus.master_node_id
    shared = 0x210                                     # the default layout's shared RPDO: the three torques
    syncs = [i for i, m in enumerate(msgs) if m.arbitration_id == 0x80]
    rpdos = [i for i, m in enumerate(msgs) if m.arbitration_id == shared]
    beats = [i for i, m in enumerate(msgs) if m.arbitration_id == hb_id]
    loop = out["loop_start_s"] * rate                  # SYNCs of the start-up before the loop's first
    first, last = syncs[int(round(loop)) + 2], syncs[-30]   # inside the loop (the safe stop is at the end)
    inside = [b for b in beats if first < b < last]
    cycles_inside = sum(1 for i in syncs if first < i < last)
    expected = cycles_inside / rate / (cfg.bus.heartbeat_ms / 1000)  # one every heartbeat period
    assert len(inside) >= 0.8 * expected - 1, (len(inside), expected)
    judged = 0
    for b in inside:
        s = max(i for i in syncs if i < b)              # the SYNC before the heartbeat
        nxt = min(i for i in syncs if i > b)
        if not any(s < r < nxt for r in rpdos):
            # a SYNC the loop came too late for: it has no RPDO (the producer holds the last commands), so there
            # is no "between"
            continue
        judged += 1
        assert any(s < r < b for r in rpdos), f"heartbeat at frame {b} between SYNC {s} and its RPDO"
    # nearly every heartbeat follows a SYNC the loop answered (a loop late for most SYNCs would prove nothing)
    assert judged >= 0.8 * len(inside) - 1, (judged, len(inside))
