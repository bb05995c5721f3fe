"""The floor of ``python -m fivebar_hil.bench --floor``: a bare master and a bare responder on one bus.

Behaviour, not speed: the frames each cycle puts on the bus, the warm-up that keeps a slow first
frame out of the timed cycles, and the harness/floor ratios against numpy's percentiles.
"""
from __future__ import annotations

import threading
import time
import uuid

import can
import numpy as np
import pytest

import fivebar_hil.bench as bench
from fivebar_hil.config import load_config


class _Recorder(can.BusABC):
    """A virtual bus that keeps what the master sends (with monotonic times); the first ``recv`` can stall."""

    def __init__(self, channel: str, stall_s: float = 0.0):
        self._bus = can.Bus(interface="virtual", channel=channel)
        self.sent: list[tuple[float, int]] = []
        self.stall_s = stall_s
        self.stall: tuple[float, float] | None = None
        super().__init__(channel=channel)

    def send(self, msg, timeout=None):
        self.sent.append((time.monotonic(), msg.arbitration_id))
        self._bus.send(msg, timeout)

    def _recv_internal(self, timeout):
        if self.stall is None:
            t0 = time.monotonic()
            time.sleep(self.stall_s)              # as the first frames on a bus between processes can be
            self.stall = (t0, time.monotonic())
        return self._bus.recv(timeout), False

    def shutdown(self):
        self._bus.shutdown()
        super().shutdown()


def _run(stall_s: float = 0.0, rate: float = 200.0, seconds: float = 0.1):
    tpdos, rpdo = bench._floor_frames(load_config())
    ch = f"floor-test-{uuid.uuid4().hex[:8]}"
    master, rbus = _Recorder(ch, stall_s), can.Bus(interface="virtual", channel=ch)
    done = threading.Event()
    t = threading.Thread(target=bench.floor_responder, args=(rbus, tpdos, done.is_set), daemon=True)
    t.start()
    try:
        res = bench.floor_master(master, tpdos, rpdo, rate, seconds)
    finally:
        done.set()
        t.join(5)
        master.shutdown()
        rbus.shutdown()
    return res, master, tpdos, rpdo


def test_every_cycle_sends_sync_then_the_rpdo_and_measures_both_latencies():
    res, master, tpdos, rpdo = _run()
    n = res["cycles"]
    assert n == 20 and len(tpdos) == 4 and len(rpdo) == 1      # the default layout: 3 drives + gauge, shared RPDO
    ids = [i for _, i in master.sent]
    per = [0x080] + [m.arbitration_id for m in rpdo]
    assert ids == per * (bench.FLOOR_WARMUP + n)
    fb, cmd = np.asarray(res["feedback_latency_us"]), np.asarray(res["command_latency_us"])
    assert fb.shape == cmd.shape == (n,) and np.all(np.isfinite(fb)) and np.all(fb > 0)
    assert np.all(cmd >= fb + 60.0)                            # the 60 us spin lies between the last TPDO and the RPDO


def test_a_slow_first_frame_falls_in_the_warm_up_not_in_the_timed_cycles():
    res, master, _, rpdo = _run(stall_s=0.2)
    assert master.stall is not None
    syncs = [t for t, i in master.sent if i == 0x080]
    timed = syncs[bench.FLOOR_WARMUP:]
    assert len(timed) == res["cycles"] and timed[0] > master.stall[1]


def test_ratios_are_harness_over_floor_percentiles():
    rng = np.random.default_rng(3)
    h = {m: rng.gamma(3.0, 100.0, 500) for m in ("feedback_latency_us", "command_latency_us")}
    f = {m: rng.gamma(3.0, 40.0, 500) for m in ("feedback_latency_us", "command_latency_us")}
    h["feedback_latency_us"][:7] = np.nan                       # missing feedback is left out, not counted as 0
    out = bench._ratios({**h, "misses": 2, "cycles": 500}, {**f, "misses": 0, "cycles": 500})
    assert (out["harness_misses"], out["floor_misses"]) == (2, 0)
    for m in h:
        hx = h[m][np.isfinite(h[m])]
        for p, q in (("p50", 50), ("p99", 99)):
            assert out[m]["ratio"][p] == np.percentile(hx, q) / np.percentile(f[m], q)


