"""The row of a cycle the loop came too late for (a SYNC producer held the commands) has every column of
cycles.csv: the measurements and the statuswords empty, the command and reference it held.

A real-time loop that falls behind its schedule (no SCHED_FIFO on a busy machine) records such rows; one short
of a column stopped the run with an exception in the log."""
from __future__ import annotations

import math

import numpy as np
import pytest

from fivebar_hil.control.host import StepResult
from fivebar_hil.cycle.loop import _Rows, log_columns


@pytest.mark.parametrize("n", [1, 3])
def test_a_skipped_cycle_row_has_every_column(n):
    out = StepResult(tau=np.arange(1.0, n + 1), q_ref=np.arange(n) * 0.1, tip_estimate=2e-4,
                     estimate=np.zeros(4))
    cols = log_columns(n)
    row = dict(zip(cols, _Rows(n, 1e-3, 1.7e9).skipped(7, out), strict=True))
    assert len(row) == len(cols)
    assert row["cycle"] == 7 and row["t"] == pytest.approx(7e-3) and row["miss"] == 1 and row["held"] == 1
    assert row["tip_est"] == 2e-4
    for j in range(1, n + 1):
        assert row[f"tau{j}"] == float(j) and row[f"q{j}_ref"] == pytest.approx(0.1 * (j - 1))
        assert math.isnan(row[f"statusword{j}"]) and math.isnan(row[f"q{j}"])
