"""Beam modes: eigenvalues, mode shapes, normalisation, tip-body modes (fivebar_hil.model.beam)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import quad_vec
from scipy.optimize import brentq

from fivebar_hil.config import BeamParams
from fivebar_hil.model.beam import BeamModes, clamped_free_modes, clamped_free_roots, modes_for, pinned_free_roots

# the default strip: 0.5 m x 50 mm x 2 mm aluminium
STRIP = BeamParams()
L, EI, RHO = STRIP.length, STRIP.ei, STRIP.rho


def naive_clamped_free(lam: float, x: np.ndarray) -> np.ndarray:
    """Textbook clamped-free shape, unit generalised mass; accurate for low modes only."""
    s = lam * x / L
    sigma = (math.cosh(lam) + math.cos(lam)) / (math.sinh(lam) + math.sin(lam))
    return (np.cosh(s) - np.cos(s) - sigma * (np.sinh(s) - np.sin(s))) / math.sqrt(RHO * L)


def generalised_mass(m: BeamModes) -> np.ndarray:
    """Adaptive quadrature (independent of the modes' own Gauss rule) plus the tip-body terms."""
    val, _ = quad_vec(lambda x: m.rho * np.outer(m.phi(x), m.phi(x)), 0.0, m.length,
                      epsabs=1e-13, epsrel=1e-12, limit=2000)
    t, s = m.phi(m.length), m.phi(m.length, 1)
    return val + m.payload_mass * np.outer(t, t) + m.payload_inertia * np.outer(s, s)


# --------------------------------------------------------------------------- eigenvalues

def test_clamped_free_roots_match_tabulated_values():
    ref = [1.8751040687, 4.6940911330, 7.8547574382, 10.9955407349]
    np.testing.assert_allclose(clamped_free_roots(4), ref, rtol=0, atol=1e-8)


def test_pinned_free_roots_match_tabulated_values():
    ref = [3.9266023120, 7.0685827500, 10.2101761242]
    np.testing.assert_allclose(pinned_free_roots(3), ref, rtol=0, atol=1e-8)


def test_roots_satisfy_their_equations_and_approach_asymptotes():
    n = 40
    c = clamped_free_roots(n)
    p = pinned_free_roots(n)
    assert np.all(np.diff(c) > 2.5) and np.all(np.diff(p) > 3.0)   # strictly increasing, one per bracket
    # residuals of the unscaled equations, relative to the size of their terms
    assert np.all(np.abs(1.0 + np.cos(c) * np.cosh(c)) / np.cosh(c) < 1e-14)
    assert np.all(np.abs(np.tan(p) - np.tanh(p)) < 1e-12)
    k = np.arange(1, n + 1)
    np.testing.assert_allclose(c[5:], (2 * k[5:] - 1) * np.pi / 2, atol=1e-6)
    np.testing.assert_allclose(p[5:], (4 * k[5:] + 1) * np.pi / 4, atol=1e-6)


def test_sum_of_inverse_fourth_powers_is_one_twelfth():
    # sum_n 1/(b_n L)^4 = 1/12 for clamped-free; tail beyond N by the midpoint
    # rule on the asymptote (n - 1/2) pi: int_N^inf dx / (pi x)^4 = 1/(3 pi^4 N^3)
    n = 300
    lam = clamped_free_roots(n)
    total = np.sum(lam ** -4.0) + 1.0 / (3.0 * np.pi ** 4 * n ** 3)
    assert abs(total - 1.0 / 12.0) < 1e-13
    assert abs(np.sum(lam ** -4.0) - 1.0 / 12.0) > 1e-11    # the tail matters at this level


def test_bad_counts_are_rejected():
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError):
            clamped_free_roots(bad)
    with pytest.raises(ValueError):
        clamped_free_modes(-0.5, EI, RHO, 3)
    with pytest.raises(ValueError):
        clamped_free_modes(L, EI, RHO, 3, payload_mass=-1.0)


# --------------------------------------------------------------------------- shapes

def test_shapes_match_textbook_form_for_low_modes():
    m = clamped_free_modes(L, EI, RHO, 6)
    x = np.linspace(0.0, L, 101)
    for i, lam in enumerate(m.beta * L):
        # the textbook form carries round-off of order eps * cosh(bL)
        np.testing.assert_allclose(m.phi(x)[i], naive_clamped_free(lam, x), rtol=0,
                                   atol=1e-14 * math.cosh(lam) + 1e-13)
    np.testing.assert_allclose(m.omega, (m.beta * L) ** 2 * math.sqrt(EI / (RHO * L ** 4)), rtol=1e-14)


