"""Bending modes of a uniform Euler-Bernoulli beam clamped at its root.

The beam lies along ``0 <= x <= L`` (m), clamped at ``x = 0``; at ``x = L`` it is
free or carries a rigid tip body (point mass ``m_p``, rotary inertia ``J_p``
about the bending axis through the tip).  A mode ``phi_i(x)`` satisfies
``EI phi'''' = rho omega^2 phi`` with ``beta^4 = rho omega^2 / EI``, and the tip
conditions obtained from the Lagrangian of beam + tip body::

    EI phi''(L)  =  omega^2 J_p phi'(L)      (tip moment balances the body's rotary inertia)
    EI phi'''(L) = -omega^2 m_p phi(L)       (tip shear balances the body's translational inertia)

Modes are normalised with the generalised mass::

    int_0^L rho phi_i phi_j dx + m_p phi_i(L) phi_j(L) + J_p phi_i'(L) phi_j'(L) = delta_ij

so ``phi`` is in 1/sqrt(kg) (and its k-th derivative in 1/(sqrt(kg) m^k)); the
modal coordinates ``q_i`` are in sqrt(kg) and ``w(x, t) = sum_i q_i(t) phi_i(x)``.
The sign is fixed by ``phi_i''(0) > 0``.

Numerics
--------
A mode is written in the bounded basis ``cos(s), sin(s), exp(-s), exp(-(lambda - s))``
with ``s = beta x`` and ``lambda = beta L``, instead of the textbook
``cosh - cos - sigma (sinh - sin)`` whose terms grow like ``exp(lambda)`` and
cancel: here no term exceeds a few units, so high modes (n = 40) keep full
precision.  Frequency equations are written in the same basis (equivalently
divided by ``cosh lambda``) and solved by bracketing and Brent's method.
"""
from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import brentq

from fivebar_hil.config import BeamParams

__all__ = [
    "BeamModes",
    "clamped_free_roots",
    "pinned_free_roots",
    "clamped_free_modes",
    "modes_for",
    "tip_body_roots",
    "find_roots",
]

#: tolerance on the wavenumber roots (dimensionless beta*L)
_XTOL = 1e-14
_RTOL = 4.0 * np.finfo(float).eps


def _brent(f: Callable[[float], float], a: float, b: float) -> float:
    return float(brentq(f, a, b, xtol=_XTOL, rtol=_RTOL, maxiter=200))


def _check_count(n: int) -> int:
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ValueError(f"number of modes must be a positive integer, got {n!r}")
    return int(n)


# --------------------------------------------------------------------------- eigenvalues

def clamped_free_roots(n: int) -> np.ndarray:
    """The first ``n`` roots ``beta_n L`` of ``1 + cos(bL) cosh(bL) = 0`` (clamped-free beam).

    Solved as ``cos(bL) + 1/cosh(bL) = 0`` in the bracket ``(2n-1) pi/2 +/- pi/4``,
    where ``|sin|`` >= 1/sqrt(2) keeps the function monotone.
    """
    n = _check_count(n)

    def f(lam: float) -> float:
        return math.cos(lam) + (1.0 / math.cosh(lam) if lam < 700.0 else 0.0)

    out = np.empty(n)
    for k in range(1, n + 1):
        c = (2 * k - 1) * math.pi / 2.0
        out[k - 1] = _brent(f, c - math.pi / 4.0, c + math.pi / 4.0)
    return out


def pinned_free_roots(n: int) -> np.ndarray:
    """The first ``n`` nonzero roots ``beta_n L`` of ``tan(bL) = tanh(bL)`` (pinned-free beam).

    Solved as ``sin(bL) - cos(bL) tanh(bL) = 0`` in the bracket ``[n pi, n pi + pi/2]``
    around the asymptote ``(4n+1) pi/4``; the rigid-body root ``bL = 0`` is excluded.
    """
    n = _check_count(n)

    def f(lam: float) -> float:
        return math.sin(lam) - math.cos(lam) * math.tanh(lam)

    out = np.empty(n)
    for k in range(1, n + 1):
        out[k - 1] = _brent(f, k * math.pi, k * math.pi + math.pi / 2.0)
    return out


