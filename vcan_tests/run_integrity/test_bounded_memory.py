"""A run's memory does not grow with its length: the log streams, the references come a chunk at a time."""
from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

import fivebar_hil.control.host as control
import fivebar_hil.plant.node as plant_node
import fivebar_hil.records.runlog as runlog
from fivebar_hil.control.host import REF_CHUNK
from fivebar_hil.cycle.loop import log_columns
from fivebar_hil.records.runlog import CycleLog, RunStats, plot_columns
from fivebar_hil.runners.session import Session, SessionOptions

ROOT = Path(__file__).resolve().parents[2]


def _robust_config(tmp_path: Path) -> str:
    """The default robot with heartbeat consumer times of 10 s: a loaded machine may starve the heartbeat
    threads of a lockstep run for longer than 300 ms; what is measured here is memory."""
    path = tmp_path / "robot.toml"
    path.write_text('base = "fivebar"\n[bus]\nheartbeat_consumer_ms = 10000\n')
    return str(path)


def _fill_log(d: Path, rows: int, seed: int = 0) -> tuple[int, CycleLog]:
    """Record ``rows`` random rows into a fresh log, draining as the writer would; (peak traced bytes, log)."""
    d.mkdir()
    cols = log_columns(3)
    index = {c: i for i, c in enumerate(cols)}
    rng = np.random.default_rng(seed)
    log = CycleLog(d, cols, flush_interval=3600.0, stats=RunStats(index, 3, window_start=1.0),
                   plot_columns=plot_columns(3), plot_points=500, ring_rows=256)
    tracemalloc.start()
    try:
        for k in range(rows):
            row = rng.normal(size=len(cols))
            row[index["t"]] = k * 0.002
            log.record(row)
            if k % 50 == 49:
                log._drain()
        log._drain()
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    log.close()
    return peak, log


def test_cycle_log_memory_does_not_grow_with_the_rows(tmp_path):
    short, log_s = _fill_log(tmp_path / "short", 2_000)
    long, log_l = _fill_log(tmp_path / "long", 20_000)
    # ten times the rows, not more memory (the 20 000 rows alone are 5.3 MB as floats)
    assert long <= short * 1.15 + 200_000, (short, long)
    for log, n in ((log_s, 2_000), (log_l, 20_000)):
        with open(log.dir / "cycles.csv") as f:
            assert sum(1 for _ in f) == n + 1
        assert log.dropped == 0 and log.stats.rows == n
        data, stride = log.plot_data()
        assert len(data["t"]) <= 1000 and stride >= n // 1000
        assert np.all(np.diff(data["t"]) == pytest.approx(0.002 * stride))


def test_running_statistics_are_exact(tmp_path):
    """The streamed RMS equals math.fsum over the rows read back from cycles.csv (9 significant digits)."""
    _, log = _fill_log(tmp_path / "s", 3_000, seed=4)
    rows = list(csv.DictReader(open(log.dir / "cycles.csv")))
    for j, got in enumerate(log.stats.tracking_rms()):
        e = [float(r[f"q{j + 1}"]) - float(r[f"q{j + 1}_ref"]) for r in rows]
        want = math.sqrt(math.fsum(x * x for x in e) / len(e))
        assert got == pytest.approx(want, rel=1e-7)
    tip = log.stats.tip()
    tt = np.array([float(r["tip_true"]) for r in rows])
    te = np.array([float(r["tip_est"]) for r in rows])
    t = np.array([float(r["t"]) for r in rows])
    assert tip["peak_vibration_m"] == pytest.approx(np.max(np.abs(tt)), rel=1e-8)
    assert tip["estimation_rms_m"] == pytest.approx(math.sqrt(math.fsum((te - tt) ** 2) / len(tt)), rel=1e-7)
    w = (t >= 1.0) & (t < 2.0)
    assert tip["residual_vibration_rms_m"] == pytest.approx(math.sqrt(math.fsum(tt[w] ** 2) / w.sum()), rel=1e-7)


def test_exact_sums_do_not_depend_on_the_blocks():
    rng = np.random.default_rng(1)
    x = (rng.normal(size=5000) * 10.0 ** rng.integers(-8, 8, 5000)).tolist()
    a, b = runlog.ExactSum(), runlog.ExactSum()
    a.add_many(x)
    for i in range(0, len(x), 37):
        b.add_many(x[i:i + 37])
    assert a.value == b.value == math.fsum(x)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    d = tmp_path_factory.mktemp("refs")
    return Session(SessionOptions(config=_robust_config(d), duration=1e9, log_dir=str(d / "run")))


