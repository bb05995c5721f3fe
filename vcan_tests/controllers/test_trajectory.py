"""Trajectories: boundary conditions, closed forms, the default cycles, CSV files and limit checks."""
from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
import sympy as sp
from scipy.interpolate import CubicSpline

from controllers.errors import InputError as UserError
from controllers.limits import check_limits
from controllers.trajectory import (
    KINDS,
    CsvTrajectory,
    MoveSequence,
    PPolyTrajectory,
    Trajectory,
    example_path,
    list_examples,
    list_trajectories,
    load_csv,
    minimum_jerk,
    named_trajectory,
    pick_and_place,
    point_to_point,
    through_waypoints,
    trajectory_from_spec,
)
from fivebar_hil.config import config_from_dict, load_config

CFG = load_config()
CFG1 = load_config("single_link")
Q0 = np.array([j.initial_position for j in CFG.joints])


def _fd_derivative(traj: PPolyTrajectory, ts: np.ndarray, h: float = 1e-5) -> tuple[np.ndarray, np.ndarray]:
    """Central differences of sample(): (d q/dt, d qd/dt) at times ts."""
    dq = np.array([(traj.sample(t + h)[0] - traj.sample(t - h)[0]) / (2 * h) for t in ts])
    dqd = np.array([(traj.sample(t + h)[1] - traj.sample(t - h)[1]) / (2 * h) for t in ts])
    return dq, dqd


def _write(tmp_path: Path, text: str, name: str = "traj.csv") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


# --------------------------------------------------------------------------- point-to-point

@pytest.mark.parametrize("kind", KINDS)
def test_point_to_point_ends_at_rest(kind: str) -> None:
    q1 = Q0 + np.array([1.2, -0.3, 0.2])
    tr = point_to_point(Q0, q1, 0.8, kind)
    assert isinstance(tr, Trajectory)
    q, qd, qdd = tr.sample(0.0)
    np.testing.assert_allclose(q, Q0, atol=1e-12)
    np.testing.assert_allclose(qd, 0.0, atol=1e-12)
    q, qd, qdd_end = tr.sample(0.8)
    np.testing.assert_allclose(q, q1, atol=1e-12)
    np.testing.assert_allclose(qd, 0.0, atol=1e-12)
    if kind != "spline":                      # the two-point clamped cubic starts with a jump in acceleration
        np.testing.assert_allclose(tr.sample(0.0)[2], 0.0, atol=1e-9)
        np.testing.assert_allclose(qdd_end, 0.0, atol=1e-9)
    # outside [0, T]: hold, at rest
    for t in (-1.0, 5.0):
        q, qd, qdd = tr.sample(t)
        np.testing.assert_allclose(q, Q0 if t < 0 else q1, atol=1e-12)
        assert not qd.any() and not qdd.any()
    assert tr.duration == 0.8 and tr.t_end_of_last_move == pytest.approx(0.8)


@pytest.mark.parametrize("kind", KINDS)
def test_derivatives_match_finite_differences(kind: str) -> None:
    tr = through_waypoints([0, 0.7, 1.5, 2.0, 3.0], [Q0, Q0 + [1.0, 0.2, -0.1], Q0 + [1.5, 0.1, 0.1],
                                                     Q0 + [1.5, 0.1, 0.1], Q0], kind)
    ts = np.linspace(0.011, 2.97, 61)               # off the knots (the jerk jumps there)
    assert np.abs(ts[:, None] - tr.knots[None, :]).min() > 1e-3
    dq, dqd = _fd_derivative(tr, ts)
    _, qd, qdd = tr.sample_many(ts)
    np.testing.assert_allclose(dq, qd, atol=1e-6)
    np.testing.assert_allclose(dqd, qdd, atol=1e-4)
    # sample_many agrees with sample
    for k in (0, 17, 60):
        for a, b in zip(tr.sample(ts[k]), tr.sample_many(ts)):
            np.testing.assert_allclose(a, b[k], atol=1e-12)


