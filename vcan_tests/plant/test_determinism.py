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
    m.node(1).sdo[0x1000].raw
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
