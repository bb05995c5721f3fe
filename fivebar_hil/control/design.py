"""Controller and estimator design for a robot description: the tables the loop runs on.

Everything here is computed once before the loop starts: the joint-1 + modal
models over a (q2, q3) schedule grid (from the simplified 5-bar model, or the
single-link model), their discretisations at the loop period and the Kalman
gains.  A controller designs its own tables from these models (the damping
law's in :mod:`controllers.damping`) and adds them to the same blend.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from controllers.interface import Joint1Point
from fivebar_hil.config import RobotConfig, RobotKind
from fivebar_hil.control.estimator import EstimatorDesign, NoiseModel, steady_state_gain
from fivebar_hil.devices import gauge_scaling, joint_scaling
from fivebar_hil.model.beam import BeamModes, modes_for
from fivebar_hil.model.joint1 import DiscreteJoint1, Joint1Model, ScheduleBank, Scheduled, ScheduleGrid, discretise


def joint1_model(cfg: RobotConfig, q2: float, q3: float, modes: BeamModes, model=None) -> Joint1Model:
    """The continuous joint-1 + modal model at (q2, q3) (rad).

    For the 5-bar, ``model`` is the simplified :class:`FlexibleFiveBar`; its mass
    matrix block over [q1, eta] is used.  For the single link, the hub model
    of :func:`single_link_matrices` (independent of q2, q3).
    """
    n_modes = modes.n_modes
    if cfg.kind is RobotKind.SINGLE_LINK:
        from fivebar_hil.model.single_link import single_link_matrices

        mass = single_link_matrices(modes, cfg.joints[0].hub_inertia)[0]
    else:
        q = np.zeros(model.n)
        q[1], q[2] = q2, q3
        full = model.mass_matrix(q)
        idx = [0] + list(range(3, 3 + n_modes))
        mass = full[np.ix_(idx, idx)]
    n = 1 + n_modes
    stiff = np.zeros((n, n))
    stiff[1:, 1:] = np.diag(modes.omega ** 2)
    damp = np.zeros((n, n))
    damp[0, 0] = cfg.joints[0].viscous
    damp[1:, 1:] = np.diag(2.0 * cfg.beam.damping_ratio * modes.omega)
    strain_row = 0.5 * cfg.beam.thickness * modes.phi(cfg.beam.gauge_position, 2)
    return Joint1Model(mass, damp, stiff, np.asarray(strain_row), np.asarray(modes.tip))


def default_grid(cfg: RobotConfig, n2: int = 5, n3: int = 5) -> ScheduleGrid:
    """The schedule grid over the joint limits of q2, q3 (one point for the single link)."""
    if cfg.kind is RobotKind.SINGLE_LINK:
        return ScheduleGrid(np.array([0.0]), np.array([0.0]))
    j2, j3 = cfg.joints[1], cfg.joints[2]
    return ScheduleGrid.over((j2.position_min, j2.position_max), (j3.position_min, j3.position_max), n2, n3)


def noise_model(cfg: RobotConfig) -> NoiseModel:
    """Measurement noise from the sensor models; process noise from the torque resolution and the neglected terms."""
    js = joint_scaling(cfg.drives[0])
    gs = gauge_scaling(cfg.gauge)
    enc = js.rad_per_increment / math.sqrt(12.0)
    strain = math.sqrt(cfg.gauge.noise_std ** 2 + gs.strain_per_count ** 2 / 12.0)
    return NoiseModel(encoder_std=enc, strain_std=strain, torque_std=max(0.05, js.nm_per_permille),
                      modal_std=0.02)


@dataclass
class LoopDesign:
    """All model tables the loop needs for one robot and rate (the controller designs its own from ``points``).

    ``points``: the joint-1 + modal model at every grid point (row-major), as controllers receive them
    (:class:`controllers.interface.Joint1Point`); ``tables``: the harness's tables blended every cycle
    (the estimator's ``ad``, ``bd``, ``gain``; ``inertia`` J1 = M11 + hub in kg*m^2; ``modal_gain``
    -c / omega^2, the quasi-static modal deflection per rad/s^2 of joint 1).
    """

    cfg: RobotConfig
    modes: BeamModes
    period: float
    grid: ScheduleGrid
    estimator: EstimatorDesign
    joint1_inertia: Scheduled   # (1,) J1(q2, q3) = M11 + hub (kg*m^2), for feed-forward and the no-damping PD
    modal_gain: Scheduled       # (N,) -c / omega^2: quasi-static modal deflection per rad/s^2 of joint 1
    discrete: list              # DiscreteJoint1 per grid point, row-major
    points: tuple[Joint1Point, ...] = ()

    @property
    def tables(self) -> dict[str, Scheduled]:
        e = self.estimator
        return {"ad": e.ad, "bd": e.bd, "gain": e.gain, "inertia": self.joint1_inertia, "modal_gain": self.modal_gain}

    def bank(self, extra: Mapping[str, Scheduled] | None = None) -> ScheduleBank:
        """The blend of the harness's tables and ``extra`` (a controller's), one product per cycle."""
        return ScheduleBank(self.grid, {**self.tables, **(extra or {})})

    def tabulate(self, values: Sequence[np.ndarray]) -> Scheduled:
        """Per-point arrays (one per point of :attr:`points`, row-major) as a table on the grid."""
        arr = np.array([np.asarray(v, dtype=float) for v in values])
        if arr.shape[0] != len(self.grid.q2) * len(self.grid.q3):
            raise ValueError(f"{arr.shape[0]} values for a schedule grid of "
                             f"{len(self.grid.q2) * len(self.grid.q3)} points")
        return Scheduled(self.grid, arr.reshape((len(self.grid.q2), len(self.grid.q3)) + arr.shape[1:]))


def design_loop(cfg: RobotConfig, rate_hz: float | None = None, noise: NoiseModel | None = None,
                grid: ScheduleGrid | None = None, model=None) -> LoopDesign:
    """Tabulate the joint-1 + modal models and the Kalman gains over the schedule grid."""
    rate = rate_hz or cfg.bus.rate_hz
    period = 1.0 / rate
    modes = modes_for(cfg.beam)
    if cfg.kind is RobotKind.FIVEBAR and model is None:
        from fivebar_hil.model.flexible import FlexibleFiveBar

        model = FlexibleFiveBar(cfg, simplified=True)
    grid = grid or default_grid(cfg)
    noise = noise or noise_model(cfg)
    r = noise.measurement_cov()
    shape = (len(grid.q2), len(grid.q3))
    ad, bd, gain, qd, j1, mg = [], [], [], [], [], []
    discrete: list[DiscreteJoint1] = []
    points: list[Joint1Point] = []
    c = tip = None
    for a in grid.q2:
        for b in grid.q3:
            m = joint1_model(cfg, float(a), float(b), modes, model)
            d = discretise(m, period, delay=True)
            bc = np.linalg.inv(m.mass)[:, 0]
            q = noise.process_cov(d, bc)
            g, _ = steady_state_gain(d, q, r)
            ad.append(d.ad)
            bd.append(d.bd)
            gain.append(g)
            qd.append(q)
            j1.append(np.array([m.mass[0, 0]]))
            mg.append(-m.mass[1:, 0] / modes.omega ** 2)
            discrete.append(d)
            points.append(Joint1Point(float(a), float(b), d, float(m.mass[0, 0]), mg[-1].copy(), modes.omega.copy()))
            c, tip = d.c, d.tip_row

    def tab(items: list) -> Scheduled:
        arr = np.array(items)
        return Scheduled(grid, arr.reshape(shape + arr.shape[1:]))

    if c is None or tip is None:
        raise ValueError("a schedule grid without points")
    est = EstimatorDesign(grid, tab(ad), tab(bd), tab(gain), tab(qd), c, r, tip, 1 + modes.n_modes)
    return LoopDesign(cfg, modes, period, grid, est, tab(j1), tab(mg), discrete, tuple(points))
