"""The LQI (``--controller lqi``) designed on the simplified model, closed around the FULL model, over the workspace.

The adaptive default controller's analysis: ``test_stability_adaptive.py``.

The workspace the default limits allow keeps link 4 at least delta = 15 degrees from
vertical (q3 >= pi/2 + 15 deg), the paper's condition for dropping M12, M13.
"""
import math

import pytest

from controllers.trajectory import named_trajectory
from fivebar_hil.analysis.stability import closed_loop_radius, sweep
from fivebar_hil.config import load_config
from fivebar_hil.control.design import design_loop
from fivebar_hil.control.host import build_host

DELTA = math.radians(15)


@pytest.fixture(scope="module")
def setup():
    cfg = load_config()
    design = design_loop(cfg)
    return cfg, design, build_host(cfg, design, named_trajectory("hold", cfg), "lqi")


def test_default_workspace_keeps_delta_from_vertical(setup):
    cfg = setup[0]
    assert cfg.joints[2].position_min >= math.pi / 2 + DELTA - 1e-3
    assert cfg.joints[2].position_max <= 3 * math.pi / 2 - DELTA


def test_linearised_full_model_stable_over_workspace(setup):
    pts = sweep(*setup, n2=7, n3=7)
    assert len(pts) == 49
    worst = max(p.radius for p in pts)
    assert worst < 1.0, [p for p in pts if p.radius >= 1.0]


def test_radius_detects_instability(setup):
    """The analysis is not vacuous: reversing the LQR's modal gains destabilises the loop."""
    cfg, design, mgr = setup
    q2, q3 = 0.75, 2.4
    good = closed_loop_radius(cfg, design, mgr, q2, q3).radius
    tables = mgr.controller.setup.joint1.blend.extra["k"].table     # the LQI's gains over the grid
    saved = tables.copy()
    try:
        tables[..., 1:design.modes.n_modes + 1] *= -3.0
        mgr.blend.add({})                                            # the blend taken anew from the tables
        bad = closed_loop_radius(cfg, design, mgr, q2, q3).radius
    finally:
        tables[...] = saved
        mgr.blend.add({})
    assert good < 1.0 < bad


@pytest.mark.parametrize("q2, q3", [(0.25, 1.9), (0.25, 2.85), (1.25, 1.9), (1.25, 2.85)])
def test_full_nonlinear_plant_damped_at_workspace_corners(tmp_path, capsys, q2, q3):
    """Closed loop on the embedded plant (full model) at the corners: a fast joint-1 step is damped out."""
    import json

    from fivebar_hil.cli import main

    f = tmp_path / "corner.toml"
    f.write_text(f'base = "fivebar"\n[[joints]]\ninitial_position = 0.0\n[[joints]]\ninitial_position = {q2}\n'
                 f'[[joints]]\ninitial_position = {q3}\n')
    rc = main(["run", "--config", str(f), "--trajectory", "step-q1", "--json", "--no-plots", "--controller", "lqi",
               "--log-dir", str(tmp_path / "run")])
    s = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 0 and s["stopped_by"] == "completed"
    assert s["peak_vibration_m"] > 2e-4
    assert s["residual_vibration_rms_m"] < 0.05 * s["peak_vibration_m"], s
