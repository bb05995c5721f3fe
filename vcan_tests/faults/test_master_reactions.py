"""The master's reactions to faults: each class of fault stops the robot safely, with the reason and its bound.

Each test runs `fivebar-hil run` on the embedded plant in this process (lockstep) and makes
one fault happen: frames from a second handle on the run's bus (EMCY, error frames, an SDO
write), the plant's own fault injection (``--fault``), a physical disturbance of the plant,
or a test double in the loop.  What is checked comes from the run's CAN trace (decoded
independently, see ``master_fault_rig``) and its summary:

* the reason (node, EMCY code and meaning) and exit status 1;
* detection: the SYNCs between the fault's first evidence in the trace and the first
  quick-stop RPDO (controlword 0x0002);
* the safe stop: torque 0 in every RPDO from then on, controlwords 0x0002 then 0x0000,
  every answering drive SWITCH ON DISABLED within R + 2 SYNCs, R being the SYNCs the
  drive's quick-stop ramp needs from the torque it had (the plant's ramp slope).
"""
from __future__ import annotations

import math
import re
import struct
import time

import can
import canopen
import master_fault_rig as rig
import pytest
from master_fault_rig import BusAgent, hook_session, read_trace, run_cli, stop_trace, syncs_between

from drivers.objects import emcy_meaning
from fivebar_hil.config import load_config
from fivebar_hil.plant.drive import QUICK_STOP_SLOPE

CFG = load_config("fivebar_classic")
P = CFG.bus.period
STEP = math.ceil(QUICK_STOP_SLOPE * P)          # per-mille per SYNC of the plant's quick-stop ramp


@pytest.fixture
def agent(monkeypatch):
    ch = rig.fresh_channel()
    monkeypatch.setattr(rig, "EMBEDDED_CHANNEL", ch)
    a = BusAgent(ch)
    yield a
    a.close()
    assert not a.errors, a.errors


def assert_safe_stop(msgs, summary, answering=rig.DRIVES) -> rig.StopTrace:
    st = stop_trace(msgs, STEP, answering)
    assert st.torques_after == {0}, st.torques_after            # never a torque after the stop decision
    for n in answering:
        cws = st.controlwords_after[n]
        assert cws[0] == rig.CW_QUICK_STOP and cws[-1] == rig.CW_DISABLE_VOLTAGE, (n, cws)
        assert set(cws) == {rig.CW_QUICK_STOP, rig.CW_DISABLE_VOLTAGE}
        # quick stop first, then disable voltage: no going back
        assert cws == sorted(cws, key=lambda c: c != rig.CW_QUICK_STOP)
        assert st.last_states[n] == "SWITCH ON DISABLED", st.last_states
    assert 0 < st.syncs_after <= st.ramp + 2, (st.syncs_after, st.ramp)
    ss = summary["safe_stop"]
    assert ss["complete"] is True and ss["cycles"] == st.syncs_after
    assert sum(1 for m in msgs[st.first_qs:] if rig.is_sync(m)) == ss["cycles"]   # no SYNC after the stop
    return st


def test_emcy_from_a_drive_stops_with_code_and_meaning(tmp_path, agent):
    n_sync = 300
    agent.at(n_sync, lambda bus: bus.send(can.Message(arbitration_id=rig.EMCY + 2, is_extended_id=False,
                                                      data=struct.pack("<HB5s", 0x2310, 0x03, b"\x00" * 5))))
    rc, s, err = run_cli(tmp_path / "r", "--duration", "2")
    assert rc == 1
    want = f"node 2: EMCY 0x2310 {emcy_meaning(0x2310)}, error register 0x03"
    assert s["stopped_by"] == want and "continuous over-current" in want
    assert f"stopped: {want}" in err
    f = s["faults"][0]
    assert (f["source"], f["kind"], f["node"], f["code"], f["meaning"]) == ("master", "emcy", 2, "0x2310",
                                                                              emcy_meaning(0x2310))
    assert s["stop_time_s"] == f["t"]
    msgs = read_trace(tmp_path / "r")
    i_emcy = next(i for i, m in enumerate(msgs) if rig.data_frame(m, rig.EMCY + 2))
    st = assert_safe_stop(msgs, s)
    assert syncs_between(msgs, i_emcy, st.first_qs) <= 1
    # the run clock: SYNC n at (n - 1) * P; the EMCY came after SYNC m: the stop is decided at SYNC m or m + 1
    m = sum(1 for x in msgs[:i_emcy] if rig.is_sync(x))
    assert m >= n_sync
    assert s["stop_time_s"] in (pytest.approx((m - 1) * P, abs=1e-9), pytest.approx(m * P, abs=1e-9))
    # SYNCs before the stop: the start-up's, one per recorded cycle, and the stop cycle's own
    assert len(st.syncs_before) == round(s["loop_start_s"] / P) + s["cycles"] + 1
    assert s["cycles"] == sum(1 for _ in open(tmp_path / "r" / "cycles.csv")) - 1


def test_error_reset_emcy_is_not_a_fault(tmp_path, agent):
    agent.at(100, lambda bus: bus.send(can.Message(arbitration_id=rig.EMCY + 1, is_extended_id=False,
                                                   data=bytes(8))))
    rc, s, _ = run_cli(tmp_path / "r", "--duration", "0.5")
    assert rc == 0 and s["stopped_by"] == "completed" and s["faults"] == []


