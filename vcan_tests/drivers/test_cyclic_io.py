"""The cyclic path on its own: TPDO frames injected on the bus -> SI feedback, commands -> RPDO bytes.

Devices here are plain descriptions (node ID, scaling, PDO layouts); frames come from a raw bus.
"""
from __future__ import annotations

import math
import struct
import time
from types import SimpleNamespace

import can
import numpy as np
import pytest
from fake_canopen_devices import make_bus

from drivers.cyclic_io import CyclicIO
from drivers.errors import MappingError
from drivers.objects import SHARED_RPDO_COB_ID, drive_rpdos, drive_tpdos, gauge_tpdos
from drivers.units import JointScaling
from fivebar_hil.config import GaugeParams
from fivebar_hil.devices import gauge_scaling

# gear 10, 16384 increments/rev -> 163840 increments per joint turn; 1 per-mille = 0.5 mN*m * 10 = 5 mN*m
SCALING = JointScaling(gear_ratio=10.0, encoder_increments=16384, rated_torque=0.5, max_torque_permille=2000)
GAUGE = gauge_scaling(GaugeParams())


def drives(n=3, shared=False, slots=None):
    slots = slots or list(range(n))
    return [SimpleNamespace(node_id=j + 1, scaling=SCALING, tpdos=drive_tpdos(j + 1),
                            rpdos=drive_rpdos(j + 1, shared=shared, slot=slots[j], n_drives=n)) for j in range(n)]


def gauge(node_id=4):
    return SimpleNamespace(node_id=node_id, scaling=GAUGE, tpdos=gauge_tpdos(node_id))


@pytest.fixture
def raw(rig):
    bus = make_bus(rig.interface, rig.channel)
    rig.on_close(bus.shutdown)
    return bus


def wait_until(cond, timeout=5.0, rx=None):
    """Wait for ``cond()``; a receiver driven by this thread (after ``send_sync``) is read meanwhile."""
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "condition not met in time"
        if rx is not None and rx.reads_here():
            rx.poll(time.monotonic() + 0.002)
        else:
            time.sleep(0.002)


def make_io(rig, *a, **kw) -> CyclicIO:
    io = CyclicIO(rig.network, *a, **kw)
    rig.on_close(io.close)
    return io


def tpdo1(sw, pos, tq):
    return struct.pack("<Hih", sw, pos, tq)


def send(bus, cob_id, data, **kw):
    bus.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=kw.pop("ext", False), **kw))


def test_tpdos_decoded_to_si(rig, raw):
    io = make_io(rig, drives(), gauge())
    assert tuple(map(str, io.frames)) == ("node1.tpdo1", "node1.tpdo2", "node2.tpdo1", "node2.tpdo2", "node3.tpdo1",
                                          "node3.tpdo2", "node4.tpdo1")
    assert math.isnan(io.sync_time)
    t_sync = io.send_sync()
    assert io.sync_time == t_sync
    assert [bytes(m.data) for m in rig.sniffer.wait(0x080)] == [b""]
    positions, velocities, torques = [40960, -163840, 1], [8192, 0, -3], [-150, 2000, 7]
    for j in range(3):
        send(raw, 0x181 + j, tpdo1(0x0237, positions[j], torques[j]))
        send(raw, 0x281 + j, struct.pack("<i", velocities[j]))
    send(raw, 0x184, struct.pack("<h", -2000))
    fb = io.wait_feedback(time.monotonic() + 5.0)
    assert fb.complete and fb.missing == () and fb.bad == 0 and fb.cycle == 1
    # hand-computed: 40960 incr = 1/4 joint turn; 8192 incr/s = 1/20 turn/s; -150 per-mille = -0.75 N*m
    np.testing.assert_allclose(fb.q, [math.pi / 2, -2 * math.pi, 2 * math.pi / 163840], rtol=1e-14)
    np.testing.assert_allclose(fb.qd, [math.pi / 10, 0.0, -6 * math.pi / 163840], rtol=1e-14)
    np.testing.assert_allclose(fb.torque, [-0.75, 10.0, 0.035], rtol=1e-12)
    assert fb.statusword.tolist() == [0x0237] * 3 and fb.statusword_of(1) == 0x0237
    # gauge: 5 V / 2^15 per count over 5 V * 2/4 * 2.0 * 500 = 2500 V per unit strain
    assert fb.strain == pytest.approx(-2000 * (5.0 / 32768) / 2500.0, rel=1e-12)
    assert fb.strain_counts == -2000 and not fb.strain_saturated
    assert fb.received.all() and np.all(fb.rx_time >= t_sync) and not fb.stale.any()
    assert fb.last_rx == fb.rx_time.max()


