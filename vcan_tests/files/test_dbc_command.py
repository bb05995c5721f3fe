"""``fivebar-hil dbc``: the CAN database of a description's bus, its scales the drivers' own."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cantools
import pytest

from fivebar_hil.cli import main
from fivebar_hil.config import load_config
from fivebar_hil.devices import gauge_scaling, joint_scaling
from fivebar_hil.records.runrecord import default_layout

ROOT = Path(__file__).resolve().parents[2]


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


@pytest.mark.parametrize("config", ["fivebar", "fivebar_classic", "single_link"])
def test_the_dbc_has_every_pdo_of_the_layout_with_the_drivers_scales(config, tmp_path):
    out = tmp_path / "bus.dbc"
    assert main(["dbc", "--config", config, "-o", str(out)]) == 0
    db = cantools.database.load_file(str(out))
    cfg = load_config(config)
    layout = default_layout(cfg)
    by_id = {m.frame_id: m for m in db.messages}
    for j, d in enumerate(layout["drives"]):
        s = joint_scaling(cfg.drives[j])
        for p in d["tpdos"] + d["rpdos"]:
            m = by_id[p["cob_id"]]
            assert m.length == sum(e[2] for e in p["entries"]) // 8
        sig = {x.name: x for m in db.messages for x in m.signals}
        n = d["node_id"]
        assert sig[f"node{n}_position_actual"].scale == s.rad_per_increment
        assert sig[f"node{n}_velocity_actual"].scale == s.velocity_divisor * s.rad_per_increment
        assert sig[f"node{n}_target_torque"].scale == s.nm_per_permille
        assert sig[f"node{n}_position_actual"].is_signed and sig[f"node{n}_position_actual"].length == 32
        assert all(x.offset == 0 for x in sig.values())
        if cfg.bus.tpdo_layout == "classic":
            assert sig[f"node{n}_torque_actual"].scale == s.nm_per_permille
    g = layout["gauge"]["node_id"]
    strain = next(x for m in db.messages for x in m.signals if x.name == f"node{g}_strain")
    assert strain.scale == gauge_scaling(cfg.gauge).strain_per_count and strain.unit == "m/m"
    # a frame encodes and decodes as the drivers' codec does: 16384 * 10 increments are one joint turn
    n = layout["drives"][0]["node_id"]
    msg = next(m for m in db.messages if any(x.name == f"node{n}_position_actual" for x in m.signals))
    data = msg.encode({x.name: 0.0 for x in msg.signals} | {f"node{n}_position_actual": 1.0}, strict=False)
    raw = int.from_bytes(bytes(data)[msg.get_signal_by_name(f"node{n}_position_actual").start // 8:][:4],
                         "little", signed=True)
    assert raw == joint_scaling(cfg.drives[0]).position_to_device(1.0)


def test_the_dbc_goes_to_standard_output_and_a_bad_output_is_refused():
    r = subprocess.run([sys.executable, "-m", "fivebar_hil.cli", "dbc"], capture_output=True, text=True, env=_env(),
                       cwd=ROOT, timeout=120)
    assert r.returncode == 0 and 'BO_ 128 SYNC: 0 master' in r.stdout
    assert cantools.database.load_string(r.stdout, "dbc").get_message_by_name("NMT").frame_id == 0
    r = subprocess.run([sys.executable, "-m", "fivebar_hil.cli", "dbc", "-o", "/nonexistent-dir/x.dbc"],
                       capture_output=True, text=True, env=_env(), cwd=ROOT, timeout=120)
    assert r.returncode == 2
    assert r.stderr.strip() == "fivebar-hil dbc: error: -o /nonexistent-dir/x.dbc: no directory /nonexistent-dir"


def test_a_harness_process_imports_python_can_without_asammdf():
    """python-can imports asammdf (a second) when it is installed; the harness's processes do not pay for it."""
    code = "import fivebar_hil, can, sys; print('asammdf' in sys.modules); import asammdf; print('ok')"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=_env(), cwd=ROOT,
                       timeout=120)
    assert r.stdout.split() == ["False", "ok"], r.stderr
