"""A drive of another make (vendor_drive.eds: own identity, 4+4 PDOs with their own default mapping,
extra objects): start-up with the harness's layout written, and with the vendor's mapping verified."""
from __future__ import annotations

import dataclasses
import math
import struct
from pathlib import Path

import numpy as np
import pytest

from drivers.device import StartupOptions
from drivers.errors import MappingError
from drivers.master import Master
from drivers.objects import drive_rpdos, drive_tpdos
from fivebar_hil.config import load_config
from fivebar_hil.devices import master_setup
from vcan_tests.emulation import answer_timeout_s

VENDOR_EDS = Path(__file__).with_name("vendor_drive.eds")
CFG = load_config("single_link")     # one drive (node 1, rated 0.3 N*m like the vendor drive) + gauge (node 4)
#: start-up timeouts for answers that come (a test of a timeout sets its own)
FAST = StartupOptions(bootup_timeout=answer_timeout_s(2.0), sdo_timeout=answer_timeout_s(0.3),
                      mode_timeout=answer_timeout_s(0.5))


def vendor_master(rig, options=FAST, **drive_kw):
    fake = rig.drive(1, eds=VENDOR_EDS, **drive_kw)
    gauge = rig.gauge(4)
    m = Master(rig.network, master_setup(CFG, drive_overrides=[{"eds": VENDOR_EDS}]), options)
    rig.on_close(m.close)
    return m, fake, gauge


def words(fake, index):
    return [fake.get(index, s) for s in range(1, fake.get(index, 0) + 1)]


def test_vendor_identity_and_harness_layout_written(rig):
    m, fake, _ = vendor_master(rig)
    reports = m.startup()
    ident = reports[0].identity
    assert (ident.vendor_id, ident.product_code, ident.revision, ident.serial) == (0xACED, 0x00A20200, 0x00020003,
                                                                                    1234567)
    assert words(fake, 0x1A00) == [e.word for e in drive_tpdos(1)[0].entries]
    assert words(fake, 0x1A01) == [e.word for e in drive_tpdos(1)[1].entries]
    assert words(fake, 0x1600) == [e.word for e in drive_rpdos(1)[0].entries]
    # the vendor's "no RTR" bit is kept; its extra PDOs are switched off
    assert fake.get(0x1800, 1) == 0x40000181 and fake.get(0x1801, 1) == 0x40000281
    assert all(fake.get(0x1800 + i, 1) >> 31 for i in (2, 3))
    assert all(fake.get(0x1400 + i, 1) >> 31 for i in (1, 2, 3))
    assert fake.get(0x6060) == 10 and fake.get(0x6072) == CFG.drives[0].max_torque_permille
    assert fake.get(0x1016, 1) == (CFG.bus.master_node_id << 16) | CFG.bus.heartbeat_consumer_ms
    assert fake.get(0x1016, 2) == 0           # other consumer entries left alone
    fb = m.run_power_sequence(feedback_budget=0.25)
    assert fb.complete and m.power[0].operation_enabled


def test_vendor_mapping_verified_and_used(rig):
    m, fake, gauge = vendor_master(rig, dataclasses.replace(FAST, verify_only=True))
    m.startup()
    d = m.drives[0]
    # the vendor's own layout is what the cyclic path uses
    assert [(s.cob_id, [e.word for e in s.entries]) for s in d.tpdos] == [
        (0x181, [0x60410010, 0x60610008, 0x60770010]), (0x281, [0x60640020, 0x606C0020])]
    assert [(s.cob_id, [e.word for e in s.entries]) for s in d.rpdos] == [(0x201, [0x60400010, 0x60710010,
                                                                                  0x60600008])]
    assert any(n.startswith("tpdo3 (0x1802/0x1A02)") and "ignored" in n for n in d.report.notes)
    assert any(n.startswith("using the device's own mapping: tpdo1 COB-ID 0x181, type 1, [6041:00/16 6061:00/8 "
                            "6077:00/16]") for n in d.report.notes)
    # no mapping object was written
    pdo_writes = [mm for mm in rig.sniffer.frames(0x601)
                  if mm.data[0] & 0xE0 == 0x20 and 0x1400 <= struct.unpack_from("<H", mm.data, 1)[0] <= 0x1BFF]
    assert pdo_writes == []
    m.run_power_sequence(feedback_budget=0.25)
    # hand-computed SI: 16384 increments/rev, gear 10 -> 163840 increments per joint turn
    fake.position, fake.velocity = 81920, -16384         # pi rad, -0.2*pi rad/s
    gauge.counts = -1200
    rig.sniffer.clear()
    m.cycle(np.array([0.6]), 0.25)                               # 0.6 N*m / (0.3 N*m * 10 / 1000) = 200 per-mille
    fb = m.cycle(np.array([0.6]), 0.25)
    assert fb.complete
    assert fb.q[0] == pytest.approx(math.pi, rel=1e-12)
    assert fb.qd[0] == pytest.approx(-0.2 * math.pi, rel=1e-12)
    assert fb.torque[0] == pytest.approx(0.6, rel=1e-12)  # torque actual = target torque of the previous cycle
    assert fb.strain == pytest.approx(-1200 * CFG.gauge.strain_per_count)
    rig.sniffer.barrier()                                        # the last cycle's RPDO is recorded
    rpdo = [bytes(mm.data) for mm in rig.sniffer.frames(0x201)]
    assert rpdo[-1] == struct.pack("<HhB", 0x000F, 200, 10)   # controlword, target torque, modes of operation


def test_vendor_mapping_with_unknown_rpdo_object_refused(rig):
    m, _, _ = vendor_master(rig, dataclasses.replace(FAST, verify_only=True),
                            hardware={(0x1600, 0): 3, (0x1600, 3): 0x607A0020})   # target position in RPDO1
    with pytest.raises(MappingError, match=r"node 1: rpdo1 \(0x1400/0x1600\) maps 0x607A:00, which the master does "
                                           r"not drive"):
        m.startup()


def test_vendor_mapping_with_event_driven_feedback_refused(rig):
    m, _, _ = vendor_master(rig, dataclasses.replace(FAST, verify_only=True), hardware={(0x1801, 2): 255})
    with pytest.raises(MappingError, match=r"node 1: position actual value 0x6064:00 is mapped only in tpdo2 "
                                           r"\(0x1801/0x1A01\) with transmission type 255"):
        m.startup()
