"""The SYNC producer on its own (drivers/producer.py, the thread kind on the test's bus): SYNCs on its schedule,
the master heartbeat, and the last RPDOs published sent again after each SYNC the master does not answer -- and
not after those it answers."""
from __future__ import annotations

import time

import can

from drivers.producer import CyclicProducer, ProducerKind, ProducerSetup
from vcan_tests.emulation import EMULATED, timeout_s

#: the SYNC period: under the emulator (Python ~20x slower) one the test can answer within
PERIOD = 0.25 if EMULATED else 0.01


def test_sync_heartbeat_and_the_held_rpdos(can_interface, can_channel):
    """The test answers SYNCs 1-10 as a master would (publish, then send), then stops answering.  Whether the
    producer had to repeat after a SYNC follows from when the answers were published (the test's clock) against
    the producer's schedule (its shared block): a repeat where no answer to this SYNC or the one before was
    published by the SYNC's slot + fallback and the next SYNC's send time (a starved test answers late, and the
    producer rightly repeats then); none where one was published before the slot + fallback."""
    kw = {"interface": can_interface, "channel": can_channel}
    bus = can.Bus(**kw)
    setup = ProducerSetup(PERIOD, 0.05, 127, bus=kw)
    p = CyclicProducer(ProducerKind.THREAD, setup)
    frames: list[can.Message] = []
    published: dict[int, float] = {}              # SYNC number answered -> when (monotonic s)
    try:
        p.start()
        p.heartbeat(True)
        p.start_sync(time.monotonic() + PERIOD)
        seen = 0
        end = time.monotonic() + 40 * PERIOD + timeout_s(1.0)
        while time.monotonic() < end and seen < 30:
            m = bus.recv(PERIOD)
            if m is None:
                continue
            frames.append(m)
            if m.arbitration_id != 0x080:
                continue
            seen += 1
            n = seen
            if n <= 10:                                                 # the master answers SYNCs 1-10
                published[n] = time.monotonic()
                p.publish([(0x201, bytes([0x0F, 0, n, 0]))], n)
                bus.send(can.Message(arbitration_id=0x201, is_extended_id=False, data=bytes([0x0F, 0, n, 0])))
        p.stop_sync()
        stats = p.stats()
        sent = {c: p.sync_time(c) for c in range(1, seen + 2)}
        slots = {c: p.sync_slot(c) for c in range(1, seen + 1)}
    finally:
        p.close()
        bus.shutdown()
    ids = [m.arbitration_id for m in frames]
    syncs = [i for i, c in enumerate(ids) if c == 0x080]
    assert len(syncs) >= 20 and 0x77F in ids
    # per window after SYNC c (c = 1, 2, ...): the producer's repeats (a handle does not receive its own frames:
    # the test's answers are not among them)
    between = [[frames[i] for i in range(a + 1, b) if ids[i] == 0x201] for a, b in zip(syncs, syncs[1:])]
    fallback = float(setup.fallback_s)
    must_not = must = 0
    for c, repeats in enumerate(between, start=1):
        first = min((t for a, t in published.items() if a >= c - 1), default=float("inf"))
        if first < slots[c] + fallback:          # answered in time: never overtaken by an old command
            must_not += 1
            assert not repeats, (c, repeats)
        elif first > sent[c + 1]:                # no answer before the next SYNC: one repeat of the last published
            # (the last published by the producer's check, between the fallback and the next SYNC)
            lo = max((a for a, t in published.items() if t < slots[c] + fallback), default=1)
            hi = max((a for a, t in published.items() if t < sent[c + 1]), default=0)
            if hi == 0:                          # nothing published yet: nothing to repeat
                assert not repeats, (c, repeats)
                continue
            must += 1
            assert len(repeats) == 1 and repeats[0].data[:2] == bytes([0x0F, 0]) \
                and lo <= repeats[0].data[2] <= hi, (c, repeats, lo, hi)
        else:                                    # answered between the fallback and the next SYNC: either
            assert len(repeats) <= 1, (c, repeats)
    # both cases seen: SYNCs 12 on are never answered; of the ten answered, the first ones are in time on any
    # machine where the test's thread runs within the fallback (7.5 ms, 190 ms in the VM) of a SYNC
    assert must >= len(between) - 11 and must_not >= 1, (must, must_not)
    assert stats.repeats >= must and stats.syncs >= len(syncs)