def test_error_frames_stop_the_run(tmp_path, agent):
    def burst(bus):
        for _ in range(12):
            bus.send(can.Message(is_error_frame=True, arbitration_id=0x88, dlc=8, data=bytes(8)))

    agent.at(200, burst)
    rc, s, _ = run_cli(tmp_path / "r", "--duration", "2")
    assert rc == 1 and s["stopped_by"] == "bus: 10 error frames within 1 s"
    assert s["faults"][0]["kind"] == "bus"
    msgs = read_trace(tmp_path / "r")
    errs = [i for i, m in enumerate(msgs) if m.is_error_frame]
    assert len(errs) == 12                      # the trace keeps them
    st = assert_safe_stop(msgs, s)
    assert syncs_between(msgs, errs[9], st.first_qs) <= 1


def test_a_few_error_frames_are_counted_not_acted_on(tmp_path, agent):
    agent.at(100, lambda bus: [bus.send(can.Message(is_error_frame=True, arbitration_id=0x88, dlc=8,
                                                    data=bytes(8))) for _ in range(3)])
    rc, s, _ = run_cli(tmp_path / "r", "--duration", "0.5")
    assert rc == 0 and s["stopped_by"] == "completed"


def test_bus_off_stops_the_run(tmp_path, agent):
    # SocketCAN reports bus-off as an error frame with the CAN_ERR_BUSOFF class bit (0x40) in its identifier
    agent.at(200, lambda bus: bus.send(can.Message(is_error_frame=True, arbitration_id=0x40, dlc=8,
                                                   data=bytes(8))))
    rc, s, _ = run_cli(tmp_path / "r", "--duration", "2")
    assert rc == 1 and s["stopped_by"].startswith("bus: bus-off")
    msgs = read_trace(tmp_path / "r")
    i_err = next(i for i, m in enumerate(msgs) if m.is_error_frame)
    st = assert_safe_stop(msgs, s)
    assert syncs_between(msgs, i_err, st.first_qs) <= 1


def test_send_failure_stops_and_the_safe_stop_does_not_hang(tmp_path, monkeypatch):
    """The bus refuses every frame from cycle 100 on (a bus-off controller): stop, bounded, reported."""

    def break_bus(session):
        def refuse(msg, timeout=None):
            raise can.CanOperationError("Transmit buffer full")
        session.bus.send = refuse

    hook_session(monkeypatch, at_cycle=100, action=break_bus)
    rc, s, err = run_cli(tmp_path / "r", "--duration", "2")
    assert rc == 1
    assert s["stopped_by"] in ("bus: SYNC not sent (CanOperationError: Transmit buffer full)",
                               "bus: RPDO not sent (CanOperationError: Transmit buffer full)")
    assert s["cycles"] == 101
    kinds = [(f["kind"], f["detail"]) for f in s["faults"]]
    assert kinds[0][0] == "bus", kinds
    assert any(k == "safe-stop" and re.fullmatch(r"bus: \d+ frames of the safe stop not sent", d)
               for k, d in kinds), kinds
    assert s["safe_stop"]["complete"] is False and s["safe_stop"]["cycles"] == 0


def test_drive_leaving_operation_enabled_stops(tmp_path, agent):
    """Another SDO client disables node 2's voltage (0x6040 = 0): no EMCY, only the statusword tells."""
    def disable(_bus):
        net = canopen.Network()
        net.connect(interface="virtual", channel=agent.channel)
        try:
            node = net.add_node(2, canopen.ObjectDictionary())
            node.sdo.download(0x6040, 0, struct.pack("<H", 0))
        finally:
            net.disconnect()

    agent.at(300, disable)
    rc, s, _ = run_cli(tmp_path / "r", "--duration", "2")
    assert rc == 1
    assert s["stopped_by"] == "node 2: drive left OPERATION ENABLED (SWITCH ON DISABLED, statusword 0x0240)"
    f = s["faults"][0]
    assert f["kind"] == "statusword" and f["node"] == 2
    msgs = read_trace(tmp_path / "r")
    st = assert_safe_stop(msgs, s)
    # the last SDO download response of node 2 before the stop is the write's
    i_ack = max(i for i, m in enumerate(msgs[:st.first_qs]) if rig.data_frame(m, rig.SDO_TX + 2)
                and m.data[0] == 0x60)
    assert i_ack > st.syncs_before[round(s["loop_start_s"] / P)]          # ... made during the loop
    assert syncs_between(msgs, i_ack, st.first_qs) <= 1


def test_bus_error_monitor_counts_within_its_window():
    from drivers.master import BusErrorMonitor

    class Bus:
        state = can.BusState.ACTIVE

    bus = Bus()
    mon = BusErrorMonitor(bus, limit=10, window=1.0)
    err = can.Message(is_error_frame=True, arbitration_id=0x88, dlc=8, data=bytes(8))
    for _ in range(9):
        mon.on_message_received(err)
    mon.on_message_received(can.Message(arbitration_id=0x181, data=bytes(8)))   # data frames do not count
    assert mon.check() is None
    mon.on_message_received(err)
    now = time.monotonic()
    assert mon.check(now + 1.5) is None                  # ten, but spread over more than the window
    alert = mon.check(now)
    assert alert is not None and str(alert) == "bus: 10 error frames within 1 s"
    assert mon.check(now) is None and mon.count == 10    # reported once, then counted afresh
    mon.on_message_received(can.Message(is_error_frame=True, arbitration_id=0x40, dlc=8, data=bytes(8)))
    assert mon.check().kind == "bus-off"
    bus.state = can.BusState.ERROR                       # an interface that reports its controller's state
    assert mon.check(now + 10).kind == "bus-off"
