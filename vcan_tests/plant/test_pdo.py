"""PDO traffic of the simulated devices: SYNC-locked TPDOs, RPDO timing, remapping, length errors, robustness."""
from __future__ import annotations

import struct
import time

import can
from canopen_master import GAUGE_EDS, NMT_START, RPDO1, SYNC, TPDO1, TPDO2, rpdo1, sw_state, tpdo1

from vcan_tests.emulation import window_us

DRIVE_TPDOS = (TPDO1 + 1, TPDO2 + 1)
GAUGE_TPDO = TPDO1 + 4
ALL_TPDOS = DRIVE_TPDOS + (GAUGE_TPDO,)


def barrier(m) -> None:
    """An SDO round trip: every frame sent before it has been handled by the plant (one receive thread)."""
    _ = m.node(1).sdo[0x1000].raw


def tpdo_frames(m, mark):
    return [f for f in m.log.since(mark) if f.arbitration_id in ALL_TPDOS]


def test_tpdos_only_on_sync_and_only_when_operational(plant_factory, master_factory):
    plant_factory(config="single_link")
    m = master_factory()
    mark = m.log.mark()
    m.send(SYNC)                               # PRE-OPERATIONAL: no PDOs
    barrier(m)
    assert tpdo_frames(m, mark) == []
    m.nmt(NMT_START)
    barrier(m)
    time.sleep(0.05)
    assert tpdo_frames(m, mark) == []          # OPERATIONAL but no SYNC yet
    for k in range(1, 6):
        m.sync(ALL_TPDOS)
        barrier(m)
        got = tpdo_frames(m, mark)
        assert len(got) == 3 * k               # one set per SYNC
        assert sorted(f.arbitration_id for f in got[-3:]) == sorted(ALL_TPDOS)
    lengths = {f.arbitration_id: f.dlc for f in tpdo_frames(m, mark)}
    assert lengths == {TPDO1 + 1: 8, TPDO2 + 1: 4, GAUGE_TPDO: 2}
    m.nmt(0x80)                                # back to PRE-OPERATIONAL: silent again
    before = len(tpdo_frames(m, mark))
    m.send(SYNC)
    barrier(m)
    assert len(tpdo_frames(m, mark)) == before


def test_sync_with_counter_byte_is_a_sync_and_longer_is_refused(plant_factory, master_factory):
    p = plant_factory(config="single_link")
    m = master_factory()
    m.nmt(NMT_START)
    mark = m.log.mark()
    m.send(SYNC, b"\x05")                      # CiA 301 SYNC with counter
    barrier(m)
    assert len(tpdo_frames(m, mark)) == 3
    m.send(SYNC, b"\x01\x02")
    barrier(m)
    assert len(tpdo_frames(m, mark)) == 3
    m.wait_emcy(1, 0x8240, mark)
    assert p.stop()["syncs"] == 1


def test_transmission_type_every_nth_sync(plant_factory, master_factory):
    plant_factory(config="single_link")
    m = master_factory()
    d = m.node(1)
    d.sdo[0x1801][2].raw = 3
    assert d.sdo[0x1801][2].raw == 3
    m.nmt(NMT_START)
    mark = m.log.mark()
    for _ in range(9):
        m.sync([TPDO1 + 1])
    barrier(m)
    ids = [f.arbitration_id for f in m.log.since(mark)]
    assert ids.count(TPDO1 + 1) == 9 and ids.count(TPDO2 + 1) == 3


def test_rpdo_takes_effect_at_the_next_sync(plant_factory, master_factory):
    plant_factory(config="single_link")
    m = master_factory()
    d = m.node(1)
    m.nmt(NMT_START)
    m.send(RPDO1 + 1, rpdo1(0x06))
    barrier(m)
    assert sw_state(d.sdo[0x6041].raw) == "SWITCH ON DISABLED"   # latched, not yet applied
    assert d.sdo[0x6040].raw == 0
    sw, _, _ = tpdo1(m.sync([TPDO1 + 1])[TPDO1 + 1])
    assert sw_state(sw) == "READY TO SWITCH ON"                 # the TPDO of that SYNC shows it
    assert d.sdo[0x6040].raw == 0x06


