"""The default compact PDO layout on the embedded plant: the statusword as an event-driven TPDO keeps every
supervision of the loop; its inhibit time and event timer hold on the bus; the mapping is written and read back.

Decoded from the run's can.log, independently of ``drivers/``: drive TPDO1 (0x180 + n) = statusword u16, type
255; TPDO2 (0x280 + n) = position i32, velocity i32, every SYNC; the shared RPDO 0x210 = three torques i16.
"""
import math
import struct

import master_fault_rig as rig
import pytest
from master_fault_rig import read_trace, run_cli

from fivebar_hil.config import load_config

CFG = load_config()
P = CFG.bus.period
INHIBIT_SYNCS = math.ceil(CFG.bus.statusword_inhibit_us * 1e-6 / P - 1e-9)   # 5 ms at 500 Hz: 3 SYNCs
EVENT_SYNCS = round(CFG.bus.statusword_event_ms * 1e-3 / P)                # 100 ms: 50 SYNCs
AT = 0.6


def _statuswords(msgs):
    """node -> [(SYNCs seen before the frame, statusword)] for the drives' TPDO1."""
    syncs, out = 0, {n: [] for n in rig.DRIVES}
    for m in msgs:
        if rig.is_sync(m):
            syncs += 1
        for n in rig.DRIVES:
            if rig.data_frame(m, 0x180 + n):
                assert len(m.data) == 2, m
                out[n].append((syncs, struct.unpack("<H", bytes(m.data))[0]))
    return out


def _sdo_writes(msgs, node):
    """(index, sub, value) of the expedited SDO downloads to ``node``."""
    out = []
    for m in msgs:
        if rig.data_frame(m, 0x600 + node) and len(m.data) == 8 and m.data[0] & 0xE3 in (0x23, 0x22, 0x2B, 0x2F):
            index, sub = struct.unpack("<HB", bytes(m.data[1:4]))
            out.append((index, sub, struct.unpack("<I", bytes(m.data[4:8]))[0]))
    return out


def test_defaults_are_the_compact_layout():
    assert (CFG.bus.tpdo_layout, CFG.bus.shared_rpdo) == ("compact", True)
    assert INHIBIT_SYNCS == 3 and EVENT_SYNCS == 50


def test_statusword_fault_stops_at_that_sync_with_the_compact_layout(tmp_path):
    rc, s, _ = run_cli(tmp_path / "r", "--config", "fivebar", "--duration", "1.5",
                       "--fault", f"fault-state:node=2:at={AT}")
    assert rc == 1, s
    assert s["stop_time_s"] == pytest.approx(AT, abs=1e-9), s        # detected at the SYNC it happened
    assert s["faults"][0]["node"] == 2 and s["faults"][0]["kind"] in ("emcy", "statusword"), s["faults"]
    msgs = read_trace(tmp_path / "r")
    sw = _statuswords(msgs)
    # the FAULT statusword of node 2 came with the TPDOs of the SYNC at AT (SYNC number AT / P + 1)
    n_at = round(AT / P) + 1
    faults = [(k, w) for k, w in sw[2] if rig.state_of(w) == "FAULT"]
    assert faults and faults[0][0] == n_at, (faults[:2], n_at)
    for n in rig.DRIVES:
        ks = [k for k, _ in sw[n]]
        assert ks, n
        gaps = [b - a for a, b in zip(ks, ks[1:])]
        assert all(g >= INHIBIT_SYNCS for g in gaps), (n, gaps)               # the inhibit time holds
        assert all(g <= EVENT_SYNCS for g in gaps), (n, gaps)                 # the event timer too
        # in steady state (OPERATION ENABLED, no change) the frame comes with the event timer only
        steady = [b - a for (a, wa), (b, wb) in zip(sw[n], sw[n][1:]) if wa == wb and rig.state_of(wa) ==
                  "OPERATION ENABLED"]
        assert steady and all(g == EVENT_SYNCS for g in steady), (n, steady)
    # every other drive ends SWITCH ON DISABLED after the safe stop; node 2 stays in FAULT
    assert rig.state_of(sw[1][-1][1]) == rig.state_of(sw[3][-1][1]) == "SWITCH ON DISABLED"
    assert rig.state_of(sw[2][-1][1]) == "FAULT"


def test_compact_mapping_written_and_read_back(tmp_path):
    rc, s, _ = run_cli(tmp_path / "r", "--config", "fivebar", "--duration", "0.1", "--trajectory", "hold")
    assert rc == 0, s
    msgs = read_trace(tmp_path / "r")
    for n in rig.DRIVES:
        w = _sdo_writes(msgs, n)
        assert (0x1800, 2, 255) in w and (0x1800, 3, CFG.bus.statusword_inhibit_us // 100) in w
        assert (0x1800, 5, CFG.bus.statusword_event_ms) in w
        assert (0x1A00, 1, 0x60410010) in w and (0x1A00, 0, 1) in w
        assert (0x1A01, 1, 0x60640020) in w and (0x1A01, 2, 0x606C0020) in w and (0x1A01, 0, 2) in w
        # and read back: uploads of 0x1800:03 and :05 answered
        ups = [m for m in msgs if rig.data_frame(m, 0x600 + n) and m.data[0] == 0x40
               and tuple(m.data[1:4]) in ((0x00, 0x18, 3), (0x00, 0x18, 5))]
        assert len(ups) >= 2
    # the shared RPDO: the three torques in one frame every cycle, no per-drive RPDO1
    assert any(rig.data_frame(m, 0x210) and len(m.data) == 6 for m in msgs)
    assert not any(rig.data_frame(m, 0x200 + n) for m in msgs for n in rig.DRIVES)