def test_quintic_peak_velocity_and_acceleration_closed_form() -> None:
    dq, T = np.array([1.3, -0.4, 0.25]), 0.9
    tr = point_to_point(Q0, Q0 + dq, T)
    ts = np.linspace(0, T, 90001)
    _, qd, qdd = tr.sample_many(ts)
    np.testing.assert_allclose(np.abs(qd).max(axis=0), 15 / 8 * np.abs(dq) / T, rtol=1e-9)
    assert ts[np.argmax(np.abs(qd[:, 0]))] == pytest.approx(T / 2, abs=T / 9000)
    np.testing.assert_allclose(np.abs(qdd).max(axis=0), 10 / math.sqrt(3) * np.abs(dq) / T ** 2, rtol=1e-6)


def test_minimum_jerk_is_the_quintic() -> None:
    """Solve the minimum-jerk problem symbolically (Euler-Lagrange) and compare with both kinds."""
    t = sp.symbols("t")
    x = sp.Function("x")
    (el,) = sp.euler_equations(sp.diff(x(t), t, 3) ** 2, x(t), t)
    general = sp.dsolve(el, x(t)).rhs                    # a quintic with six constants
    consts = sorted(general.free_symbols - {t}, key=str)
    bcs = [general.subs(t, 0), sp.diff(general, t).subs(t, 0), sp.diff(general, t, 2).subs(t, 0),
           general.subs(t, 1) - 1, sp.diff(general, t).subs(t, 1), sp.diff(general, t, 2).subs(t, 1)]
    profile = sp.expand(general.subs(sp.solve(bcs, consts)))
    assert sp.simplify(profile - (10 * t ** 3 - 15 * t ** 4 + 6 * t ** 5)) == 0
    f = sp.lambdify(t, profile)
    s = np.linspace(0, 1, 201)
    np.testing.assert_allclose(minimum_jerk(s)[0], f(s), atol=1e-14)
    dq, T = np.array([0.9, 0.2, -0.3]), 1.7
    ref = Q0 + np.outer(f(s), dq)
    for kind in ("quintic", "minimum-jerk"):
        q, _, _ = point_to_point(Q0, Q0 + dq, T, kind).sample_many(s * T)
        np.testing.assert_allclose(q, ref, atol=1e-12)


def test_via_quintic_keeps_moving_through_a_via_point_with_continuous_acceleration() -> None:
    tr = through_waypoints([0, 1, 2], [[0.0], [1.0], [3.0]], "via-quintic")
    _, qd, _ = tr.sample(1.0)
    assert qd[0] == pytest.approx(0.5 * (1.0 + 2.0))     # mean of the neighbouring slopes
    for kind in ("via-quintic", "spline"):
        tr = through_waypoints([0, 0.6, 1.3, 2.0], [[0.0], [0.5], [1.4], [1.0]], kind)
        for tk in (0.6, 1.3):
            left, right = tr.sample(tk - 1e-9), tr.sample(tk + 1e-9)
            for a, b in zip(left, right):
                np.testing.assert_allclose(a, b, atol=1e-6)
    # the rest-to-rest quintic stops at the via point
    assert through_waypoints([0, 1, 2], [[0.0], [1.0], [3.0]], "quintic").sample(1.0)[1][0] == 0.0


def test_repeated_waypoints_are_exact_stops_for_every_kind() -> None:
    for kind in KINDS:
        tr = through_waypoints([0, 1, 1.5, 2.5, 4.0], [[0.0], [1.0], [1.0], [0.2], [0.2]], kind)
        q, qd, qdd = tr.sample_many(np.linspace(1.0, 1.5, 51))
        np.testing.assert_allclose(q, 1.0, atol=1e-12)
        np.testing.assert_allclose(qd, 0.0, atol=1e-12)
        assert tr.t_end_of_last_move == pytest.approx(2.5)


def test_bad_waypoints_are_user_errors() -> None:
    with pytest.raises(UserError, match="kind 'trapezoid'"):
        point_to_point(0.0, 1.0, 1.0, "trapezoid")
    with pytest.raises(UserError, match="duration"):
        point_to_point(0.0, 1.0, 0.0)
    with pytest.raises(UserError, match="does not increase"):
        through_waypoints([0, 1, 1], [[0], [1], [2]])
    with pytest.raises(UserError, match="must be 0"):
        through_waypoints([0.5, 1], [[0], [1]])


# --------------------------------------------------------------------------- named trajectories

