"""Joint-1 vibration damping: LQR on the joint-1 + modal subsystem, scheduled on (q2, q3).

The paper's conclusion: joints 2-3 run a rigid-body controller while joint 1
damps the flexible link's vibration.  The law here is a discrete LQR
(python-control ``dlqr``) on the augmented discrete joint-1 + modal model
(any :class:`DiscreteModel`: state s = [q1, eta, qd1, etad, u_prev]),
tracking a joint-1 reference:

    u = u_ff - K(q2, q3) (s_hat - s_ref),   s_ref = [q1_ref, eta_ref, qd1_ref, etad_ref, u_ff]

with the feed-forward u_ff = J1 qdd1_ref + friction (J1 the joint-1 inertia
at (q2, q3)) and the quasi-static modal reference that a rigid reference
motion implies: from eq. 32, eta_ref = -c qdd1_ref / omega^2 and
etad_ref = -c qddd1_ref / omega^2 (c the coupling column).  Without it the
LQR would fight the deflection every acceleration needs.  Weights: joint-1 error, tip deflection (through the
mode shapes' tip values), modal velocities, torque.
"""
from __future__ import annotations

from dataclasses import dataclass

import control
import numpy as np

from typing import Any, Protocol


class DiscreteModel(Protocol):
    """The augmented discrete joint-1 + modal model: ``s[k+1] = ad s[k] + bd u[k]``, tip = ``tip_row @ s``."""

    @property
    def ad(self) -> np.ndarray: ...       # (dim, dim)

    @property
    def bd(self) -> np.ndarray: ...       # (dim, 1)

    @property
    def tip_row(self) -> np.ndarray: ...  # (dim,), m per unit state

    @property
    def n(self) -> int: ...               # 1 + number of modes

    @property
    def period(self) -> float: ...        # s

    @property
    def dim(self) -> int: ...


@dataclass(frozen=True)
class DampingWeights:
    """LQR weights (SI): errors that cost as much as one N*m of torque."""

    q1_error: float = 0.01         # rad
    qd1_error: float = 0.2         # rad/s
    tip_deflection: float = 1e-5   # m
    modal_velocity: float = 2e-4   # sqrt(kg)*m/s
    torque: float = 1.0            # N*m
    q1_integral: float | None = 1e-3  # rad*s of integrated joint-1 error; None: no integral action (plain LQR)


def lqr_gain(d: DiscreteModel, w: DampingWeights) -> np.ndarray:
    """The LQR gain K (1, dim) on the augmented discrete model (Bryson-style weights)."""
    return lqi_gain(d, w)[0]


def lqi_gain(d: DiscreteModel, w: DampingWeights) -> tuple[np.ndarray, float]:
    """The gains (K (1, dim), ki) of the LQR on the discrete model, augmented with the integrated joint-1 error.

    With ``w.q1_integral`` the state is extended by ``xi[k+1] = xi[k] + P q1[k]``
    (the error's integral, rad*s) weighted like the other errors, and the law is
    ``u = -K s - ki xi``; without it ``ki = 0`` and K is the plain LQR.
    """
    n, dim = d.n, d.dim
    q = np.zeros((dim, dim))
    q[0, 0] = 1.0 / w.q1_error ** 2
    q[n, n] = 1.0 / w.qd1_error ** 2
    tip = d.tip_row[:dim]
    q += np.outer(tip, tip) / w.tip_deflection ** 2
    for i in range(1, n):
        q[n + i, n + i] += 1.0 / w.modal_velocity ** 2
    q[:2 * n, :2 * n] += 1e-9 * np.eye(2 * n)  # keep Q positive semi-definite numerically
    r = np.array([[1.0 / w.torque ** 2]])
    if w.q1_integral is None:
        k, _, _ = control.dlqr(d.ad, d.bd, q, r)
        return np.asarray(k), 0.0
    a = np.zeros((dim + 1, dim + 1))
    a[:dim, :dim] = d.ad
    a[dim, 0] = d.period
    a[dim, dim] = 1.0
    b = np.vstack([d.bd, [[0.0]]])
    qa = np.zeros((dim + 1, dim + 1))
    qa[:dim, :dim] = q
    qa[dim, dim] = 1.0 / w.q1_integral ** 2
    k, _, _ = control.dlqr(a, b, qa, r)
    k = np.asarray(k)
    return k[:, :dim], float(k[0, dim])


class DampingController:
    """Scheduled LQR for joint 1.  Pure: ``torque(s_hat, q1_ref, qd1_ref, u_ff, q2, q3) -> N*m``."""

    def __init__(self, gains: Any, n: int):
        self.gains = gains
        self.n = n

    def torque(self, s_hat: np.ndarray, s_ref: np.ndarray, u_ff: float, q2: float, q3: float) -> float:
        """Joint-1 torque (N*m) from the estimate ``s_hat`` and the reference state ``s_ref`` (see module doc)."""
        k = self.gains.at(q2, q3)[0]
        return float(u_ff - k @ (s_hat - s_ref))


def reference_state(n: int, q1: float, qd1: float, qdd1: float, qddd1: float, modal_gain: np.ndarray,
                    u_ff: float) -> np.ndarray:
    """s_ref = [q1, eta_ref, qd1, etad_ref, u_ff] with eta_ref = g * qdd1, etad_ref = g * qddd1, g = -c / omega^2."""
    s = np.empty(2 * n + 1)
    s[0] = q1
    s[1:n] = modal_gain * qdd1
    s[n] = qd1
    s[n + 1:2 * n] = modal_gain * qddd1
    s[2 * n] = u_ff
    return s
