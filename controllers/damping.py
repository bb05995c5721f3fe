"""Joint-1 vibration damping by LQI, in one place: the weights, the gain design, its tables, the law.

The paper's conclusion: joints 2-3 run a rigid-body controller while joint 1
damps the flexible link's vibration.  The law here is a discrete LQR with integral
action (:func:`dlqr` on SciPy's Riccati solver, :func:`lqi_gain`) on the augmented discrete joint-1 +
modal model (any :class:`DiscreteModel`: state s = [q1, eta, qd1, etad, u_prev]), designed
at every point of the harness's (q2, q3) schedule grid (:func:`lqi_tables`) and blended
between them each cycle, tracking a joint-1 reference (:class:`Lqi`):

    u = u_ff - K(q2, q3) (s_hat - s_ref) - ki(q2, q3) xi,   s_ref = [q1_ref, eta_ref, qd1_ref, etad_ref, u_ff]

with the feed-forward u_ff = J1 qdd1_ref + friction (J1 the joint-1 inertia
at (q2, q3)) and the quasi-static modal reference that a rigid reference
motion implies: from eq. 32, eta_ref = -c qdd1_ref / omega^2 and
etad_ref = -c qddd1_ref / omega^2 (c the coupling column).  Without it the
LQR would fight the deflection every acceleration needs.  Weights: joint-1 error, tip deflection (through the
mode shapes' tip values), modal velocities, torque.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from scipy.linalg import solve_discrete_are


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
        return dlqr(d.ad, d.bd, q, r), 0.0
    a = np.zeros((dim + 1, dim + 1))
    a[:dim, :dim] = d.ad
    a[dim, 0] = d.period
    a[dim, dim] = 1.0
    b = np.vstack([d.bd, [[0.0]]])
    qa = np.zeros((dim + 1, dim + 1))
    qa[:dim, :dim] = q
    qa[dim, dim] = 1.0 / w.q1_integral ** 2
    k = dlqr(a, b, qa, r)
    return k[:, :dim], float(k[0, dim])


def dlqr(a: np.ndarray, b: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """The discrete LQR gain K of ``u = -K x`` for ``x[k+1] = a x + b u`` and the cost ``sum x'q x + u'r u``.

    SciPy's Riccati solver (what python-control's ``dlqr`` runs without slycot), called directly: importing
    python-control brings scipy.signal and matplotlib in, 2-3 s at every start of a run."""
    x = solve_discrete_are(a, b, q, r)
    return np.linalg.solve(b.T @ x @ b + r, b.T @ x @ a)


#: LQI tables already designed, by (weights, the models' matrices): a sweep designs each description once
_TABLES: dict[tuple, dict[str, list[np.ndarray]]] = {}


def lqi_tables(points: Sequence[Any], w: DampingWeights) -> dict[str, list[np.ndarray]]:
    """The LQI at every schedule point (``points``: :class:`~controllers.interface.Joint1Point`, the
    ``model`` of each a :class:`DiscreteModel`): ``k`` (1, dim) and ``ki`` (1,) per point, in their order.

    Pure; the result of the same models and weights is kept (designing 25 points takes tens of ms)."""
    key = (w, tuple(p.model.ad.tobytes() + p.model.bd.tobytes() + p.model.tip_row.tobytes() for p in points))
    out = _TABLES.get(key)
    if out is None:
        if len(_TABLES) >= 32:
            _TABLES.clear()
        k, ki = [], []
        for p in points:
            kk, kki = lqi_gain(p.model, w)
            k.append(kk)
            ki.append(np.array([kki]))
        out = _TABLES[key] = {"k": k, "ki": ki}
    return out


class Lqi:
    """The joint-1 law with integral action on the blended tables (``k``, ``ki``; see the module docstring).

    ``period`` (s), ``torque_max`` (N*m) of joint 1, ``integral_limit`` (N*m) the most ``ki xi`` may give,
    ``integral``: integral action on (``ki`` used) or off.  State: ``xi``, the integrated joint-1 error (rad*s).
    """

    def __init__(self, period: float, torque_max: float, integral_limit: float, integral: bool = True):
        self.period = period
        self.torque_max = torque_max
        self.integral_limit = integral_limit
        self.integral = integral
        self.xi = 0.0

    def torque(self, s_hat: np.ndarray, s_ref: np.ndarray, u_ff: float, k: np.ndarray, ki: float,
               e1: float, integrate: bool = True) -> float:
        """Joint-1 torque (N*m): ``u_ff - k (s_hat - s_ref) - ki xi``; then (``integrate``) ``xi`` integrates the
        joint-1 error ``e1`` (rad) of this SYNC, bounded so that ``ki xi`` stays within ``integral_limit`` and the
        total within the drive's limit (no wind-up); else it holds."""
        u = u_ff - float(k @ (s_hat - s_ref))
        ki = ki if self.integral else 0.0
        tau = u - ki * self.xi
        if ki and integrate:
            self.xi = bounded_integral(self.xi + self.period * e1, ki, u, self.integral_limit, self.torque_max)
        return tau


def bounded_integral(xi: float, ki: float, u: float, limit: float, torque_max: float) -> float:
    """``xi`` (rad*s) bounded so that ``ki xi`` stays within ``limit`` N*m and ``u + ki xi`` within
    ``torque_max`` (no wind-up)."""
    room = max(torque_max - abs(u), 0.0)
    bound = min(limit, room) / ki if ki > 0 else 0.0
    return max(-bound, min(bound, xi))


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