def test_default_pick_and_place_is_within_the_default_limits() -> None:
    tr = named_trajectory("pick-and-place", CFG)
    ts = np.linspace(0, tr.duration, 20001)
    q, qd, _ = tr.sample_many(ts)
    lo = np.array([j.position_min for j in CFG.joints])
    hi = np.array([j.position_max for j in CFG.joints])
    vmax = np.array([j.velocity_max for j in CFG.joints])
    assert np.all(q >= lo) and np.all(q <= hi)
    assert np.all(np.abs(qd) <= vmax)
    np.testing.assert_allclose(q[0], Q0, atol=1e-12)
    summary = check_limits(tr, CFG)
    np.testing.assert_allclose(summary.qd_peak, np.abs(qd).max(axis=0), rtol=1e-6)


def test_pick_and_place_swings_q1_a_quarter_turn_in_one_second_and_rests() -> None:
    tr = pick_and_place(CFG)
    q_out, qd_out, _ = tr.sample(1.0)
    assert q_out[0] - Q0[0] == pytest.approx(math.pi / 2, abs=1e-12)
    assert not np.allclose(q_out[1:], Q0[1:], atol=0.05)          # q2, q3 moved ...
    assert q_out[1] < Q0[1]                                        # ... lowering link 1
    q1 = tr.sample_many(np.linspace(0, 1.0, 201))[0][:, 0]
    assert np.all(np.diff(q1) > 0)                                 # one monotone swing
    np.testing.assert_allclose(tr.sample(2.5)[0], Q0, atol=1e-12)   # back home
    assert tr.t_end_of_last_move == pytest.approx(2.5)
    assert tr.duration - tr.t_end_of_last_move >= 1.5
    q, qd, qdd = tr.sample_many(np.linspace(tr.t_end_of_last_move, tr.duration, 301))
    np.testing.assert_allclose(q, np.broadcast_to(Q0, q.shape), atol=1e-12)
    np.testing.assert_allclose(qd, 0.0, atol=1e-12)
    assert np.abs(tr.sample(tr.t_end_of_last_move - 0.05)[1]).max() > 0.01


def test_pick_and_place_swings_the_other_way_near_the_upper_limit() -> None:
    cfg = config_from_dict({"joints": [{"initial_position": 2.0}]}, "test", base=CFG)
    tr = pick_and_place(cfg)
    assert tr.sample(1.0)[0][0] == pytest.approx(2.0 - math.pi / 2)
    check_limits(tr, cfg)
    narrow = config_from_dict({"joints": [{"position_min": -1.0, "position_max": 1.0}]}, "narrow.toml", base=CFG)
    with pytest.raises(UserError, match=r"narrow\.toml.*q1"):
        pick_and_place(narrow)


def test_single_link_pick_and_place_moves_the_hub_60_degrees_and_back() -> None:
    tr = named_trajectory("pick-and-place", CFG1)
    assert tr.n_joints == 1
    assert tr.sample(1.0)[0][0] == pytest.approx(math.radians(60))
    assert tr.sample(2.5)[0][0] == pytest.approx(CFG1.joints[0].initial_position)
    check_limits(tr, CFG1)


@pytest.mark.parametrize("cfg", [CFG, CFG1], ids=["fivebar", "single_link"])
def test_every_named_trajectory_starts_home_and_is_within_limits(cfg) -> None:
    names = list_trajectories()
    assert list(names)[0] == "pick-and-place"
    assert {"pick-and-place", "step-q1", "hold", "sweep"} <= set(names)
    home = np.array([j.initial_position for j in cfg.joints])
    for name in names:
        tr = named_trajectory(name, cfg)
        np.testing.assert_allclose(tr.sample(0.0)[0], home, atol=1e-12)
        np.testing.assert_allclose(tr.sample(tr.duration)[0], tr.sample(tr.t_end_of_last_move)[0], atol=1e-12)
        check_limits(tr, cfg)
    assert named_trajectory("hold", cfg).t_end_of_last_move == 0.0
    step = named_trajectory("step_q1", cfg)
    assert step.sample(0.7)[0][0] - home[0] == pytest.approx(0.2)
    with pytest.raises(UserError, match="unknown trajectory 'wave'.*pick-and-place"):
        named_trajectory("wave", cfg)


