"""NMT slave, heartbeat producer and SDO server of the simulated devices, seen from an independent master."""
from __future__ import annotations

import struct
import time

import pytest
from canopen.sdo import SdoAbortedError, SdoCommunicationError
from canopen_master import GAUGE_EDS, HEARTBEAT, NMT_PREOP, NMT_RESET_COMM, NMT_RESET_NODE, NMT_START, NMT_STOP

from fivebar_hil.config import load_config
from vcan_tests.emulation import answer_timeout_s

CFG = load_config("single_link")


def _heartbeats(m, node_id, mark):
    return [bytes(f.data) for f in m.log.since(mark, HEARTBEAT + node_id)]


def test_bootup_after_reset_node_and_reset_communication(plant_factory, master_factory):
    plant_factory(config="single_link")
    m = master_factory()
    for command in (NMT_RESET_NODE, NMT_RESET_COMM):
        mark = m.log.mark()
        m.reset_and_wait_bootups([1, 4], command)
        for n in (1, 4):
            frames = [bytes(f.data) for f in m.log.since(mark, HEARTBEAT + n)]
            # a PRE-OPERATIONAL heartbeat the node sent before it took the command may come first; then one
            # boot-up message (one byte, 0x00)
            boot = frames.index(b"\x00")
            assert set(frames[:boot]) <= {b"\x7f"} and frames.count(b"\x00") == 1, frames
        # then PRE-OPERATIONAL heartbeats (producer time from the configuration)
        m.log.wait(lambda fs: any(f.arbitration_id == HEARTBEAT + 4 and bytes(f.data) == b"\x7f" for f in fs),
                   mark, timeout=answer_timeout_s(5 * CFG.bus.heartbeat_ms / 1000 + 2))


def test_heartbeat_shows_nmt_state_and_restarts_when_written(plant_factory, master_factory):
    plant_factory(config="single_link")
    m = master_factory()
    d = m.node(1)
    d.sdo[0x1017].raw = 20
    assert d.sdo[0x1017].raw == 20
    for command, state in ((NMT_START, 0x05), (NMT_STOP, 0x04), (NMT_PREOP, 0x7F)):
        mark = m.log.mark()
        m.nmt(command, 1)
        m.log.wait(lambda fs, state=state: any(f.arbitration_id == HEARTBEAT + 1 and bytes(f.data) == bytes([state])
                                  for f in fs), mark, timeout=answer_timeout_s(3))
    # 20 ms: several heartbeats in the time the configured 100 ms would give one
    mark = m.log.mark()
    m.log.wait(lambda fs: sum(f.arbitration_id == HEARTBEAT + 1 for f in fs) >= 4, mark,
               timeout=answer_timeout_s(3))
    d.sdo[0x1017].raw = 0
    _ = d.sdo[0x1000].raw            # the write was handled before this answer
    time.sleep(answer_timeout_s(0.05))   # a heartbeat already queued when 0 was written may still arrive
    mark = m.log.mark()
    t0 = time.monotonic()
    # the window: 15 of node 1's former 20 ms periods, and until the other node's heartbeat producer (the
    # plant's same kind of timer) has sent 3 and node 1 has answered an SDO at the end -- a plant whose
    # producers or receive thread did not run in the window fails here rather than pass for silence
    m.log.wait(lambda fs: sum(f.arbitration_id == HEARTBEAT + 4 for f in fs) >= 3, mark,
               timeout=answer_timeout_s(3 * 3 * CFG.bus.heartbeat_ms / 1000))
    time.sleep(max(0.0, 0.3 - (time.monotonic() - t0)))
    _ = d.sdo[0x1000].raw
    assert _heartbeats(m, 1, mark) == []
    assert len(_heartbeats(m, 4, mark)) >= 3   # the other node goes on


def test_sdo_identity_and_configuration(plant_factory, master_factory):
    plant_factory(config="single_link")
    m = master_factory()
    d, g = m.node(1), m.node(4, GAUGE_EDS)
    assert d.sdo[0x1000].raw == 0x00020192
    assert g.sdo[0x1000].raw == 0x00040191
    for node, nid in ((d, 1), (g, 4)):
        ident = node.sdo[0x1018]
        assert ident[1].raw == 0x00000FB5
        assert ident[4].raw == nid
        assert ident[2].raw != 0 and ident[3].raw != 0
    assert d.sdo[0x1018][2].raw != g.sdo[0x1018][2].raw
    assert d.sdo[0x1006].raw == round(1e6 / CFG.bus.rate_hz)
    assert d.sdo[0x1007].raw == CFG.bus.sync_window_us
    assert d.sdo[0x1017].raw == CFG.bus.heartbeat_ms
    assert d.sdo[0x6072].raw == CFG.drives[0].max_torque_permille
    assert d.sdo[0x6076].raw == round(CFG.drives[0].rated_torque * 1000)
    assert d.sdo[0x6502].raw >> 9 & 1
    assert d.sdo[0x6041].raw & 0x4F == 0x40      # SWITCH ON DISABLED after power-on
    assert d.sdo[0x6061].raw == 0
    d.sdo[0x6060].raw = 10
    assert d.sdo[0x6061].raw == 10
    d.sdo[0x6060].raw = 0
    assert d.sdo[0x6061].raw == 0


