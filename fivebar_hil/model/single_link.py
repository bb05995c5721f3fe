"""The single flexible link: a hub of inertia I_h driving a clamped strip (paper, eqs. 6-13).

The strip rotates in a horizontal plane about the hub axis.  Its points move by
``y(x, t) = theta(t) x + w(x, t)``: ``theta`` (rad) is the hub angle, ``w`` (m) the
elastic deflection in the frame rotating with the hub, expanded in the
clamped-free modes of :mod:`fivebar_hil.model.beam`,
``w = sum_i q_i phi_i(x)`` (``q_i`` in sqrt(kg)).  With generalised coordinates
``[theta, q_1 .. q_N]`` the linearised Lagrangian gives::

    M = [[I_h + I_b, gamma^T],      K = diag(0, omega_1^2 .. omega_N^2),   B = [1, 0 .. 0]^T
         [gamma,     I      ]]

with ``I_b = rho L^3/3 + m_p L^2 + J_p`` and ``gamma_i = int rho x phi_i + m_p L phi_i(L) + J_p phi_i'(L)``.
The hub entry of ``M^-1`` is ``1/S`` with the Schur complement
``S = I_h + I_b - sum gamma_i^2``.  The paper (eq. 11-13) replaces ``S`` by ``I_h``
through Bessel's equality ``I_b = sum gamma_i^2``, exact only for infinitely many
modes; ``paper_form=True`` reproduces that, the default uses the exact inverse
(a Rayleigh-Ritz model, whose frequencies bound the continuum's from above).

The continuum answer (hub of inertia I_h on a pinned axis, free or tip-loaded
strip) is :func:`exact_frequencies_hz`; the hub condition is
``EI y''(0) = -omega^2 I_h y'(0)``, the tip conditions those of :mod:`.beam`.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import scipy.linalg
from scipy.optimize import brentq

from fivebar_hil.config import RobotConfig
from fivebar_hil.model.beam import (
    BeamModes,
    _basis,
    _check_count,
    _dunkerley_lower,
    _tip_rows,
    clamped_free_modes,
    clamped_free_roots,
    find_roots,
    modes_for,
    pinned_free_roots,
)

if TYPE_CHECKING:  # python-control is imported where a state-space model is built (it loads slowly)
    import control

__all__ = [
    "single_link_matrices",
    "single_link_ss",
    "single_link_ss_from_config",
    "natural_frequencies_hz",
    "exact_frequencies_hz",
    "exact_roots",
    "clamped_free_hz",
    "pinned_free_hz",
    "OUTPUTS",
]

#: output names of :func:`single_link_ss`, in order (rad, m, strain)
OUTPUTS = ("hub_angle", "tip_deflection", "root_strain")


def _check_inertia(hub_inertia: float) -> float:
    v = float(hub_inertia)
    if not math.isfinite(v) or v < 0:
        raise ValueError(f"hub inertia must be finite and >= 0 (kg m^2), got {hub_inertia!r}")
    return v


def single_link_matrices(modes: BeamModes, hub_inertia: float,
                         paper_form: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mass ``M`` (kg m^2 / kg / sqrt(kg) m blocks), stiffness ``K`` and input ``B`` of the link.

    Coordinates ``[theta, q_1 .. q_N]``; ``M q'' + K q = B T`` with T the hub torque (N m).
    With ``paper_form`` the hub entry is ``I_h + sum gamma_i^2`` (so that the Schur
    complement is ``I_h``, the paper's eq. 13) instead of ``I_h + I_b``.
    """
    ih = _check_inertia(hub_inertia)
    g = np.asarray(modes.gamma, float)
    n = len(g)
    M = np.eye(n + 1)
    M[0, 0] = ih + (float(g @ g) if paper_form else modes.inertia_about_root)
    M[0, 1:] = g
    M[1:, 0] = g
    K = np.diag(np.concatenate([[0.0], modes.omega ** 2]))
    B = np.zeros(n + 1)
    B[0] = 1.0
    return M, K, B


def _inverse_mass(modes: BeamModes, hub_inertia: float, paper_form: bool) -> np.ndarray:
    """Closed-form inverse of M by its Schur complement S (I_h in the paper's form)."""
    g = np.asarray(modes.gamma, float)
    ih = _check_inertia(hub_inertia)
    s = ih if paper_form else ih + modes.inertia_about_root - float(g @ g)
    if not s > 0:
        raise ValueError("the paper's form needs a hub inertia > 0" if paper_form
                         else "mass matrix is singular (hub Schur complement <= 0)")
    n = len(g)
    inv = np.empty((n + 1, n + 1))
    inv[0, 0] = 1.0 / s
    inv[0, 1:] = -g / s
    inv[1:, 0] = -g / s
    inv[1:, 1:] = np.eye(n) + np.outer(g, g) / s
    return inv


