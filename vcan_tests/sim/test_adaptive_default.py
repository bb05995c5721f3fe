"""The default (adaptive) controller on a handful of bus-less plants: the corners of the payload x EI box,
a part picked up mid-cycle, and the nominal plant against the LQI it replaces.

Reduction = residual vibration with ``--no-damping`` over the default's, same plant and seed.  The bounds
are below the measured figures (docs/robustness.md) by a margin; what they check is the design's reach over
the box, not the last digit.
"""
import pytest

from fivebar_hil.config import load_config
from fivebar_hil.runners.sim import simulate
from fivebar_hil.runners.sweep import plant_for


@pytest.fixture(scope="module")
def cfg():
    return load_config()


def _reduction(cfg, params, seed=1, **kw):
    plant = plant_for(cfg, params)
    on = simulate(cfg, plant_config=plant, seed=seed, **kw)
    off = simulate(cfg, plant_config=plant, seed=seed, damping=False, **kw)
    assert on.summary["stopped_by"] == "completed", on.summary["stopped_by"]
    assert off.summary["stopped_by"] == "completed", off.summary["stopped_by"]
    return off.summary["residual_vibration_rms_m"] / on.summary["residual_vibration_rms_m"], on.summary


@pytest.mark.parametrize("payload, ei, bound", [(0.0, 0.7, 10.0), (0.0, 1.3, 6.0), (0.5, 0.7, 10.0), (0.5, 1.3, 10.0)])
def test_corners_of_the_box(cfg, payload, ei, bound):
    """The box's corners: >= 10x, except the lightest, stiffest strip (no payload, EI 1.3: measured 8.2x, the
    grid's smallest; the target there is >= 3x)."""
    red, _ = _reduction(cfg, {"payload_mass": payload, "ei_scale": ei})
    assert red >= bound


@pytest.mark.parametrize("pick, ei", [(0.1, 0.8), (0.3, 0.8), (0.3, 1.2)])
def test_part_picked_up_mid_cycle(cfg, pick, ei):
    """A part gripped at the start pose and released at the place pose, >= 10x each (the 3 x 3 pick grid's
    smallest: 0.1 kg at EI 0.8 measured 11.7x; 0.3 kg at EI 1.2, 13.8x, was 7.0x with the tip weighted 3 um)."""
    red, s = _reduction(cfg, {"ei_scale": ei}, pick_mass=pick)
    assert red >= 10.0


def test_nominal_plant_no_worse_than_the_lqi(cfg):
    red, s = _reduction(cfg, {}, seed=7)
    red_lqi, _ = _reduction(cfg, {}, seed=7, controller="lqi")
    assert red >= 12.8 and red >= red_lqi
    assert abs(s["final_error_rad"][0]) <= 2e-3
    assert s["tracking_rms_rad"][0] <= 10e-3


def test_payload_events_change_the_plant(cfg):
    """An event on the bus-less path changes the plant's tip mass: joints 2-3 then hold more (their torques)."""
    s0 = simulate(cfg, trajectory="hold", duration=1.0, damping=False)
    s1 = simulate(cfg, trajectory="hold", duration=1.0, damping=False, events=["payload:mass=0.35:inertia=2e-6:at=0.4"])
    t = s1.column("t")
    late = t > 0.8
    extra = (s1.column("tau3")[late] - s0.column("tau3")[late]).mean()
    # 0.3 kg more at the tip: its gravity torque on joint 3, h4 |cos q3| g per kg
    assert extra == pytest.approx(0.3 * 9.81 * 0.5 * abs(__import__("math").cos(2.356194)), rel=0.1)


@pytest.mark.parametrize("params", [{"friction_scale": 0.5}, {"friction_scale": 1.5},
                                    {"friction_scale": 1.5, "payload_mass": 0.01}])
def test_joint_friction_off_the_description(cfg, params):
    """Joint friction half or one and a half times the description's: the payload estimate is then off by grams
    during a move.  The tables hold the point the stiffness was identified at instead of following that error
    (the design it replaced, scheduled on the live estimates: 1.9x, 3.7x and 1.7x here, measured 11.0x, 14.5x,
    8.3x)."""
    red, _ = _reduction(cfg, params)
    assert red >= 5.0
