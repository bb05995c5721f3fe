"""A real-time run's log is written by the loop's own thread between cycles (``CycleLog(by_loop=True)``).

What is checked: the files and the summary's statistics are the same as the writer thread's
for the same rows and frames; the writer thread does not write while the loop may; a slice
that does not fit before its end is not started (and a stalled slice's cost does not block
later ones); a loop that falls behind or stops writing hands the work back to the thread; the
loop serves the bus, then writes the log in the stretch its pending work needs; a plant in the
loop's process keeps the writer thread (the loop's idle time is the plant's).
"""
from __future__ import annotations

import time
from pathlib import Path

import can
import numpy as np

import fivebar_hil.records.runlog as runlog
from fivebar_hil.cycle.loop import _between_cycles, log_columns
from fivebar_hil.records.runlog import CycleLog, RunStats, plot_columns

COLS = log_columns(3)
INDEX = {c: i for i, c in enumerate(COLS)}


def _log(d: Path, by_loop: bool, **kw) -> CycleLog:
    d.mkdir()
    return CycleLog(d, COLS, stats=RunStats(INDEX, 3, window_start=0.5), plot_columns=plot_columns(3),
                    plot_points=300, keep=["compute_us"], by_loop=by_loop, **kw)


def _rows(n: int, seed: int = 1) -> np.ndarray:
    rows = np.random.default_rng(seed).normal(size=(n, len(COLS)))
    rows[:, INDEX["t"]] = np.arange(n) * 1e-3
    rows[::7, INDEX["q2"]] = np.nan                   # held cycles leave cells empty
    return rows


def _frame(k: int) -> can.Message:
    return can.Message(arbitration_id=0x181 + k % 4, data=k.to_bytes(8, "little"), timestamp=1.7e9 + k * 1e-3)


def _poll(cond, tries: int = 3000) -> bool:
    """Polled up to a minute, no time asserted (a busy machine's thread wake-up)."""
    for _ in range(tries):
        if cond():
            return True
        time.sleep(0.02)
    return cond()


def test_the_loop_writes_what_the_writer_thread_would(tmp_path):
    """700 rows and 2100 frames, written by background() between 'cycles' of 10 rows: cycles.csv, can.log, the
    statistics, the plots' copy and the kept column are those of the writer thread's log."""
    rows = _rows(700)
    logs = {}
    for by_loop in (False, True):
        log = _log(tmp_path / str(by_loop), by_loop, flush_interval=3600.0)
        for k0 in range(0, len(rows), 10):
            for k in range(k0, k0 + 10):
                log.record(rows[k])
                for f in range(3):
                    log.on_message(_frame(3 * k + f))
            if by_loop:
                assert log.background(time.monotonic() + 60.0) is False      # time enough: nothing left
                assert log.written == k0 + 10 and log.frames == 3 * (k0 + 10)
            else:
                log._drain()
        log.close()
        logs[by_loop] = log
    a, b = logs[False], logs[True]
    for name in ("cycles.csv", "can.log"):
        assert (tmp_path / "True" / name).read_bytes() == (tmp_path / "False" / name).read_bytes()
    assert len((tmp_path / "True" / "cycles.csv").read_text().splitlines()) == 701
    assert b.stats.tracking_rms() == a.stats.tracking_rms() and b.stats.tip() == a.stats.tip()
    assert b.stats.final_errors() == a.stats.final_errors()
    da, db = a.plot_data(), b.plot_data()
    assert da[1] == db[1] and all(np.array_equal(da[0][c], db[0][c], equal_nan=True) for c in da[0])
    assert np.array_equal(b.column("compute_us"), rows[:, INDEX["compute_us"]])


def test_the_writer_thread_leaves_a_loops_log_alone(tmp_path):
    """by_loop, an hour's flush interval: rows below half the ring and more trace lines than wake a thread's log
    (WAKE_LINES) stay for the loop; half the ring wakes the thread, which then writes them all."""
    log = _log(tmp_path / "log", True, flush_interval=3600.0, ring_rows=256)
    for k in range(127):
        log.record(_rows(1, k)[0])
    for k in range(runlog.WAKE_LINES + 10):
        log.on_message(_frame(k))
    t0 = time.monotonic()
    time.sleep(0.3)                                     # time for a thread to write if it would
    window = time.monotonic() - t0
    assert log.written == 0 and log.frames == 0
    # ... and the writer thread was there to write: the 128th row (half the ring) wakes it, and it writes
    # everything in a fraction of the window.  A writer thread that is gone or never runs leaves the log
    # alone too; this is where it fails.
    t1 = time.monotonic()
    log.record(_rows(1, 127)[0])
    while (log.written < 128 or log.frames < runlog.WAKE_LINES + 10) and time.monotonic() - t1 < 10.0:
        time.sleep(0.001)
    took = time.monotonic() - t1
    assert log.written == 128 and log.frames == runlog.WAKE_LINES + 10, "the writer thread did not write"
    assert took < window, f"the writer thread took {took:.3f} s to write, the window was {window:.3f} s"
    log.close()
    assert log.written == 128 and log.frames == runlog.WAKE_LINES + 10
    assert len((tmp_path / "log" / "can.log").read_text().splitlines()) == runlog.WAKE_LINES + 10


