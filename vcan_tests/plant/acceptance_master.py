"""Acceptance run of the plant by an independent master: canopen + python-can only, plant in its own process.

    python acceptance_master.py --interface IFACE --channel CHANNEL [--spawn-plant] [--config NAME]

With ``--spawn-plant`` it starts ``fivebar-hil plant -i IFACE -c CHANNEL`` itself (and stops
it with SIGTERM at the end).  It then, over the bus only:

1. resets all nodes (NMT reset node) and waits for the boot-ups of nodes 1-4;
2. reads 0x1000, 0x1018 and (drives) 0x6502, and every PDO's COB-ID, transmission type
   and mapping by SDO, and loads the PDO maps from the devices (canopen ``PdoMap.read``);
3. writes 0x6060 = 10 and reads 0x6061 back, switches the sync window 0x1007 off (this
   master is not real-time); starts the nodes (NMT start);
4. enables each drive with controlwords 0x06, 0x07, 0x0F in its mapped RPDO, one SYNC
   each, and reads the statusword from its synchronous TPDO;
5. commands +30 % torque (300 per-mille) on joint 1 for a number of SYNCs, recording
   its position and velocity actual;
6. shuts the drives down (0x06) and reads the statusword.

It prints one JSON document on stdout (what it saw, and the plant's exit status and
summary line) and exits 0 when it could run through (the caller judges the results).
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
import traceback

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from canopen_master import DRIVE_EDS, GAUGE_EDS, HEARTBEAT, NMT_RESET_NODE, NMT_START, Master, plant_command, sw_state  # noqa: E402

DRIVES = (1, 2, 3)
GAUGE = 4
TORQUE_CYCLES = 40


class TpdoWatch:
    """Counts receptions of canopen ``PdoMap`` objects so a SYNC's TPDOs can be awaited without races."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.count: dict[int, int] = {}
        self.last: dict[int, dict[str, int]] = {}

    def attach(self, pdo_map) -> None:
        pdo_map.add_callback(self._on)

    def _on(self, pdo_map) -> None:
        with self.cond:
            self.count[pdo_map.cob_id] = self.count.get(pdo_map.cob_id, 0) + 1
            self.last[pdo_map.cob_id] = {v.name: v.raw for v in pdo_map.map}
            self.cond.notify_all()

    def snapshot(self) -> dict[int, int]:
        with self.cond:
            return dict(self.count)

    def wait(self, before: dict[int, int], cob_ids, timeout: float = 5.0) -> dict[int, dict[str, int]]:
        end = time.monotonic() + timeout
        with self.cond:
            while not all(self.count.get(c, 0) > before.get(c, 0) for c in cob_ids):
                left = end - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"no TPDO from {[hex(c) for c in cob_ids]} within {timeout} s")
                self.cond.wait(left)
            return {c: dict(self.last[c]) for c in cob_ids}


def pdo_config(node, comm: int, mapping: int) -> dict:
    cob = node.sdo[comm][1].raw
    n = node.sdo[mapping][0].raw
    return {"cob_id": cob, "transmission_type": node.sdo[comm][2].raw,
            "mapping": [node.sdo[mapping][k].raw for k in range(1, n + 1)]}


def start_plant(interface: str, channel: str, config: str) -> tuple[subprocess.Popen, list[str]]:
    cmd = plant_command() + ["plant", "-i", interface, "-c", channel, "--config", config]
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    lines: list[str] = []
    ready = threading.Event()

    def read() -> None:
        for line in proc.stderr:
            lines.append(line.rstrip("\n"))
            if ": ready:" in line:
                ready.set()
        ready.set()
    threading.Thread(target=read, daemon=True).start()
    if not ready.wait(60) or proc.poll() is not None:
        raise RuntimeError(f"plant did not become ready: {lines[-5:]}")
    return proc, lines


