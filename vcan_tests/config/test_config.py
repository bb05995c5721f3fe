"""Robot descriptions: the packaged ones load and are consistent; bad files give one-line errors."""
import subprocess
import sys

import pytest

from fivebar_hil.config import ConfigError, load_config


def test_default_fivebar_numbers():
    c = load_config()
    assert c.kind == "fivebar" and c.n_joints == 3
    # aluminium strip 0.5 m x 50 mm x 2 mm bending about its vertical axis
    assert c.beam.ei == pytest.approx(70e9 * 0.05 * 0.002 ** 3 / 12)
    assert c.beam.rho == pytest.approx(2700 * 0.05 * 0.002)
    assert [d.node_id for d in c.drives] == [1, 2, 3] and c.gauge.node_id == 4
    assert c.bus.period == pytest.approx(1 / 500)


def test_single_link_loads():
    c = load_config("single_link")
    assert c.kind == "single_link" and c.n_joints == 1 and len(c.drives) == 1


def _write(tmp_path, text):
    p = tmp_path / "robot.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("text, needle", [
    ('base = "fivebar"\n[beam]\nlength = -0.5\n', "[beam] length = -0.5: must be > 0 (m)"),
    ('base = "fivebar"\n[beam]\nlenght = 0.5\n', "unknown key 'lenght'"),
    ('base = "fivebar"\n[bus]\nrate_hz = "fast"\n', "[bus] rate_hz = 'fast': must be a number (Hz)"),
    ('base = "fivebar"\n[beam]\nn_modes = 2.5\n', "must be a whole number"),
    ('base = "fivebar"\n[gauge]\nbridge_arms = 3\n', "must be one of 1, 2, 4"),
    ('base = "fivebar"\nkind = "sixbar"\n', "kind = 'sixbar': must be one of"),
    ('base = "fivebar"\n[[drives]]\nnode_id = 4\n', "must be distinct"),
    ('base = "nonsense"\n', "base = 'nonsense'"),
    ('base = "fivebar"\n[beam\n', "not valid TOML"),
    ('base = "fivebar"\n[bus]\nshared_rpdo = 1\n', "must be true or false"),
    ('base = "fivebar"\n[[links]]\nlength = 0.25\n', "a parallelogram needs"),
    ('base = "fivebar"\n[bus]\nrate_hz = 2000\nsync_window_us = 800\n', "must not exceed the cycle period"),
])
def test_bad_config_one_line(tmp_path, text, needle):
    p = _write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert needle in msg and str(p) in msg and "\n" not in msg


def test_override_keeps_the_rest(tmp_path):
    p = _write(tmp_path, 'base = "fivebar"\n[beam]\nlength = 0.4\n[bus]\nrate_hz = 250\n')
    c = load_config(p)
    assert c.beam.length == 0.4 and c.bus.rate_hz == 250 and c.beam.thickness == 0.002
    assert c.links == load_config().links


def test_missing_file_message():
    with pytest.raises(ConfigError, match="config file not found"):
        load_config("/nonexistent/robot.toml")


def test_cli_reports_bad_config_without_traceback(tmp_path):
    p = _write(tmp_path, 'base = "fivebar"\n[beam]\nlength = 0\n')
    r = subprocess.run([sys.executable, "-m", "fivebar_hil.cli", "modes", "--config", str(p)],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert "[beam] length = 0" in r.stderr