def test_references_memory_independent_of_the_run_length(session):
    mgr = session.manager
    peaks = []
    for n in (1_000, 10 ** 12):
        tracemalloc.start()
        try:
            mgr.prepare(n)
            peaks.append(tracemalloc.get_traced_memory()[1])
        finally:
            tracemalloc.stop()
    assert peaks[1] <= peaks[0] * 1.1 + 50_000, peaks


def test_references_chunked_equal_the_trajectory(session):
    """Through the refills of a run longer than the trajectory, every cycle's reference is the trajectory's."""
    mgr = session.manager
    P = mgr.period
    n = 4 * REF_CHUNK + int(session.trajectory.duration / P) + 7
    mgr.prepare(n)
    ks = np.arange(n + 1)
    q, qd, qdd = session.trajectory.sample_many(ks * P)
    for k in range(n):
        r = mgr.reference(k + 1)
        np.testing.assert_array_equal(r.q, q[k + 1])
        np.testing.assert_array_equal(r.qd, qd[k + 1])
        np.testing.assert_array_equal(r.qdd, qdd[k + 1])
        assert mgr.reference(k).q.tolist() == q[k].tolist()
        mgr.refill(k)
        assert len(mgr._ref[0]) <= 3 * REF_CHUNK
    assert mgr._ref_base > 0                                   # old chunks were dropped


def test_lockstep_run_memory_independent_of_its_duration(tmp_path, monkeypatch):
    """The traced peak of the loop and the safe stop for 500 and for 3 000 cycles.

    Every bounded store is at its bound in both runs (the plots' copy, the ring, the plant's
    arrival record, the references' chunks).  The peak is taken from the loop's first cycle on
    (:func:`tracemalloc.reset_peak` then), after a full collection: the start-up's own peak is the
    same for any length, and its height varies with when the collector last ran.
    """
    import gc

    monkeypatch.setattr(runlog, "PLOT_POINTS", 200)
    monkeypatch.setattr(runlog, "RING_ROWS", 512)
    monkeypatch.setattr(plant_node, "RPDO_ARRIVALS", 256)
    monkeypatch.setattr(control, "REF_CHUNK", 64)
    config = _robust_config(tmp_path)
    # a first run, not measured: what a process allocates once (caches, first calls) is not the run's
    assert Session(SessionOptions(config=config, duration=1.0, trajectory="hold",
                                  log_dir=str(tmp_path / "warm-up"))).execute().stopped_by == "completed"
    peaks = {}
    for n in (500, 3_000):
        s = Session(SessionOptions(config=config, duration=n / 500, trajectory="hold",
                                   log_dir=str(tmp_path / f"r{n}")), on_loop_start=tracemalloc.reset_peak)
        gc.collect()
        tracemalloc.start()
        try:
            res = s.execute()
            peaks[n] = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert res.stopped_by == "completed" and res.cycles == n
    # 2 500 cycles more: the old preallocated table and references would be 0.9 MB of that, a row kept per cycle
    # 0.7 MB.  What does vary is the writer's passing memory (a drained block as floats and text, the plots' copy
    # while it is halved): its height depends on when the machine let the writer run, and differed by up to
    # 190 kB between the two runs on a quiet machine (10-40 kB usually), so the bound is 300 kB
    assert abs(peaks[3_000] - peaks[500]) < 300_000, peaks


