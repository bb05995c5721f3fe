"""Start-up of one drive / the gauge against a fake device: frames on the wire, resulting OD, every error path."""
from __future__ import annotations

import dataclasses
import struct

import pytest

from drivers.cia402 import Cia402Drive
from drivers.device import StartupOptions
from drivers.errors import (
    BootupTimeout,
    ConfigurationError,
    DeviceError,
    IdentityError,
    ReadbackError,
    SdoError,
    StateTimeout,
)
from drivers.gauge import StrainGauge
from drivers.objects import DUMMY_INT16, SHARED_RPDO_COB_ID, Obj, drive_tpdos, gauge_tpdos
from fivebar_hil.config import load_config
from fivebar_hil.devices import drive_setup, gauge_setup
from vcan_tests.emulation import answer_timeout_s

CFG = load_config("fivebar_classic")   # the tests check the classic layout's SDO sequence
#: start-up timeouts for answers that come (a test of a timeout sets its own)
FAST = StartupOptions(bootup_timeout=answer_timeout_s(2.0), sdo_timeout=answer_timeout_s(0.3),
                      mode_timeout=answer_timeout_s(0.5))


def drive_for(rig, joint: int = 1, options: StartupOptions = FAST, cfg=CFG, **overrides) -> Cia402Drive:
    return Cia402Drive(rig.network, drive_setup(cfg, joint, **overrides), options)


def sdo_requests(frames, node):
    """(kind, index, sub, value) of the SDO client requests to ``node``: kind 'w' expedited download, 'r' upload."""
    out = []
    for m in frames:
        if m.arbitration_id != 0x600 + node:
            continue
        cmd = m.data[0]
        index, sub = struct.unpack_from("<HB", m.data, 1)
        if cmd & 0xE0 == 0x20:
            n = 4 - ((cmd >> 2) & 3) if cmd & 0x01 else 4
            out.append(("w", index, sub, int.from_bytes(m.data[4:4 + n], "little")))
        elif cmd & 0xE0 == 0x40:
            out.append(("r", index, sub, None))
    return out


def mapping_words(fake, map_index):
    return [fake.get(map_index, s) for s in range(1, fake.get(map_index, 0) + 1)]


def test_drive_startup_frames_and_resulting_od(rig):
    fake = rig.drive(2, mode_display_lag=3)
    drv = drive_for(rig, joint=1)
    report = drv.startup()
    rig.sniffer.barrier()                   # every frame of the start-up recorded (the NMT start is the last)
    frames = rig.sniffer.frames()
    ids = [(m.arbitration_id, bytes(m.data)) for m in frames]
    # NMT reset node first, then the boot-up, then SDO; NMT start after the last SDO request
    i_reset = ids.index((0x000, bytes([0x81, 2])))
    i_boot = ids.index((0x702, b"\x00"))
    sdo_idx = [k for k, (cid, _) in enumerate(ids) if cid == 0x602]
    i_start = ids.index((0x000, bytes([0x01, 2])))
    assert i_reset < i_boot < sdo_idx[0] and sdo_idx[-1] < i_start
    assert fake.nmt_commands == [0x81, 0x01]
    # every configuration write is read back afterwards
    reqs = sdo_requests(frames, 2)
    writes = [(k, i, s, v) for k, (kind, i, s, v) in enumerate(reqs) if kind == "w"]
    for k, i, s, _v in writes:
        assert any(r[0] == "r" and r[1:3] == (i, s) for r in reqs[k + 1:]), f"0x{i:04X}:{s} not read back"
    written = {(i, s): v for _, i, s, v in writes}
    assert written[(0x6060, 0)] == 10 and written[(0x6072, 0)] == CFG.drives[1].max_torque_permille
    # 0x6061 was polled until it showed the mode (3 reads lag)
    assert sum(1 for r in reqs if r[:3] == ("r", 0x6061, 0)) == 4
    # the device's object dictionary now holds the configuration
    assert fake.get(Obj.MODES_OF_OPERATION) == 10 and fake.get(Obj.MODES_DISPLAY) == 10
    b = CFG.bus
    assert fake.get(Obj.MAX_TORQUE) == CFG.drives[1].max_torque_permille
    assert fake.get(Obj.COMM_CYCLE_PERIOD) == round(1e6 / b.rate_hz)
    assert fake.get(Obj.SYNC_WINDOW) == b.sync_window_us
    assert fake.get(Obj.PRODUCER_HEARTBEAT) == b.heartbeat_ms
    assert fake.get(Obj.CONSUMER_HEARTBEAT, 1) == (b.master_node_id << 16) | b.heartbeat_consumer_ms
    assert fake.get(Obj.ABORT_CONNECTION) == 3
    tp = drive_tpdos(2)
    assert fake.get(0x1800, 1) & 0x7FF == 0x182 and not fake.get(0x1800, 1) >> 31
    assert fake.get(0x1801, 1) & 0x7FF == 0x282 and fake.get(0x1801, 2) == 1
    assert mapping_words(fake, 0x1A00) == [e.word for e in tp[0].entries]
    assert mapping_words(fake, 0x1A01) == [e.word for e in tp[1].entries]
    assert mapping_words(fake, 0x1600) == [0x60400010, 0x60710010]
    assert fake.get(0x1401, 1) >> 31 == 1                      # RPDO2 unused: invalid
    # the CiA 301 order for a PDO: invalidate, count 0, entries, count, validate
    seq = [(i, s, v) for kind, i, s, v in reqs if kind == "w" and i in (0x1800, 0x1A00)]
    assert seq == [(0x1800, 1, 0x182 | 1 << 31), (0x1800, 2, 1), (0x1A00, 0, 0), (0x1A00, 1, 0x60410010),
                   (0x1A00, 2, 0x60640020), (0x1A00, 3, 0x60770010), (0x1A00, 0, 3), (0x1800, 1, 0x182)]
    assert report.identity.vendor_id == 0x0FB5 and report.identity.profile == 402
    assert [s.cob_id for s in drv.tpdos] == [0x182, 0x282] and [s.cob_id for s in drv.rpdos] == [0x202]


