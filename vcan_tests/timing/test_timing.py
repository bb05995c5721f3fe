"""`fivebar-hil timing`: it measures what it claims (an injected TPDO delay is seen), reports, and judges."""
import json

import numpy as np
import pytest

from fivebar_hil.analysis.timing import Budget, default_budget, evaluate, format_table, load_budget, stats
from fivebar_hil.cli import main
from fivebar_hil.errors import UserError
from fivebar_hil.machine.realtime import cpu_times, steal_fraction


def _timing(capsys, tmp_path, name, *extra):
    rc = main(["timing", "--report", str(tmp_path / name), "--json", *extra])
    out = capsys.readouterr().out.strip().splitlines()
    return rc, json.loads(out[-1])


@pytest.mark.timing
def test_injected_tpdo_delay_shifts_feedback_latency(capsys, tmp_path):
    """The plant holds its TPDOs N us after SYNC: the measured feedback latency moves by N (same run, relative).

    Compared at the 10th percentile of each run's cycles: the delay is a floor under every cycle's latency,
    and a machine that is busy for a moment only adds to some cycles, so the low percentiles keep the shift.
    """
    from fivebar_hil.records.runlog import read_column

    med = {}
    for n_us in (1000, 4000, 7000):
        rc, rep = _timing(capsys, tmp_path, f"d{n_us}", "--rate", "50", "--duration", "1.5",
                          "--plant-tpdo-delay-us", str(n_us))
        assert rc in (0, 1)  # the verdict may be either on a loaded machine; the measurement is what counts
        assert rep["conditions"]["stopped_by"] == "completed", rep
        fb = read_column(tmp_path / f"d{n_us}" / "cycles.csv", "feedback_latency_us")
        fb = fb[np.isfinite(fb)]
        assert fb.size >= 70
        med[n_us] = float(np.percentile(fb, 10))
        assert rep["conditions"]["plant_tpdo_delay_us"] == n_us
    assert med[1000] > 1000
    assert med[4000] - med[1000] == pytest.approx(3000, abs=1000), med
    assert med[7000] - med[1000] == pytest.approx(6000, abs=1000), med


def test_report_shape_and_files(capsys, tmp_path):
    rc, rep = _timing(capsys, tmp_path, "r", "--rate", "100", "--duration", "0.5")
    assert rc in (0, 1)
    assert set(rep) >= {"samples", "rate_hz", "deadline_misses", "verdict", "metrics", "conditions"}
    assert rep["samples"] == rep["cycles"] == 50 and rep["skipped_syncs"] == 0 and rep["rate_hz"] == 100, \
        rep["conditions"].get("stopped_by")
    for m in ("sync_lateness_us", "feedback_latency_us", "compute_us", "command_latency_us", "rpdo_arrival_us"):
        s = rep["metrics"][m]
        assert s["p50"] <= s["p90"] <= s["p99"] <= s["p999"] <= s["max"]
    # every synchronous RPDO of the 3 drives seen by the plant, after its SYNC
    assert rep["metrics"]["rpdo_arrival_us"]["n"] >= 3 * 50 and rep["metrics"]["rpdo_arrival_us"]["p50"] > 0
    c = rep["conditions"]
    assert {"kernel", "policy", "priority", "affinity", "rate_hz", "interface", "cpu_steal"} <= set(c)
    assert c["cpu_steal"] is None or 0.0 <= c["cpu_steal"] <= 1.0
    assert (tmp_path / "r" / "timing.png").stat().st_size > 0
    assert json.loads((tmp_path / "r" / "timing.json").read_text())["samples"] == 50


def test_verdict_follows_budget_file(capsys, tmp_path):
    loose = tmp_path / "loose.toml"
    loose.write_text("[budget]\nsync_lateness_us = 1e9\nfeedback_latency_us = 1e9\ncompute_us = 1e9\n"
                     "command_latency_us = 1e9\nrpdo_arrival_us = 1e9\ndeadline_misses = 1000000\n")
    tight = tmp_path / "tight.toml"
    tight.write_text("[budget]\ncompute_us = 0\n")
    rc, rep = _timing(capsys, tmp_path, "l", "--rate", "100", "--duration", "0.3", "--budget", str(loose))
    assert rc == 0 and rep["verdict"] == "pass"
    rc, rep = _timing(capsys, tmp_path, "t", "--rate", "100", "--duration", "0.3", "--budget", str(tight))
    assert rc == 1 and rep["verdict"] == "fail" and any("compute_us" in v for v in rep["violations"])


@pytest.mark.parametrize("text, needle", [
    ("[budget]\ncompute = 5\n", "unknown key 'compute'"),
    ("[budget]\ncompute_us = -1\n", "compute_us = -1"),
    ("[limits]\ncompute_us = 5\n", "expected one [budget] table"),
    ("[budget\n", "not valid TOML"),
])
def test_bad_budget_file(tmp_path, text, needle):
    f = tmp_path / "b.toml"
    f.write_text(text)
    with pytest.raises(UserError, match=needle.replace("[", r"\[")):
        load_budget(f, default_budget(0.002, 3e-4, 8e-4))