def test_resets_restore_the_defaults(plant_factory, master_factory):
    plant_factory(config="single_link")
    m = master_factory()
    d = m.node(1)
    d.sdo[0x1017].raw = 55
    d.sdo[0x1007].raw = 1234
    d.sdo[0x1016][1].raw = (127 << 16) | 500
    d.sdo[0x1800][2].raw = 7
    d.sdo[0x6060].raw = 10
    d.sdo[0x605A].raw = 1
    d.sdo[0x6072].raw = 500
    m.reset_and_wait_bootups([1], NMT_RESET_COMM)
    # communication objects back to their defaults, application objects kept
    assert d.sdo[0x1017].raw == CFG.bus.heartbeat_ms
    assert d.sdo[0x1007].raw == CFG.bus.sync_window_us
    assert d.sdo[0x1016][1].raw == 0
    assert d.sdo[0x1800][2].raw == 1
    assert (d.sdo[0x6060].raw, d.sdo[0x605A].raw, d.sdo[0x6072].raw) == (10, 1, 500)
    m.reset_and_wait_bootups([1], NMT_RESET_NODE)
    assert (d.sdo[0x6060].raw, d.sdo[0x6061].raw) == (0, 0)
    assert d.sdo[0x605A].raw == 2
    assert d.sdo[0x6072].raw == CFG.drives[0].max_torque_permille


ABORTS = [
    ("unsupported mode", lambda d: setattr(d.sdo[0x6060], "raw", 8), 0x06090030),
    ("negative mode", lambda d: setattr(d.sdo[0x6060], "raw", -1), 0x06090030),
    ("quick stop option", lambda d: setattr(d.sdo[0x605A], "raw", 6), 0x06090030),
    ("abort connection option", lambda d: setattr(d.sdo[0x6007], "raw", 4), 0x06090030),
    ("read-only statusword", lambda d: setattr(d.sdo[0x6041], "raw", 0), 0x06010002),
    ("read-only device type", lambda d: setattr(d.sdo[0x1000], "raw", 0), 0x06010002),
    ("no such object", lambda d: d.sdo.upload(0x2345, 0), 0x06020000),
    ("no such sub-index", lambda d: d.sdo.upload(0x1018, 9), 0x06090011),
    ("wrong length", lambda d: d.sdo.download(0x6060, 0, b"\x0a\x00"), 0x06070010),
    ("mapping while sub 0 != 0", lambda d: d.sdo.download(0x1A00, 1, struct.pack("<I", 0x60410010)), 0x06010000),
    ("mapping count while PDO valid", lambda d: d.sdo.download(0x1A00, 0, b"\x00"), 0x06010000),
    ("COB-ID change of a valid PDO", lambda d: d.sdo.download(0x1800, 1, struct.pack("<I", 0x190)), 0x06090030),
    ("restricted COB-ID", lambda d: d.sdo.download(0x1800, 1, struct.pack("<I", 0x701)), 0x06090030),
    ("29-bit COB-ID", lambda d: d.sdo.download(0x1800, 1, struct.pack("<I", 0x20000181)), 0x06090030),
    ("RTR-only transmission type", lambda d: d.sdo.download(0x1800, 2, b"\xfc"), 0x06090030),
]


@pytest.mark.parametrize("name,action,code", ABORTS, ids=[a[0] for a in ABORTS])
def test_sdo_aborts(plant_factory, master_factory, name, action, code):
    plant_factory(config="single_link")
    d = master_factory().node(1)
    with pytest.raises(SdoAbortedError) as e:
        action(d)
    assert e.value.code == code
    # the device still answers and the refused value did not land
    assert d.sdo[0x6061].raw == 0
    assert d.sdo[0x1800][1].raw == 0x181


def test_sdo_mapping_aborts_on_an_invalid_pdo(plant_factory, master_factory):
    plant_factory(config="single_link")
    d = master_factory().node(1)
    d.sdo.download(0x1800, 1, struct.pack("<I", 0x80000181))
    d.sdo.download(0x1A00, 0, b"\x00")
    with pytest.raises(SdoAbortedError) as e:                 # 0x6502 is not PDO-mappable
        d.sdo.download(0x1A00, 1, struct.pack("<I", 0x65020020))
    assert e.value.code == 0x06040041
    with pytest.raises(SdoAbortedError) as e:                 # wrong size for the object
        d.sdo.download(0x1A00, 1, struct.pack("<I", 0x60410020))
    assert e.value.code == 0x06040041
    with pytest.raises(SdoAbortedError) as e:                 # dummies only in RPDOs
        d.sdo.download(0x1A00, 1, struct.pack("<I", 0x00030010))
    assert e.value.code == 0x06040041
    for k, word in enumerate([0x60640020, 0x606C0020, 0x60410010], start=1):
        d.sdo.download(0x1A00, k, struct.pack("<I", word))
    with pytest.raises(SdoAbortedError) as e:                 # 80 bits
        d.sdo.download(0x1A00, 0, b"\x03")
    assert e.value.code == 0x06040042
    with pytest.raises(SdoAbortedError) as e:                 # RPDO: read-only object
        d.sdo.download(0x1401, 1, struct.pack("<I", 0x80000301))
        d.sdo.download(0x1601, 1, struct.pack("<I", 0x60410010))
    assert e.value.code == 0x06040041
    d.sdo.download(0x1A00, 0, b"\x02")
    assert d.sdo[0x1A00][0].raw == 2


def test_stopped_node_ignores_sdo(plant_factory, master_factory):
    plant_factory(config="single_link")
    m = master_factory()
    d = m.node(1)
    m.nmt(NMT_STOP, 1)
    d.sdo.RESPONSE_TIMEOUT = 0.3
    with pytest.raises(SdoCommunicationError):
        _ = d.sdo[0x1000].raw
    assert m.node(4, GAUGE_EDS).sdo[0x1000].raw == 0x00040191     # node 4 was not addressed
    m.nmt(NMT_PREOP, 1)
    d.sdo.RESPONSE_TIMEOUT = 2.0
    assert d.sdo[0x1000].raw == 0x00020192