def single_link_ss(modes: BeamModes, hub_inertia: float, *, paper_form: bool = False,
                   damping_ratio: float = 0.0, gauge_position: float = 0.0,
                   thickness: float | None = None) -> control.StateSpace:
    """Linear state-space model of the link (python-control ``StateSpace``).

    States ``[theta, theta_dot, q_1, q_1_dot, ..]`` (rad, rad/s, sqrt(kg), sqrt(kg)/s);
    input the hub torque T (N m); outputs :data:`OUTPUTS`: hub angle (rad), elastic
    tip deflection ``w(L)`` in the rotating frame (m), and the surface strain
    ``(thickness/2) w''(gauge_position)`` (dimensionless, tensile on the side facing
    negative ``w``).  ``thickness`` (m) defaults to ``modes.thickness``.  Modal damping
    adds ``2 damping_ratio omega_i q_i_dot`` to each modal equation.
    """
    import control

    if not 0.0 <= damping_ratio < 1.0:
        raise ValueError(f"damping ratio must be in [0, 1), got {damping_ratio!r}")
    h = modes.thickness if thickness is None else thickness
    if h is None or not h > 0:
        raise ValueError("single_link_ss needs the strip thickness (m) for the strain output")
    n = modes.n_modes
    minv = _inverse_mass(modes, hub_inertia, paper_form)
    _, K, Bq = single_link_matrices(modes, hub_inertia)
    D = np.diag(np.concatenate([[0.0], 2.0 * damping_ratio * modes.omega]))
    # first-order form in [positions, velocities], then interleave to [theta, theta_dot, q1, q1_dot, ..]
    A = np.block([[np.zeros((n + 1, n + 1)), np.eye(n + 1)], [-minv @ K, -minv @ D]])
    B = np.concatenate([np.zeros(n + 1), minv @ Bq])[:, None]
    C = np.zeros((3, 2 * (n + 1)))
    C[0, 0] = 1.0
    C[1, 1:n + 1] = modes.tip
    C[2, 1:n + 1] = modes.surface_strain(gauge_position, h)
    order = np.ravel(np.column_stack([np.arange(n + 1), np.arange(n + 1) + n + 1]))
    A = A[np.ix_(order, order)]
    B = B[order]
    C = C[:, order]
    states = ["theta", "theta_dot"] + [f"q{i}{d}" for i in range(1, n + 1) for d in ("", "_dot")]
    return control.ss(A, B, C, np.zeros((3, 1)), inputs=["torque"], outputs=list(OUTPUTS), states=states,
                      name="single_link_paper" if paper_form else "single_link")


def single_link_ss_from_config(cfg: RobotConfig, *, n_modes: int | None = None,
                               paper_form: bool = False) -> control.StateSpace:
    """:func:`single_link_ss` for a robot description: beam, ``joints[0].hub_inertia``, damping, gauge."""
    beam = cfg.beam
    return single_link_ss(modes_for(beam, n_modes), cfg.joints[0].hub_inertia, paper_form=paper_form,
                          damping_ratio=beam.damping_ratio, gauge_position=beam.gauge_position,
                          thickness=beam.thickness)


def natural_frequencies_hz(modes: BeamModes, hub_inertia: float, paper_form: bool = False) -> np.ndarray:
    """Nonzero natural frequencies (Hz, ascending) of the free, undamped, zero-torque link.

    Solves ``K v = w^2 M v`` and drops the rigid-body rotation (w = 0).
    """
    M, K, _ = single_link_matrices(modes, hub_inertia, paper_form)
    if paper_form and not hub_inertia > 0:
        raise ValueError("the paper's form needs a hub inertia > 0")
    w2 = np.sort(scipy.linalg.eigh(K, M, eigvals_only=True))[1:]
    return np.sqrt(np.clip(w2, 0.0, None)) / (2.0 * math.pi)


# --------------------------------------------------------------------------- continuum answers

def _omega_scale(length: float, ei: float, rho: float) -> float:
    """omega / (beta L)^2 = sqrt(EI / (rho L^4)) (rad/s)."""
    return math.sqrt(ei / (rho * length ** 4))


