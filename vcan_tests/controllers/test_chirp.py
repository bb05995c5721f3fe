"""The joint-1 chirp: band over the strip's first two modes, within the limits, joints 2-3 held."""
from __future__ import annotations

import math

import numpy as np
import pytest

from controllers.trajectory import chirp, clamped_free_hz, trajectory_from_spec
from fivebar_hil.config import load_config
from fivebar_hil.model.beam import modes_for
from fivebar_hil.runners.session import rigid_torque_check

CFG = load_config()


def test_clamped_free_frequencies_agree_with_the_beam_model() -> None:
    """The chirp's own band estimate (tip inertia left out) against the model's modes (tip inertia in)."""
    b = CFG.beam
    ref = modes_for(b).omega[:2] / (2 * math.pi)
    np.testing.assert_allclose(clamped_free_hz(b.length, b.ei, b.rho, b.payload_mass, 2), ref, rtol=5e-3)
    # no payload: the textbook roots 1.8751, 4.6941 of 1 + cos x cosh x = 0
    w = clamped_free_hz(1.0, 1.0, 1.0, 0.0, 2) * 2 * math.pi
    np.testing.assert_allclose(np.sqrt(w), [1.87510407, 4.69409113], rtol=1e-7)


def test_chirp_covers_the_first_two_modes_within_the_limits() -> None:
    torque_fn, limit = rigid_torque_check(CFG)
    traj, peaks = trajectory_from_spec("chirp", CFG, torque_fn, limit)
    f = modes_for(CFG.beam).omega[:2] / (2 * math.pi)
    lo, hi = traj.band_hz
    assert lo < 0.6 * f[0] and hi > 1.4 * f[1]
    # joints 2-3 stand still; joint 1 starts and ends at rest at its initial position
    ts = np.arange(0.0, traj.duration, 1e-3)
    q, qd, qdd = traj.sample_many(ts)
    q0 = np.array([j.initial_position for j in CFG.joints])
    np.testing.assert_allclose(q[:, 1:], np.broadcast_to(q0[1:], (len(ts), 2)), atol=1e-12)
    for t in (0.0, traj.duration):
        qq, vv, aa = traj.sample(t)
        assert qq[0] == pytest.approx(q0[0], abs=1e-12) and abs(vv[0]) < 1e-9 and abs(aa[0]) < 1e-6
    # speed and torque within the fractions asked for (the limit check passed too)
    assert peaks.qd_peak[0] <= 0.3 * CFG.joints[0].velocity_max * 1.02
    assert peaks.tau_peak[0] <= 0.25 * limit[0] * 1.05 + abs(torque_fn(q0, np.zeros(3), np.zeros(3))[0])
    # instantaneous frequency from the zero crossings follows f_lo (f_hi/f_lo)^(s/T)
    s = ts - traj.start_hold
    x = q[:, 0] - q0[0]
    zc = np.flatnonzero((x[:-1] < 0) & (x[1:] >= 0))
    tz = s[zc]
    mid = (tz[1:] + tz[:-1]) / 2
    f_meas = 1.0 / np.diff(tz)
    inside = (mid > 2.0) & (mid < traj.sweep_time - 2.0)
    f_expect = lo * (hi / lo) ** (mid[inside] / traj.sweep_time)
    np.testing.assert_allclose(f_meas[inside], f_expect, rtol=0.03)


def test_chirp_band_is_checked() -> None:
    from controllers.errors import InputError

    with pytest.raises(InputError, match="band"):
        chirp(CFG, band_hz=(10.0, 5.0))
