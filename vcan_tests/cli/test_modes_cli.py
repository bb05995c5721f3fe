"""``fivebar-hil modes``: JSON and table against the library, the plot file, bad input."""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from fivebar_hil.cli import main
from fivebar_hil.config import load_config
from fivebar_hil.model.beam import clamped_free_modes, clamped_free_roots, pinned_free_roots
from fivebar_hil.model.single_link import exact_frequencies_hz, natural_frequencies_hz

CFG = load_config("single_link")
B = CFG.beam


def run_cli(capsys: pytest.CaptureFixture, *args: str) -> tuple[int, str, str]:
    try:
        rc = main(["modes", *args])
    except SystemExit as e:          # argparse's own errors
        rc = e.code
    out, err = capsys.readouterr()
    return rc, out, err


def run_json(capsys: pytest.CaptureFixture, *args: str) -> dict:
    rc, out, err = run_cli(capsys, "--json", *args)
    assert rc == 0, err
    return json.loads(out)


def test_json_matches_the_library(capsys):
    res = run_json(capsys, "--hub-inertia", "0.001", "0.01", "0.1", "--modes", "5")
    for key in ("modes", "hub_inertia", "model_hz", "exact_hz", "clamped_free_hz", "pinned_free_hz"):
        assert key in res
    assert res["modes"] == 5 and res["hub_inertia"] == [0.001, 0.01, 0.1]
    m = clamped_free_modes(B.length, B.ei, B.rho, 5)
    for ih, model, exact in zip(res["hub_inertia"], res["model_hz"], res["exact_hz"]):
        assert len(model) == 5 and len(exact) == 5
        assert np.all(np.diff(model) > 0)
        np.testing.assert_allclose(model, natural_frequencies_hz(m, ih), rtol=1e-12)
        np.testing.assert_allclose(exact, exact_frequencies_hz(B.length, B.ei, B.rho, ih, 5), rtol=1e-12)
        assert np.all(np.array(model) >= np.array(exact) * (1 - 1e-12))
    w0 = math.sqrt(B.ei / (B.rho * B.length ** 4)) / (2 * math.pi)
    np.testing.assert_allclose(res["clamped_free_hz"], clamped_free_roots(5) ** 2 * w0, rtol=1e-12)
    np.testing.assert_allclose(res["pinned_free_hz"], pinned_free_roots(5) ** 2 * w0, rtol=1e-12)
    assert "paper_hz" not in res


def test_defaults_come_from_the_config(capsys):
    res = run_json(capsys)
    assert res["hub_inertia"] == [CFG.joints[0].hub_inertia]
    assert res["modes"] == B.n_modes
    five = load_config("fivebar")
    res5 = run_json(capsys, "--config", "fivebar")
    assert res5["hub_inertia"] == [five.joints[0].hub_inertia]
    fb = five.beam                   # the 5-bar's strip carries a tip body
    assert res5["beam"]["payload_mass"] == fb.payload_mass > 0
    ref = clamped_free_modes(fb.length, fb.ei, fb.rho, fb.n_modes, fb.payload_mass, fb.payload_inertia)
    np.testing.assert_allclose(res5["clamped_free_hz"], ref.frequencies_hz, rtol=1e-12)


def test_flags_override_the_beam(capsys, tmp_path):
    res = run_json(capsys, "--length", "0.3", "--ei", "1.5", "--rho", "0.2", "--modes", "2")
    w0 = math.sqrt(1.5 / (0.2 * 0.3 ** 4)) / (2 * math.pi)
    np.testing.assert_allclose(res["clamped_free_hz"], clamped_free_roots(2) ** 2 * w0, rtol=1e-12)
    # a file with base = "single_link" overriding the strip length
    f = tmp_path / "robot.toml"
    f.write_text('base = "single_link"\n[beam]\nlength = 0.25\n')
    res = run_json(capsys, "--config", str(f))
    w0 = math.sqrt(B.ei / (B.rho * 0.25 ** 4)) / (2 * math.pi)
    np.testing.assert_allclose(res["clamped_free_hz"][0], clamped_free_roots(1)[0] ** 2 * w0, rtol=1e-12)