def test_shapes_array_and_scalar_forms():
    m = clamped_free_modes(L, EI, RHO, 4)
    assert m.phi(0.3).shape == (4,)
    assert m.phi(np.array([0.1, 0.2, 0.3])).shape == (4, 3)
    np.testing.assert_allclose(m.phi(np.array([0.3]))[:, 0], m.phi(0.3))
    for bad in (-0.1, L * 1.01, float("nan")):
        with pytest.raises(ValueError):
            m.phi(bad)
    with pytest.raises(ValueError):
        m.phi(0.1, deriv=-1)


@pytest.mark.parametrize("payload", [(0.0, 0.0), (0.2, 0.0), (0.2, 1e-3), (0.0, 5e-3)])
def test_derivatives_are_consistent_and_satisfy_the_beam_equation(payload):
    mp, jp = payload
    m = clamped_free_modes(L, EI, RHO, 6, mp, jp)
    x = np.linspace(0.05, 0.45, 9)
    h = 1e-5
    for k in range(3):
        fd = (m.phi(x + h, k) - m.phi(x - h, k)) / (2 * h)
        scale = np.abs(m.phi(x, k + 1)).max(axis=1, keepdims=True)
        np.testing.assert_allclose(fd / scale, m.phi(x, k + 1) / scale, atol=1e-6)
    # phi'''' = beta^4 phi
    np.testing.assert_allclose(m.phi(x, 4), m.beta[:, None] ** 4 * m.phi(x), rtol=1e-10, atol=1e-10)
    # clamped root, tip-body conditions at the tip
    np.testing.assert_allclose(m.phi(0.0), 0.0, atol=1e-13)
    np.testing.assert_allclose(m.phi(0.0, 1), 0.0, atol=1e-12)
    w2 = m.omega ** 2
    np.testing.assert_allclose(EI * m.phi(L, 2), w2 * jp * m.phi(L, 1),
                               atol=1e-10 * np.abs(EI * m.phi(L, 2)).max() + 1e-9)
    np.testing.assert_allclose(EI * m.phi(L, 3), -w2 * mp * m.phi(L, 0),
                               atol=1e-10 * np.abs(EI * m.phi(0.0, 3)).max())
    assert np.all(m.root_curvature > 0)


@pytest.mark.parametrize("payload", [(0.0, 0.0), (0.2, 0.0), (0.2, 1e-3), (0.05, 2e-2)])
def test_orthonormal_with_generalised_mass(payload):
    m = clamped_free_modes(L, EI, RHO, 8, *payload)
    np.testing.assert_allclose(generalised_mass(m), np.eye(8), atol=1e-10)
    # stiffness is diagonal with omega^2 (1/s^2)
    np.testing.assert_allclose(m.stiffness_matrix() / np.sqrt(np.outer(m.omega, m.omega) ** 2),
                               np.eye(8), atol=1e-10)


def test_high_modes_are_finite_and_orthonormal():
    m = clamped_free_modes(L, EI, RHO, 30)
    x = np.linspace(0.0, L, 2001)
    p = m.phi(x)
    assert np.all(np.isfinite(p)) and np.all(np.isfinite(m.phi(x, 3)))
    np.testing.assert_allclose(generalised_mass(m), np.eye(30), atol=1e-10)
    # int phi^2 = L phi(L)^2 / 4 for a free tip, so |phi(L)| = 2/sqrt(rho L) for every mode
    np.testing.assert_allclose(np.abs(m.tip), 2.0 / math.sqrt(RHO * L), rtol=1e-11)
    # the textbook form has lost all its digits by then: this is what the bounded basis avoids
    naive = naive_clamped_free(m.beta[29] * L, x)
    assert not np.allclose(naive, p[29], atol=1e-3 * np.abs(p[29]).max())


def test_high_tip_loaded_modes_are_orthonormal():
    m = clamped_free_modes(L, EI, RHO, 30, 0.1, 2e-3)
    assert np.all(np.isfinite(m.phi(np.linspace(0, L, 501), 3)))
    np.testing.assert_allclose(generalised_mass(m), np.eye(30), atol=1e-9)


# --------------------------------------------------------------------------- integrals

