"""Fixed-step RK4 integration of the linkage models, torques held over each step.

The plant simulator advances the model once per communication cycle (``dt`` = 2 ms at
500 Hz) with the torques of that cycle held (zero-order hold), splitting the cycle into
``substeps`` classical Runge-Kutta steps.  RK4 is stable for ``omega h < 2.78`` and its
error per step on a mode is about ``(omega h)^5 / 120`` (``h = dt / substeps``): with the default
strip's highest retained (third) coupled mode near 100 Hz (610 rad/s), 2 ms and ``substeps = 2`` give
``omega h ~ 0.6``; ``substeps = 4`` halves it.

The state is carried as a Python list; a model's fused ``step_list`` (see
:mod:`fivebar_hil.model.kernels`) is used when it has one, else its plain-Python
``rhs_list(x, tau1, tau2, tau3)`` in :func:`rk4_list`.  Both are several times faster than numpy
for these small systems.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np

__all__ = ["step_rk4", "simulate", "rk4_list"]


class _Model(Protocol):
    """A model with ``rhs_list`` (and, optionally, a fused ``step_list(x, t1, t2, t3, h, nsteps)``)."""

    def rhs_list(self, x: list, tau1: float, tau2: float, tau3: float) -> list: ...


def rk4_list(f: Callable[..., list], x: list, tau: Sequence[float], h: float, steps: int) -> list:
    """``steps`` RK4 steps of size ``h`` (s) of ``dx/dt = f(x, *tau)`` on a plain list ``x``."""
    t1, t2, t3 = tau
    h2 = 0.5 * h
    h6 = h / 6.0
    for _ in range(steps):
        k1 = f(x, t1, t2, t3)
        k2 = f([a + h2 * b for a, b in zip(x, k1, strict=False)], t1, t2, t3)
        k3 = f([a + h2 * b for a, b in zip(x, k2, strict=False)], t1, t2, t3)
        k4 = f([a + h * b for a, b in zip(x, k3, strict=False)], t1, t2, t3)
        x = [a + h6 * (b + 2.0 * (c + d) + e) for a, b, c, d, e in zip(x, k1, k2, k3, k4, strict=False)]
    return x


def step_rk4(model: _Model, x: np.ndarray, tau: Sequence[float], dt: float, substeps: int = 1) -> np.ndarray:
    """Advance the state ``x`` (2 n,) by ``dt`` (s) under constant torques ``tau`` (3,), N m.

    ``substeps`` RK4 steps of ``dt / substeps`` each.  Returns a new array.
    """
    if substeps < 1:
        raise ValueError(f"substeps must be >= 1, got {substeps!r}")
    t1, t2, t3 = (float(v) for v in tau)
    xl = np.asarray(x, float).tolist()
    stepper = getattr(model, "step_list", None)
    if stepper is not None:
        return np.array(stepper(xl, t1, t2, t3, dt / substeps, int(substeps)))
    return np.array(rk4_list(model.rhs_list, xl, (t1, t2, t3), dt / substeps, int(substeps)))


def simulate(model: _Model, x0: np.ndarray, tau_fn: Callable[[float, np.ndarray], Sequence[float]],
             t_end: float, dt: float, substeps: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Integrate from ``x0`` for ``t_end`` (s) in cycles of ``dt`` (s), torques from ``tau_fn``.

    ``tau_fn(t, x) -> (tau1, tau2, tau3)`` (N m) is called at the start of every cycle with the
    state at that time (``x`` a list, for speed) and held over the cycle.  Returns ``(t, X)``:
    the times (m + 1,) and the states (m + 1, 2 n), ``m = round(t_end / dt)``.
    """
    if substeps < 1:
        raise ValueError(f"substeps must be >= 1, got {substeps!r}")
    m = int(round(t_end / dt))
    x = np.asarray(x0, float).tolist()
    h = dt / substeps
    stepper = getattr(model, "step_list", None)
    if stepper is None:
        f = model.rhs_list

        def stepper(x, t1, t2, t3, h, k):
            return rk4_list(f, x, (t1, t2, t3), h, k)
    out = [x]
    for k in range(m):
        tau = tau_fn(k * dt, x)
        x = stepper(x, float(tau[0]), float(tau[1]), float(tau[2]), h, substeps)
        out.append(x)
    return np.arange(m + 1) * dt, np.array(out)
