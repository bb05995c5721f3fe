"""The simulator's own API (in this process, on a virtual bus): true state, counters, TPDO delay, faults."""
from __future__ import annotations

import itertools
import math
import time

import can
import numpy as np
import pytest
from canopen_master import NMT_RESET_COMM, NMT_START, RPDO1, TPDO1, TPDO2, Master, rpdo1, sw_state, tpdo1, tpdo2

from fivebar_hil.config import load_config
from fivebar_hil.plant.simulator import EMCY_SIMULATION_DIVERGED, PlantSimulator

SINGLE = load_config("single_link")
FIVEBAR = load_config("fivebar")
_ch = itertools.count()


@pytest.fixture
def sim_and_master(request):
    cfg = getattr(request, "param", SINGLE)
    channel = f"plant-api-{next(_ch)}"
    bus = can.Bus(interface="virtual", channel=channel)
    sims = []

    def make(**kw):
        s = PlantSimulator(bus, cfg, **kw)
        s.start()
        sims.append(s)
        return s
    m = Master("virtual", channel)
    yield make, m
    for s in sims:
        s.stop()
    m.close()
    bus.shutdown()


def test_truth_is_what_the_sensors_sample(sim_and_master):
    make, m = sim_and_master
    sim = make(seed=1)
    m.node(1).sdo[0x6060].raw = 10
    m.nmt(NMT_START)
    m.enable([1])
    rad = 2 * math.pi / (SINGLE.drives[0].encoder_increments * SINGLE.drives[0].gear_ratio)
    for _ in range(30):
        before = sim.truth()                    # the state the next SYNC samples
        m.send(RPDO1 + 1, rpdo1(0x0F, 200))
        got = m.sync([TPDO1 + 1, TPDO2 + 1])
        sw, pos, torque, = tpdo1(got[TPDO1 + 1])
        vel = tpdo2(got[TPDO2 + 1])
        assert pos == round(before.q[0] / rad) and vel == round(before.qd[0] / rad)
        after = sim.truth()
        assert after.t == pytest.approx(before.t + SINGLE.bus.period)
        assert after.torque[0] == pytest.approx(torque * SINGLE.drives[0].rated_torque * SINGLE.drives[0].gear_ratio
                                                / 1000)
    assert after.syncs == sim.counters().syncs == 3 + 30
    assert after.strain < 0 and after.tip_deflection < 0


def test_counters(sim_and_master):
    make, m = sim_and_master
    sim = make()
    m.nmt(NMT_START)
    _ = m.node(1).sdo[0x1000].raw
    for _ in range(4):
        m.sync([TPDO1 + 4])
    m.send(RPDO1 + 1, b"\x01")
    m.network.bus.send(can.Message(arbitration_id=0x123, is_extended_id=True))
    _ = m.node(1).sdo[0x1000].raw
    c = sim.counters()
    assert (c.syncs, c.tpdos, c.bootups, c.emcys, c.bad_frames, c.ignored_frames) == (4, 12, 2, 1, 1, 1)
    assert c.callback_errors == 0 and c.frames >= 8
    assert "syncs=4 " in c.summary()


def test_tpdo_delay_holds_the_tpdos_but_not_the_sdo_server(sim_and_master):
    make, m = sim_and_master
    delay = 0.15
    make(tpdo_delay_us=delay * 1e6)
    m.nmt(NMT_START)
    d = m.node(1)
    _ = d.sdo[0x1000].raw
    mark = m.log.mark()
    t0 = time.monotonic()
    m.send(0x080)
    assert d.sdo[0x1018][1].raw == 0xFB5                 # answered while the TPDOs are held
    t_sdo = time.monotonic()
    frames = m.log.wait(lambda fs: any(f.arbitration_id == TPDO1 + 4 for f in fs), mark, 5)
    t_tpdo = time.monotonic()
    ids = [f.arbitration_id for f in frames]
    assert ids.index(0x581) < ids.index(TPDO1 + 1)       # the SDO answer came first
    assert t_tpdo - t0 >= delay                          # never earlier than the delay (a lower bound)
    assert t_sdo < t_tpdo


def test_inject_fault_and_divergence(sim_and_master):
    make, m = sim_and_master
    sim = make()
    m.node(1).sdo[0x6060].raw = 10
    m.nmt(NMT_START)
    m.enable([1])
    mark = m.log.mark()
    sim.inject_fault(1, 0x2310)
    m.wait_emcy(1, 0x2310, mark)
    assert sw_state(m.drive_cycle([1], 0x0F, 300)[1][0]) == "FAULT"
    assert m.node(1).sdo[0x603F].raw == 0x2310
    m.drive_cycle([1], 0x80)
    m.enable([1])
    with pytest.raises(KeyError):
        sim.inject_fault(4, 0x1000)

    advance = sim.mechanics.advance

    def blow_up(t1, t2, t3, dt, held=()):
        return advance(math.nan, t2, t3, dt, held)        # a torque that makes the state NaN
    good = sim.truth()
    sim.mechanics.advance = blow_up
    mark = m.log.mark()
    m.drive_cycle([1], 0x0F, 300)
    sim.truth()       # that SYNC's step is integrated when the next command arrives or the state is read
    m.wait_emcy(1, EMCY_SIMULATION_DIVERGED, mark)
    fb = m.drive_cycle([1], 0x0F, 300)[1]
    assert sw_state(fb[0]) == "FAULT" and fb[2] == 0
    assert np.all(np.isfinite(sim.truth().q)) and sim.truth().q[0] == pytest.approx(good.q[0])
    assert sim.counters().callback_errors == 0


