"""Acceptance: an independent canopen master drives the plant running as its own process.

On the default (``virtual``) interface there is no bus between processes here, so the
master script and the plant it starts run inside a private network namespace (only
loopback) on python-can's ``udp_multicast`` interface.  With ``--can-interface socketcan``
the same script runs directly on that interface (e.g. vcan0).
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from fivebar_hil.config import load_config

HERE = os.path.dirname(os.path.abspath(__file__))
SCRIPT = os.path.join(HERE, "acceptance_master.py")
GROUP = "239.74.163.2"
CFG = load_config("fivebar")


def _namespace_problem() -> str | None:
    if sys.platform != "linux":
        return "network namespaces need Linux"
    for tool in ("unshare", "ip"):
        if shutil.which(tool) is None:
            return f"'{tool}' is not installed"
    try:
        r = subprocess.run(["unshare", "-n", "true"], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"unshare -n failed: {e}"
    if r.returncode != 0:
        return f"unshare -n is not permitted here: {r.stderr.strip() or r.returncode}"
    return None


def run_script(can_interface: str, can_channel: str, cross_process: bool) -> dict:
    py = [sys.executable, SCRIPT, "--spawn-plant"]
    if cross_process:
        cmd = py + ["--interface", can_interface, "--channel", can_channel]
    else:
        problem = _namespace_problem()
        if problem:
            pytest.skip(f"no cross-process bus: {problem}")
        inner = " ".join(py + ["--interface", "udp_multicast", "--channel", GROUP])
        cmd = ["unshare", "-n", "sh", "-c", f"ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec {inner}"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=HERE)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["errors"] == [], out.get("traceback")
    return out


def test_independent_master_drives_the_plant_across_processes(can_interface, can_channel, cross_process):
    out = run_script(can_interface, can_channel, cross_process)
    assert out["bootups"] == [1, 2, 3, 4]
    devices = {int(k): v for k, v in out["devices"].items()}
    for n in (1, 2, 3):
        d = devices[n]
        assert d["device_type"] == 0x00020192
        assert d["identity"][0] == 0x00000FB5 and d["identity"][3] == n
        assert d["supported_modes"] >> 9 & 1
        assert d["mode_display"] == 10 and d["sync_window"] == 0
        rp1, rp2 = d["rpdo"]
        assert (rp1["cob_id"], rp1["transmission_type"], rp1["mapping"]) == (0x200 + n, 1, [0x60400010, 0x60710010])
        assert rp2["cob_id"] & 0x80000000                       # RPDO2 not in use by default
        tp1, tp2 = d["tpdo"]
        assert (tp1["cob_id"], tp1["transmission_type"]) == (0x180 + n, 1)
        assert tp1["mapping"] == [0x60410010, 0x60640020, 0x60770010]
        assert (tp2["cob_id"], tp2["transmission_type"], tp2["mapping"]) == (0x280 + n, 1, [0x606C0020])
        assert out["enable"][str(n)] == ["READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED"]
        assert out["shutdown"][str(n)] == "READY TO SWITCH ON"
    g = devices[4]
    assert g["device_type"] == 0x00040191 and g["identity"][3] == 4
    assert g["tpdo"] == [{"cob_id": 0x184, "transmission_type": 1, "mapping": [0x64010110]}]
    assert out["torque_actual"] == 300
    pos = np.array(out["joint1"]["position"])
    vel = np.array(out["joint1"]["velocity"])
    # +30 % torque from rest: the joint speeds up and turns forward (later the strip's swing takes momentum)
    assert vel[0] == 0 and np.all(np.diff(vel[:15]) > 0)
    assert np.all(np.diff(pos[1:]) > 0)
    rad = 2 * np.pi / (CFG.drives[0].encoder_increments * CFG.drives[0].gear_ratio)
    assert (pos[-1] - pos[0]) * rad > 0.05
    plant = out["plant"]
    assert plant["returncode"] == 0
    assert any(": stopped:" in ln and "callback_errors=0" in ln for ln in plant["stderr"])