def _hub_no_payload(mu: float, lam: float) -> float:
    """[mu l^3 (1 + cos l cosh l) + (sin l cosh l - cos l sinh l)] / (cosh l (1 + mu l^3))."""
    m3 = mu * lam ** 3
    sech = 1.0 / math.cosh(lam) if lam < 700.0 else 0.0
    return (m3 * (sech + math.cos(lam)) + (math.sin(lam) - math.cos(lam) * math.tanh(lam))) / (1.0 + m3)


def _hub_matrix(lam: np.ndarray, mu: float, alpha: float, kappa: float) -> np.ndarray:
    """Scaled 4x4 conditions: y(0) = 0, f''(0) + mu l^3 f'(0) = 0 (hub), tip body at s = l."""
    lam = np.asarray(lam, float)
    zero = np.zeros_like(lam)
    m3 = mu * lam ** 3
    hub = (_basis(zero, lam, 2) + m3[..., None] * _basis(zero, lam, 1)) / (1.0 + m3)[..., None]
    moment, shear = _tip_rows(lam, alpha, kappa)
    return np.stack([_basis(zero, lam, 0), hub, moment, shear], axis=-2)


def exact_roots(n: int, inertia_ratio: float, mass_ratio: float = 0.0, tip_inertia_ratio: float = 0.0
                ) -> np.ndarray:
    """First ``n`` nonzero roots ``beta L`` of the hub-strip-tip-body continuum.

    ``inertia_ratio = mu = I_h / (rho L^3)``, ``mass_ratio = m_p / (rho L)``,
    ``tip_inertia_ratio = J_p / (rho L^3)``.  Without a tip body the root n lies
    between the clamped-free root n (mu -> inf) and the pinned-free root n (mu = 0).
    """
    n = _check_count(n)
    mu, a, k = float(inertia_ratio), float(mass_ratio), float(tip_inertia_ratio)
    if min(mu, a, k) < 0 or not all(map(math.isfinite, (mu, a, k))):
        raise ValueError("inertia and mass ratios must be finite and >= 0")
    if a == 0 and k == 0:
        if mu == 0:
            return pinned_free_roots(n)
        lo, hi = clamped_free_roots(n), pinned_free_roots(n)
        out = np.empty(n)
        for i in range(n):
            fa, fb = _hub_no_payload(mu, lo[i]), _hub_no_payload(mu, hi[i])
            if fa == 0.0 or fb == 0.0 or fa * fb > 0:     # root at a bracket end within round-off
                out[i] = lo[i] if abs(fa) <= abs(fb) else hi[i]
            else:
                out[i] = brentq(lambda z: _hub_no_payload(mu, z), lo[i], hi[i],
                                xtol=1e-14, rtol=4 * np.finfo(float).eps, maxiter=200)
        return out

    def det(lam: np.ndarray) -> np.ndarray:
        return np.linalg.det(_hub_matrix(lam, mu, a, k))

    # the hub roots lie above the clamped ones (a constraint theta = 0 raises frequencies)
    return find_roots(det, n, 0.9 * _dunkerley_lower(a, k))


def exact_frequencies_hz(length: float, ei: float, rho: float, hub_inertia: float, n: int,
                         payload_mass: float = 0.0, payload_inertia: float = 0.0) -> np.ndarray:
    """First ``n`` nonzero natural frequencies (Hz) of the continuum: hub on a pinned axis,
    clamped strip (length m, EI N m^2, rho kg/m), free tip or tip body (kg, kg m^2)."""
    lam = exact_roots(n, _check_inertia(hub_inertia) / (rho * length ** 3),
                      payload_mass / (rho * length), payload_inertia / (rho * length ** 3))
    return lam ** 2 * _omega_scale(length, ei, rho) / (2.0 * math.pi)


def clamped_free_hz(length: float, ei: float, rho: float, n: int,
                    payload_mass: float = 0.0, payload_inertia: float = 0.0) -> np.ndarray:
    """Natural frequencies (Hz) of the strip clamped at the root (the limit I_h -> inf)."""
    return clamped_free_modes(length, ei, rho, n, payload_mass, payload_inertia).frequencies_hz


def pinned_free_hz(length: float, ei: float, rho: float, n: int,
                   payload_mass: float = 0.0, payload_inertia: float = 0.0) -> np.ndarray:
    """Nonzero natural frequencies (Hz) of the strip pinned at the root (the limit I_h -> 0)."""
    return exact_frequencies_hz(length, ei, rho, 0.0, n, payload_mass, payload_inertia)