def test_reset_communication_option(rig):
    fake = rig.drive(1)
    drive_for(rig, 0, dataclasses.replace(FAST, reset="communication")).startup()
    assert fake.nmt_commands[0] == 0x82
    assert (0x000, bytes([0x82, 1])) in [(m.arbitration_id, bytes(m.data)) for m in rig.sniffer.frames()]


def test_shared_rpdo_layout_written(rig):
    cfg = dataclasses.replace(CFG, bus=dataclasses.replace(CFG.bus, shared_rpdo=True))
    fake = rig.drive(2)
    drv = drive_for(rig, 1, cfg=cfg)
    drv.startup()
    assert fake.get(0x1400, 1) == SHARED_RPDO_COB_ID and fake.get(0x1400, 2) == 1
    assert mapping_words(fake, 0x1600) == [DUMMY_INT16 << 16 | 16, 0x60710010, DUMMY_INT16 << 16 | 16]
    assert fake.get(0x1401, 1) == 0x302 and fake.get(0x1401, 2) == 255
    assert mapping_words(fake, 0x1601) == [0x60400010]
    assert [s.cob_id for s in drv.rpdos] == [SHARED_RPDO_COB_ID, 0x302]


def test_no_bootup_times_out_naming_the_node(rig):
    rig.drive(3, send_bootup=False)
    drv = drive_for(rig, 2, dataclasses.replace(FAST, bootup_timeout=0.2))
    with pytest.raises(BootupTimeout, match=r"^node 3: no boot-up message \(0x703, data 00\) within 0.2 s"):
        drv.startup()


def test_wrong_device_type(rig):
    rig.drive(1, hardware={(0x1000, 0): 0x00040191})
    with pytest.raises(IdentityError, match=r"node 1: device type 0x1000 = 0x00040191 is profile CiA 401.*CiA 402"):
        drive_for(rig, 0).startup()


def test_cst_not_supported(rig):
    rig.drive(1, hardware={(0x6502, 0): 0x00000080})   # cyclic synchronous position only
    with pytest.raises(ConfigurationError, match=r"0x6502 = 0x00000080: bit 9 \(cyclic synchronous torque\)"):
        drive_for(rig, 0).startup()