@pytest.mark.parametrize("payload", [(0.0, 0.0), (0.3, 0.0), (0.3, 4e-3)])
def test_modal_integrals_against_quadrature(payload):
    mp, jp = payload
    m = clamped_free_modes(L, EI, RHO, 10, mp, jp)
    ip, _ = quad_vec(lambda x: RHO * m.phi(x), 0.0, L, epsabs=1e-14, epsrel=1e-13)
    gx, _ = quad_vec(lambda x: RHO * x * m.phi(x), 0.0, L, epsabs=1e-14, epsrel=1e-13)
    np.testing.assert_allclose(m.int_rho_phi, ip + mp * m.tip, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(m.gamma, gx + mp * L * m.tip + jp * m.tip_slope, rtol=1e-10, atol=1e-13)
    assert m.inertia_about_root == pytest.approx(RHO * L ** 3 / 3 + mp * L ** 2 + jp, rel=1e-15)
    np.testing.assert_allclose(m.tip, m.phi(L))
    np.testing.assert_allclose(m.tip_slope, m.phi(L, 1))
    np.testing.assert_allclose(m.root_curvature, m.phi(0.0, 2))


def test_no_payload_gamma_closed_form():
    # gamma_i^2 = 12 I_b / (b_i L)^4 with I_b = rho L^3 / 3 (from phi''(0) = 2 b^2 / sqrt(rho L))
    m = clamped_free_modes(L, EI, RHO, 12)
    np.testing.assert_allclose(m.gamma ** 2, 12.0 * m.inertia_about_root / (m.beta * L) ** 4, rtol=1e-12)


@pytest.mark.parametrize("payload", [(0.0, 0.0), (0.2, 1e-3)])
def test_bessel_sum_of_gamma_squared_approaches_inertia_from_below(payload):
    m = clamped_free_modes(L, EI, RHO, 40, *payload)
    partial = np.cumsum(m.gamma ** 2) / m.inertia_about_root
    assert np.all(np.diff(partial) > 0)
    assert np.all(partial < 1.0)
    assert 1.0 - partial[-1] < 1e-5
    assert 1.0 - partial[2] > 1e-4      # three modes leave a visible remainder


def test_modes_for_uses_the_config():
    beam = BeamParams(length=0.4, thickness=0.003, n_modes=5, payload_mass=0.1, payload_inertia=1e-4)
    m = modes_for(beam)
    assert m.n_modes == 5 and m.length == 0.4
    assert m.ei == pytest.approx(beam.ei) and m.rho == pytest.approx(beam.rho)
    assert m.payload_mass == 0.1 and m.payload_inertia == 1e-4 and m.thickness == 0.003
    assert modes_for(beam, 2).n_modes == 2
    np.testing.assert_allclose(m.surface_strain(0.0), 0.0015 * m.root_curvature)


# --------------------------------------------------------------------------- tip body

def _tip_mass_roots(alpha: float, n: int) -> np.ndarray:
    """Roots of 1 + cos cosh + alpha bL (cos sinh - sin cosh) = 0, divided by cosh; bracketed on a grid."""
    def f(z: float) -> float:
        return 1.0 / math.cosh(z) + math.cos(z) + alpha * z * (math.cos(z) * math.tanh(z) - math.sin(z))
    grid = np.linspace(0.05, (n + 1) * math.pi, 20000)
    vals = np.array([f(z) for z in grid])
    idx = np.nonzero(np.sign(vals[:-1]) != np.sign(vals[1:]))[0][:n]
    return np.array([brentq(f, grid[i], grid[i + 1], xtol=1e-15) for i in idx])


@pytest.mark.parametrize("mass", [0.01, 0.135, 1.0, 20.0])
def test_tip_mass_frequencies_match_transcendental_equation(mass):
    m = clamped_free_modes(L, EI, RHO, 6, payload_mass=mass)
    ref = _tip_mass_roots(mass / (RHO * L), 6)
    np.testing.assert_allclose(m.beta * L, ref, rtol=1e-11)
    # a heavy mass gives the massless-beam spring: w^2 -> 3 EI / (m_p L^3) (beam mass adds ~ 0.24 rho L)
    if mass >= 20.0:
        assert m.omega[0] ** 2 == pytest.approx(3 * EI / ((mass + 0.2235 * RHO * L) * L ** 3), rel=1e-3)


@pytest.mark.parametrize("payload", [(0.2, 1e-3), (0.0, 5e-3), (1.0, 0.05)])
def test_tip_body_frequencies_match_finite_elements(payload, beam_fe):
    m = clamped_free_modes(L, EI, RHO, 5, *payload)
    ref = beam_fe(L, EI, RHO, 120, payload_mass=payload[0], payload_inertia=payload[1])[:5]
    np.testing.assert_allclose(m.omega, ref, rtol=1e-6)


def test_the_same_strip_gives_the_same_read_only_modes_and_another_strip_its_own():
    a = clamped_free_modes(L, EI, RHO, 3, 0.2, 1e-4, 0.002)
    assert clamped_free_modes(L, EI, RHO, 3, 0.2, 1e-4, 0.002) is a            # kept for the same arguments
    for arr in (a.beta, a.coefficients, a.omega, a.tip, a.gamma):
        assert not arr.flags.writeable                                       # so nobody can change the kept one
    b = clamped_free_modes(L, 1.1 * EI, RHO, 3, 0.2, 1e-4, 0.002)
    np.testing.assert_allclose(b.omega, a.omega * math.sqrt(1.1), rtol=1e-12)    # omega ~ sqrt(EI), same shapes
    with pytest.raises(ValueError, match="ei must be > 0"):
        clamped_free_modes(L, -EI, RHO, 3)                                    # errors are not kept as results
    with pytest.raises(ValueError, match="ei must be > 0"):
        clamped_free_modes(L, -EI, RHO, 3)