def test_default_rpdo_round_trip_torque_and_saturation(plant_factory, master_factory):
    plant_factory(config="single_link")
    m = master_factory()
    d = m.node(1)
    d.sdo[0x6060].raw = 10
    limit = d.sdo[0x6072].raw
    m.nmt(NMT_START)
    fb = m.enable([1])
    assert sw_state(fb[1][0]) == "OPERATION ENABLED"
    assert fb[1][0] & 0x1200 == 0x1200          # remote, following the target torque (CST)
    for target, expect in ((123, 123), (-77, -77), (limit + 500, limit), (-32768, -limit), (0, 0)):
        sw, _, torque, _ = m.drive_cycle([1], 0x0F, target)[1]
        assert torque == expect
        assert bool(sw & 0x0800) == (target != expect)       # internal limit active while saturated
        assert d.sdo[0x6071].raw == target
        assert d.sdo[0x6077].raw == expect
    d.sdo[0x6072].raw = 50
    assert m.drive_cycle([1], 0x0F, 200)[1][2] == 50


def test_remap_tpdo_and_shared_rpdo_with_dummies(plant_factory, master_factory):
    """Reconfigure with canopen's PdoMap (as a master would) and check frames and read-back."""
    plant_factory(config="single_link")
    m = master_factory()
    d = m.node(1)
    d.sdo[0x6060].raw = 10
    d.tpdo.read()
    d.rpdo.read()
    t1 = d.tpdo[1]
    t1.clear()
    t1.add_variable(0x606C)
    t1.add_variable(0x6041)
    t1.trans_type = 2
    t1.save()
    r1, r2 = d.rpdo[1], d.rpdo[2]
    r1.clear()
    r1.cob_id = 0x210                            # one frame for all drives; this drive's torque in slot 1
    r1.add_variable(0x0003)
    r1.add_variable(0x6071)
    r1.add_variable(0x0003)
    r1.trans_type = 1
    r1.save()
    r2.clear()
    r2.cob_id = 0x301
    r2.add_variable(0x6040)
    r2.trans_type = 255
    r2.enabled = True
    r2.save()
    # read back by SDO
    assert d.sdo[0x1A00][0].raw == 2
    assert [d.sdo[0x1A00][k].raw for k in (1, 2)] == [0x606C0020, 0x60410010]
    assert d.sdo[0x1800][2].raw == 2
    assert d.sdo[0x1400][1].raw == 0x210
    assert [d.sdo[0x1600][k].raw for k in (0, 1, 2, 3)] == [3, 0x00030010, 0x60710010, 0x00030010]
    assert d.sdo[0x1401][1].raw == 0x301 and d.sdo[0x1401][2].raw == 255
    assert d.sdo[0x1601][1].raw == 0x60400010
    m.nmt(NMT_START)
    barrier(m)
    # event-driven controlword: acts at once, without SYNC
    for cw, state in ((0x06, "READY TO SWITCH ON"), (0x07, "SWITCHED ON"), (0x0F, "OPERATION ENABLED")):
        m.send(0x301, struct.pack("<H", cw))
        assert sw_state(d.sdo[0x6041].raw) == state
    m.send(0x210, struct.pack("<hhh", 999, 250, -999))
    mark = m.log.mark()
    for _ in range(2):
        m.sync([GAUGE_TPDO])
    barrier(m)
    frames = [f for f in m.log.since(mark) if f.arbitration_id == TPDO1 + 1]
    assert len(frames) == 1 and frames[0].dlc == 6          # every 2nd SYNC, 6 bytes
    vel, sw = struct.unpack("<iH", bytes(frames[0].data))
    assert sw_state(sw) == "OPERATION ENABLED"
    assert d.sdo[0x6077].raw == 250 and d.sdo[0x6071].raw == 250