def test_readback_mismatch_names_object_and_values(rig):
    want = CFG.drives[0].max_torque_permille
    rig.drive(1, read_overrides={(0x6072, 0): lambda v: v // 2})   # the drive caps max torque
    with pytest.raises(ReadbackError, match=fr"node 1: max torque 0x6072:00: wrote {want} per-mille, "
                                            fr"reads back {want // 2} per-mille"):
        drive_for(rig, 0).startup()


def test_mapping_readback_mismatch(rig):
    # the device silently keeps only two of the three TPDO1 entries
    rig.drive(1, read_overrides={(0x1A00, 0): lambda v: min(v, 2)})
    with pytest.raises(ReadbackError, match=r"tpdo1 \(0x1800/0x1A00\): wrote COB-ID 0x181, type 1, "
                                            r"\[6041:00/16 6064:00/32 6077:00/16\], "
                                            r"reads back .*\[6041:00/16 6064:00/32\]"):
        drive_for(rig, 0).startup()


def test_sdo_abort_reported_with_meaning(rig):
    rig.drive(1, write_aborts={(0x1006, 0): 0x06090030})
    period_us = round(1e6 / CFG.bus.rate_hz)
    with pytest.raises(SdoError, match=fr"node 1: writing {period_us} to communication cycle period 0x1006:00: "
                                       r"SDO abort 0x06090030 \(Value range of parameter exceeded\)"):
        drive_for(rig, 0).startup()


def test_mapping_rejected_by_device(rig):
    rig.drive(1, write_aborts={(0x1A00, 2): 0x06040041})
    with pytest.raises(SdoError, match=r"0x1A00:02: SDO abort 0x06040041 \(Object cannot be mapped to the PDO\)"):
        drive_for(rig, 0).startup()


def test_no_sdo_response(rig):
    fake = rig.drive(1)
    fake.network.unsubscribe(0x601)            # the SDO server goes deaf
    drv = drive_for(rig, 0, dataclasses.replace(FAST, sdo_timeout=0.05))
    with pytest.raises(SdoError, match=r"node 1: reading device type 0x1000:00: no valid SDO response within 0.05 s"):
        drv.startup()


def test_rated_torque_must_match_config(rig):
    rated = CFG.drives[0].rated_torque
    rig.drive(1, hardware={(0x6076, 0): round(rated * 1000) + 100})
    with pytest.raises(ConfigurationError, match=fr"0x6076:00 = {round(rated * 1000) + 100} mN\*m, but the "
                                                 fr"configuration says {rated:g} N\*m \({round(rated * 1000)} mN\*m\)"):
        drive_for(rig, 0).startup()


def test_mode_display_never_follows(rig):
    rig.drive(1, mode_display_lag=None)
    drv = drive_for(rig, 0, dataclasses.replace(FAST, mode_timeout=0.05))
    with pytest.raises(StateTimeout, match=r"modes of operation display 0x6061:00 = 0 0.05 s after writing "
                                           r"0x6060 = 10"):
        drv.startup()


def test_expected_identity_checked(rig):
    rig.drive(1)
    with pytest.raises(IdentityError, match=r"product code 0x1018:02 = 0x00010402, expected 0x00000042"):
        drive_for(rig, 0, expected_product=0x42).startup()
    drv = drive_for(rig, 0, expected_vendor=0x0FB5, expected_product=0x00010402)
    assert drv.startup().identity.product_code == 0x00010402


def test_missing_eds_is_one_line(rig):
    with pytest.raises(DeviceError, match=r"node 1: cannot load EDS /nonexistent.eds"):
        drive_for(rig, 0, eds="/nonexistent.eds")


def test_gauge_startup_and_profile(rig):
    fake = rig.gauge(4)
    g = StrainGauge(rig.network, gauge_setup(CFG), FAST)
    rep = g.startup()
    assert rep.identity.profile == 401
    assert mapping_words(fake, 0x1A00) == [e.word for e in gauge_tpdos(4)[0].entries] == [0x64010110]
    assert fake.get(0x1800, 1) == 0x184 and fake.get(0x1800, 2) == 1
    assert fake.get(Obj.PRODUCER_HEARTBEAT) == CFG.bus.heartbeat_ms
    assert fake.nmt_commands == [0x81, 0x01]
    assert any("0x1016:01 not in the EDS" in n for n in rep.notes)
    # a drive at the gauge's node ID is refused
    rig.drive(5)
    g5 = StrainGauge(rig.network, gauge_setup(CFG, node_id=5), FAST)
    with pytest.raises(IdentityError, match=r"node 5: .*CiA 402; a CiA 401 strain-gauge node must be CiA 401"):
        g5.startup()