def test_missing_frame_holds_value_and_flags_it(rig, raw):
    io = make_io(rig, drives(1), gauge())
    io.send_sync()
    send(raw, 0x181, tpdo1(0x0237, 100, 10))
    send(raw, 0x281, struct.pack("<i", 50))
    send(raw, 0x184, struct.pack("<h", 5))
    assert io.wait_feedback(time.monotonic() + 5.0).complete
    io.send_sync()
    send(raw, 0x181, tpdo1(0x0233, 200, 20))          # TPDO2 (velocity) and the gauge stay silent
    wait_until(lambda: io.arrived == 1, rx=io.receiver)
    fb = io.wait_feedback(time.monotonic())
    assert not fb.complete and tuple(map(str, fb.missing)) == ("node1.tpdo2", "node4.tpdo1")
    assert fb.stale.tolist() == [True] and fb.statusword_stale.tolist() == [False] and fb.strain_stale
    assert fb.q[0] == pytest.approx(200 * SCALING.rad_per_increment)       # fresh
    assert fb.qd[0] == pytest.approx(50 * SCALING.rad_per_increment)       # held
    assert fb.strain_counts == 5 and math.isnan(fb.rx_time[1]) and io.incomplete_cycles == 1
    assert fb.last_rx == np.nanmax(fb.rx_time)         # of the frames that came
    io.send_sync()
    fb = io.wait_feedback(time.monotonic() + 0.05)      # nothing at all
    assert fb.statusword_of(0) is None and fb.statusword[0] == 0x0233
    assert math.isnan(fb.last_rx)


def test_before_first_frame_values_are_nan(rig):
    io = make_io(rig, drives(2), None)
    io.send_sync()
    fb = io.wait_feedback(time.monotonic() + 0.02)
    assert np.isnan(fb.q).all() and fb.statusword.tolist() == [-1, -1] and math.isnan(fb.strain)
    assert fb.strain_stale and len(fb.missing) == 4


def test_malformed_frames_counted_not_decoded(rig, raw):
    io = make_io(rig, drives(3), gauge())
    io.send_sync()
    for j in range(3):
        send(raw, 0x281 + j, struct.pack("<i", 9))
    send(raw, 0x181, tpdo1(0x0237, 1, 1)[:7])                          # wrong DLC
    send(raw, 0x182, b"", is_remote_frame=True, dlc=8)                 # RTR on a TPDO COB-ID
    send(raw, 0x183, tpdo1(0x0237, 3, 3), ext=True)                    # 29-bit ID, same number
    send(raw, 0x184, b"\x01\x02\x03")                                  # gauge frame too long
    wait_until(lambda: sum(io.bad_frames) == 4, rx=io.receiver)                         # frames are handled in order
    fb = io.wait_feedback(time.monotonic())
    assert fb.bad == 4 and not fb.complete
    assert tuple(map(str, fb.missing)) == ("node1.tpdo1", "node2.tpdo1", "node3.tpdo1", "node4.tpdo1")
    assert io.bad_frames == [1, 0, 1, 0, 1, 0, 1]
    assert np.isnan(fb.q).all() and fb.statusword_stale.all()
    assert fb.qd.tolist() == pytest.approx([9 * SCALING.rad_per_increment] * 3)
    # the receiving thread is alive: the next cycle is complete
    io.send_sync()
    for j in range(3):
        send(raw, 0x181 + j, tpdo1(0x0237, 7, 0))
        send(raw, 0x281 + j, struct.pack("<i", 0))
    send(raw, 0x184, struct.pack("<h", 0))
    fb = io.wait_feedback(time.monotonic() + 5.0)
    assert fb.complete and fb.bad == 0 and rig.network.notifier.exception is None


def test_rpdo_frames_bytes(rig):
    io = make_io(rig, drives(3), gauge())
    io.send_commands(np.array([1.0, -0.5, 0.25]), [0x000F, 0x000F, 0x0006])
    io.send_commands(np.array([100.0, -100.0, -0.0024]), [0x0007, 0x0080, 0x0000])
    rig.sniffer.wait(0x203, 2)
    got = {cid: [bytes(m.data) for m in rig.sniffer.frames(cid)] for cid in (0x201, 0x202, 0x203)}
    # 1 N*m / 5 mN*m = 200 per-mille; clipped at +-2000 (0x6072); -0.0024 N*m rounds to 0
    assert got[0x201] == [struct.pack("<Hh", 0x000F, 200), struct.pack("<Hh", 0x0007, 2000)]
    assert got[0x202] == [struct.pack("<Hh", 0x000F, -100), struct.pack("<Hh", 0x0080, -2000)]
    assert got[0x203] == [struct.pack("<Hh", 0x0006, 50), struct.pack("<Hh", 0x0000, 0)]
    assert io.tx_cob_ids == (0x201, 0x202, 0x203)