def test_bad_budget_file_cli_one_line(capsys, tmp_path):
    f = tmp_path / "b.toml"
    f.write_text("[budget]\ncompute_us = 'fast'\n")
    rc = main(["timing", "--report", str(tmp_path / "x"), "--budget", str(f), "--duration", "0.2"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "compute_us" in err[0]
    # the refused run let go of the machine's real-time lock: the next real-time run in this process may start
    from fivebar_hil.machine.sharing import active_realtime_run

    assert active_realtime_run() is None


def test_rate_over_bus_budget_refused(capsys, tmp_path):
    rc = main(["timing", "--report", str(tmp_path / "x"), "--rate", "1100"])   # max 1002 Hz at the 70 % budget
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and "over the 70 % budget" in err[-1]


def test_cpu_steal_share():
    assert steal_fraction((30.0, 1000.0), (80.0, 1140.0)) == pytest.approx(50 / 140)
    assert steal_fraction((30.0, 1000.0), (30.0, 1100.0)) == 0.0
    assert steal_fraction(None, (80.0, 1140.0)) is None and steal_fraction((80.0, 1140.0), (30.0, 1000.0)) is None
    real = cpu_times()                           # this machine's (Linux reports steal)
    assert real is not None and 0.0 <= real[0] <= real[1]
    later = cpu_times()
    assert later is not None and later[1] >= real[1] and later[0] >= real[0]


def test_default_budget_from_period_and_wire_times():
    b = default_budget(0.002, rpdo_wire_s=285e-6, tpdo_wire_s=820e-6)
    assert b.command_latency_us == pytest.approx(2000 - 285 - 100)
    assert b.feedback_latency_us == pytest.approx(820 + 400)
    assert b.sync_lateness_us == pytest.approx(200) and b.compute_us == pytest.approx(500)
    assert b.deadline_misses == 0
    # deadline misses: at most 0.1 % of the cycles measured
    assert default_budget(0.001, 115e-6, 535e-6, n_cycles=10000).deadline_misses == 10
    assert default_budget(0.001, 115e-6, 535e-6, n_cycles=999).deadline_misses == 0


def test_stats_and_evaluate_against_numpy():
    rng = np.random.default_rng(0)
    x = rng.exponential(100.0, 10000)
    s = stats(x)
    assert s["p99"] == pytest.approx(np.percentile(x, 99)) and s["max"] == x.max() and s["n"] == 10000
    cols = {"sync_lateness_us": x, "feedback_latency_us": x, "compute_us": x, "command_latency_us": x}
    b = Budget(1e9, 1e9, 10.0, 1e9, 1e9, 0)
    rep = evaluate(cols, 0, 500.0, b, {})
    assert rep.verdict == "fail" and rep.violations == [f"compute_us p99 {s['p99']:.0f} us > budget 10 us"]
    assert evaluate(cols, 3, 500.0, Budget(1e9, 1e9, 1e9, 1e9, 1e9, 2), {}).violations == \
        ["deadline misses 3 > budget 2"]


def test_a_sync_the_loop_came_too_late_for_is_a_cycle_without_a_sample(tmp_path):
    """A skipped SYNC's row has no latencies: the report counts it among the cycles, not the samples, says so in
    its table and figure, and the JSON carries both counts."""
    from fivebar_hil.analysis.timing import plot_histograms

    x = np.array([10.0, 20.0, np.nan, 40.0, np.nan])
    cols = {m: x for m in ("sync_lateness_us", "feedback_latency_us", "compute_us", "command_latency_us")}
    rep = evaluate(cols, 2, 20.0, Budget(1e9, 1e9, 1e9, 1e9, 1e9, 5), {}, skipped_syncs=2)
    d = rep.as_dict()
    assert (d["cycles"], d["samples"], d["skipped_syncs"]) == (5, 3, 2)
    assert rep.metrics["compute_us"]["n"] == 3 and rep.metrics["compute_us"]["max"] == 40.0
    table = format_table(rep)
    assert "5 cycles at 20 Hz (3 measured, 2 SYNCs the loop came too late for)" in table, table
    assert plot_histograms(cols, rep, tmp_path / "t.png").read_bytes()[:4] == b"\x89PNG"


def test_a_run_stopped_before_its_first_cycle_still_gets_its_plot(tmp_path):
    """No cycle measured (the run stopped at once): the report and its figure say so instead of failing."""
    from fivebar_hil.analysis.timing import plot_histograms

    empty = np.array([], dtype=float)
    cols = {"sync_lateness_us": empty, "feedback_latency_us": empty, "compute_us": empty, "command_latency_us": empty}
    rep = evaluate(cols, 0, 500.0, Budget(1e9, 1e9, 1e9, 1e9, 1e9, 0), {})
    assert rep.samples == 0 and all(v is None for v in rep.metrics.values())
    path = plot_histograms(cols, rep, tmp_path / "timing.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "0 cycles" in format_table(rep) or "0 samples" in format_table(rep), format_table(rep)
