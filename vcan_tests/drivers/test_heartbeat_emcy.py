"""Heartbeat producer/consumer and EMCY consumer, with frames injected on the bus.

Expiry is checked with explicit ``now`` values relative to the recorded receive times, never
against the wall clock."""
from __future__ import annotations

import time

import can
import pytest
from fake_canopen_devices import make_bus

from drivers.emcy import EmcyMonitor
from drivers.heartbeat import HeartbeatConsumer, HeartbeatProducer
from drivers.sync import SyncProducer


@pytest.fixture
def raw(rig):
    bus = make_bus(rig.interface, rig.channel)
    rig.on_close(bus.shutdown)
    return bus


def send(bus, cob_id, data):
    bus.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))


def wait_until(cond, timeout=5.0):
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        time.sleep(0.002)


def test_master_heartbeat_producer(rig):
    hb = HeartbeatProducer(rig.network.bus, 127, 0.01)
    rig.on_close(hb.stop)
    hb.start()
    frames = rig.sniffer.wait(0x77F, 3)
    assert [bytes(m.data) for m in frames[:3]] == [b"\x05"] * 3 and not frames[0].is_extended_id
    hb.set_state(0x7F)
    wait_until(lambda: bytes(rig.sniffer.frames(0x77F)[-1].data) == b"\x7f")
    hb.stop()
    assert not hb.running


def test_sync_producer_frames(rig):
    plain = SyncProducer(rig.network.bus)
    counted = SyncProducer(rig.network.bus, counter_overflow=3)
    plain.send()
    for _ in range(4):
        counted.send()
    frames = rig.sniffer.wait(0x080, 5)
    assert [bytes(m.data) for m in frames] == [b"", b"\x01", b"\x02", b"\x03", b"\x01"]
    assert counted.counter == 1 and plain.count == 1
    with pytest.raises(ValueError):
        SyncProducer(rig.network.bus, counter_overflow=1)


def test_consumer_expiry_and_resume(rig, raw):
    hc = HeartbeatConsumer(rig.network, {5: 0.3, 6: 0.1})
    rig.on_close(hc.stop)
    events = []
    hc.add_callback(events.append)
    hc.start()
    send(raw, 0x705, b"\x05")
    send(raw, 0x706, b"\x7f")
    wait_until(lambda: hc.last_time(5) is not None and hc.last_time(6) is not None)
    t5, t6 = hc.last_time(5), hc.last_time(6)
    assert (hc.state(5), hc.state(6)) == (0x05, 0x7F)
    assert hc.expired(now=max(t5, t6) + 10.0) == []            # not monitored yet
    t0 = max(t5, t6)
    hc.monitor(now=t0)
    assert hc.expired(now=t0 + 0.05) == []
    assert hc.expired(now=t0 + 0.2) == [6]                      # consumer time 0.1 s for node 6
    assert hc.expired(now=t0 + 0.31) == [5, 6]
    evs = hc.poll(now=t0 + 0.2)
    assert [(e.kind, e.node) for e in evs] == [("expired", 6)] and hc.alarm.is_set()
    assert hc.poll(now=t0 + 0.25) == []                         # reported once
    assert str(evs[0]) == "node 6: heartbeat lost (last state PRE-OPERATIONAL)"
    send(raw, 0x706, b"\x05")
    wait_until(lambda: any(e.kind == "resumed" for e in events))
    kinds = [(e.kind, e.node, e.state) for e in events]
    assert ("resumed", 6, 0x05) in kinds and ("state", 6, 0x05) in kinds
    assert hc.expired(now=hc.last_time(6) + 0.05) == []


def test_consumer_detects_bootup_and_bad_frames(rig, raw):
    hc = HeartbeatConsumer.for_nodes(rig.network, [2, 3], 0.3)
    rig.on_close(hc.stop)
    events = []
    hc.add_callback(events.append)
    hc.start()
    send(raw, 0x702, b"\x00")                                   # boot-up before supervision: expected
    wait_until(lambda: hc.bootups(2) == 1)
    assert not hc.alarm.is_set()
    hc.monitor()
    send(raw, 0x703, b"")                                       # wrong length
    send(raw, 0x703, b"\x05\x00")
    send(raw, 0x702, b"\x05")
    send(raw, 0x702, b"\x00")                                   # the device reset itself
    wait_until(lambda: hc.bootups(2) == 2)
    assert hc.alarm.is_set() and hc.bad_frames(3) == 2 and hc.state(3) is None
    boots = [e for e in events if e.kind == "bootup"]
    assert [(e.node, e.monitored) for e in boots] == [(2, False), (2, True)]
    assert str(boots[1]) == "node 2: boot-up message (the device reset)"


def test_watchdog_thread_reports_expiry(rig, raw):
    hc = HeartbeatConsumer(rig.network, {7: 0.02})
    rig.on_close(hc.stop)
    hc.start()
    hc.monitor()
    hc.start_watchdog(0.005)
    wait_until(lambda: hc.alarm.is_set())
    assert [e.kind for e in hc.events] == ["expired"]
    hc.stop_watchdog()


def test_emcy_records(rig, raw):
    em = EmcyMonitor(rig.network, [1, 2])
    rig.on_close(em.stop)
    got = []
    em.add_callback(got.append)
    em.start()
    send(raw, 0x081, bytes([0x10, 0x23, 0x03, 1, 2, 3, 4, 5]))
    send(raw, 0x082, bytes([0x50, 0x86, 0x81, 0, 0, 0, 0, 0]))    # 0x8650: neither it nor its class tabulated
    send(raw, 0x082, bytes([0x10, 0x42]))                          # too short: still recorded, flagged
    wait_until(lambda: em.count == 3)
    r = got[0]
    assert (r.node, r.code, r.register, r.data) == (1, 0x2310, 0x03, bytes([1, 2, 3, 4, 5]))
    assert r.meaning == "continuous over-current (device output side)" and not r.malformed
    assert str(r) == ("node 1: EMCY 0x2310 continuous over-current (device output side), error register 0x03, "
                      "data 01 02 03 04 05")
    assert got[1].code == 0x8650 and got[1].meaning == "unknown error code"
    assert got[2].malformed and got[2].code == 0x4210 and got[2].meaning == "excess temperature (device)"
    assert em.event.is_set() and [e.code for e in em.active(2)] == [0x8650, 0x4210]
    count = em.count
    send(raw, 0x082, bytes(8))                                     # error reset
    wait_until(lambda: em.count == count + 1)
    assert em.active(2) == [] and [e.code for e in em.active(1)] == [0x2310]
    assert [r.code for r in em.since(count)] == [0x0000] and em.since(count)[0].is_reset
