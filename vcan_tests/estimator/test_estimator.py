"""The modal Kalman filter: consistency (NEES/NIS) against its own model with known noise; both paths agree."""
import numpy as np
import pytest
from scipy.stats import chi2

from fivebar_hil.config import load_config
from fivebar_hil.control.design import design_loop
from fivebar_hil.control.estimator import make_estimator


def _simulate(design, steps, seed, mode, burn_in=200):
    """Simulate the filter's own discrete model with its Q and R, run the filter, collect NEES and NIS."""
    rng = np.random.default_rng(seed)
    est = design.estimator
    ad, bd, q = est.ad.at(0, 0), est.bd.at(0, 0), est.qd.at(0, 0)
    c, r = est.c, est.r
    dim = ad.shape[0]
    # process noise sampled through its covariance factor (Q is rank-deficient: use an eigen factor)
    w, v = np.linalg.eigh(q)
    fac = v * np.sqrt(np.clip(w, 0, None))
    x = np.zeros(dim)
    kf = make_estimator(mode, est)
    if mode == "filterpy":
        kf.kf.P = np.zeros((dim, dim)) + np.diag(np.full(dim, 1e-12))
    nees, nis = [], []
    from fivebar_hil.control.estimator import steady_state_gain_for
    _, p_prior = steady_state_gain_for(est, 0.0, 0.0)
    gain = est.gain.at(0, 0)
    p_post = (np.eye(dim) - gain @ c) @ p_prior
    s_cov = c @ p_prior @ c.T + r
    for k in range(steps):
        y = c @ x + rng.multivariate_normal(np.zeros(2), r)
        xh = kf.correct(y, 0.0, 0.0)
        if k >= burn_in:
            e = x - xh
            pp = p_post if mode == "fast" else kf.covariance
            nees.append(e @ np.linalg.pinv(pp, rcond=1e-12) @ e)
            s = s_cov if mode == "fast" else kf.last_innovation_cov
            nis.append(kf.last_innovation @ np.linalg.solve(s, kf.last_innovation))
        u = 0.5 * np.sin(0.01 * k)
        kf.predict(u)
        x = ad @ x + bd[:, 0] * u + fac @ rng.standard_normal(dim)
    return np.array(nees), np.array(nis), np.linalg.matrix_rank(p_post, tol=1e-14)


def _monte_carlo(design, runs, steps, seed, mode):
    """NEES and NIS of ``runs`` independent runs (rows) over ``steps`` cycles (columns), plus the NEES rank."""
    nees, nis = [], []
    rank = None
    for r in range(runs):
        e, i, rank = _simulate(design, steps, seed=seed + r, mode=mode, burn_in=steps // 2)
        nees.append(e)
        nis.append(i)
    return np.array(nees), np.array(nis), rank


@pytest.mark.parametrize("mode", ["fast", "filterpy"])
def test_nees_nis_within_chi_square_bounds(mode):
    """Bar-Shalom's test: the across-run average NEES (NIS) at each time lies in the 95 % chi-square band
    of ``runs * dim`` degrees of freedom for (about) 95 % of the time steps."""
    design = design_loop(load_config("single_link"))
    runs = 40
    nees, nis, rank = _monte_carlo(design, runs, 400, seed=11, mode=mode)
    for values, dof in ((nees, rank), (nis, 2)):
        avg = values.mean(axis=0)
        lo, hi = chi2.ppf([0.025, 0.975], df=runs * dof) / runs
        inside = np.mean((avg > lo) & (avg < hi))
        assert inside >= 0.85, (dof, inside, avg.mean(), lo, hi)
        assert lo < avg.mean() < hi


def test_fast_path_matches_filterpy_in_steady_state():
    design = design_loop(load_config("single_link"))
    a = make_estimator("fast", design.estimator)
    b = make_estimator("filterpy", design.estimator)
    rng = np.random.default_rng(1)
    for k in range(1500):
        y = np.array([0.01 * np.sin(0.02 * k), 1e-5 * rng.standard_normal()])
        xa, xb = a.correct(y, 0, 0), b.correct(y, 0, 0)
        a.predict(0.1)
        b.predict(0.1)
    assert np.allclose(xa, xb, rtol=1e-6, atol=1e-9)


def test_estimated_tip_tracks_true_tip_of_linear_plant():
    design = design_loop(load_config("single_link"))
    est = design.estimator
    ad, bd, c = est.ad.at(0, 0), est.bd.at(0, 0), est.c
    kf = make_estimator("fast", est)
    x = np.zeros(ad.shape[0])
    rng = np.random.default_rng(2)
    errs, tips = [], []
    for k in range(2000):
        u = 1.0 if 100 <= k < 130 else 0.0  # a torque pulse excites the modes
        y = c @ x + rng.normal(0, np.sqrt(np.diag(est.r)))
        kf.correct(y, 0, 0)
        if k > 150:
            errs.append(kf.tip_deflection() - est.tip_row @ x)
            tips.append(est.tip_row @ x)
        kf.predict(u)
        x = ad @ x + bd[:, 0] * u
    assert np.sqrt(np.mean(np.square(errs))) < 0.05 * np.max(np.abs(tips))
