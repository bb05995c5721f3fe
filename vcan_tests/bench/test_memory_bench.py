"""The memory benchmark's sampling (``python -m fivebar_hil.bench --memory SECONDS``)."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from fivebar_hil.bench import _children, memory_growth, rss_mib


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
def test_memory_of_a_short_realtime_run():
    r = memory_growth(6.0)
    print(f"\n{r['loop_rss_mib']} {r['plant_rss_mib']}")
    assert r["exit_status"] == 0 and r["stopped_by"] == "completed", r
    assert r["samples"] >= 3 and r["loop_rss_mib"]["settled"] is not None and r["plant_rss_mib"]["settled"] is not None