def test_rpdo_refuses_non_finite_torque_before_sending(rig):
    io = make_io(rig, drives(2), None)
    with pytest.raises(ValueError, match="not finite"):
        io.send_commands(np.array([0.0, math.nan]), [0, 0])
    with pytest.raises(ValueError, match="need 2 torques"):
        io.send_commands(np.array([0.0]), [0, 0])
    io.send_sync()
    rig.sniffer.wait(0x080)
    assert rig.sniffer.frames(0x201) == []


def test_shared_rpdo_frames(rig):
    io = make_io(rig, drives(3, shared=True), gauge())
    assert io.tx_cob_ids == (SHARED_RPDO_COB_ID, 0x301, 0x302, 0x303)
    io.send_commands(np.array([1.0, -0.5, 0.25]), [0x06, 0x06, 0x06])
    io.send_commands(np.array([0.0, 0.0, 0.005]), [0x06, 0x07, 0x06])   # only drive 2's controlword changed
    io.send_commands(np.array([0.0, 0.0, 0.0]), [0x06, 0x07, 0x06])
    rig.sniffer.wait(SHARED_RPDO_COB_ID, 3)
    assert [bytes(m.data) for m in rig.sniffer.frames(SHARED_RPDO_COB_ID)] == [
        struct.pack("<hhh", 200, -100, 50), struct.pack("<hhh", 0, 0, 1), bytes(6)]
    assert [bytes(m.data) for m in rig.sniffer.frames(0x301)] == [struct.pack("<H", 0x06)]
    assert [bytes(m.data) for m in rig.sniffer.frames(0x302)] == [struct.pack("<H", 0x06), struct.pack("<H", 0x07)]
    assert [bytes(m.data) for m in rig.sniffer.frames(0x303)] == [struct.pack("<H", 0x06)]
    io.resend_event_frames()
    io.send_commands(np.zeros(3), [0x06, 0x07, 0x06])
    assert len(rig.sniffer.wait(0x303, 2)) == 2 and len(rig.sniffer.frames(0x301)) == 2


def test_shared_rpdo_conflicts_detected(rig):
    with pytest.raises(MappingError, match=r"node 2: rpdo1 entry 0x6071:00 overlaps node 1's data in COB-ID 0x210"):
        CyclicIO(rig.network, drives(2, shared=True, slots=[0, 0]), None)
    d = drives(2, shared=True)
    d[1].rpdos = drive_rpdos(2, shared=True, slot=1, n_drives=3)
    with pytest.raises(MappingError, match=r"node 2: rpdo1 maps 6 bytes on COB-ID 0x210; node\(s\) \[1\] map 4"):
        CyclicIO(rig.network, d, None)
    d = drives(2)
    d[1].tpdos = drive_tpdos(1)
    with pytest.raises(MappingError, match=r"node 2: tpdo1 COB-ID 0x181 is also node1.tpdo1"):
        CyclicIO(rig.network, d, None)


def test_single_link_sizes(rig, raw):
    io = make_io(rig, drives(1), gauge())
    assert io.n_joints == 1 and io.tx_cob_ids == (0x201,)
    io.send_sync()
    send(raw, 0x181, tpdo1(0x0627, -40960, -1))
    send(raw, 0x281, struct.pack("<i", 0))
    send(raw, 0x184, struct.pack("<h", 32767))
    fb = io.wait_feedback(time.monotonic() + 5.0)
    assert fb.q.shape == fb.qd.shape == fb.torque.shape == fb.statusword.shape == (1,)
    assert fb.q[0] == pytest.approx(-math.pi / 2) and fb.torque[0] == pytest.approx(-0.005)
    assert fb.strain_saturated


def test_late_and_duplicate_frames_counted(rig, raw):
    io = make_io(rig, drives(1), None)
    io.send_sync()
    send(raw, 0x181, tpdo1(0x0237, 1, 0))
    send(raw, 0x181, tpdo1(0x0237, 2, 0))
    wait_until(lambda: io.duplicate_frames == 1, rx=io.receiver)
    fb = io.wait_feedback(time.monotonic())
    assert tuple(map(str, fb.missing)) == ("node1.tpdo2",)
    send(raw, 0x281, struct.pack("<i", 0))           # after the feedback was taken
    wait_until(lambda: io.late_frames > 0, rx=io.receiver)   # the loop reads it between cycles
    assert io.late_frames == 1 and io.duplicate_frames == 1