def _rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def _lines(path: Path) -> int:
    try:
        with open(path, "rb") as f:
            return sum(1 for _ in f) - 1
    except FileNotFoundError:
        return 0


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs /proc for the RSS")
def test_run_of_1e9_seconds_starts_streams_and_stops_on_sigint(tmp_path):
    d = tmp_path / "r"
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    p = subprocess.Popen([sys.executable, "-m", "fivebar_hil.cli", "run", "--duration", "1e9", "--no-plots",
                          "--json", "--log-dir", str(d), "--config", _robust_config(tmp_path)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    err: list[str] = []
    reader = threading.Thread(target=lambda: err.extend(p.stderr), daemon=True)
    reader.start()
    try:
        def until(rows: int) -> int:
            while _lines(d / "cycles.csv") < rows:
                assert p.poll() is None, "".join(err)
                time.sleep(0.05)
            return _rss_kb(p.pid)

        rss0 = until(2_000)
        rss1 = until(8_000)
        p.send_signal(signal.SIGINT)
        out, _ = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    reader.join(5)
    assert p.returncode == 130, "".join(err)
    assert "MemoryError" not in "".join(err) and "Traceback" not in "".join(err)
    s = json.loads(out.strip().splitlines()[-1])
    assert s["stopped_by"] == "SIGINT" and s["cycles"] >= 8_000
    assert s["cycles"] == _lines(d / "cycles.csv")
    # 6000 cycles more, no more memory (the old preallocated table alone was 116 TiB)
    assert rss1 - rss0 < 8_000, (rss0, rss1)


def test_small_blocks_are_joined_and_give_the_same_plot_copy_and_tail():
    """Row by row (the writer woken often) or in one block: the same decimated rows and the same residual."""
    cols = log_columns(3)
    index = {c: i for i, c in enumerate(cols)}
    rng = np.random.default_rng(5)
    data = rng.normal(size=(1_500, len(cols)))
    data[:, index["t"]] = np.arange(len(data)) * 0.002
    one, many = runlog.Decimator(index, plot_columns(3), 400), runlog.Decimator(index, plot_columns(3), 400)
    s_one, s_many = RunStats(index, 3, window_start=None), RunStats(index, 3, window_start=None)
    one.update(data)
    s_one.update(data)
    for k in range(len(data)):
        many.update(data[k:k + 1])
        s_many.update(data[k:k + 1])
        assert len(many._blocks) <= runlog.MAX_BLOCKS and len(s_many._tail) <= runlog.MAX_BLOCKS + 1
    a, b = one.data(), many.data()
    assert one.stride == many.stride and all(np.array_equal(a[c], b[c]) for c in a)
    # the run ended before its window: the residual is the RMS of the last second, however it came
    last = data[data[:, index["t"]] >= data[-1, index["t"]] - 1.0, index["tip_true"]]
    want = math.sqrt(math.fsum(last ** 2) / len(last))
    assert s_one.tip()["residual_vibration_rms_m"] == s_many.tip()["residual_vibration_rms_m"] == want


def test_a_piling_can_trace_wakes_the_writer_before_its_interval(tmp_path):
    """An hour's flush interval: the writer still writes can.log once WAKE_LINES frames wait."""
    import can

    cols = log_columns(3)
    log = CycleLog(tmp_path, cols, flush_interval=3600.0)
    try:
        for k in range(runlog.WAKE_LINES - 1):
            log.on_message(can.Message(arbitration_id=0x181, data=bytes(8), timestamp=k * 1e-3))
        time.sleep(0.2)
        assert log.frames == 0                  # below the mark: the writer sleeps on
        log.on_message(can.Message(arbitration_id=0x181, data=bytes(8), timestamp=1.0))
        for _ in range(3000):                   # polled up to a minute, no time asserted: a busy machine's wake-up
            if log.frames:
                break
            time.sleep(0.02)
        assert log.frames == runlog.WAKE_LINES
    finally:
        log.close()
    assert (tmp_path / "can.log").read_text().count("\n") == runlog.WAKE_LINES


@pytest.mark.parametrize("wait", [True, False])
def test_a_lockstep_trace_waits_for_a_late_writer_and_a_realtime_one_does_not(tmp_path, wait):
    """The writer held up (its file lock taken): a lockstep run's frames stop at TRACE_LINES_MAX lines until the
    writer has taken them, none lost, in order; a real-time run's trace never waits."""
    import can

    log = CycleLog(tmp_path, log_columns(3), flush_interval=0.01, wait_for_writer=wait)
    n = 2 * runlog.TRACE_LINES_MAX
    done = threading.Event()

    def produce() -> None:
        for k in range(n):
            log.on_message(can.Message(arbitration_id=0x181, data=k.to_bytes(8, "little"), timestamp=k * 1e-3))
        done.set()

    try:
        with log._io_lock:                                  # the writer cannot write (a disk that stalls)
            producer = threading.Thread(target=produce, daemon=True)
            producer.start()
            if wait:
                for _ in range(3000):                       # polled, no time asserted
                    if len(log._lines.lines) >= runlog.TRACE_LINES_MAX:
                        break
                    time.sleep(0.02)
                time.sleep(0.2)                             # time to go past the mark if it could
                assert len(log._lines.lines) == runlog.TRACE_LINES_MAX and not done.is_set()
            else:
                assert done.wait(60) and len(log._lines.lines) == n
        producer.join(60)
        assert done.is_set()
    finally:
        log.close()
    lines = (tmp_path / "can.log").read_text().splitlines()
    assert len(lines) == n
    assert [int.from_bytes(bytes.fromhex(ln.split("#")[1].split()[0]), "little") for ln in lines] == list(range(n))
