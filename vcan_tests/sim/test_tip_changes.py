"""A part gripped and released: the tip body changes in the plant, as data, on the CAN plant and the bus-less path.

``run --pick-mass`` and ``run --event payload:...`` change the embedded plant's tip mass at a time; the
controller is not told.  The two paths make the same change at the same step (value for value), the plant's
physics shows it (the arm holds more), and every bad spec or combination is a one-line error naming it.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from test_sim import _can_run, _compare, _config

from fivebar_hil.cli import main
from fivebar_hil.config import load_config
from fivebar_hil.errors import UserError
from fivebar_hil.plant.events import TipChange, TipSchedule, parse_event
from fivebar_hil.plant.physics import make_mechanics
from fivebar_hil.runners.sim import simulate


def test_a_picked_part_same_on_the_can_path(tmp_path) -> None:
    session, res, summary = _can_run(tmp_path, seed=4, pick_mass=0.3, duration=2.0)
    assert res.stopped_by == "completed"
    sim = simulate(_config(tmp_path), seed=4, pick_mass=0.3, duration=2.0)
    _compare(session, summary, sim)
    # the part was gripped when the loop's first cycle began (after the start-up's SYNCs) and released at the
    # end of the first move (1 s later); the run record says so
    rec = json.loads((tmp_path / "run" / "run.json").read_text())
    start = rec["loop_start_sync"] / rec["rate_hz"]
    assert [(c["source"], c["mass"]) for c in rec["tip_changes"]] == [("pick", 0.35), ("place", 0.05)]
    assert [c["t"] for c in rec["tip_changes"]] == pytest.approx([start, start + 1.0])
    assert session.plant.tip_changes_applied()[0]["t"] == pytest.approx(start)
    # and it changed the run: without the part the record differs
    plain = simulate(_config(tmp_path), seed=4, duration=2.0)
    assert not np.array_equal(plain.column("tau2"), sim.column("tau2"))


def test_an_event_changes_what_the_arm_holds() -> None:
    """0.3 kg more at the tip from t = 0.4 s: joint 3 then holds its gravity torque, h4 |cos q3| g per kg."""
    cfg = load_config()
    before = simulate(cfg, trajectory="hold", duration=1.0, damping=False)
    after = simulate(cfg, trajectory="hold", duration=1.0, damping=False, events=["payload:mass=0.35:at=0.4"])
    t = after.column("t")
    early, late = t < 0.35, t > 0.8
    np.testing.assert_array_equal(after.column("tau3")[early], before.column("tau3")[early])
    extra = (after.column("tau3")[late] - before.column("tau3")[late]).mean()
    q3 = cfg.joints[2].initial_position
    assert extra == pytest.approx(0.3 * cfg.gravity * cfg.beam.length * abs(math.cos(q3)), rel=0.05)


def test_the_schedule_applies_each_change_at_the_first_step_at_or_after_its_time() -> None:
    mech = make_mechanics(load_config())
    tips = TipSchedule([TipChange(0.004, 0.2), TipChange(0.0041, 0.25, 1e-5, "second")])
    p = 0.002
    for k in range(4):
        mech = tips.apply(mech)
        mech.advance(0.0, 0.0, 0.0, p)
        if k < 2:
            assert mech.cfg.beam.payload_mass == 0.05 and not tips.applied
    assert [c["t"] for c in tips.applied] == pytest.approx([0.004, 0.006])
    assert mech.cfg.beam.payload_mass == 0.25 and mech.cfg.beam.payload_inertia == 1e-5
    assert mech.t == pytest.approx(4 * p)


@pytest.mark.parametrize("spec, words", [
    ("payload:mass=0.3", "at required"),
    ("payload:at=1", "mass required"),
    ("payload:mass=-1:at=1", "mass='-1' must be a finite number >= 0"),
    ("payload:mass=x:at=1", "mass='x' is not a number"),
    ("payload:mass=0.1:at=1:colour=red", "unknown key 'colour'"),
    ("payload:mass=0.1:mass=0.2:at=1", "mass given twice"),
    ("payload:mass=0.1:at=nan", "at='nan' must be a finite number"),
    ("tip:mass=0.1:at=1", "unknown kind 'tip'"),
    ("payload:mass", "'mass' is not key=value"),
])
def test_a_bad_event_spec_is_one_line_naming_it(spec, words) -> None:
    with pytest.raises(UserError) as e:
        parse_event(spec)
    assert str(e.value).startswith(f"--event {spec!r}: ") and words in str(e.value)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("argv, words", [
    (["--pick-mass", "0.2", "--trajectory", "step-q1"], "--pick-mass goes with the pick-and-place trajectory"),
    (["--pick-mass", "-0.2"], "--pick-mass"),
    (["--config", "single_link", "--event", "payload:mass=0.1:at=0.5"], "the tip body changes on the 5-bar only"),
    (["--event", "payload:mass=0.1"], "at required"),
    (["-i", "virtual", "-c", "nowhere", "--event", "payload:mass=0.1:at=0.5"],
     "--event works on the embedded plant only"),
    (["-i", "virtual", "-c", "nowhere", "--pick-mass", "0.1"], "--pick-mass works on the embedded plant only"),
])
def test_run_refuses_bad_tip_changes_in_one_line(tmp_path, capsys, argv, words) -> None:
    rc = main(["run", "--no-plots", "--log-dir", str(tmp_path / "run"), *argv])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert words in err and "Traceback" not in err
    assert not (tmp_path / "run" / "cycles.csv").exists()


def test_the_plant_command_takes_events(tmp_path, capsys) -> None:
    rc = main(["plant", "-i", "virtual", "-c", "x", "--event", "payload:mass=0.1:colour=1:at=2"])
    err = capsys.readouterr().err
    assert rc == 2 and "unknown key 'colour'" in err and "Traceback" not in err