def test_check_limits_finds_an_overshoot_between_coarse_samples() -> None:
    """A spline peaking 1 um over q1's limit between knots: found from the extrema, not the grid."""
    shape = through_waypoints([0, 1, 3], [[0.0], [1.0], [0.0]], "spline")
    peak = shape.sample_many(np.linspace(0, 3, 300001))[0].max()
    scale = (CFG.joints[0].position_max + 1e-6) / peak
    pts = np.zeros((3, 3)) + Q0
    pts[1, 0] = scale
    tr = through_waypoints([0, 1, 3], pts, "spline", name="overshoot")
    grid = tr.sample_many(np.linspace(0, 3, 7))[0]
    assert grid[:, 0].max() < CFG.joints[0].position_max           # a 0.5 s grid alone would pass
    with pytest.raises(UserError, match=r"trajectory 'overshoot': joint q1 .*above position_max = 3"):
        check_limits(tr, CFG, dt=0.5)


def test_torque_check_with_a_fake_torque_model() -> None:
    inertia = np.array([0.1, 0.05, 0.05])

    def torque_fn(q, qd, qdd):
        return inertia * qdd

    tr = pick_and_place(CFG)
    summary = check_limits(tr, CFG, torque_fn, torque_limit=10.0)
    qdd_peak = 10 / math.sqrt(3) * (math.pi / 2) / 1.0 ** 2            # quintic closed form, q1
    assert summary.tau_peak[0] == pytest.approx(inertia[0] * qdd_peak, rel=1e-4)
    with pytest.raises(UserError, match=r"'pick-and-place': joint q1 .*torque 0\.9\d* N\*m, over the limit 0\.5"):
        check_limits(tr, CFG, torque_fn, torque_limit=[0.5, 10, 10])
    with pytest.raises(UserError, match="joint q3"):
        check_limits(tr, CFG, lambda q, qd, qdd: np.array([0.0, 0.0, np.nan]), torque_limit=10.0)


# --------------------------------------------------------------------------- CSV files

def test_csv_round_trip_positions_only(tmp_path: Path) -> None:
    ref = pick_and_place(CFG)
    ts = np.round(np.arange(0, ref.duration + 1e-9, 0.02), 6)
    q = ref.sample_many(ts)[0]
    lines = ["# exported trajectory", "t, q1, q2, q3   # header", ""]
    lines += [f"{t:.6f}, " + ", ".join(f"{v:.12f}" for v in row) for t, row in zip(ts, q)]
    path = tmp_path / "traj.csv"
    path.write_bytes(("\ufeff" + "\r\n".join(lines) + "\r\n").encode("utf-8"))   # BOM, CRLF: as spreadsheets save
    tr = load_csv(path, CFG)
    assert isinstance(tr, CsvTrajectory) and not tr.has_velocity
    assert tr.duration == pytest.approx(ref.duration)
    np.testing.assert_allclose(tr.sample_many(ts)[0], q, atol=1e-11)          # through every row
    dense = np.linspace(0, ref.duration, 4501)
    np.testing.assert_allclose(tr.sample_many(dense)[0], ref.sample_many(dense)[0], atol=2e-5)
    np.testing.assert_allclose(tr.sample_many(dense)[1], ref.sample_many(dense)[1], atol=2e-3)
    assert tr.t_end_of_last_move == pytest.approx(2.5)                        # trailing rows = rest
    assert tr.limits is not None and tr.limits.n_samples > ts.size


def test_csv_round_trip_with_velocities(tmp_path: Path) -> None:
    ref = pick_and_place(CFG1)
    ts = np.round(np.arange(0, ref.duration + 1e-9, 0.05), 6)
    q, qd, _ = ref.sample_many(ts)
    body = "".join(f"{t:.6f},{a:.12f},{b:.12f}\n" for t, a, b in zip(ts, q[:, 0], np.round(qd[:, 0], 12) + 0.0))
    tr = load_csv(_write(tmp_path, "t,q1,qd1\n" + body), CFG1)
    assert tr.has_velocity
    got_q, got_qd, _ = tr.sample_many(ts)
    np.testing.assert_allclose(got_q, q, atol=1e-11)
    np.testing.assert_allclose(got_qd, qd, atol=1e-11)
    dense = np.linspace(0, ref.duration, 2001)
    np.testing.assert_allclose(tr.sample_many(dense)[0], ref.sample_many(dense)[0], atol=2e-5)


