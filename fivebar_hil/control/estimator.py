"""Kalman filter of the joint-1 + modal subsystem, scheduled on (q2, q3).

Model: :mod:`fivebar_hil.model.joint1` (paper eqs. 29 and 32, discretised at
the loop period with the drive's one-cycle torque delay).  Measurements: the
joint-1 encoder (rad) and the root strain gauge (surface strain, -).

Two filters with the same model and noise (:class:`EstimatorKind`, :func:`make_estimator`):

* :class:`SteadyStateFilter` (``fast``, default): the steady-state (predictor-corrector)
  Kalman gain, solved once per grid point from the discrete algebraic Riccati equation
  and interpolated in (q2, q3); one update is a few small matrix products.
* :class:`CovarianceFilter` (``filterpy``): filterpy's ``KalmanFilter`` with its full
  covariance predict/update each cycle (F, B scheduled the same way), for checking and
  for users who want the time-varying gain.

Each owns its schedule: ``correct(y, q2, q3)``, then ``predict(u)`` at that configuration.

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

from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from typing import Protocol

import numpy as np
from scipy.linalg import solve_discrete_are

from fivebar_hil.model.joint1 import DiscreteJoint1, Scheduled, ScheduleGrid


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


class EstimatorKind(StrEnum):
    """Which Kalman filter runs (``run --estimator``)."""

    FAST = "fast"            #: the steady-state gain, interpolated in (q2, q3): :class:`SteadyStateFilter`
    FILTERPY = "filterpy"    #: filterpy's full covariance predict/update: :class:`CovarianceFilter`


class Schedule(Protocol):
    """The cycle's blend of the tabulated models at (q2, q3): ``at(q2, q3)`` -> name -> array (``gain``, ``ad``,
    ``bd``, ...), one blend per configuration (the same (q2, q3) again returns the same blend)."""

    def at(self, q2: float, q3: float) -> Mapping[str, np.ndarray]: ...


class ModalEstimator(ABC):
    """Estimates s = [q1, eta, qd1, etad, u_prev] from the joint-1 encoder and the root strain.

    Call order each cycle: :meth:`correct` with the SYNC-time measurement and the cycle's (q2, q3) (returns
    the posterior state), then :meth:`predict` with the torque just commanded (it acts from the next SYNC),
    scheduled at the configuration of the last correction.  ``schedule``: the tables' blend, shared with the
    controller so that one blend serves both in a cycle.
    """

    kind: EstimatorKind

    def __init__(self, design: EstimatorDesign, schedule: Schedule, x0: np.ndarray | None = None):
        self.design = design
        self.schedule = schedule
        dim = design.c.shape[1]
        self.x = np.zeros(dim) if x0 is None else np.array(x0, dtype=float)
        self.last_innovation = np.zeros(2)
        self.last_innovation_cov = design.r.copy()
        #: (q2, q3) of the last correction (rad): where the next predict is scheduled; None before the first
        self.configuration: tuple[float, float] | None = None

    @abstractmethod
    def correct(self, y: np.ndarray, q2: float, q3: float) -> np.ndarray:
        """Measurement update with y = [q1 (rad), strain (-)] at (q2, q3) (rad); returns the posterior state."""

    @abstractmethod
    def predict(self, u: float) -> None:
        """Time update with the torque u (N*m) commanded this cycle, at the last correction's configuration
        (nothing before the first correction: there is no configuration to schedule on yet)."""

    @property
    def covariance(self) -> np.ndarray | None:
        """The state covariance where the filter carries one (None for the steady-state gain)."""
        return None

    def tip_deflection(self) -> float:
        """Estimated tip deflection (m)."""
        return self.tip_of(self.x)

    def tip_of(self, x: np.ndarray) -> float:
        """The tip deflection (m) of a state ``x`` of this filter."""
        return float(self.design.tip_row @ x)


class SteadyStateFilter(ModalEstimator):
    """The steady-state (predictor-corrector) Kalman gain of each grid point, blended in (q2, q3): a few small
    matrix products a cycle."""

    kind = EstimatorKind.FAST

    def correct(self, y: np.ndarray, q2: float, q3: float) -> np.ndarray:
        gain = self.schedule.at(q2, q3)["gain"]
        self.configuration = (q2, q3)
        innov = y - self.design.c @ self.x
        self.x = self.x + gain @ innov
        self.last_innovation = innov
        return self.x

    def predict(self, u: float) -> None:
        at = self.configuration
        if at is None:
            return
        s = self.schedule.at(*at)
        self.x = s["ad"] @ self.x + s["bd"][:, 0] * u


class ScheduledMeasurementFilter(SteadyStateFilter):
    """:class:`SteadyStateFilter` whose measurement matrix and tip row are scheduled too (the schedule's ``cmat``
    and ``tip``): the gauge's and the tip's mode shapes of tables over the payload."""

    #: the schedule's tip row of its last blend (a view the blends overwrite in place), once known
    _tip: np.ndarray | None = None

    def correct(self, y: np.ndarray, q2: float, q3: float) -> np.ndarray:
        s = self.schedule.at(q2, q3)
        self.configuration = (q2, q3)
        innov = y - s["cmat"] @ self.x
        self.x = self.x + s["gain"] @ innov
        self.last_innovation = innov
        self._tip = s["tip"]
        return self.x

    def tip_of(self, x: np.ndarray) -> float:
        # the blend of the last correction or prediction: both are at the configuration the filter is at
        tip = self._tip
        return float((self.design.tip_row if tip is None else tip) @ x)


class CovarianceFilter(ModalEstimator):
    """filterpy's ``KalmanFilter`` with its full covariance predict/update each cycle (F, B, Q scheduled on the
    grid), for checking the steady-state path and for users who want the time-varying gain."""

    kind = EstimatorKind.FILTERPY

    def __init__(self, design: EstimatorDesign, schedule: Schedule, x0: np.ndarray | None = None):
        super().__init__(design, schedule, x0)
        from filterpy.kalman import KalmanFilter

        dim = design.c.shape[1]
        kf = KalmanFilter(dim_x=dim, dim_z=2, dim_u=1)
        kf.x = self.x.reshape(-1, 1).copy()
        kf.H = design.c.copy()
        kf.R = design.r.copy()
        g = design.grid
        mid = (float(g.q2[len(g.q2) // 2]), float(g.q3[len(g.q3) // 2]))
        _, kf.P = steady_state_gain_for(design, *mid)
        self.kf = kf

    def correct(self, y: np.ndarray, q2: float, q3: float) -> np.ndarray:
        kf = self.kf
        self.configuration = (q2, q3)
        kf.update(np.asarray(y, dtype=float).reshape(-1, 1))
        self.last_innovation = np.asarray(kf.y).ravel().copy()
        self.last_innovation_cov = np.asarray(kf.S).copy()
        self.x = np.asarray(kf.x).ravel().copy()
        return self.x

    def predict(self, u: float) -> None:
        at = self.configuration
        if at is None:
            return
        kf, d = self.kf, self.design
        kf.F = d.ad.at(*at)
        kf.B = d.bd.at(*at)
        kf.Q = d.qd.at(*at)
        kf.predict(u=np.array([[u]]))
        self.x = np.asarray(kf.x).ravel().copy()

    @property
    def covariance(self) -> np.ndarray:
        return np.asarray(self.kf.P)


class _OwnSchedule:
    """A schedule of the estimator's own tables alone (an estimator used without a controller host)."""

    def __init__(self, design: EstimatorDesign):
        self.design = design

    def at(self, q2: float, q3: float) -> dict[str, np.ndarray]:
        d = self.design
        return {"gain": d.gain.at(q2, q3), "ad": d.ad.at(q2, q3), "bd": d.bd.at(q2, q3)}