def run(args: argparse.Namespace) -> dict:
    out: dict = {"errors": []}
    m = Master(args.interface, args.channel)
    try:
        drives = {n: m.node(n, DRIVE_EDS) for n in DRIVES}
        gauge = m.node(GAUGE, GAUGE_EDS)
        # 1. boot-ups after an NMT reset
        frames = m.reset_and_wait_bootups(list(DRIVES) + [GAUGE], NMT_RESET_NODE, timeout=10)
        out["bootups"] = sorted({f.arbitration_id - HEARTBEAT for f in frames
                                 if HEARTBEAT < f.arbitration_id < HEARTBEAT + 0x80 and bytes(f.data) == b"\x00"})
        # 2. identification and PDO configuration by SDO
        devices = {}
        for n, node in list(drives.items()) + [(GAUGE, gauge)]:
            dev = {"device_type": node.sdo[0x1000].raw,
                   "identity": [node.sdo[0x1018][k].raw for k in (1, 2, 3, 4)]}
            if n in DRIVES:
                dev["supported_modes"] = node.sdo[0x6502].raw
                dev["rpdo"] = [pdo_config(node, 0x1400 + i, 0x1600 + i) for i in range(2)]
                dev["tpdo"] = [pdo_config(node, 0x1800 + i, 0x1A00 + i) for i in range(2)]
                node.sdo[0x6060].raw = 10
                dev["mode_display"] = node.sdo[0x6061].raw
                # this master is not a real-time controller (it runs the plant in lockstep, as fast as
                # Python goes): no sync window, so its RPDOs are never "late"
                node.sdo[0x1007].raw = 0
                dev["sync_window"] = node.sdo[0x1007].raw
            else:
                dev["tpdo"] = [pdo_config(node, 0x1800, 0x1A00)]
            devices[n] = dev
        out["devices"] = devices
        watch = TpdoWatch()
        for node in list(drives.values()) + [gauge]:
            node.tpdo.read()
            for pm in node.tpdo.values():
                if pm.enabled:
                    watch.attach(pm)
        for node in drives.values():
            node.rpdo.read()
        tpdo_ids = [pm.cob_id for node in list(drives.values()) + [gauge] for pm in node.tpdo.values() if pm.enabled]
        # 3. start
        m.nmt(NMT_START)

        def cycle(controlwords: dict[int, int], torques: dict[int, int]) -> dict[int, dict[str, int]]:
            for n, node in drives.items():
                rp = node.rpdo[1]
                rp["Controlword"].raw = controlwords[n]
                rp["Target torque"].raw = torques.get(n, 0)
                rp.transmit()
            before = watch.snapshot()
            m.network.sync.transmit()
            return watch.wait(before, tpdo_ids)

        def statusword(got, n):
            return got[drives[n].tpdo[1].cob_id]["Statusword"]

        # 4. enable every drive through its mapped RPDO, one SYNC per controlword
        out["enable"] = {n: [] for n in DRIVES}
        for cw in (0x06, 0x07, 0x0F):
            got = cycle({n: cw for n in DRIVES}, {})
            for n in DRIVES:
                out["enable"][n].append(sw_state(statusword(got, n)))
        # 5. +30 % torque on joint 1
        pos, vel = [], []
        tp1, tp2 = drives[1].tpdo[1].cob_id, drives[1].tpdo[2].cob_id
        for _ in range(TORQUE_CYCLES):
            got = cycle({n: 0x0F for n in DRIVES}, {1: 300})
            pos.append(got[tp1]["Position actual value"])
            vel.append(got[tp2]["Velocity actual value"])
            out.setdefault("torque_actual", got[tp1]["Torque actual value"])
        out["joint1"] = {"position": pos, "velocity": vel}
        # 6. shut down
        got = cycle({n: 0x06 for n in DRIVES}, {})
        out["shutdown"] = {n: sw_state(statusword(got, n)) for n in DRIVES}
    except Exception as e:  # noqa: BLE001 - reported in the JSON for the test to show
        out["errors"].append(f"{type(e).__name__}: {e}")
        out["traceback"] = traceback.format_exc()
    finally:
        m.close()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--interface", required=True)
    ap.add_argument("--channel", required=True)
    ap.add_argument("--config", default="fivebar")
    ap.add_argument("--spawn-plant", action="store_true")
    args = ap.parse_args()
    proc, lines = (None, [])
    if args.spawn_plant:
        proc, lines = start_plant(args.interface, args.channel, args.config)
    try:
        out = run(args)
    finally:
        if proc is not None:
            proc.send_signal(signal.SIGTERM)
            try:
                rc = proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                rc = proc.wait()
            time.sleep(0.1)
    if proc is not None:
        out["plant"] = {"returncode": rc, "stderr": lines[-3:]}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
