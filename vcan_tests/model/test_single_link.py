"""The single flexible link (paper eqs. 6-13): matrices, state space, frequencies, Figure 6."""
from __future__ import annotations

import math

import control
import numpy as np
import pytest

from fivebar_hil.config import load_config
from fivebar_hil.model.beam import clamped_free_modes, clamped_free_roots, pinned_free_roots
from fivebar_hil.model.single_link import (
    OUTPUTS,
    clamped_free_hz,
    exact_frequencies_hz,
    exact_roots,
    natural_frequencies_hz,
    pinned_free_hz,
    single_link_matrices,
    single_link_ss,
    single_link_ss_from_config,
)

CFG = load_config("single_link")
B = CFG.beam
L, EI, RHO, H = B.length, B.ei, B.rho, B.thickness
IB = RHO * L ** 3 / 3.0
W0 = math.sqrt(EI / (RHO * L ** 4))          # omega / (beta L)^2, rad/s
RATIOS = np.logspace(-3, 3, 13)              # I_h / I_b


def modes(n: int, mp: float = 0.0, jp: float = 0.0):
    return clamped_free_modes(L, EI, RHO, n, mp, jp, thickness=H)


# --------------------------------------------------------------------------- matrices and state space

def test_matrices_and_exact_inverse():
    m = modes(5)
    ih = 0.004
    M, K, Bv = single_link_matrices(m, ih)
    assert M[0, 0] == pytest.approx(ih + IB)
    np.testing.assert_allclose(M[0, 1:], m.gamma)
    np.testing.assert_allclose(M[1:, 1:], np.eye(5))
    np.testing.assert_allclose(np.diag(K), np.r_[0.0, m.omega ** 2])
    np.testing.assert_allclose(Bv, np.eye(6)[0])
    sys = single_link_ss(m, ih)
    # velocity rows of A and B are M^-1 (-K, B): compare with a numerical inverse
    minv = np.linalg.inv(M)
    pos = np.arange(0, 12, 2)
    vel = pos + 1
    np.testing.assert_allclose(sys.A[np.ix_(vel, pos)], -minv @ K, rtol=1e-10, atol=1e-8)
    np.testing.assert_allclose(sys.B[vel, 0], minv @ Bv, rtol=1e-10)
    np.testing.assert_allclose(sys.A[np.ix_(pos, vel)], np.eye(6))
    # hub entry 1/S with S = I_h + I_b - sum gamma^2, strictly larger than the paper's I_h
    s = ih + IB - np.sum(m.gamma ** 2)
    assert sys.B[1, 0] == pytest.approx(1.0 / s, rel=1e-12)
    assert s > ih