def _block(scale: float, n: int, misses: int = 0, **extra) -> dict:
    x = np.arange(1.0, n + 1) * scale
    return {"feedback_latency_us": x, "command_latency_us": 2 * x, "misses": misses, "cycles": n, **extra}


def test_interleaved_alternates_the_sides_and_pools_their_cycles():
    """Floor first in the even rounds, harness first in the odd ones; percentiles over all the blocks' cycles;
    each round's own ratios as well."""
    order: list[str] = []
    fl = iter([_block(1.0, 100), _block(1.0, 100, misses=1), _block(1.0, 100)])
    hs = iter([_block(1.5, 100), _block(3.0, 100, misses=2), _block(1.5, 100, stopped_by="completed")])

    def floor():
        order.append("floor")
        return next(fl)

    def harness():
        order.append("harness")
        return next(hs)

    out = bench.interleaved(floor, harness, 3)
    assert order == ["floor", "harness", "harness", "floor", "floor", "harness"]
    assert (out["harness_cycles"], out["floor_cycles"], out["harness_misses"], out["floor_misses"]) == (300, 300, 2, 1)
    h = np.concatenate([np.arange(1.0, 101) * s for s in (1.5, 3.0, 1.5)]) * 2
    f = np.tile(np.arange(1.0, 101), 3) * 2
    assert out["command_latency_us"]["ratio"]["p99"] == np.percentile(h, 99) / np.percentile(f, 99)
    per = [r["command_latency_ratio"]["p50"] for r in out["rounds"]]
    assert per == [pytest.approx(1.5), pytest.approx(3.0), pytest.approx(1.5)]
    assert [r["harness_misses"] for r in out["rounds"]] == [0, 2, 0]
    assert out["harness_stopped_by"] == "completed"


def test_a_stopped_harness_block_is_reported():
    blocks = iter([_block(1.0, 50, stopped_by="completed"), _block(1.0, 20, stopped_by="fault: node 2")])
    out = bench.interleaved(lambda: _block(1.0, 50), lambda: next(blocks), 2)
    assert out["harness_stopped_by"] == "fault: node 2" and out["harness_cycles"] == 70


@pytest.mark.parametrize("argv, needle", [
    (["--floor", "--rounds", "0"], "--rounds 0: must be at least 1"),
    (["--floor", "--seconds", "1", "--rounds", "8"], "blocks of 0.125 s"),
    (["--floor", "--seconds", "-2"], "--seconds -2"),
    (["--floor", "--rate", "0"], "--rate 0"),
])
def test_bad_floor_arguments_are_one_line(capsys, argv, needle):
    with pytest.raises(SystemExit) as e:
        bench.main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and needle in err[-1], err


def _fake_unshare(tmp_path, monkeypatch, body: str) -> None:
    """An ``unshare`` (and ``ip``) earlier on PATH that runs ``body`` as a shell script."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for name, text in (("unshare", body), ("ip", "exit 0")):
        f = bin_dir / name
        f.write_text("#!/bin/sh\n" + text + "\n")
        f.chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}:{__import__('os').environ['PATH']}")


def test_the_namespace_run_passes_its_progress_on_and_returns_its_result(tmp_path, monkeypatch, capsys):
    _fake_unshare(tmp_path, monkeypatch, 'echo "bench: plant process: round 1 of 2" >&2\n'
                                         'echo "some other line" >&2\necho \'{"rate_hz": 1000.0, "x": 1}\'')
    assert bench.floor_process_in_namespace(1000, 1, 2) == {"rate_hz": 1000.0, "x": 1}
    err = capsys.readouterr().err
    assert "bench: plant process: round 1 of 2" in err and "some other line" not in err


def test_a_namespace_run_that_fails_is_skipped_with_its_last_line(tmp_path, monkeypatch):
    _fake_unshare(tmp_path, monkeypatch, 'echo "unshare: unshare failed: Operation not permitted" >&2\nexit 1')
    out = bench.floor_process_in_namespace(1000, 1, 2)
    assert out == {"skipped": "namespace run failed: unshare: unshare failed: Operation not permitted"}
