"""A real-time run where the process may not have SCHED_FIFO: the harness asks for it, is refused, and goes on
under the normal scheduler (docs/timing.md: SCHED_FIFO "where permitted"); ``timing`` reports what it obtained and
why (its conditions), ``run --realtime`` completes as it would with the privilege."""
from __future__ import annotations

import errno
import json
import os

import pytest

from fivebar_hil.cli import main

TOLERANT = ["--max-missing-cycles", "1000"]


@pytest.fixture
def no_fifo(monkeypatch):
    """os.sched_setscheduler refused as for a process without CAP_SYS_NICE / RLIMIT_RTPRIO; the calls asked."""
    asked: list[int] = []

    def refuse(pid, policy, param):
        asked.append(policy)
        if policy == os.SCHED_FIFO:
            raise PermissionError(errno.EPERM, os.strerror(errno.EPERM))

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    return asked


def test_timing_without_the_privilege_reports_sched_other_and_why(no_fifo, capsys, tmp_path):
    report = tmp_path / "timing"
    rc = main(["timing", "--duration", "0.5", "--json", "--report", str(report), *TOLERANT])
    out, err = capsys.readouterr()
    assert rc in (0, 1), err                  # 1 only for a p99 over its budget on a busy machine: not a refusal
    assert "Traceback" not in err
    assert os.SCHED_FIFO in no_fifo           # it was asked for
    c = json.loads(out.strip().splitlines()[-1])["conditions"]
    assert c["policy"] == "SCHED_OTHER" and c["priority"] == 0
    assert f"SCHED_FIFO not granted: {os.strerror(errno.EPERM)}" in c["notes"]
    assert c["stopped_by"] == "completed"
    assert c["gc_frozen"] is True             # the rest of the real-time set-up is done all the same
    assert json.loads((report / "timing.json").read_text())["conditions"]["policy"] == "SCHED_OTHER"


def test_run_realtime_without_the_privilege_completes(no_fifo, capsys, tmp_path):
    d = tmp_path / "r"
    rc = main(["run", "--realtime", "--trajectory", "hold", "--duration", "0.5", "--json", "--no-plots",
               "--no-extra-files", "--plant-late-rpdo-limit", "0", "--log-dir", str(d), *TOLERANT])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert os.SCHED_FIFO in no_fifo
    s = json.loads(out.strip().splitlines()[-1])
    assert s["stopped_by"] == "completed" and s["faults"] == []
    assert s["cycles"] == json.loads((d / "summary.json").read_text())["cycles"] > 0
    assert os.sched_getscheduler(0) == os.SCHED_OTHER      # the test process was never made real-time
