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
