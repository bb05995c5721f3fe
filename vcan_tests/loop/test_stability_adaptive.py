"""The adaptive default controller closed around the linearised full model (fivebar_hil.analysis.stability).

At the limit its estimates converge to (the plant's payload and stiffness scale), over the workspace, at the
corners of the payload x EI box; the analysis is not vacuous (a sign flip of the modal gains destabilises it),
and estimates off by a few per cent in stiffness and grams in payload keep it stable.
"""
import numpy as np
import pytest

from controllers.trajectory import named_trajectory
from fivebar_hil.analysis.stability import adaptive_closed_loop, adaptive_radius, closed_loop_radius
from fivebar_hil.config import load_config
from fivebar_hil.control.design import design_loop
from fivebar_hil.control.host import build_host
from fivebar_hil.runners.sweep import plant_for


@pytest.fixture(scope="module")
def setup():
    cfg = load_config()
    design = design_loop(cfg)
    return cfg, design, build_host(cfg, design, named_trajectory("hold", cfg))


@pytest.mark.parametrize("payload, ei", [(0.0, 0.7), (0.0, 1.3), (0.5, 0.7), (0.5, 1.3), (0.05, 1.0)])
def test_stable_over_the_workspace_at_the_corners_of_the_box(setup, payload, ei):
    cfg, design, host = setup
    plant = plant_for(cfg, {"payload_mass": payload, "ei_scale": ei})
    radii = [closed_loop_radius(plant, design, host, float(a), float(b)).radius
             for a in np.linspace(0.2, 1.3, 4) for b in np.linspace(1.85, 2.9, 4)]
    assert max(radii) < 1.0


@pytest.mark.parametrize("dp, ds", [(0.005, 0.0), (-0.005, 0.0), (0.0, 0.03), (0.0, -0.03)])
def test_stable_with_estimates_a_little_off(setup, dp, ds):
    cfg, design, host = setup
    plant = plant_for(cfg, {"payload_mass": 0.05, "ei_scale": 1.0})
    r = adaptive_radius(plant, host, 0.75, 2.4, payload=0.05 + dp, stiffness=1.0 + ds)
    assert r.radius < 1.0


def test_radius_detects_instability(setup):
    cfg, design, host = setup
    plant = plant_for(cfg, {"payload_mass": 0.05})
    tables = host.controller.setup.joint1
    good = np.max(np.abs(np.linalg.eigvals(adaptive_closed_loop(plant, host, 0.75, 2.4, 0.05, 1.0))))
    cells = tables._bslab.stack
    saved = cells.copy()
    try:
        k = tables.design.bank.column("k").start
        cells[..., k + 1:k + 4] *= -3.0          # the gains on the modal coordinates, reversed
        tables._slab_point = None
        bad = np.max(np.abs(np.linalg.eigvals(adaptive_closed_loop(plant, host, 0.75, 2.4, 0.05, 1.0))))
    finally:
        cells[...] = saved
        tables._slab_point = None
    assert good < 1.0 < bad