def make_estimator(kind: EstimatorKind | str, design: EstimatorDesign, schedule: Schedule | None = None,
                   x0: np.ndarray | None = None, scheduled_measurement: bool = False) -> ModalEstimator:
    """The filter of ``kind`` on ``design`` (``schedule``: the shared blend; default: its own tables').
    ``scheduled_measurement``: the schedule carries the measurement matrix and tip row too (``cmat``, ``tip``;
    the steady-state filter only)."""
    try:
        kind = EstimatorKind(kind)
    except ValueError:
        raise ValueError(f"estimator {kind!r}: must be one of {', '.join(k.value for k in EstimatorKind)}") from None
    if scheduled_measurement and kind is not EstimatorKind.FAST:
        raise ValueError(f"estimator {kind.value!r}: the tables over the payload run with the steady-state filter "
                         f"({EstimatorKind.FAST.value!r}) only")
    cls: type[ModalEstimator] = SteadyStateFilter if kind is EstimatorKind.FAST else CovarianceFilter
    if scheduled_measurement:
        cls = ScheduledMeasurementFilter
    return cls(design, schedule if schedule is not None else _OwnSchedule(design), x0)


def steady_state_gain_for(design: EstimatorDesign, q2: float, q3: float) -> tuple[np.ndarray, np.ndarray]:
    """Recompute the steady-state gain and prior covariance at one (q2, q3) from the tabulated model."""
    d = DiscreteJoint1(design.ad.at(q2, q3), design.bd.at(q2, q3), design.c, 0.0, design.tip_row, design.n)
    return steady_state_gain(d, design.qd.at(q2, q3), design.r)
