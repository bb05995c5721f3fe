"""The master with fake devices: start-up of the whole robot, the CiA 402 power sequence in the RPDO frames
across cycles, fault reset, shared-RPDO layout, single link, supervision alerts."""
from __future__ import annotations

import dataclasses
import struct
import time

import can
import cia402_reference as ref
import numpy as np
import pytest
from fake_canopen_devices import make_bus

from drivers.cia402_states import State
from drivers.device import StartupOptions
from drivers.errors import StateTimeout
from drivers.master import Master
from drivers.objects import SHARED_RPDO_COB_ID
from fivebar_hil.config import load_config
from fivebar_hil.devices import joint_scaling, master_setup
from vcan_tests.emulation import answer_timeout_s

CFG = load_config("fivebar_classic")   # the tests decode the classic layout's frames
#: start-up timeouts for answers that come (a test of a timeout sets its own)
FAST = StartupOptions(bootup_timeout=answer_timeout_s(2.0), sdo_timeout=answer_timeout_s(0.3),
                      mode_timeout=answer_timeout_s(0.5))


def started(rig, cfg=CFG, **kw):
    # each fake drive's motor is the one the configuration describes (0x6076 in mN*m)
    fakes = [rig.drive(d.node_id, hardware={(0x6076, 0): round(d.rated_torque * 1000)})
             for d in cfg.drives[:cfg.n_joints]]
    gauge = rig.gauge(cfg.gauge.node_id)
    m = Master(rig.network, master_setup(cfg), FAST, **kw)
    rig.on_close(m.close)
    m.startup()
    return m, fakes, gauge


BUDGET = 0.25   # s to wait at most for a cycle's TPDOs (a complete cycle returns at once): the machine is shared


def controlwords(rig, cob_id, n=1):
    return [struct.unpack_from("<H", m.data)[0] for m in rig.sniffer.wait(cob_id, n)]


def steps(seq):
    """Consecutive repeats collapsed: a controlword is held while a statusword is late."""
    return [c for k, c in enumerate(seq) if k == 0 or seq[k - 1] != c]


def test_enable_sequence_one_step_per_cycle(rig):
    m, fakes, _ = started(rig)
    rig.sniffer.clear()
    fb = m.run_power_sequence(feedback_budget=BUDGET)
    # the fakes' states and statuswords are the standard's (cia402_reference), not the product's tables
    assert all(f.state == ref.OPERATION_ENABLED for f in fakes)
    assert fb.statusword.tolist() == [ref.statusword(ref.OPERATION_ENABLED, ref.SW_REMOTE)] * 3
    rig.sniffer.barrier()                   # every frame of the sequence recorded before counting
    n_sync = len(rig.sniffer.frames(0x080))
    for node in (1, 2, 3):
        cws = controlwords(rig, 0x200 + node, n_sync)
        assert steps(cws) in ([0x06, 0x07, 0x0F], [0x00, 0x06, 0x07, 0x0F])   # 0x00 while no statusword yet
        assert len(cws) == n_sync               # one RPDO per drive per SYNC
    assert steps(fakes[0].controlwords) == [0x00, 0x06, 0x07, 0x0F]   # what the drive acted on at its SYNCs


def test_torque_commands_reach_the_drives(rig):
    m, fakes, gauge = started(rig)
    m.run_power_sequence(feedback_budget=BUDGET)
    s = [joint_scaling(d) for d in CFG.drives]
    tq = np.array([0.8, -0.35, 0.05])
    gauge.counts = 321
    m.cycle(tq, BUDGET)
    fb = m.cycle(tq, BUDGET)                      # the drives apply synchronous RPDOs at the next SYNC
    want = [s[j].torque_to_device(tq[j]) for j in range(3)]
    assert [f.get(0x6071) for f in fakes] == want
    np.testing.assert_allclose(fb.torque, [want[j] * s[j].nm_per_permille for j in range(3)], rtol=1e-12)
    assert fb.strain_counts == 321 and fb.complete


def test_fault_needs_a_request_and_resets_on_a_rising_edge(rig):
    m, fakes, _ = started(rig)
    m.run_power_sequence(feedback_budget=BUDGET)
    fakes[1].fault(0x2310)
    zero = np.zeros(3)
    rig.sniffer.clear()
    for _ in range(4):
        m.cycle(zero, BUDGET)
    assert m.power[1].fault_latched
    assert set(controlwords(rig, 0x202, 4)) == {0x0000}          # no automatic fault reset
    alerts = m.check()
    assert "node 2: EMCY 0x2310 continuous over-current (device output side), error register 0x03" in alerts
    rig.sniffer.clear()
    m.run_power_sequence(feedback_budget=BUDGET)
    cws = controlwords(rig, 0x202, 4)
    assert steps(cws) == [0x0080, 0x0006, 0x0007, 0x000F]    # rising edge of bit 7 after 0x0000
    assert fakes[1].state == ref.OPERATION_ENABLED
    assert set(controlwords(rig, 0x201, len(cws))) == {0x000F}    # the other drives stayed enabled