def test_no_slice_starts_that_does_not_fit(tmp_path):
    """An end already passed: nothing is written; a measured cost over the time left: nothing this call, and the
    estimate decays so that a stalled slice's cost does not stop the loop's writing for good."""
    log = _log(tmp_path / "log", True, flush_interval=3600.0)
    try:
        for k in range(20):
            log.record(_rows(1, k)[0])
            log.on_message(_frame(k))
        assert log.background(time.monotonic() - 1e-3) is True
        assert log.written == 0 and log.frames == 0
        log._row_cost = 10.0                            # as if a slice had stalled for seconds
        assert log.background(time.monotonic() + 0.5) is True
        assert log.written == 0 and log.frames == 20    # the trace's lines are cheap: written
        assert log._row_cost < 10.0
        for _ in range(200):
            if log.written:
                break
            log.background(time.monotonic() + 0.5)
        assert log.written == 20
    finally:
        log.close()


def test_a_feed_waits_for_time_enough(tmp_path):
    """FEED_ROWS rows written, the feed's cost over the time left: the statistics wait (the rows are in
    cycles.csv already); with time enough they are fed."""
    log = _log(tmp_path / "log", True, flush_interval=3600.0)
    try:
        for k in range(runlog.FEED_ROWS):
            log.record(_rows(1, k)[0])
        log._feed_cost = 10.0
        assert log.background(time.monotonic() + 0.5) is True
        assert log.written == runlog.FEED_ROWS and log._unfed_count() == runlog.FEED_ROWS
        log._feed_cost = 1e-6
        assert log.background(time.monotonic() + 60.0) is False
        assert log._unfed_count() == 0 and len(log.column("compute_us")) == runlog.FEED_ROWS
    finally:
        log.close()


def test_a_loop_half_a_ring_behind_wakes_the_writer_thread(tmp_path):
    """by_loop, an hour's flush interval, no background() at all: at half the ring the thread writes."""
    log = _log(tmp_path / "log", True, flush_interval=3600.0, ring_rows=256)
    try:
        for k in range(128):
            log.record(_rows(1, k)[0])
        assert _poll(lambda: log.written == 128)
    finally:
        log.close()


def test_rows_the_loop_leaves_for_an_interval_are_the_threads(tmp_path):
    """by_loop, a short flush interval, the loop stopped writing (its run ended): the thread writes rows and
    frames within a few intervals, as it does for a lockstep run."""
    log = _log(tmp_path / "log", True, flush_interval=0.01)
    try:
        for k in range(5):
            log.record(_rows(1, k)[0])
            log.on_message(_frame(k))
        assert _poll(lambda: log.written == 5 and log.frames == 5)
    finally:
        log.close()
    assert len((tmp_path / "log" / "cycles.csv").read_text().splitlines()) == 6


class _FakeLog:
    by_loop = True

    def __init__(self, calls: list, cost: float):
        self.calls, self.cost = calls, cost

    def pending_cost(self) -> float:
        return self.cost

    def background(self, until: float) -> bool:
        self.calls.append(("write", until))
        return False


def test_between_cycles_serves_the_bus_writes_the_log_last_then_serves_to_the_end():
    """The bus is served until the log's pending work is due, the log is written, the bus served to the end."""
    calls: list = []
    until = time.monotonic() + 0.5
    idle = _between_cycles(lambda u: calls.append(("serve", u)), _FakeLog(calls, 0.2))
    idle(until)
    assert [c[0] for c in calls] == ["serve", "write", "serve"]
    assert calls[0][1] == until - 0.2 and calls[1][1] == until and calls[2][1] == until
    calls.clear()
    _between_cycles(lambda u: calls.append(("serve", u)), _FakeLog(calls, 5.0))(until)
    assert calls[0][1] <= time.monotonic() and calls[1:] == [("write", until), ("serve", until)]   # no time: now


def test_a_log_the_loop_does_not_write_leaves_the_hardwares_idle_as_it_was():
    def serve(u: float) -> None:
        pass
    log = _FakeLog([], 0.0)
    log.by_loop = False
    assert _between_cycles(serve, log) is serve and _between_cycles(serve, None) is serve


def test_a_stalled_slice_moves_the_cost_estimate_by_at_most_2_5x():
    """The machine stalls one slice for a second: the next estimate is 2.5x the last, not half a second."""
    assert runlog._mean_of(30e-6, 1.0) == 0.5 * (30e-6 + 120e-6)
    assert runlog._mean_of(30e-6, 10e-6) == 20e-6


def test_columns_and_plots_include_rows_written_but_not_yet_fed(tmp_path):
    """Fewer than FEED_ROWS rows written by the loop: a kept column and the plots' copy have them all."""
    log = _log(tmp_path / "log", True, flush_interval=3600.0)
    rows = _rows(40)
    try:
        for r in rows:
            log.record(r)
        assert log.background(time.monotonic() + 60.0) is False and log._unfed_count() == 40
        assert np.array_equal(log.column("compute_us"), rows[:, INDEX["compute_us"]])
        data, stride = log.plot_data()
        assert stride == 1 and np.array_equal(data["t"], rows[:, INDEX["t"]])
    finally:
        log.close()