def test_wrong_length_rpdo_emcy_and_ignored(plant_factory, master_factory):
    p = plant_factory(config="single_link")
    m = master_factory()
    d = m.node(1)
    m.nmt(NMT_START)
    for data in (b"\x06\x00\x00", b"", rpdo1(0x06) + b"\x00"):
        mark = m.log.mark()
        m.send(RPDO1 + 1, data)
        m.wait_emcy(1, 0x8210, mark)
        sw, _, _ = tpdo1(m.sync([TPDO1 + 1])[TPDO1 + 1])
        assert sw_state(sw) == "SWITCH ON DISABLED"        # the frame was not used
        code, reg, _ = m.emcys(1, mark)[0]
        assert code == 0x8210
    assert d.sdo[0x6040].raw == 0
    assert p.stop()["bad_frames"] >= 3


def test_frames_a_device_must_ignore(plant_factory, master_factory):
    p = plant_factory(config="single_link")
    m = master_factory()
    m.nmt(NMT_START)
    barrier(m)
    mark = m.log.mark()
    m.send(RPDO1 + 1, rpdo1(0x06), is_remote_frame=False)
    bus = m.network.bus
    bus.send(can.Message(arbitration_id=SYNC, is_remote_frame=True, is_extended_id=False))        # RTR
    bus.send(can.Message(arbitration_id=SYNC, is_extended_id=True))                               # 29-bit
    bus.send(can.Message(arbitration_id=RPDO1 + 1, data=rpdo1(0x0F), is_extended_id=True))
    try:
        bus.send(can.Message(is_error_frame=True, arbitration_id=0x004, is_extended_id=True, data=b"\x00" * 8))
    except can.CanError:                      # an interface may refuse to send error frames
        pass
    bus.send(can.Message(arbitration_id=0x7E0, data=b"junk", is_extended_id=False))                # unknown
    bus.send(can.Message(arbitration_id=0x000, data=b"\x01", is_extended_id=False))                 # short NMT
    bus.send(can.Message(arbitration_id=0x601, data=b"\x40\x00", is_extended_id=False))             # short SDO
    bus.send(can.Message(arbitration_id=0x77F, data=b"\x05\x05", is_extended_id=False))
    barrier(m)
    assert tpdo_frames(m, mark) == []          # none of them was taken for a SYNC
    sw, _, _ = tpdo1(m.sync([TPDO1 + 1])[TPDO1 + 1])
    assert sw_state(sw) == "READY TO SWITCH ON"    # the good RPDO counted, the 29-bit one did not
    assert m.node(4, GAUGE_EDS).sdo[0x1000].raw == 0x00040191
    c = p.stop()
    assert c["callback_errors"] == 0
    assert c["syncs"] == 1
    assert c["ignored_frames"] >= 3
    assert c["bad_frames"] >= 2


def test_sync_window_counts_late_rpdos(plant_factory, master_factory):
    p = plant_factory(config="single_link")
    m = master_factory()
    d = m.node(1)
    window = window_us(200_000)              # 200 ms on the host: generous, the test must not depend on the
    d.sdo[0x1007].raw = window               # machine's speed (in the VM one stall longer)
    late_s = window / 1e6 + 0.3
    m.nmt(NMT_START)
    m.sync([TPDO1 + 1])
    m.send(RPDO1 + 1, rpdo1(0x06))           # right after the SYNC: inside the window
    m.sync([TPDO1 + 1])
    time.sleep(late_s)
    m.send(RPDO1 + 1, rpdo1(0x07))           # longer than the window after it: late
    sw, _, _ = tpdo1(m.sync([TPDO1 + 1])[TPDO1 + 1])
    assert sw_state(sw) == "SWITCHED ON"     # counted, still used
    d.sdo[0x1007].raw = 0                    # 0: no window
    time.sleep(late_s)
    m.send(RPDO1 + 1, rpdo1(0x07))
    m.sync([TPDO1 + 1])
    c = p.stop()
    assert c["late_rpdos"] == 1
    assert c["rpdos"] == 3
