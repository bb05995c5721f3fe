"""A seeded lockstep run repeats byte for byte; another seed changes only the gauge noise."""
from __future__ import annotations

from canopen_master import NMT_START, RPDO1, TPDO1, TPDO2, rpdo1

IDS = (TPDO1 + 1, TPDO2 + 1, TPDO1 + 4)


def record(plant_factory, master_factory, seed):
    p = plant_factory(config="single_link", seed=seed)
    m = master_factory()
    m.reset_and_wait_bootups([1, 4])
    m.node(1).sdo[0x6060].raw = 10
    m.nmt(NMT_START)
    mark = m.log.mark()
    for k in range(60):
        cw = 0x06 if k == 0 else 0x07 if k == 1 else 0x0F
        torque = 250 if 5 <= k < 30 else -120 if 30 <= k < 45 else 0
        m.send(RPDO1 + 1, rpdo1(cw, torque))
        m.sync(IDS)
    _ = m.node(1).sdo[0x1000].raw
    stream = [(f.arbitration_id, bytes(f.data)) for f in m.log.since(mark) if f.arbitration_id in IDS]
    m.close()
    p.stop()
    return stream


def test_same_seed_same_bytes_other_seed_other_noise(plant_factory, master_factory):
    a = record(plant_factory, master_factory, 5)
    b = record(plant_factory, master_factory, 5)
    c = record(plant_factory, master_factory, 6)
    assert len(a) == 3 * 60
    assert a == b
    drives = lambda s: [x for x in s if x[0] != TPDO1 + 4]      # noqa: E731
    gauge = lambda s: [x for x in s if x[0] == TPDO1 + 4]       # noqa: E731
    assert drives(a) == drives(c)                  # the mechanics do not depend on the seed
    diff = sum(x != y for x, y in zip(gauge(a), gauge(c)))
    assert diff > 30                               # ~3 counts of noise: most samples differ
    assert len({d for _, d in drives(a)}) > 50     # and the run did move


def _record_ahead(ahead: bool, ids, n: int = 60, between=None):
    """A seeded single-link run against the plant in this process (virtual bus, the EDS's PDO layout), encoding
    ahead or not: per SYNC the frames of ``ids`` (sorted) and their bus order; ``between(k, master)`` runs
    after cycle k's RPDO, before its SYNC."""
    import uuid

    from canopen_master import Master

    from conftest import start_plant

    ch = f"ahead-{uuid.uuid4().hex[:8]}"
    h = start_plant("virtual", ch, False, config="single_link", seed=11)
    h.sim.ahead = ahead
    m = Master("virtual", ch)
    try:
        m.reset_and_wait_bootups([1, 4])
        m.node(1).sdo[0x6060].raw = 10
        m.nmt(NMT_START)
        marks = []
        for k in range(n):
            cw = 0x06 if k == 0 else 0x07 if k == 1 else 0x0F
            torque = 250 if 5 <= k < 30 else -120 if 30 <= k < 45 else 0
            m.send(RPDO1 + 1, rpdo1(cw, torque))
            if between is not None:
                between(k, m)
            marks.append(m.log.mark())
            m.sync([i for i in (TPDO1 + 1, TPDO1 + 4) if i in ids])
        _ = m.node(1).sdo[0x1000].raw
        frames = m.log.since(0)
        stream, order = [], []
        for a, b in zip(marks, marks[1:] + [len(frames)]):
            got = [(f.arbitration_id, bytes(f.data)) for f in frames[a:b] if f.arbitration_id in ids]
            stream.append(sorted(got))
            order.append([i for i, _ in got])
        return stream, order, h.sim.counters()
    finally:
        m.close()
        h.stop()


IDS_AHEAD = (TPDO1 + 1, TPDO2 + 1, TPDO1 + 4)


def test_encoding_ahead_sends_the_same_frames_the_sampled_ones_first():
    """Encoded once the step is integrated or at the SYNC: the same TPDOs, byte for byte, SYNC by SYNC (the
    gauge's noise too: one conversion per SYNC either way).  Ahead, the drive's velocity TPDO and the gauge's
    strain TPDO (they map only samples) go out before the drive's TPDO1 (statusword: known at the SYNC)."""
    a, order_a, ca = _record_ahead(True, IDS_AHEAD)
    b, order_b, cb = _record_ahead(False, IDS_AHEAD)
    assert a == b
    assert sum(len(s) for s in a) == 3 * 60 and len({d for s in a for i, d in s if i == TPDO2 + 1}) > 40
    assert ca.tpdos == cb.tpdos
    assert all(o == [TPDO1 + 1, TPDO2 + 1, TPDO1 + 4] for o in order_b[1:])
    assert all(o == [TPDO2 + 1, TPDO1 + 4, TPDO1 + 1] for o in order_a[3:]), order_a[:6]


def test_a_pdo_disabled_before_the_sync_is_not_sent_from_what_was_encoded_ahead():
    """TPDO2 disabled by SDO (0x1801:01 bit 31) between a step and the next SYNC, enabled again later: no frame
    of it at those SYNCs, and the same frames with and without encoding ahead."""
    def between(k, m):
        if k == 20:
            m.node(1).sdo[0x1801][1].raw = 0x80000000 | (TPDO2 + 1)
        elif k == 30:
            m.node(1).sdo[0x1801][1].raw = TPDO2 + 1

    a, order_a, _ = _record_ahead(True, IDS_AHEAD, between=between)
    b, _, _ = _record_ahead(False, IDS_AHEAD, between=between)
    assert a == b
    assert all(TPDO2 + 1 not in o for o in order_a[20:30]) and all(TPDO2 + 1 in o for o in order_a[31:])
