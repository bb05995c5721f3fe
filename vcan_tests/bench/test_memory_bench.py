"""The memory benchmark's sampling (``python -m fivebar_hil.bench --memory SECONDS``).

Smoke mode (``--benchmark-smoke``): a shorter run sampled more often; the figures' shape only.
"""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from fivebar_hil.bench import _children, memory_growth, rss_mib
from vcan_tests import smoke


def test_rss_and_children_of_a_process():
    big = subprocess.Popen([sys.executable, "-c", "import sys, time; b = bytearray(64 << 20); "
                            "b[::4096] = b'x' * len(b[::4096]); print('ok', flush=True); time.sleep(30)"],
                           stdout=subprocess.PIPE, text=True)
    try:
        assert big.stdout is not None and big.stdout.readline().strip() == "ok"
        assert big.pid in _children(os.getpid())
        mine, its = rss_mib(os.getpid()), rss_mib(big.pid)
        assert mine is not None and mine > 1.0
        assert its is not None and its >= 64.0           # the 64 MiB it touched are resident
    finally:
        big.kill()
        big.wait()
    assert rss_mib(big.pid) is None and big.pid not in _children(os.getpid())


@pytest.mark.benchmark
def test_memory_of_a_short_realtime_run(benchmark_smoke):
    r = memory_growth(3.0, sample_s=0.5) if benchmark_smoke else memory_growth(6.0)
    print(f"\n{r['loop_rss_mib']} {r['plant_rss_mib']}")
    assert r["exit_status"] == 0 and r["stopped_by"] == "completed", (r["exit_status"], r["stopped_by"], r["cycles"], r)
    assert r["samples"] >= 3 and r["loop_rss_mib"]["settled"] is not None and r["plant_rss_mib"]["settled"] is not None
    if benchmark_smoke:
        for side in ("loop_rss_mib", "plant_rss_mib"):
            smoke.figures(f"{side} settled, end, peak", [r[side][k] for k in ("settled", "end", "peak")], (3,))
        smoke.figure("cycles", r["cycles"])
