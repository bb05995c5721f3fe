"""The SYNC clock of lockstep runs: the master's timers count SYNC periods, not seconds of the machine."""
import time

import can
import pytest

from drivers.clock import WALL, SyncClock
from drivers.heartbeat import HeartbeatConsumer, HeartbeatEventKind, HeartbeatProducer
from drivers.master import BusAlertKind, BusErrorMonitor
from drivers.sync import SyncProducer

P = 0.002


class _Bus:
    """Records what is sent (no bus needed for the clock's arithmetic)."""

    def __init__(self):
        self.sent: list[can.Message] = []
        self.state = can.BusState.ACTIVE

    def send(self, msg, timeout=None):
        self.sent.append(msg)

    def send_periodic(self, msg, period):
        raise AssertionError("lockstep: no timer once SYNCs flow")


class _Net:
    def subscribe(self, cob_id, cb):
        pass

    def unsubscribe(self, cob_id, cb):
        pass


def test_sync_clock_is_the_run_time_of_the_last_sync():
    sync = SyncProducer(_Bus())
    clock = SyncClock(sync, P)
    assert clock.now() == 0.0
    for _ in range(3):
        sync.send()
    assert clock.now() == pytest.approx(2 * P, abs=1e-12) and clock.counts_syncs and not WALL.counts_syncs
    with pytest.raises(ValueError):
        SyncClock(sync, 0.0)


def test_consumer_expires_at_the_first_sync_past_its_consumer_time_however_long_the_wall_wait():
    sync = SyncProducer(_Bus())
    clock = SyncClock(sync, P)
    hc = HeartbeatConsumer(_Net(), {2: 0.3}, clock)
    sync.send()                                     # SYNC 1, run time 0
    hc._on_heartbeat(0x702, bytearray([0x05]), 0.0)
    hc.monitor()
    time.sleep(0.35)                                # more than the consumer time of wall time: nothing
    assert hc.poll() == []
    expired_at = None
    for k in range(2, 400):
        sync.send()
        if hc.poll():
            expired_at = k
            break
    # 0.3 s = 150 periods after SYNC 1: the first SYNC more than that later is SYNC 152
    assert expired_at == 152
    ev = list(hc.events)[-1]
    assert ev.kind is HeartbeatEventKind.EXPIRED and ev.kind == "expired" and ev.time == pytest.approx(0.302)


def test_master_heartbeat_on_the_sync_count_from_the_first_sync():
    bus = _Bus()
    sync = SyncProducer(bus)
    hb = HeartbeatProducer(bus, 0x7F, 0.1)
    hb.beat_on_syncs(P)
    sync.before_send.append(hb.before_sync)
    hb._started = True                              # started (the start-up's wall-clock timer not needed here)
    for _ in range(151):
        sync.send()
    order = [("hb" if m.arbitration_id == 0x77F else "sync") for m in bus.sent]
    beats = [i for i, m in enumerate(bus.sent) if m.arbitration_id == 0x77F]
    # one heartbeat every 50 SYNCs, each just before its SYNC: SYNCs 1, 51, 101, 151
    assert len(beats) == 4 and order[:2] == ["hb", "sync"]
    assert [order[:i].count("sync") for i in beats] == [0, 50, 100, 150]


def test_error_frame_window_counts_periods():
    bus = _Bus()
    sync = SyncProducer(bus)
    mon = BusErrorMonitor(bus, limit=10, window=1.0, clock=SyncClock(sync, P))
    err = can.Message(is_error_frame=True, arbitration_id=0x88, is_extended_id=True)
    for _ in range(10):                             # 10 error frames 50 periods apart: within 0.9 s of run time
        for _ in range(50):
            sync.send()
        mon.on_message_received(err)
    alert = mon.check()
    assert alert is not None and alert.kind is BusAlertKind.ERROR_FRAMES
    for _ in range(10):                             # 10 more, 125 periods apart (2.25 s): not within the window
        for _ in range(125):
            sync.send()
        mon.on_message_received(err)
    assert mon.check() is None
