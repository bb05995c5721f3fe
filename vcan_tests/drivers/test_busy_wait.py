"""The wait for a cycle's feedback without sleeping (``[bus] busy_wait_us``), on a clock the test moves.

The receiver asks its bus for frames with ``recv(0.0)`` until ``busy_until`` and blocks only after it; the
hardware opens that window at each SYNC in a real-time run and never in a lockstep one; the session gives the
window only to a loop whose frames come from another process on a machine with a CPU to spare.
"""
from __future__ import annotations

import types

import can
import numpy as np
import pytest

import drivers.network as network
from drivers.network import BusReceiver
from fivebar_hil.cycle.canopen_port import CanopenHardware
from fivebar_hil.cycle.port import RunMode


class _Clock:
    def __init__(self, t: float = 100.0):
        self.t = t

    def monotonic(self) -> float:
        return self.t


class _ScriptedBus:
    """``recv(timeout)`` records (clock, timeout); a poll without waiting costs ``step`` s of the clock, a
    blocking one lasts its whole timeout.  ``frame_at``: the call (0-based) that returns a frame."""

    def __init__(self, clock: _Clock, frame_at: set[int] = frozenset(), step: float = 1e-3):
        self.clock, self.frame_at, self.step = clock, set(frame_at), step
        self.calls: list[tuple[float, float]] = []

    def recv(self, timeout: float):
        self.calls.append((self.clock.t, timeout))
        k = len(self.calls) - 1
        self.clock.t += self.step if timeout == 0.0 else timeout
        if k in self.frame_at:
            return can.Message(arbitration_id=0x181, is_extended_id=False, data=bytes(8))
        return None


@pytest.fixture
def clock(monkeypatch):
    c = _Clock()
    monkeypatch.setattr(network, "time", types.SimpleNamespace(monotonic=c.monotonic))
    return c


def _receiver(bus) -> tuple[BusReceiver, list]:
    rx = BusReceiver(bus)
    got: list = []
    rx.set_fast(0x181, lambda msg, now: got.append(now))
    return rx, got


def test_frames_are_asked_for_without_waiting_until_busy_until(clock):
    bus = _ScriptedBus(clock, frame_at={2, 4})
    rx, got = _receiver(bus)
    assert rx.poll(100.010, lambda: len(got) == 2, timers=False, busy_until=100.008)
    assert [t for _, t in bus.calls] == [0.0] * 5          # never slept: both frames taken by polling
    assert got == [pytest.approx(100.003), pytest.approx(100.005)]   # each at the poll that found it


def test_after_busy_until_the_wait_blocks_for_the_rest_of_the_deadline(clock):
    bus = _ScriptedBus(clock)
    rx, got = _receiver(bus)
    assert not rx.poll(100.010, lambda: len(got) == 1, timers=False, busy_until=100.0035)
    timeouts = [t for _, t in bus.calls]
    assert timeouts[:4] == [0.0] * 4                          # at 100.000 .. 100.003
    assert timeouts[4:] == [pytest.approx(0.006)]             # from 100.004: one wait to the deadline
    assert all(c < 100.0035 for c, t in bus.calls if t == 0.0)


def test_without_busy_until_the_wait_blocks_at_once(clock):
    bus = _ScriptedBus(clock, frame_at={0})
    rx, got = _receiver(bus)
    assert rx.poll(100.010, lambda: len(got) == 1, timers=False)
    assert [t for _, t in bus.calls] == [pytest.approx(0.010)]


class _Io:
    """The cyclic I/O as the hardware sees it: SYNC at a given time, the feedback wait's arguments recorded."""

    def __init__(self):
        self.t_sync = 5.0
        self.sync_time = float("nan")
        self.waits: list[tuple[float, bool, float | None]] = []

    def send_sync(self) -> float:
        self.sync_time = self.t_sync
        return self.t_sync

    def wait_feedback(self, deadline, timers=True, busy_until=None):
        self.waits.append((deadline, timers, busy_until))
        z = np.zeros(3)
        return types.SimpleNamespace(q=z, qd=z, torque=z, strain=0.0, complete=True, last_rx=self.t_sync, missing=())


class _Master:
    def __init__(self):
        self.io = _Io()
        self.n_joints = 3
        self.drives = [types.SimpleNamespace(node_id=i) for i in (1, 2, 3)]
        self.receiver = None

    def send_sync(self):
        return self.io.send_sync()

    def wait_feedback(self, deadline, timers=True, busy_until=None):
        return self.io.wait_feedback(deadline, timers, busy_until)

    def begin_cycles(self):
        pass

    def end_cycles(self):
        pass


@pytest.mark.parametrize("realtime, expect", [(True, 5.0003), (False, None)])
def test_the_hardware_opens_the_window_at_each_sync_of_a_realtime_run_only(realtime, expect):
    m = _Master()
    hw = CanopenHardware(m, RunMode(realtime=realtime), busy_wait_s=300e-6)  # type: ignore[arg-type]
    hw.begin_cycles()
    for t in (5.0, 6.0):
        m.io.t_sync = t
        hw.read(hw.sync() + 0.001)
    busy = [b for _, _, b in m.io.waits]
    if expect is None:
        assert busy == [None, None]
    else:
        assert busy == [pytest.approx(5.0003), pytest.approx(6.0003)]
    hw.end_cycles()
    hw.read(hw.sync() + 0.001)
    assert m.io.waits[-1][2] is None                            # after the cyclic run: no busy wait


def test_no_window_when_zero():
    m = _Master()
    hw = CanopenHardware(m, RunMode(realtime=True), busy_wait_s=0.0)  # type: ignore[arg-type]
    hw.begin_cycles()
    hw.read(hw.sync() + 0.001)
    assert m.io.waits[-1][2] is None