@pytest.mark.parametrize("name", ["pick_and_place_fivebar", "swing_single_link"])
def test_shipped_examples_load(name: str) -> None:
    assert name in list_examples()
    cfg = CFG if "fivebar" in name else CFG1
    tr = load_csv(example_path(name), cfg)
    assert tr.duration - tr.t_end_of_last_move >= 1.5
    assert tr.limits.q_max[0] == pytest.approx(CFG.joints[0].initial_position
                                               + (math.pi / 2 if "fivebar" in name else math.pi / 3), abs=1e-5)
    with pytest.raises(UserError, match="unknown example"):
        example_path("nope")


HOME = "0, 0, 0.785398, 2.356194"
BAD_CSV = {
    # name: (file text, line named, text the message must contain)
    "not a number": (f"t, q1, q2, q3\n{HOME}\n1.0, 0.1, abc, 2.356194\n", 3, "column q2 = 'abc': not a number"),
    "nan": (f"t, q1, q2, q3\n{HOME}\n1.0, nan, 0.785398, 2.356194\n", 3, "column q1 = 'nan': must be finite"),
    "inf": (f"t, q1, q2, q3\n{HOME}\n1.0, 0.1, 0.785398, inf\n", 3, "column q3 = 'inf': must be finite"),
    "time not increasing": (f"t, q1, q2, q3\n{HOME}\n1.0, 0.1, 0.78, 2.35\n1.0, 0.2, 0.78, 2.35\n", 4,
                            "column t = 1.0: time must increase"),
    "time decreasing": (f"t,q1,q2,q3\n{HOME}\n1.0, 0.1, 0.78, 2.35\n0.5, 0.2, 0.78, 2.35\n", 4,
                        "time must increase (line 3 has t = 1)"),
    "first point not at 0": ("t, q1, q2, q3\n0.1, 0, 0.785398, 2.356194\n1, 0, 0.7, 2.3\n", 2,
                             "column t = 0.1: the first point must be at t = 0"),
    "too few columns": (f"t, q1, q2, q3\n{HOME}\n1.0, 0.1, 0.78\n", 3, "3 columns; the header has 4"),
    "too many columns": (f"t, q1, q2, q3\n{HOME}, 7\n", 2, "5 columns; the header has 4"),
    "no header": (f"# comment\n{HOME}\n1.0, 0.1, 0.78, 2.35\n", 2, "no header line; expected 't, q1, q2, q3'"),
    "wrong header": (f"time, a, b, c\n{HOME}\n", 1, "header 'time, a, b, c'"),
    "position over the limit": (f"t, q1, q2, q3\n{HOME}\n1.0, 0.1, 1.35, 2.35\n2.0, 0, 0.785398, 2.356194\n", 3,
                                "column q2 = 1.35: outside the joint limits [0.2, 1.3]"),
    "position under the limit": (f"t, q1, q2, q3\n{HOME}\n1.0, 0.1, 0.7, 1.8\n", 3,
                                 "column q3 = 1.8: outside the joint limits [1.85, 2.9]"),
    "overshoot between rows": (f"t, q1, q2, q3\n{HOME}\n0.5, 0, 1.25, 2.356194\n0.6, 0, 1.29, 2.356194\n"
                               "2.0, 0, 0.785398, 2.356194\n", 4, "between lines 4 and 5): position 1.30"),
    "velocity between rows": (f"t, q1, q2, q3\n{HOME}\n0.5, 2.2, 0.785398, 2.356194\n", 2,
                              "between lines 2 and 3): velocity 6.6 rad/s exceeds velocity_max = 6"),
    "start jump": ("t, q1, q2, q3\n0, 0, 0.9, 2.356194\n1, 0, 0.785398, 2.356194\n", 2,
                   "column q2 (t = 0 s): starts at 0.9 rad, 0.1146 rad from the robot's position 0.785398"),
    "velocity column over the limit": (f"t,q1,q2,q3,qd1,qd2,qd3\n{HOME},0,0,0\n0.5,0.2,0.7,2.3,7,0,0\n"
                                       f"1,0.3,0.7,2.3,0,0,0\n", 3, "column qd1 = 7: exceeds velocity_max = 6"),
    "moving at the start": (f"t,q1,q2,q3,qd1,qd2,qd3\n{HOME},0,0.5,0\n1,0.3,0.7,2.3,0,0,0\n", 2,
                            "column qd2 = 0.5: the first point must be at rest"),
    "one row": (f"t, q1, q2, q3\n{HOME}\n", None, "1 data row(s)"),
    "empty": ("# nothing here\n\n", None, "empty trajectory file"),
}


