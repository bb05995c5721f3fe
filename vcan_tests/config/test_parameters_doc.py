"""docs/parameters.md documents every key of a robot description, in its table, and its example loads."""
from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest

from fivebar_hil import config as c

ROOT = Path(__file__).resolve().parents[2]
DOC = (ROOT / "docs" / "parameters.md").read_text()
SECTIONS = {"Top level": c.RobotConfig, "`[beam]`": c.BeamParams, "`[[links]]`": c.LinkParams,
            "`[[joints]]`": c.JointParams, "`[[drives]]`": c.DriveParams, "`[gauge]`": c.GaugeParams,
            "`[bus]`": c.BusParams}


def section(title: str) -> str:
    m = re.search(r"^### " + re.escape(title) + r".*?(?=^### |^## |\Z)", DOC, re.S | re.M)
    assert m, f"docs/parameters.md has no section '### {title}'"
    return m.group(0)


@pytest.mark.parametrize("title", SECTIONS)
def test_every_key_is_documented_in_its_table(title):
    text = section(title)
    keys = [f.name for f in dataclasses.fields(SECTIONS[title]) if f.metadata]
    missing = [k for k in keys if f"| `{k}` |" not in text]
    assert not missing, f"{title}: keys not documented: {missing}"
    unknown = [k for k in re.findall(r"^\| `(\w+)` \|", text, re.M) if k not in keys]
    assert not unknown, f"{title}: documented keys that do not exist: {unknown}"


def test_the_example_drive_of_another_make_loads(tmp_path):
    toml = re.search(r"```toml\n(.*?)```", DOC, re.S).group(1)
    (tmp_path / "ax200.eds").write_bytes((ROOT / "vcan_tests" / "drivers" / "vendor_drive.eds").read_bytes())
    (tmp_path / "robot.toml").write_text(toml)
    cfg = c.load_config(tmp_path / "robot.toml")
    d = cfg.drives[0]
    assert (d.vendor_id, d.product_code, d.mapping, d.rated_torque) == (0xACED, 0x00A20200, "write", 0.3)
    assert d.eds == str((tmp_path / "ax200.eds").resolve())