def test_cycle_period_and_sync_window_follow_the_dictionary(sim_and_master):
    """The drive's 0x1006 / 0x1007 as its SYNC path reads them: an SDO write takes effect, a reset restores them."""
    make, m = sim_and_master
    sim = make()
    d, drive = m.node(1), sim.drives[0]
    assert drive.period == pytest.approx(1.0 / SINGLE.bus.rate_hz)
    assert drive.sync_window_us() == SINGLE.bus.sync_window_us
    d.sdo[0x1006].raw = 4000
    d.sdo[0x1007].raw = 1500
    assert drive.period == pytest.approx(0.004) and drive.sync_window_us() == 1500
    d.sdo[0x1006].raw = 0                        # 0: the configured period
    assert drive.period == pytest.approx(1.0 / SINGLE.bus.rate_hz) and drive.sync_window_us() == 1500
    d.sdo[0x1006].raw = 4000
    m.reset_and_wait_bootups([1], NMT_RESET_COMM)
    assert drive.period == pytest.approx(1.0 / SINGLE.bus.rate_hz)
    assert drive.sync_window_us() == SINGLE.bus.sync_window_us


@pytest.mark.parametrize("sim_and_master", [FIVEBAR], indirect=True)
def test_fivebar_nodes(sim_and_master):
    make, m = sim_and_master
    sim = make()
    assert [n.id for n in sim.nodes] == [1, 2, 3, 4]
    m.reset_and_wait_bootups([1, 2, 3, 4])
    t = sim.truth()
    assert list(t.q) == pytest.approx([j.initial_position for j in FIVEBAR.joints])
    assert t.t == 0 and t.syncs == 0


def _frames_before_encoding(sim, m, node) -> list[list[int]]:
    """Three SYNCs; for each, the frames on the bus when ``node``'s TPDOs of that SYNC are encoded."""
    gauge_tpdo = TPDO1 + FIVEBAR.gauge.node_id
    m.sync([gauge_tpdo])                          # the event-driven statuswords of the start are out
    observer = can.Bus(interface="virtual", channel=sim.bus.channel_id)   # delivered to at once, no notifier
    seen: list[list[int]] = []
    encode = node.tpdo_frames

    def spy(now: float = 0.0, ahead=()):
        ids = []
        while (msg := observer.recv(0.0)) is not None:
            ids.append(msg.arbitration_id)
        seen.append(ids)
        return encode(now, ahead)
    node.tpdo_frames = spy
    try:
        for _ in range(3):
            m.sync([gauge_tpdo])
    finally:
        observer.shutdown()
    assert len(seen) == 3
    out = []
    for ids in seen:
        assert 0x080 in ids, [hex(i) for i in ids]
        this_sync = ids[len(ids) - ids[::-1].index(0x080):]     # the frames after this cycle's SYNC
        out.append([i for i in this_sync if 0x180 <= i < 0x580])
    return out


@pytest.mark.parametrize("sim_and_master", [FIVEBAR], indirect=True)
def test_a_syncs_tpdos_go_out_node_by_node(sim_and_master):
    """Encoded at the SYNC: the drives' TPDOs of a SYNC are on the bus before the gauge's (the last node's) are
    encoded: the master reads the first nodes' frames while the plant encodes the next ones."""
    make, m = sim_and_master
    sim = make()
    sim.ahead = False
    m.nmt(NMT_START)
    drives = {d.node_id for d in FIVEBAR.drives[:FIVEBAR.n_joints]}
    for tpdos in _frames_before_encoding(sim, m, sim.gauge):
        assert {i & 0x7F for i in tpdos} == drives, [hex(i) for i in tpdos]
        assert TPDO1 + FIVEBAR.gauge.node_id not in tpdos


@pytest.mark.parametrize("sim_and_master", [FIVEBAR], indirect=True)
def test_a_syncs_sampled_tpdos_go_out_before_any_node_runs_its_sync(sim_and_master):
    """Encoded ahead (real time, the default): every TPDO that maps only samples (the drives' position and
    velocity, the strain) is on the bus before the first drive's TPDOs of the SYNC are encoded."""
    make, m = sim_and_master
    sim = make()
    assert sim.ahead
    m.nmt(NMT_START)
    sampled = {TPDO2 + d.node_id for d in FIVEBAR.drives[:FIVEBAR.n_joints]} | {TPDO1 + FIVEBAR.gauge.node_id}
    for tpdos in _frames_before_encoding(sim, m, sim.drives[0]):
        assert set(tpdos) == sampled, [hex(i) for i in tpdos]


def test_arguments_and_lifecycle():
    bus = can.Bus(interface="virtual", channel=f"plant-api-{next(_ch)}")
    try:
        for bad in (-1.0, math.nan, math.inf):
            with pytest.raises(ValueError):
                PlantSimulator(bus, SINGLE, tpdo_delay_us=bad)
        for bad in (-1, 1.5, True):
            with pytest.raises(ValueError):
                PlantSimulator(bus, SINGLE, seed=bad)
        sim = PlantSimulator(bus, SINGLE)
        with sim:
            with pytest.raises(RuntimeError):
                sim.start()
        sim.stop()                                       # idempotent
    finally:
        bus.shutdown()
