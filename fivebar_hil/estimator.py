"""Kalman filter of the joint-1 + modal subsystem, scheduled on (q2, q3).

Model: :mod:`fivebar_hil.model.joint1` (paper eqs. 29 and 32, discretised at
the loop period with the drive's one-cycle torque delay).  Measurements: the
joint-1 encoder (rad) and the root strain gauge (surface strain, -).

Two paths with the same model and noise:

* ``fast`` (default): the steady-state (predictor-corrector) Kalman gain, solved
  once per grid point from the discrete algebraic Riccati equation and
  interpolated in (q2, q3); one update is a few small matrix products.
* ``filterpy``: filterpy's ``KalmanFilter`` with its full covariance
  predict/update each cycle (F, B scheduled the same way), for checking and
  for users who want the time-varying gain.

Noise covariances (documented in docs/estimator.md):

* encoder: uniform quantisation, variance q^2/12 with q = one increment at the joint;
* strain: gauge noise std (GaugeParams.noise_std) plus ADC quantisation, variance
  sigma^2 + c^2/12 with c = strain per count;
* process: a torque disturbance at joint 1 of std ``torque_std`` (N*m; the drive's
  per-mille quantisation, friction and the unmodelled coupling from joints 2-3),
  plus a small modal force noise ``modal_std`` (sqrt(kg)*m/s^2) for the
  truncated/neglected terms; held constant over a period.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_discrete_are

from .model.joint1 import DiscreteJoint1, Scheduled, ScheduleGrid


@dataclass(frozen=True)
class NoiseModel:
    """Standard deviations of the estimator's noises (SI)."""

    encoder_std: float          # rad
    strain_std: float           # strain
    torque_std: float = 0.05    # N*m, process noise on joint 1's torque
    modal_std: float = 0.02     # sqrt(kg)*m/s^2, process noise on each modal acceleration

    def measurement_cov(self) -> np.ndarray:
        return np.diag([self.encoder_std ** 2, self.strain_std ** 2])

    def process_cov(self, d: DiscreteJoint1, b_cont_col: np.ndarray) -> np.ndarray:
        """Qd for the augmented state: torque noise through joint 1's input column, modal force noise on the modes."""
        n, p = d.n, d.period
        dim = d.dim
        q = np.zeros((dim, dim))
        # torque disturbance held over one period: enters like the applied torque (velocity kick + position term)
        g = np.zeros(dim)
        g[:n] = 0.5 * p * p * b_cont_col
        g[n:2 * n] = p * b_cont_col
        q += self.torque_std ** 2 * np.outer(g, g)
        for i in range(1, n):
            gi = np.zeros(dim)
            gi[i] = 0.5 * p * p
            gi[n + i] = p
            q += self.modal_std ** 2 * np.outer(gi, gi)
        return q


def steady_state_gain(d: DiscreteJoint1, qd: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Steady-state Kalman gain L (dim, 2) of the corrector and the prior covariance P (dim, dim)."""
    p = solve_discrete_are(d.ad.T, d.c.T, qd, r)
    s = d.c @ p @ d.c.T + r
    gain = p @ d.c.T @ np.linalg.inv(s)
    return gain, p


@dataclass
class EstimatorDesign:
    """Tabulated models and gains over the schedule grid."""

    grid: ScheduleGrid
    ad: Scheduled
    bd: Scheduled
    gain: Scheduled
    qd: Scheduled
    c: np.ndarray
    r: np.ndarray
    tip_row: np.ndarray
    n: int


class ModalEstimator:
    """Estimates s = [q1, eta, qd1, etad, u_prev] from the joint-1 encoder and the root strain.

    Call order each cycle: ``correct(y, q2, q3)`` with the SYNC-time measurement
    (returns the posterior state), then ``predict(u, q2, q3)`` with the torque just
    commanded (it acts from the next SYNC).
    """

    def __init__(self, design: EstimatorDesign, x0: np.ndarray | None = None, mode: str = "fast"):
        if mode not in ("fast", "filterpy"):
            raise ValueError(f"estimator mode {mode!r}: must be 'fast' or 'filterpy'")
        self.design = design
        self.mode = mode
        dim = design.c.shape[1]
        self.x = np.zeros(dim) if x0 is None else np.array(x0, dtype=float)
        self._kf = None
        if mode == "filterpy":
            from filterpy.kalman import KalmanFilter

            kf = KalmanFilter(dim_x=dim, dim_z=2, dim_u=1)
            kf.x = self.x.reshape(-1, 1).copy()
            kf.H = design.c.copy()
            kf.R = design.r.copy()
            g = design.grid
            mid = (float(g.q2[len(g.q2) // 2]), float(g.q3[len(g.q3) // 2]))
            _, kf.P = steady_state_gain_for(design, *mid)
            self._kf = kf
        self.last_innovation = np.zeros(2)
        self.last_innovation_cov = design.r.copy()

    def correct(self, y: np.ndarray, q2: float, q3: float) -> np.ndarray:
        """Measurement update with y = [q1 (rad), strain (-)]; returns the posterior state."""
        if self._kf is None:
            innov = y - self.design.c @ self.x
            self.x = self.x + self.design.gain.at(q2, q3) @ innov
            self.last_innovation = innov
            return self.x
        kf = self._kf
        kf.update(np.asarray(y, dtype=float).reshape(-1, 1))
        self.last_innovation = np.asarray(kf.y).ravel().copy()
        self.last_innovation_cov = np.asarray(kf.S).copy()
        self.x = np.asarray(kf.x).ravel().copy()
        return self.x

    def correct_with(self, y: np.ndarray, gain: np.ndarray) -> np.ndarray:
        """Fast-path measurement update with an already interpolated gain (see ScheduleBank)."""
        innov = y - self.design.c @ self.x
        self.x = self.x + gain @ innov
        self.last_innovation = innov
        return self.x

    def predict_with(self, u: float, ad: np.ndarray, bd: np.ndarray) -> None:
        """Fast-path time update with already interpolated model matrices."""
        self.x = ad @ self.x + bd[:, 0] * u

    def predict(self, u: float, q2: float, q3: float) -> None:
        """Time update with the torque u (N*m) commanded this cycle."""
        if self._kf is None:
            self.x = self.design.ad.at(q2, q3) @ self.x + self.design.bd.at(q2, q3)[:, 0] * u
            return
        kf = self._kf
        kf.F = self.design.ad.at(q2, q3)
        kf.B = self.design.bd.at(q2, q3)
        kf.Q = self.design.qd.at(q2, q3)
        kf.predict(u=np.array([[u]]))
        self.x = np.asarray(kf.x).ravel().copy()

    @property
    def covariance(self) -> np.ndarray | None:
        return None if self._kf is None else np.asarray(self._kf.P)

    def tip_deflection(self) -> float:
        """Estimated tip deflection (m)."""
        return float(self.design.tip_row @ self.x)


def steady_state_gain_for(design: EstimatorDesign, q2: float, q3: float) -> tuple[np.ndarray, np.ndarray]:
    """Recompute the steady-state gain and prior covariance at one (q2, q3) from the tabulated model."""
    d = DiscreteJoint1(design.ad.at(q2, q3), design.bd.at(q2, q3), design.c, 0.0, design.tip_row, design.n)
    return steady_state_gain(d, design.qd.at(q2, q3), design.r)