def test_payload_paper_form_and_sweep(capsys):
    res = run_json(capsys, "--payload-mass", "0.1", "--payload-inertia", "1e-4", "--paper-form",
                   "--sweep", "1e-4", "1", "5", "--modes", "4")
    np.testing.assert_allclose(res["hub_inertia"], np.logspace(-4, 0, 5), rtol=1e-12)
    m = clamped_free_modes(B.length, B.ei, B.rho, 4, 0.1, 1e-4)
    for ih, model, exact, paper in zip(res["hub_inertia"], res["model_hz"], res["exact_hz"], res["paper_hz"]):
        np.testing.assert_allclose(model, natural_frequencies_hz(m, ih), rtol=1e-12)
        np.testing.assert_allclose(paper, natural_frequencies_hz(m, ih, paper_form=True), rtol=1e-12)
        np.testing.assert_allclose(exact, exact_frequencies_hz(B.length, B.ei, B.rho, ih, 4, 0.1, 1e-4),
                                   rtol=1e-12)
    np.testing.assert_allclose(res["clamped_free_hz"], m.frequencies_hz, rtol=1e-12)
    assert res["inertia_about_root"] == pytest.approx(B.rho * B.length ** 3 / 3 + 0.1 * B.length ** 2 + 1e-4)


def test_table_shows_the_same_numbers(capsys):
    res = run_json(capsys, "--hub-inertia", "0.02", "--paper-form")
    rc, out, err = run_cli(capsys, "--hub-inertia", "0.02", "--paper-form")
    assert rc == 0 and err == ""
    for key in ("model_hz", "exact_hz", "paper_hz"):
        for f in res[key][0]:
            assert f"{f:.4f}" in out
    assert "clamped-free" in out and "pinned-free" in out


def test_plot_writes_a_png(capsys, tmp_path):
    png = tmp_path / "fig6.png"
    rc, out, err = run_cli(capsys, "--plot", str(png), "--paper-form", "--modes", "4")
    assert rc == 0, err
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    assert width > 600 and height > 600
    assert str(png) in out
    # several given inertias are plotted as they are; JSON output stays one object
    png2 = tmp_path / "given.png"
    res = run_json(capsys, "--plot", str(png2), "--hub-inertia", "0.001", "0.01", "0.1")
    assert png2.read_bytes()[:4] == b"\x89PNG" and len(res["hub_inertia"]) == 3


@pytest.mark.parametrize("args, word", [
    (["--length", "-0.5"], "--length"),
    (["--ei", "0"], "--ei"),
    (["--rho", "inf"], "--rho"),
    (["--modes", "0"], "--modes"),
    (["--modes", "41"], "--modes"),
    (["--modes", "three"], "--modes"),
    (["--hub-inertia", "-1"], "--hub-inertia"),
    (["--hub-inertia", "0", "--paper-form"], "--paper-form"),
    (["--payload-mass", "-0.1"], "--payload-mass"),
    (["--sweep", "1", "0.1", "4"], "--sweep"),
    (["--sweep", "1e-3", "1", "x"], "--sweep"),
    (["--sweep", "1e-3", "1", "4", "--hub-inertia", "0.1"], "--sweep"),
    (["--config", "/nonexistent/robot.toml"], "/nonexistent/robot.toml"),
    (["--plot", "/nonexistent-dir/fig.png"], "/nonexistent-dir"),
    (["--plot", "fig.jpg"], "png"),
])
def test_bad_input_is_one_line_and_exit_2(capsys, args, word):
    rc, out, err = run_cli(capsys, *args)
    assert rc == 2
    assert out == ""
    assert len(err.strip().splitlines()) == 1 and word in err
    assert "Traceback" not in err


def test_unreadable_and_invalid_config_files(capsys, tmp_path):
    rc, out, err = run_cli(capsys, "--config", str(tmp_path))          # a directory
    assert rc == 2 and out == "" and len(err.strip().splitlines()) == 1 and str(tmp_path) in err
    bad = tmp_path / "bad.toml"
    bad.write_text('base = "single_link"\n[beam]\nlength = -3\n')
    rc, out, err = run_cli(capsys, "--config", str(bad))
    assert rc == 2 and out == "" and "length" in err and len(err.strip().splitlines()) == 1


def test_installed_command_reports_without_traceback(tmp_path):
    p = subprocess.run([sys.executable, "-m", "fivebar_hil.cli", "modes", "--length", "-1"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr.strip().splitlines() == ["fivebar-hil modes: error: --length -1.0: must be a finite number > 0"]