def test_paper_form_is_equation_13():
    """Written out from the paper: A, B of eq. 13 with gamma_i = int phi_i x dm and 1/I_h."""
    n, ih = 3, 0.01
    m = modes(n)
    g, w2 = m.gamma, m.omega ** 2
    A = np.zeros((8, 8))
    Bp = np.zeros(8)
    A[0, 1] = 1.0
    Bp[1] = 1.0 / ih
    for j in range(n):
        A[1, 2 + 2 * j] = w2[j] * g[j] / ih
        A[2 + 2 * j, 3 + 2 * j] = 1.0
        Bp[3 + 2 * j] = -g[j] / ih
        for k in range(n):
            A[3 + 2 * j, 2 + 2 * k] = -w2[k] * ((j == k) + g[j] * g[k] / ih)
    sys = single_link_ss(m, ih, paper_form=True)
    np.testing.assert_allclose(sys.A, A, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(sys.B[:, 0], Bp, rtol=1e-12)


def test_state_space_outputs_and_names():
    m = modes(4)
    sys = single_link_ss(m, 0.01, gauge_position=0.02)
    assert sys.nstates == 10 and sys.ninputs == 1 and sys.noutputs == 3
    assert tuple(sys.output_labels) == OUTPUTS
    assert list(sys.state_labels[:4]) == ["theta", "theta_dot", "q1", "q1_dot"]
    np.testing.assert_allclose(sys.C[0], np.eye(10)[0])
    np.testing.assert_allclose(sys.C[1, 2::2], m.phi(L))
    np.testing.assert_allclose(sys.C[2, 2::2], 0.5 * H * m.phi(0.02, 2))
    assert np.all(sys.C[:, 1::2] == 0) and np.all(sys.D == 0)
    cfg_sys = single_link_ss_from_config(CFG)
    assert cfg_sys.nstates == 2 * (B.n_modes + 1)


def test_bad_arguments_are_rejected():
    m = clamped_free_modes(L, EI, RHO, 3)           # no thickness
    with pytest.raises(ValueError, match="thickness"):
        single_link_ss(m, 0.01)
    with pytest.raises(ValueError):
        single_link_ss(modes(3), -1.0)
    with pytest.raises(ValueError):
        single_link_ss(modes(3), 0.0, paper_form=True)
    with pytest.raises(ValueError):
        natural_frequencies_hz(modes(3), 0.0, paper_form=True)
    with pytest.raises(ValueError):
        single_link_ss(modes(3), 0.01, damping_ratio=1.5)


def test_step_torque_gives_rigid_acceleration_and_static_inertial_deflection():
    """Damped step response: theta'' -> T/(I_h + I_b), and the strip deflects as a cantilever
    under the inertial load -rho x theta'' (tip: 11 q0 L^4 / (120 EI) for a linear load, q0 at the tip)."""
    ih, torque, xg = 0.01, 0.05, 0.01
    sys = single_link_ss(modes(20), ih, damping_ratio=0.1, gauge_position=xg)
    t = np.linspace(0.0, 4.0, 4001)
    res = control.forced_response(sys, t, torque * np.ones_like(t))
    acc = torque / (ih + IB)
    theta = res.outputs[0]
    # theta = acc t^2 / 2 + const t + const late in the run: second difference
    dt = t[1] - t[0]
    assert np.mean(np.diff(theta[-200:], 2)) / dt ** 2 == pytest.approx(acc, rel=1e-6)
    q0 = -RHO * acc * L
    assert res.outputs[1][-1] == pytest.approx(11.0 * q0 * L ** 4 / (120.0 * EI), rel=1e-5)
    moment = -RHO * acc * ((L ** 3 - xg ** 3) / 3.0 - xg * (L ** 2 - xg ** 2) / 2.0)
    assert res.outputs[2][-1] == pytest.approx(0.5 * H * moment / EI, rel=1e-4)


def test_undamped_poles_are_the_natural_frequencies_and_damping_is_modal_for_a_heavy_hub():
    m = modes(5)
    sys = single_link_ss(m, 0.02)
    p = np.linalg.eigvals(sys.A)
    assert np.sum(np.abs(p) < 1e-6) == 2                        # rigid rotation, double pole at 0
    wn = np.sort(np.abs(p[np.abs(p) > 1e-6]))[::2]
    np.testing.assert_allclose(wn / (2 * np.pi), natural_frequencies_hz(m, 0.02), rtol=1e-9)
    heavy = single_link_ss(m, 1e6 * IB, damping_ratio=0.02)
    p = np.linalg.eigvals(heavy.A)
    p = p[np.abs(p) > 1e-6]
    np.testing.assert_allclose(-p.real / np.abs(p), 0.02, rtol=1e-4)
    np.testing.assert_allclose(np.sort(np.abs(p))[::2], m.omega, rtol=1e-5)


# --------------------------------------------------------------------------- continuum

def test_exact_equation_residual_and_brackets():
    for mu in (1e-4, 0.1, 1.0, 30.0):
        lam = exact_roots(6, mu)
        res = mu * lam ** 3 * (1 + np.cos(lam) * np.cosh(lam)) + np.sin(lam) * np.cosh(lam) \
            - np.cos(lam) * np.sinh(lam)
        assert np.all(np.abs(res) / (np.cosh(lam) * (1 + mu * lam ** 3)) < 1e-13)
        assert np.all(clamped_free_roots(6) < lam) and np.all(lam < pinned_free_roots(6))


@pytest.mark.parametrize("ratio", [1e-3, 0.3, 10.0])
def test_exact_frequencies_match_finite_elements(ratio, beam_fe):
    ih = ratio * IB
    ref = beam_fe(L, EI, RHO, 120, root="hub", hub_inertia=ih)[:5] / (2 * np.pi)
    np.testing.assert_allclose(exact_frequencies_hz(L, EI, RHO, ih, 5), ref, rtol=1e-6)


@pytest.mark.parametrize("ratio, mp, jp", [(0.9, 0.2, 1e-3), (1e-3, 0.2, 0.0), (0.0, 1.0, 0.05),
                                           (100.0, 0.05, 0.0), (0.5, 0.0, 4e-3)])
def test_exact_frequencies_with_tip_body(ratio, mp, jp, beam_fe):
    ih = ratio * IB
    exact = exact_frequencies_hz(L, EI, RHO, ih, 5, mp, jp)
    fe = beam_fe(L, EI, RHO, 120, root="hub", hub_inertia=ih, payload_mass=mp, payload_inertia=jp)[:5]
    np.testing.assert_allclose(exact, fe / (2 * np.pi), rtol=1e-6)
    # a many-mode truncated model converges to it from above
    many = natural_frequencies_hz(modes(24, mp, jp), ih)[:5]
    np.testing.assert_allclose(many, exact, rtol=1e-6)
    assert np.all(many >= exact * (1 - 1e-9))  # 24 modes: converged to eigen-solver round-off
    few = natural_frequencies_hz(modes(6, mp, jp), ih)[:5]
    assert np.all(few >= exact * (1 - 1e-12))


def test_clamped_and_pinned_helpers():
    np.testing.assert_allclose(clamped_free_hz(L, EI, RHO, 4), clamped_free_roots(4) ** 2 * W0 / (2 * np.pi))
    np.testing.assert_allclose(pinned_free_hz(L, EI, RHO, 4), pinned_free_roots(4) ** 2 * W0 / (2 * np.pi))
    # with a tip body the two limits are those of the hub continuum
    np.testing.assert_allclose(clamped_free_hz(L, EI, RHO, 3, 0.1, 1e-3),
                               exact_frequencies_hz(L, EI, RHO, 1e9, 3, 0.1, 1e-3), rtol=1e-9)


# --------------------------------------------------------------------------- truncated model vs continuum

def test_truncated_frequencies_decrease_to_the_continuum_from_above():
    for ratio in (1e-3, 0.1, 1.0, 100.0):
        ih = ratio * IB
        exact = exact_frequencies_hz(L, EI, RHO, ih, 3)
        series = np.array([natural_frequencies_hz(modes(n), ih)[:3] for n in range(3, 13)])
        assert np.all(series >= exact * (1 - 1e-12))
        assert np.all(np.diff(series, axis=0) <= exact * 1e-12)
        assert np.all(np.abs(series[-1] / exact - 1) < 1e-5)


def test_eight_modes_within_half_a_percent_over_six_decades():
    m = modes(8)
    for ratio in RATIOS:
        ih = ratio * IB
        err = natural_frequencies_hz(m, ih)[:3] / exact_frequencies_hz(L, EI, RHO, ih, 3) - 1
        assert np.all(err >= -1e-12) and np.all(err < 5e-3), (ratio, err)


def test_paper_form_is_visibly_worse_at_small_hub_inertia():
    ih = 1e-3 * IB
    exact = exact_frequencies_hz(L, EI, RHO, ih, 3)
    for n, k in ((3, 2), (8, 3)):          # (modes, frequencies the truncation resolves)
        m = modes(n)
        err_exact_inv = np.abs(natural_frequencies_hz(m, ih)[:k] / exact[:k] - 1)
        err_paper = np.abs(natural_frequencies_hz(m, ih, paper_form=True)[:k] / exact[:k] - 1)
        assert np.all(err_paper > 8 * err_exact_inv), (n, err_paper, err_exact_inv)
    # the paper's sixth-order model (three modes) misses the second frequency by percents
    assert abs(natural_frequencies_hz(modes(3), ih, paper_form=True)[1] / exact[1] - 1) > 0.02
    assert abs(natural_frequencies_hz(modes(3), ih)[1] / exact[1] - 1) < 0.005
    # with a heavy hub the two forms agree
    ih = 1e3 * IB
    m = modes(3)
    np.testing.assert_allclose(natural_frequencies_hz(m, ih, paper_form=True), natural_frequencies_hz(m, ih),
                               rtol=1e-6)


# --------------------------------------------------------------------------- Figure 6

def test_heavy_hub_approaches_clamped_free():
    cf = clamped_free_hz(L, EI, RHO, 3)
    m = modes(8)
    big = natural_frequencies_hz(m, 1e7 * IB)[:3]
    np.testing.assert_allclose(big, cf, rtol=1e-6)
    np.testing.assert_allclose(exact_frequencies_hz(L, EI, RHO, 1e7 * IB, 3), cf, rtol=1e-6)
    far = natural_frequencies_hz(m, 10 * IB)[:3]
    assert np.all(far > big) and np.all(np.abs(far / cf - 1) > 1e-5)


def test_light_hub_approaches_pinned_free():
    pf = pinned_free_hz(L, EI, RHO, 3)
    np.testing.assert_allclose(exact_frequencies_hz(L, EI, RHO, 1e-12 * IB, 3), pf, rtol=1e-10)
    for n, tol in ((8, 5e-3), (16, 5e-4)):
        np.testing.assert_allclose(natural_frequencies_hz(modes(n), 0.0)[:3], pf, rtol=tol)
    assert np.all(np.diff(np.array([exact_frequencies_hz(L, EI, RHO, r * IB, 3) for r in RATIOS]),
                          axis=0) < 0)      # frequencies fall monotonically as the hub gets heavier


@pytest.mark.parametrize("ratio", [1e-3, 1.0, 1e3])
def test_clamped_free_frequencies_are_the_zeros_of_hub_angle_over_torque(ratio):
    m = modes(4)
    sys = single_link_ss(m, ratio * IB)
    z = control.zeros(sys[0, 0])
    assert len(z) == 8
    np.testing.assert_allclose(z.real, 0.0, atol=1e-6 * m.omega[-1])
    np.testing.assert_allclose(np.sort(np.abs(z.imag)), np.repeat(m.omega, 2), rtol=1e-9)