def find_roots(det: Callable[[np.ndarray], np.ndarray], n: int, start: float,
               step: float = 0.02) -> np.ndarray:
    """The first ``n`` roots above ``start`` of a continuous characteristic function.

    ``det`` maps an array of ``lambda`` values to an array of values; it is
    sampled on a grid of spacing ``step`` and every sign change is refined by
    Brent's method.  The function must be bounded (scaled) and have simple
    roots spaced by more than ``step``, as the scaled beam determinants here do
    (their roots are spaced by about pi).
    """
    n = _check_count(n)
    roots: list[float] = []
    lo = float(start)
    while len(roots) < n:
        grid = lo + step * np.arange(0, 2048 + 1)
        vals = det(grid)
        s = np.sign(vals)
        for i in np.nonzero(s[:-1] * s[1:] <= 0)[0]:
            a, b = grid[i], grid[i + 1]
            if vals[i] == 0.0:
                r = a
            else:
                r = _brent(lambda z: float(det(np.array([z]))[0]), a, b)
            if not roots or r - roots[-1] > 1e-9:
                roots.append(r)
            if len(roots) == n:
                break
        lo = grid[-1]
    return np.array(roots)


# --------------------------------------------------------------------------- bounded basis

def _basis(s: np.ndarray, lam: np.ndarray, k: int) -> np.ndarray:
    """k-th derivative (with respect to s) of [cos s, sin s, exp(-s), exp(-(lam - s))].

    ``s`` and ``lam`` broadcast together; the result has a trailing axis of 4.
    """
    s, lam = np.broadcast_arrays(np.asarray(s, float), np.asarray(lam, float))
    ph = k * math.pi / 2.0
    return np.stack([np.cos(s + ph), np.sin(s + ph), (-1.0) ** k * np.exp(-s), np.exp(-(lam - s))], axis=-1)


def _tip_rows(lam: np.ndarray, alpha: float, kappa: float) -> tuple[np.ndarray, np.ndarray]:
    """Scaled tip conditions at s = lam, for a tip body alpha = m_p/(rho L), kappa = J_p/(rho L^3).

    Moment:  f'' - kappa lam^3 f' = 0,   shear:  f''' + alpha lam f = 0  (derivatives in s).
    """
    k3 = kappa * lam ** 3
    a1 = alpha * lam
    moment = (_basis(lam, lam, 2) - k3[..., None] * _basis(lam, lam, 1)) / (1.0 + k3)[..., None]
    shear = (_basis(lam, lam, 3) + a1[..., None] * _basis(lam, lam, 0)) / (1.0 + a1)[..., None]
    return moment, shear


def _clamped_tip_matrix(lam: np.ndarray, alpha: float, kappa: float) -> np.ndarray:
    """4x4 boundary-condition matrices (..., 4, 4) of a clamped root and a tip body."""
    lam = np.asarray(lam, float)
    zero = np.zeros_like(lam)
    moment, shear = _tip_rows(lam, alpha, kappa)
    return np.stack([_basis(zero, lam, 0), _basis(zero, lam, 1), moment, shear], axis=-2)


def _dunkerley_lower(alpha: float, kappa: float) -> float:
    """Lower bound on the first clamped-tip-body root (Dunkerley: 1/w1^2 <= sum 1/w_k^2)."""
    lam_c = 1.8751040687119611
    return (1.0 / (lam_c ** -4 + alpha / 3.0 + kappa)) ** 0.25


def tip_body_roots(n: int, mass_ratio: float = 0.0, inertia_ratio: float = 0.0) -> np.ndarray:
    """First ``n`` roots ``beta L`` of a clamped beam carrying a tip body.

    ``mass_ratio = m_p / (rho L)``, ``inertia_ratio = J_p / (rho L^3)``; both zero
    gives :func:`clamped_free_roots`.
    """
    n = _check_count(n)
    if mass_ratio < 0 or inertia_ratio < 0:
        raise ValueError("tip mass and rotary inertia must be >= 0")
    if mass_ratio == 0 and inertia_ratio == 0:
        return clamped_free_roots(n)

    def det(lam: np.ndarray) -> np.ndarray:
        return np.linalg.det(_clamped_tip_matrix(lam, mass_ratio, inertia_ratio))

    return find_roots(det, n, 0.9 * _dunkerley_lower(mass_ratio, inertia_ratio))


# --------------------------------------------------------------------------- modes

