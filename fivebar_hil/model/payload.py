"""A change of the tip body (a part gripped or released): the full model's state mapped onto the new model.

The state of :class:`~fivebar_hil.model.flexible.FlexibleFiveBar` is ``x = [q1, q2, q3, eta, qd1, qd2, qd3,
etad]``; the modal coordinates ``eta`` are on the clamped-free modes *of the tip body*, which are orthonormal
in the mass metric ``<f, g> = int rho f g dx + m f(L) g(L) + J f'(L) g'(L)`` of that body's mass ``m`` and
rotary inertia ``J``.  When the tip body changes at an instant:

* **Positions** are continuous: the joints stay, and the deflection field ``w(x) = sum phi_i(x) eta_i`` is
  projected onto the new modes in the new metric, ``eta+ = T eta``, ``T_ji = <phi_j_new, phi_i_old>_new``
  (exact where the old field lies in the span of the new modes; the truncation error is what the retained
  modes cannot represent).
* **Velocities**: the field ``wdot`` is projected the same way (``qd_c``: joints unchanged, ``T etad``).
  A part that *leaves* (release) takes its own momentum with it and no impulse acts on the rest: the
  remaining material keeps its velocity, ``qd+ = qd_c``.  A part that *joins* at rest (grip) collides
  inelastically with the tip: no impulsive force acts through the joints (the drives' torques are finite),
  so the generalised momentum of structure + part is conserved, and the part had none:
  ``M_new(q) qd+ = (M_new(q) - M_part(q)) qd_c``, with ``M_part`` the part's own share of the new mass
  matrix, ``dm J_t^T J_t + dJ J_w^T J_w`` (``J_t`` the Jacobian of the tip point, ``J_w`` that of the tip
  body's rotation about the bending axis, ``qd1 cos q3 - w'(L)_dot``).  The kinetic energy lost is what an
  inelastic grip dissipates.

``map_payload_change(old, new, x)`` is a pure function of the two descriptions and the state.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fivebar_hil.config import RobotConfig
from fivebar_hil.model.beam import BeamModes, modes_for

__all__ = ["projection", "part_mass_matrix", "map_payload_change"]


def projection(old: BeamModes, new: BeamModes) -> np.ndarray:
    """``T`` (N_new, N_old): modal coordinates on ``old`` -> on ``new``, the projection in ``new``'s mass metric."""
    x, w = new.quadrature()
    pn, po = new.phi(x), old.phi(x)
    t = (pn * (new.rho * w)) @ po.T
    t += new.payload_mass * np.outer(new.tip, old.tip)
    t += new.payload_inertia * np.outer(new.tip_slope, old.tip_slope)
    return t


def part_mass_matrix(model, q: np.ndarray, mass: float, inertia: float, h: float = 1e-7) -> np.ndarray:
    """The mass matrix (n, n) of a tip part (point ``mass`` kg, rotary ``inertia`` kg m^2 about the bending
    axis) moving with the tip of ``model`` (a :class:`FlexibleFiveBar`) at generalised coordinates ``q``."""
    q = np.asarray(q, dtype=float)
    n = model.n
    jt = np.zeros((3, n))
    for i in range(n):
        dq = np.zeros(n)
        dq[i] = h
        jt[:, i] = (model.tip_position(q + dq) - model.tip_position(q - dq)) / (2 * h)
    jw = np.zeros(n)
    jw[0] = np.cos(q[2])
    if model.modes is not None:
        jw[3:] = -np.asarray(model.modes.tip_slope, dtype=float)
    return mass * jt.T @ jt + inertia * np.outer(jw, jw)


def map_payload_change(old: RobotConfig, new: RobotConfig, x: Sequence[float]) -> list[float]:
    """The full model's state ``x`` (2 n) with ``old``'s tip body mapped onto ``new``'s (see the module docstring).

    ``old`` and ``new`` differ in ``beam.payload_mass`` / ``beam.payload_inertia`` only.  A grip (mass, or
    else inertia, increases) conserves the generalised momentum with the part at rest; a release keeps the
    velocity field.
    """
    from fivebar_hil.model.flexible import FlexibleFiveBar

    mo, mn = modes_for(old.beam), modes_for(new.beam)
    n_modes = mo.n_modes
    if mn.n_modes != n_modes:
        raise ValueError("the two descriptions keep different numbers of modes")
    xa = np.asarray(x, dtype=float)
    n = 3 + n_modes
    if xa.shape != (2 * n,):
        raise ValueError(f"expected a state of {2 * n} numbers, got {xa.shape}")
    t = projection(mo, mn)
    q, qd = xa[:n].copy(), xa[n:].copy()
    q[3:] = t @ q[3:]
    qd[3:] = t @ qd[3:]
    dm = new.beam.payload_mass - old.beam.payload_mass
    dj = new.beam.payload_inertia - old.beam.payload_inertia
    if dm > 0 or (dm == 0 and dj > 0):              # gripped at rest: momentum of structure + part conserved
        model = FlexibleFiveBar(new)
        m_new = model.mass_matrix(q)
        m_part = part_mass_matrix(model, q, max(dm, 0.0), max(dj, 0.0))
        qd = np.linalg.solve(m_new, (m_new - m_part) @ qd)
    return q.tolist() + qd.tolist()
