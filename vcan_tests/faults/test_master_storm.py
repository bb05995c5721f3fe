"""A storm of random frames on the bus of a running `fivebar-hil run` (embedded plant, lockstep).

For 10 s a second handle on the run's virtual channel puts >= 5,000 random frames/s, and at
least 6 per SYNC of the run, on the bus (see ``master_fault_rig.storm_frames`` for what is drawn
and what is left out: the frames a device or the master is right to believe -- a forged TPDO of the right length would
be taken for the drive's feedback; that is CAN, which has no sender authentication).  Then
every node must answer SDO, the run is stopped with SIGINT, and:

* the master kept running through the storm or stopped safely with a clear reason;
* the safe stop is in the trace (torque 0, every drive SWITCH ON DISABLED);
* no torque was applied that was not commanded: the torque the plant applied from each
  SYNC on (its truth, ``tau{j}_plant``) is the master's command of the cycle before
  (``tau{j}``), within the drive's quantisation (half a per-mille of rated torque).
"""
from __future__ import annotations

import csv
import math
import os
import random
import signal
import threading
import time

import canopen
import master_fault_rig as rig
import numpy as np
import pytest
from master_fault_rig import hook_session, read_trace, run_cli

from fivebar_hil.config import load_config
from fivebar_hil.devices import joint_scaling
from fivebar_hil.plant.drive import QUICK_STOP_SLOPE

CFG = load_config("fivebar_classic")
SECONDS = 10.0
RATE = 5000.0
PER_SYNC = 6                        # junk frames per cycle of the loop at least (the premise below asks 5)
STEP = math.ceil(QUICK_STOP_SLOPE * CFG.bus.period)
DEVICE_TYPES = {1: 0x00020192, 2: 0x00020192, 3: 0x00020192, 4: 0x00040191}   # CiA 402 drive, CiA 401 I/O


@pytest.mark.slow
@pytest.mark.timing                 # its premise is a frame rate the emulated VM cannot produce
def test_storm_at_the_master(tmp_path, monkeypatch):
    ch = rig.fresh_channel()
    monkeypatch.setattr(rig, "EMBEDDED_CHANNEL", ch)
    agent = rig.BusAgent(ch)
    sessions = []
    hook_session(monkeypatch, setup=sessions.append)
    report: dict = {}

    def storm() -> None:
        bus = agent.bus
        frames = rig.storm_frames(random.Random(20240), CFG)
        while agent.syncs < 200:                       # the loop is running
            time.sleep(0.01)
        t0 = time.monotonic()
        s0 = agent.syncs
        sent = 0
        while (now := time.monotonic()) - t0 < SECONDS:
            # RATE, and PER_SYNC for every SYNC so far however fast the lockstep loop runs on this machine
            due = max(int((now - t0) * RATE * 1.05), PER_SYNC * (agent.syncs - s0 + 1)) - sent
            for _ in range(max(due, 0)):
                bus.send(next(frames))
                sent += 1
            time.sleep(0.002)
        report["rate"] = sent / (time.monotonic() - t0)
        report["sent"] = sent
        report["syncs"] = agent.syncs - s0
        net = canopen.Network()
        net.connect(interface="virtual", channel=ch)
        try:
            for n in DEVICE_TYPES:
                node = net.add_node(n, canopen.ObjectDictionary())
                report[n] = int.from_bytes(node.sdo.upload(0x1000, 0), "little")
        finally:
            net.disconnect()
            os.kill(os.getpid(), signal.SIGINT)

    t = threading.Thread(target=storm, daemon=True)
    t.start()
    d = tmp_path / "r"
    rc, s, err = run_cli(d, "--duration", "300")
    t.join(60)
    agent.close()
    print(f"run: rc {rc}, {s.get('cycles')} cycles, stopped by {s.get('stopped_by')!r}")
    print(f"storm: {report.get('sent')} frames at {report.get('rate', 0):.0f} frames/s; run: {s['cycles']} cycles, "
          f"stopped by {s['stopped_by']!r}, {s['malformed_frames']} malformed frames on feedback COB-IDs, "
          f"{s['held_cycles']} held cycles")
    # the premise, against the loop's own pace in the same run (a loaded machine sends fewer frames a second,
    # and runs fewer cycles): a storm of several junk frames in every cycle of the loop, for SECONDS
    assert report["syncs"] > 0 and report["sent"] / report["syncs"] >= 5, report
    assert {n: report[n] for n in DEVICE_TYPES} == DEVICE_TYPES          # every node answers SDO
    # still running at the end of the storm (stopped by the SIGINT after it), or stopped with a reason
    assert rc == 130 and s["stopped_by"] == "SIGINT" or rc == 1 and s["faults"][0]["source"] == "master", s
    assert s["malformed_frames"] > 0                                     # the storm did reach the feedback IDs
    msgs = read_trace(d)
    st = rig.stop_trace(msgs, STEP)
    assert st.torques_after == {0} and all(v == "SWITCH ON DISABLED" for v in st.last_states.values())
    counters = sessions[0].plant.counters()
    assert counters.callback_errors == 0 and counters.receive_errors == 0
    # no torque applied that was not commanded
    rows = list(csv.DictReader(open(d / "cycles.csv")))
    assert len(rows) == s["cycles"] > 100            # cycles under the storm: as many as the machine ran
    for j, drive in enumerate(CFG.drives, start=1):
        q = joint_scaling(drive).nm_per_permille
        # row k's applied torque is the command of row k - 1 (row 0's is the start-up's holding torque)
        cmd = np.array([float(r[f"tau{j}"]) for r in rows[:-1]])
        applied = np.array([float(r[f"tau{j}_plant"]) if r[f"tau{j}_plant"] else np.nan for r in rows[1:]])
        ok = np.isfinite(applied)
        assert ok.mean() > 0.95
        err = np.abs(applied[ok] - cmd[ok])
        assert err.max() <= q / 2 + 1e-9, (j, err.max(), q)