def test_stuck_fault_times_out_with_repeated_edges(rig):
    # lockstep: the timeout counts SYNC periods (on the wall clock a stalled machine fits fewer cycles into it)
    m, fakes, _ = started(rig, transition_timeout=0.1, lockstep=True)
    fakes[0].stuck_in_fault = True
    fakes[0].fault(0x7121)
    rig.sniffer.clear()
    # refused in one line naming the drive's error (its EMCY: this drive's 0x603F reads 0)
    with pytest.raises(StateTimeout, match=r"node 1: CiA 402: in FAULT and the fault reset \(controlword bit 7\) does "
                                           r"not clear it: last EMCY = 0x7121 \(motor blocked\)"):
        m.run_power_sequence(timeout=5.0, feedback_budget=BUDGET)
    cws = steps(controlwords(rig, 0x201, 2))
    # fault reset edges for as many cycles as fitted in the timeout: 0x80, 0x00, 0x80, ...
    assert cws == [0x0080 if k % 2 == 0 else 0x0000 for k in range(len(cws))]
    assert len(cws) >= round(0.1 / m.period) - 2                  # one edge a cycle over the whole timeout


def test_quick_stop_and_disable(rig):
    m, fakes, _ = started(rig)
    m.run_power_sequence(feedback_budget=BUDGET)
    rig.sniffer.clear()
    m.run_power_sequence(State.QUICK_STOP_ACTIVE, feedback_budget=BUDGET)
    assert controlwords(rig, 0x201)[0] == 0x0002
    assert all(f.state in (ref.QUICK_STOP_ACTIVE, ref.SWITCH_ON_DISABLED) for f in fakes)
    m.run_power_sequence(State.SWITCH_ON_DISABLED, feedback_budget=BUDGET)
    assert all(f.state == ref.SWITCH_ON_DISABLED for f in fakes)


def test_shared_rpdo_layout_end_to_end(rig):
    cfg = dataclasses.replace(CFG, bus=dataclasses.replace(CFG.bus, shared_rpdo=True))
    m, fakes, _ = started(rig, cfg)
    assert m.io.tx_cob_ids == (SHARED_RPDO_COB_ID, 0x301, 0x302, 0x303)
    rig.sniffer.clear()
    m.run_power_sequence(feedback_budget=BUDGET)
    for node in (1, 2, 3):     # event-driven controlword RPDO: sent only when it changes
        assert controlwords(rig, 0x300 + node, 3) in ([0x06, 0x07, 0x0F], [0x00, 0x06, 0x07, 0x0F])
    tq = np.array([0.5, -1.0, 2.0])
    m.cycle(tq, BUDGET)
    fb = m.cycle(tq, BUDGET)
    s = joint_scaling(CFG.drives[0])
    want = [s.torque_to_device(t) for t in tq]
    rig.sniffer.barrier()          # every frame sent so far is recorded: the last one is this cycle's
    assert bytes(rig.sniffer.frames(SHARED_RPDO_COB_ID)[-1].data) == struct.pack("<hhh", *want)
    assert [f.get(0x6071) for f in fakes] == want
    np.testing.assert_allclose(fb.torque, np.array(want) * s.nm_per_permille, rtol=1e-12)


def test_single_link_robot(rig):
    cfg = load_config("single_link")
    m, fakes, gauge = started(rig, cfg)
    assert len(m.drives) == 1 and tuple(map(str, m.io.frames)) == ("node1.tpdo1", "node1.tpdo2", "node4.tpdo1")
    fakes[0].position = 16384 * 10 // 8            # 1/8 joint turn
    m.run_power_sequence(feedback_budget=BUDGET)
    fb = m.cycle(np.array([0.0]), BUDGET)
    assert fb.q.shape == (1,) and fb.q[0] == pytest.approx(np.pi / 4)


def test_heartbeats_and_unexpected_reset(rig):
    m, fakes, _ = started(rig)
    hb = rig.sniffer.wait(0x700 + CFG.bus.master_node_id)
    assert bytes(hb[0].data) == b"\x05"
    # every device reported OPERATIONAL in its heartbeat at the NMT start
    assert [m.peers.state(n) for n in (1, 2, 3, 4)] == [0x05] * 4
    assert m.check() == []
    raw = make_bus(rig.interface, rig.channel)
    rig.on_close(raw.shutdown)
    before = m.peers.bootups(2)               # the start-up's own boot-up counts too
    raw.send(can.Message(arbitration_id=0x000, data=bytes([0x81, 2]), is_extended_id=False))
    alerts: list[str] = []
    deadline = time.monotonic() + 5.0
    while "node 2: boot-up message (the device reset)" not in alerts and time.monotonic() < deadline:
        alerts += m.check()
        time.sleep(0.005)
    assert alerts == ["node 2: boot-up message (the device reset)"] and m.peers.bootups(2) == before + 1