@pytest.mark.parametrize("case", list(BAD_CSV))
def test_each_bad_csv_is_a_one_line_user_error_naming_file_and_line(tmp_path: Path, case: str) -> None:
    text, line, needle = BAD_CSV[case]
    path = _write(tmp_path, text, "bad.csv")
    with pytest.raises(UserError) as err:
        load_csv(path, CFG)
    msg = str(err.value)
    assert "\n" not in msg
    assert msg.startswith(f"{path}:{line}: " if line is not None else f"{path}: "), msg
    assert needle in msg, msg


def test_overshoot_between_rows_is_from_the_interpolant(tmp_path: Path) -> None:
    """Rows within limits, the clamped spline through them is not: the message quotes its peak."""
    text, _, _ = BAD_CSV["overshoot between rows"]
    t = np.array([0, 0.5, 0.6, 2.0])
    q2 = np.array([0.785398, 1.25, 1.29, 0.785398])
    assert q2.max() <= CFG.joints[1].position_max
    dense = np.linspace(0, 2, 2_000_001)
    spline = CubicSpline(t, q2, bc_type="clamped")(dense)
    with pytest.raises(UserError) as err:
        load_csv(_write(tmp_path, text, "bad.csv"), CFG)
    m = re.search(r"bad\.csv:4: column q2 \(t = ([0-9.]+) s, between lines 4 and 5\): position ([0-9.]+) rad "
                  r"is above position_max = 1\.3 rad$", str(err.value))
    assert m, str(err.value)
    assert float(m.group(1)) == pytest.approx(dense[np.argmax(spline)], abs=1e-5)
    assert float(m.group(2)) == pytest.approx(spline.max(), abs=1e-5)


def test_csv_for_the_wrong_robot_and_missing_file(tmp_path: Path) -> None:
    path = _write(tmp_path, f"t, q1, q2, q3\n{HOME}\n")
    with pytest.raises(UserError, match=r"traj\.csv:1: header .*expected 't, q1' .*single_link"):
        load_csv(path, CFG1)
    with pytest.raises(UserError, match="nope.csv: trajectory file not found"):
        load_csv(tmp_path / "nope.csv", CFG)


def test_csv_torque_check(tmp_path: Path) -> None:
    """Clamped cubic 0 -> 0.5 rad in 0.5 s: peak acceleration 6 dq / T^2 = 12 rad/s^2 at t = 0."""
    inertia = np.array([0.1, 0.05, 0.05])

    def torque_fn(q, qd, qdd):
        return inertia * qdd

    path = _write(tmp_path, f"t, q1, q2, q3\n{HOME}\n0.5, 0.5, 0.785398, 2.356194\n")
    tr = load_csv(path, CFG, torque_fn, np.array([1.5, 1.0, 1.0]))
    assert tr.limits.tau_peak[0] == pytest.approx(0.1 * 12.0, rel=1e-9)
    with pytest.raises(UserError, match=r"traj\.csv:2: column q1 \(t = 0 s\): needs torque 1\.2 N\*m, "
                                        r"over the limit 1 N\*m"):
        load_csv(path, CFG, torque_fn, np.array([1.0, 1.0, 1.0]))


def test_trajectory_from_spec(tmp_path: Path) -> None:
    tr, summary = trajectory_from_spec("pick_and_place", CFG)
    assert tr.name == "pick-and-place" and summary.tau_peak is None
    tr, summary = trajectory_from_spec(str(example_path("pick_and_place_fivebar")), CFG,
                                       lambda q, qd, qdd: 0.1 * qdd, 10.0)
    assert isinstance(tr, CsvTrajectory) and summary.tau_peak is not None
    with pytest.raises(UserError, match="neither a named trajectory"):
        trajectory_from_spec(str(tmp_path / "missing.csv"), CFG)


def test_move_sequence_builder() -> None:
    tr = MoveSequence(Q0).move_by([0.5, 0, 0], 0.5).dwell(0.25).move_to(Q0, 0.5).build("via-quintic")
    assert tr.duration == pytest.approx(1.25)
    np.testing.assert_allclose(tr.sample(0.6)[0], Q0 + [0.5, 0, 0], atol=1e-12)
    with pytest.raises(UserError, match="dwell duration"):
        MoveSequence(Q0).dwell(-1.0)