def _gauss(n_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre nodes and weights on [0, 1]."""
    t, w = np.polynomial.legendre.leggauss(n_points)
    return 0.5 * (t + 1.0), 0.5 * w


@dataclass(frozen=True, eq=False)
class BeamModes:
    """Clamped-free modes of a (possibly tip-loaded) uniform beam.

    Attributes (SI):
        length: L (m).  ei: flexural rigidity EI (N m^2).  rho: mass per length (kg/m).
        payload_mass: tip point mass m_p (kg).  payload_inertia: tip rotary inertia J_p (kg m^2).
        beta: (n,) wavenumbers (1/m).  coefficients: (n, 4) coefficients of each mode on the
            bounded basis ``[cos bx, sin bx, exp(-bx), exp(-b(L-x))]`` (1/sqrt(kg)).
        thickness: section thickness in the bending direction (m), for surface strain, or None.

    Derived (filled in on construction):
        omega: (n,) natural frequencies (rad/s) of the beam clamped at its root.
        tip, tip_slope: phi_i(L) (1/sqrt(kg)), phi_i'(L) (1/(sqrt(kg) m)).
        root_curvature: phi_i''(0) (1/(sqrt(kg) m^2)).
        int_rho_phi: int rho phi_i dx + m_p phi_i(L) (sqrt(kg)); equals -rho phi_i'''(0)/beta^4.
        gamma: int rho x phi_i dx + m_p L phi_i(L) + J_p phi_i'(L) (sqrt(kg) m); equals
            rho phi_i''(0)/beta^4 (the root moment per unit omega^2 q_i), always > 0.
        inertia_about_root: I_b = rho L^3/3 + m_p L^2 + J_p (kg m^2).
    """

    length: float
    ei: float
    rho: float
    payload_mass: float
    payload_inertia: float
    beta: np.ndarray
    coefficients: np.ndarray = field(repr=False)
    thickness: float | None = None
    omega: np.ndarray = field(init=False)
    tip: np.ndarray = field(init=False, repr=False)
    tip_slope: np.ndarray = field(init=False, repr=False)
    root_curvature: np.ndarray = field(init=False, repr=False)
    int_rho_phi: np.ndarray = field(init=False, repr=False)
    gamma: np.ndarray = field(init=False, repr=False)
    inertia_about_root: float = field(init=False)

    def __post_init__(self) -> None:
        beta = np.array(self.beta, float)
        coef = np.array(self.coefficients, float).reshape(len(beta), 4)
        for name, arr in (("beta", beta), ("coefficients", coef)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        L = self.length
        sets = {
            "omega": beta ** 2 * math.sqrt(self.ei / self.rho),
            "tip": self.phi(L, 0),
            "tip_slope": self.phi(L, 1),
            "root_curvature": self.phi(0.0, 2),
            "int_rho_phi": -self.rho * self.phi(0.0, 3) / beta ** 4,
            "gamma": self.rho * self.phi(0.0, 2) / beta ** 4,
        }
        for name, arr in sets.items():
            arr = np.asarray(arr, float)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "inertia_about_root",
                           float(self.rho * L ** 3 / 3.0 + self.payload_mass * L ** 2 + self.payload_inertia))

    @property
    def n_modes(self) -> int:
        """Number of modes retained."""
        return len(self.beta)

    @property
    def mass(self) -> float:
        """Beam plus tip mass (kg)."""
        return self.rho * self.length + self.payload_mass

    @property
    def frequencies_hz(self) -> np.ndarray:
        """Clamped natural frequencies omega/(2 pi) (Hz)."""
        return self.omega / (2.0 * math.pi)

    def phi(self, x: float | np.ndarray, deriv: int = 0) -> np.ndarray:
        """Mode shapes (or their ``deriv``-th x-derivative) at ``x`` (m, 0 <= x <= L).

        Returns shape ``(n,)`` for a scalar ``x`` and ``(n, len(x))`` for an array,
        in 1/sqrt(kg) * m^-deriv.
        """
        if isinstance(deriv, bool) or int(deriv) != deriv or deriv < 0:
            raise ValueError(f"deriv must be a non-negative integer, got {deriv!r}")
        xa = np.asarray(x, float)
        scalar = xa.ndim == 0
        xa = np.atleast_1d(xa).ravel()
        tol = 1e-12 * self.length
        if np.any(~np.isfinite(xa)) or np.any(xa < -tol) or np.any(xa > self.length + tol):
            raise ValueError(f"x must lie on the beam, 0 <= x <= {self.length:g} m")
        xa = np.clip(xa, 0.0, self.length)
        b = self.beta[:, None]
        f = _basis(b * xa[None, :], b * self.length, int(deriv))      # (n, m, 4)
        out = np.einsum("nmk,nk->nm", f, self.coefficients) * b ** int(deriv)
        return out[:, 0] if scalar else out

    def surface_strain(self, x: float | np.ndarray, thickness: float | None = None) -> np.ndarray:
        """Surface bending strain per unit modal coordinate, ``(h/2) phi''(x)`` (1/sqrt(kg)).

        This is the strain of the surface fibre on the side facing negative ``w``
        (tensile where ``w'' > 0``).  ``thickness`` defaults to :attr:`thickness`.
        """
        h = self.thickness if thickness is None else thickness
        if h is None or not h > 0:
            raise ValueError("a positive section thickness is needed for the surface strain")
        return 0.5 * h * self.phi(x, 2)

    def deflection(self, q: np.ndarray, x: float | np.ndarray, deriv: int = 0) -> np.ndarray:
        """``sum_i q_i phi_i^(deriv)(x)`` for modal coordinates ``q`` (sqrt(kg)); deflection in m."""
        return np.asarray(q, float) @ self.phi(x, deriv)

    def quadrature(self, n_points: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Gauss-Legendre nodes (m) and weights (m) on [0, L], exact for these modes' products."""
        if n_points is None:
            n_points = 48 + 3 * int(math.ceil(float(self.beta[-1]) * self.length))
        t, w = _gauss(n_points)
        return t * self.length, w * self.length

    def mass_matrix(self, n_points: int | None = None) -> np.ndarray:
        """Generalised modal mass matrix by quadrature (identity up to round-off), (n, n)."""
        x, w = self.quadrature(n_points)
        p = self.phi(x)
        m = (p * (self.rho * w)) @ p.T
        m += self.payload_mass * np.outer(self.tip, self.tip)
        m += self.payload_inertia * np.outer(self.tip_slope, self.tip_slope)
        return m

    def stiffness_matrix(self, n_points: int | None = None) -> np.ndarray:
        """``int EI phi_i'' phi_j'' dx`` by quadrature (diag(omega^2) up to round-off), (n, n), 1/s^2."""
        x, w = self.quadrature(n_points)
        p = self.phi(x, 2)
        return (p * (self.ei * w)) @ p.T


def _no_payload_coefficients(lam: np.ndarray, rho: float, length: float) -> np.ndarray:
    """Coefficients of C[cosh - cos - sigma (sinh - sin)], C = 1/sqrt(rho L), on the bounded basis.

    cosh s - sigma sinh s = (1 + sigma)/2 e^{-s} + (1 - sigma)/2 e^{s}, and
    (1 - sigma) e^{lam}/2 = (sin - cos - e^{-lam}) / (1 - e^{-2 lam} + 2 sin e^{-lam}), computed without
    cancellation.
    """
    e = np.exp(-lam)
    den = 1.0 - e * e + 2.0 * np.sin(lam) * e
    sigma = (1.0 + e * e + 2.0 * np.cos(lam) * e) / den
    c4 = (np.sin(lam) - np.cos(lam) - e) / den
    c = 1.0 / math.sqrt(rho * length)
    return c * np.stack([-np.ones_like(lam), sigma, 0.5 * (1.0 + sigma), c4], axis=-1)


@functools.lru_cache(maxsize=256)
def clamped_free_modes(length: float, ei: float, rho: float, n_modes: int,
                       payload_mass: float = 0.0, payload_inertia: float = 0.0,
                       thickness: float | None = None) -> BeamModes:
    """The first ``n_modes`` modes of a beam clamped at x = 0, free or tip-loaded at x = L.

    length (m), ei (N m^2), rho (kg/m), payload_mass (kg), payload_inertia (kg m^2 about
    the bending axis at the tip), thickness (m, optional, for surface strain).
    """
    n = _check_count(n_modes)
    for name, v, strict in (("length", length, True), ("ei", ei, True), ("rho", rho, True),
                            ("payload_mass", payload_mass, False), ("payload_inertia", payload_inertia, False)):
        if not math.isfinite(v) or (v <= 0 if strict else v < 0):
            raise ValueError(f"{name} must be {'> 0' if strict else '>= 0'} and finite, got {v!r}")
    alpha = payload_mass / (rho * length)
    kappa = payload_inertia / (rho * length ** 3)
    lam = tip_body_roots(n, alpha, kappa)
    if alpha == 0 and kappa == 0:
        coef = _no_payload_coefficients(lam, rho, length)
    else:
        mats = _clamped_tip_matrix(lam, alpha, kappa)
        coef = np.linalg.svd(mats)[2][:, -1, :]          # null vectors, unit norm
    beta = lam / length
    raw = BeamModes(length, ei, rho, payload_mass, payload_inertia, beta, coef, thickness)
    if alpha != 0 or kappa != 0:
        scale = 1.0 / np.sqrt(np.diag(raw.mass_matrix()))
        scale *= np.sign(raw.root_curvature)
        raw = BeamModes(length, ei, rho, payload_mass, payload_inertia, beta, coef * scale[:, None], thickness)
    return raw


def modes_for(beam: BeamParams, n_modes: int | None = None) -> BeamModes:
    """Modes of a configured strip (:class:`fivebar_hil.config.BeamParams`), ``beam.n_modes`` by default."""
    return clamped_free_modes(beam.length, beam.ei, beam.rho, beam.n_modes if n_modes is None else n_modes,
                              beam.payload_mass, beam.payload_inertia, beam.thickness)
