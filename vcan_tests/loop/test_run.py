"""The closed loop end to end: `fivebar-hil run` on the embedded plant (CANopen over a virtual bus)."""
import csv
import json
from pathlib import Path

import can
import pytest

from fivebar_hil.cli import main


def _run(capsys, tmp_path, name, *extra):
    d = tmp_path / name
    rc = main(["run", "--log-dir", str(d), "--json", "--no-plots", *extra])
    out = capsys.readouterr().out.strip().splitlines()[-1]
    return rc, json.loads(out), d


@pytest.fixture(scope="module")
def acceptance(tmp_path_factory):
    """Default robot, default pick-and-place, same seed, with and without damping."""
    import contextlib
    import io

    base = tmp_path_factory.mktemp("acceptance")
    res = {}
    for label, extra in (("damped", []), ("undamped", ["--no-damping"])):
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            rc = main(["run", "--log-dir", str(base / label), "--json", "--seed", "7", *extra])
        assert rc == 0
        res[label] = json.loads(buf.getvalue().strip().splitlines()[-1])
    return res


def test_damping_reduces_residual_vibration_tenfold(acceptance):
    d, u = acceptance["damped"], acceptance["undamped"]
    assert d["damping"] is True and u["damping"] is False
    assert d["residual_vibration_rms_m"] * 10 <= u["residual_vibration_rms_m"], (d, u)


def _cycles(summary):
    with open(Path(summary["log_dir"]) / "cycles.csv") as f:
        return list(csv.DictReader(f))


def test_joint1_tracks_while_the_link_stays_still(acceptance):
    """Default move, seed 7: joint 1 ends within 2 mrad of its reference with and without damping, and stays
    within 10 mrad RMS with damping on (the residual vibration stays 10x below: the test above)."""
    d, u = acceptance["damped"], acceptance["undamped"]
    assert abs(d["final_error_rad"][0]) <= 2e-3, d["final_error_rad"]
    assert d["tracking_rms_rad"][0] <= 10e-3, d["tracking_rms_rad"]
    assert abs(u["final_error_rad"][0]) <= 2e-3, u["final_error_rad"]


def test_final_error_is_the_last_cycles_error(acceptance):
    for r in acceptance.values():
        last = _cycles(r)[-1]
        want = [float(last[f"q{j}"]) - float(last[f"q{j}_ref"]) for j in (1, 2, 3)]
        assert r["final_error_rad"] == pytest.approx(want, abs=1e-8)
        assert len(r["final_error_rad"]) == len(r["tracking_rms_rad"]) == 3


def test_no_torque_step_at_cycle_0_from_rest(acceptance):
    """The robot starts at rest on a move whose jerk steps at t = 0: the first torques are those of the move's
    start, not an impulse (before: 0.98 N*m on joint 1 at cycle 0, -0.05 at cycle 1)."""
    from fivebar_hil.config import load_config
    from fivebar_hil.model.rigid import RigidFiveBar

    cfg = load_config()
    g = RigidFiveBar(cfg).gravity(cfg.joints[1].initial_position, cfg.joints[2].initial_position)
    for r in acceptance.values():
        rows = _cycles(r)
        tau1 = [float(x["tau1"]) for x in rows[:20]]
        assert abs(tau1[0]) <= 0.2, tau1                                  # 2 % of the drive's 10 N*m
        assert abs(tau1[0]) <= max(abs(t) for t in tau1[1:]), tau1        # not an outlier: no impulse
        for j in (2, 3):                                                  # gravity holding, no kick
            assert float(rows[0][f"tau{j}"]) == pytest.approx(g[j - 1], abs=0.01)


def test_rigid_joints_track_within_5_mrad(acceptance):
    for r in acceptance.values():
        assert r["tracking_rms_rad"][1] < 5e-3 and r["tracking_rms_rad"][2] < 5e-3


def test_estimator_error_within_10_percent_of_peak(acceptance):
    for r in acceptance.values():
        assert r["estimation_rms_m"] <= 0.1 * r["peak_vibration_m"]
        assert r["peak_vibration_m"] > 1e-3  # the move really excites the link


def test_no_deadline_misses_in_lockstep(acceptance):
    for r in acceptance.values():
        assert r["deadline_misses"] == 0 and r["stopped_by"] == "completed"
        assert r["cycles"] == round(r["duration_s"] * r["rate_hz"])


def test_run_directory_contents(acceptance):
    d = Path(acceptance["damped"]["log_dir"])
    rows = list(csv.DictReader(open(d / "cycles.csv")))
    assert len(rows) == acceptance["damped"]["cycles"]
    assert float(rows[1]["t"]) == pytest.approx(0.002)
    for name in ("joints.png", "tip.png", "torques.png", "summary.json"):
        assert (d / name).stat().st_size > 0
    msgs = list(can.LogReader(str(d / "can.log")))
    syncs = sum(1 for m in msgs if m.arbitration_id == 0x080)
    assert syncs >= len(rows)  # start-up and safe stop cycle too
    # every cycle carries the shared RPDO (the three torques) after the SYNC (the default compact layout)
    rpdo1 = [m for m in msgs if m.arbitration_id == 0x210 and len(m.data) == 6]
    assert len(rpdo1) >= len(rows)
    # the summary on disk is the printed one
    assert json.loads((d / "summary.json").read_text())["cycles"] == len(rows)


def test_seeded_lockstep_run_is_deterministic(capsys, tmp_path):
    cols = ("q1", "q2", "q3", "tau1", "tau2", "tau3", "strain", "tip_est", "tip_true")

    def table(name, seed):
        rc, _, d = _run(capsys, tmp_path, name, "--duration", "0.6", "--seed", str(seed))
        assert rc == 0
        rows = list(csv.DictReader(open(d / "cycles.csv")))
        return [[r[c] for c in cols] for r in rows]

    a, b, c = table("a", 3), table("b", 3), table("c", 4)
    assert a == b
    assert [r[6] for r in a] != [r[6] for r in c]  # other seed, other gauge noise


def test_single_link_rig_runs(capsys, tmp_path):
    rc, s, _ = _run(capsys, tmp_path, "single", "--config", "single_link", "--duration", "2.0")
    assert rc == 0 and s["cycles"] == 1000 and len(s["tracking_rms_rad"]) == 1
    assert s["peak_vibration_m"] > 0


@pytest.mark.parametrize("args, needle", [
    (["--trajectory", "nonexistent-move"], "trajectory 'nonexistent-move'"),
    (["--rate", "-5"], "--rate -5"),
    (["--duration", "0"], "--duration 0"),
    (["--rate", "1100"], "over the 70 % budget"),
])
def test_bad_arguments_one_line_no_motion(capsys, tmp_path, args, needle):
    rc = main(["run", "--log-dir", str(tmp_path / "bad"), *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and needle in err[0], err
    assert not (tmp_path / "bad" / "can.log").exists()  # refused before any bus traffic


def test_bad_trajectory_file_rejected_before_torque(capsys, tmp_path):
    f = tmp_path / "t.csv"
    f.write_text("t,q1,q2,q3\n0,0,0.785398,2.356194\n1,nan,0.785398,2.356194\n")
    rc = main(["run", "--log-dir", str(tmp_path / "bad"), "--trajectory", str(f)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "t.csv:3" in err[0] and "q1" in err[0]
    assert not (tmp_path / "bad" / "can.log").exists()
