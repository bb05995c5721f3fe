"""Long trajectory files: read line by line, checked a chunk at a time, too long ones refused in one line."""
from __future__ import annotations

import tracemalloc

import numpy as np
import pytest

import controllers.limits as limits
from controllers.errors import InputError
from controllers.trajectory import load_csv, named_trajectory
from fivebar_hil.cli import main
from fivebar_hil.config import load_config
from fivebar_hil.runners.session import rigid_torque_check

CFG = load_config("fivebar")
START = "0,0,0.785398,2.356194"


def test_trajectory_ending_at_1e9_s_refused_in_one_line(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    f = tmp_path / "long.csv"
    f.write_text(f"t,q1,q2,q3\n{START}\n1e9,0.1,0.785398,2.356194\n")
    rc = main(["run", "--trajectory", str(f)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert f"{f}: lasts 1e+09 s" in err[0] and "at most 86400 s (24 h)" in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["long.csv"]            # nothing created, nothing moved


def _summary_fields(s):
    return [s.q_min, s.q_max, s.qd_peak, s.tau_peak, s.n_samples]


def test_chunked_check_equals_the_check_in_one_piece(monkeypatch):
    traj = named_trajectory("pick-and-place", CFG)
    fn, lim = rigid_torque_check(CFG)
    whole = limits.check_limits(traj, CFG, fn, lim)
    assert whole.n_samples == limits.sample_times(traj, 1e-3).size
    monkeypatch.setattr(limits, "CHECK_CHUNK", 97)
    chunked = limits.check_limits(traj, CFG, fn, lim)
    for a, b in zip(_summary_fields(whole), _summary_fields(chunked)):
        np.testing.assert_array_equal(a, b)
    # the chunks cover exactly the times of the check in one piece
    ts = np.concatenate(list(limits.sample_chunks(traj, 1e-3)))
    np.testing.assert_array_equal(ts, limits.sample_times(traj, 1e-3))
    assert np.all(np.diff(ts) > 0)


class _Synthetic:
    """A trajectory given by formulas: speed over its limit around t = 1 s, position over it around t = 30 s."""

    name = "synthetic"
    n_joints = 3
    duration = 40.0

    def sample_many(self, ts):
        ts = np.asarray(ts, dtype=float)
        q = np.tile([0.0, 0.785398, 2.356194], (ts.size, 1))
        qd = np.zeros_like(q)
        qd[:, 0] = 7.0 * np.exp(-((ts - 1.0) / 0.1) ** 2)          # velocity_max of joint 1: 6 rad/s
        q[:, 1] += 0.6 * np.exp(-((ts - 30.0) / 0.5) ** 2)          # position_max of joint 2: 1.3 rad
        return q, qd, np.zeros_like(q)


@pytest.mark.parametrize("chunk", [100_000, 400, 7])
def test_chunked_check_reports_the_first_failing_check(monkeypatch, chunk):
    """Position before speed, whichever chunk each is in; the excursion's worst value is quoted (of the
    chunk the excursion starts in, when it runs over a chunk's end: the 7-time chunks here)."""
    monkeypatch.setattr(limits, "CHECK_CHUNK", chunk)
    with pytest.raises(InputError) as e:
        limits.check_limits(_Synthetic(), CFG, dt=0.01)
    msg = str(e.value)
    if chunk == 7:
        assert msg.startswith("trajectory 'synthetic': joint q2 (t = 29.") and "above position_max = 1.3" in msg
    else:
        assert msg == ("trajectory 'synthetic': joint q2 (t = 30 s): position 1.3854 rad is above "
                       "position_max = 1.3 rad")


def test_chunked_check_reports_speed_when_positions_are_fine(monkeypatch):
    class Fast(_Synthetic):
        def sample_many(self, ts):
            q, qd, qdd = super().sample_many(ts)
            q[:, 1] = 0.785398
            return q, qd, qdd

    for chunk in (100_000, 13):
        monkeypatch.setattr(limits, "CHECK_CHUNK", chunk)
        with pytest.raises(InputError, match=r"joint q1 \(t = 1 s\): velocity 7 rad/s exceeds velocity_max"):
            limits.check_limits(Fast(), CFG, dt=0.01)


def test_check_of_a_long_file_is_bounded_by_the_chunk(tmp_path, monkeypatch):
    """A 2 000 s file: 2 million check times, held a chunk (10 000) at a time."""
    f = tmp_path / "slow.csv"
    f.write_text(f"t,q1,q2,q3\n{START}\n1000,0.3,0.785398,2.356194\n2000,0,0.785398,2.356194\n")
    monkeypatch.setattr(limits, "CHECK_CHUNK", 10_000)
    tracemalloc.start()
    try:
        traj = load_csv(f, CFG)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert traj.limits.n_samples >= 2_000_001
    assert traj.limits.q_max[0] == pytest.approx(0.3)
    # all the times at once: 2e6 x (1 + 3 x 3) floats = 160 MB
    assert peak < 20e6, peak


def test_long_file_read_line_by_line(tmp_path):
    """100 000 rows: the parsed table is what was written, line numbers for the messages included."""
    t = np.arange(100_000) * 0.01
    q1 = 0.2 * np.sin(2 * np.pi * 0.05 * t) ** 2
    f = tmp_path / "many.csv"
    with open(f, "w") as out:
        out.write("t,q1,q2,q3\n# a comment line\n")
        for a, b in zip(t, q1):
            out.write(f"{a:.2f},{b:.9f},0.785398,2.356194\n")
    traj = load_csv(f, CFG)
    assert traj.lines[0] == 3 and traj.lines[-1] == 100_002
    np.testing.assert_allclose(traj.pp(t[::997])[:, 0], np.round(q1[::997], 9), atol=1e-12)
