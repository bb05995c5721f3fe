"""The live view's and the extra files' benchmarks (``python -m fivebar_hil.bench --live`` / ``--files``).

Speed as ratios measured in the same run, alternating: ``timing --rate 1000`` with ``--live`` (and a client
subscribed to every channel) against without, the command latency's p99 within 1.1x; a lockstep run with its
extra files (bus.dbc, cycles.mf4, run.mcap) against ``--no-extra-files``, its wall time within 1.1x.
Smoke mode (``--benchmark-smoke``): one short round each, no ratio judged, only that each was measured.
"""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

import fivebar_hil.bench as bench
from fivebar_hil.cycle.loop import log_columns
from fivebar_hil.records.live_feed import LiveFeed
from vcan_tests import smoke


def test_the_benchmark_client_counts_every_message_of_every_channel():
    feed = LiveFeed(log_columns(3), ("127.0.0.1", 0), 500.0, 50.0)
    feed.start()
    url = feed.wait_ready()
    client = subprocess.Popen(bench._cli_bench("--live-client", url), stdout=subprocess.PIPE, text=True,
                              env=bench._env())
    try:
        assert client.stdout is not None and client.stdout.readline().strip() == "subscribed"
        rows = np.zeros((100, len(log_columns(3))))
        rows[:, 1] = np.arange(100)                          # cycles 0..99: every 10th goes out
        rows[:, log_columns(3).index("t_epoch")] = 1.8e9 + np.arange(100) * 0.002
        feed.rows(rows)
    finally:
        report = feed.close()
    out, _ = client.communicate(timeout=60)
    assert json.loads(out.strip().splitlines()[-1]) == {"messages": 10 * 5}      # 10 rows, 5 topics
    assert report["rows_sent"] == 10 and report["messages_sent"] == 50


@pytest.mark.benchmark
def test_the_live_view_leaves_the_command_latency_of_a_1khz_loop_as_it_is(benchmark_smoke):
    r = bench.live_ratio(rate=1000.0, seconds=1.0 if benchmark_smoke else 8.0, rounds=1 if benchmark_smoke else 4)
    print("\n" + bench.format_live(r))
    assert r["messages_received"] > 0
    if benchmark_smoke:
        assert r["cycles"]["live"] > 0 and r["cycles"]["without"] > 0, r["cycles"]
        for m in ("command_latency_us", "feedback_latency_us"):
            smoke.figures(f"{m} p50/p99 ratios", [r[m]["ratio"].get(p) for p in ("p50", "p99")], (2,))
        smoke.figures("per-round p99 ratios", r["per_round_p99_ratio"], (1,))
        return
    assert r["command_latency_us"]["ratio"]["p99"] <= 1.1, r


@pytest.mark.benchmark
def test_the_extra_files_cost_at_most_a_tenth_of_a_lockstep_run(benchmark_smoke):
    r = bench.files_ratio(rounds=1, duration=0.5) if benchmark_smoke else bench.files_ratio(rounds=5)
    print("\n" + bench.format_files(r))
    if benchmark_smoke:
        smoke.figures("wall s with, without", [r["wall_s"]["with"][0], r["wall_s"]["without"][0]], (2,))
        smoke.figures("ratio, CPU ratio, per-round ratio", [r["ratio"], r["cpu_ratio"], *r["per_round_ratio"]], (3,))
        return
    assert r["ratio"] <= 1.1, r


def test_the_live_and_files_options_of_the_benchmark_are_in_its_help():
    out = subprocess.run([sys.executable, "-m", "fivebar_hil.bench", "--help"], capture_output=True, text=True,
                         env=bench._env(), timeout=120).stdout
    assert "--live" in out and "--files" in out
