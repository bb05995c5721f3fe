"""A gauge node of another make from the TOML alone: CiA 404 profile, its process value object, 32-bit or REAL32
values, their unit and scale turned into strain by the master."""
from __future__ import annotations

import struct

import pytest

from drivers.objects import MapEntry, PdoSpec, value_entry
from drivers.pdo_codec import PdoCodec
from fivebar_hil.config import ConfigError, load_config
from fivebar_hil.devices import master_setup


def _cfg(tmp_path, gauge: str):
    p = tmp_path / "robot.toml"
    p.write_text(f'base = "fivebar"\n[gauge]\n{gauge}\n')
    return load_config(p)


def test_cia404_real32_in_mv_per_v(tmp_path):
    cfg = _cfg(tmp_path, 'profile = 404\nvalue_type = "REAL32"\nunit = "mV/V"\nscale = 0.5\nfull_scale = 2.0')
    g = master_setup(cfg).gauge
    assert (g.profile, g.value, g.value_type) == (404, (0x7130, 1), "REAL32")
    # 1 mV/V of a half bridge (2 arms) with k = 2: strain = 4 * 1e-3 / (2 * 2) = 1e-3; scale 0.5
    assert g.scaling.strain_to_si(1.0) == pytest.approx(0.5e-3, rel=1e-12)
    assert not g.scaling.is_saturated(1.99) and g.scaling.is_saturated(-2.0)
    (tpdo,) = g.layout()
    assert tpdo.entries == (MapEntry(0x7130, 1, 32, True, True),)
    codec = PdoCodec.compile(tpdo)
    assert codec.decode(struct.pack("<f", 1.25)) == (1.25,)


def test_cia401_int32_counts_and_microstrain(tmp_path):
    cfg = _cfg(tmp_path, 'value_type = "INTEGER32"\nvalue_index = 0x6402\nunit = "microstrain"')
    g = master_setup(cfg).gauge
    assert (g.profile, g.value) == (401, (0x6402, 1))
    assert g.scaling.strain_to_si(250) == pytest.approx(250e-6, rel=1e-12)
    assert not g.scaling.is_saturated(10**9)          # full_scale 0: never saturated
    codec = PdoCodec.compile(PdoSpec("tpdo1", 0x184, 1, (value_entry(0x6402, 1, "INTEGER32"),)))
    assert codec.decode(struct.pack("<i", -70000)) == (-70000,)


def test_default_gauge_unchanged(tmp_path):
    g = master_setup(load_config("fivebar")).gauge
    assert (g.profile, g.value, g.value_type) == (401, (0x6401, 1), "INTEGER16")
    assert g.scaling.is_saturated(32767) and not g.scaling.is_saturated(32766)


@pytest.mark.parametrize("line, key", [('profile = 402', "profile"), ('value_type = "REAL64"', "value_type"),
                                       ('unit = "V"', "unit"), ("scale = 0", "scale")])
def test_bad_gauge_keys_are_one_line_errors(tmp_path, line, key):
    with pytest.raises(ConfigError, match=key):
        _cfg(tmp_path, line)
