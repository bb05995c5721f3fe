"""Controller and estimator design for a robot description: the tables the loop runs on.

Everything here is computed once before the loop starts: the joint-1 + modal
models over a (q2, q3) schedule grid (from the simplified 5-bar model, or the
single-link model), their discretisations at the loop period, the Kalman gains,
the LQR gains, and the rigid controller's constant inertias.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controllers.damping import DampingController, DampingWeights, lqi_gain

from .config import RobotConfig
from .estimator import EstimatorDesign, NoiseModel, steady_state_gain
from .model.beam import BeamModes, modes_for
from .model.joint1 import DiscreteJoint1, Joint1Model, ScheduleBank, Scheduled, ScheduleGrid, discretise
from .devices import gauge_scaling, joint_scaling


def joint1_model(cfg: RobotConfig, q2: float, q3: float, modes: BeamModes, model=None) -> Joint1Model:
    """The continuous joint-1 + modal model at (q2, q3) (rad).

    For the 5-bar, ``model`` is the simplified :class:`FlexibleFiveBar`; its mass
    matrix block over [q1, eta] is used.  For the single link, the hub model
    of :func:`single_link_matrices` (independent of q2, q3).
    """
    n_modes = modes.n_modes
    if cfg.kind == "single_link":
        from .model.single_link import single_link_matrices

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
    if cfg.kind == "single_link":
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
    """All tables the loop needs for one robot and rate."""

    cfg: RobotConfig
    modes: BeamModes
    period: float
    grid: ScheduleGrid
    estimator: EstimatorDesign
    damping: DampingController
    joint1_inertia: Scheduled   # (1,) J1(q2, q3) = M11 + hub (kg*m^2), for feed-forward and the no-damping PD
    modal_gain: Scheduled       # (N,) -c / omega^2: quasi-static modal deflection per rad/s^2 of joint 1
    discrete: list              # DiscreteJoint1 per grid point, row-major (for analysis)
    integral_gain: Scheduled | None = None  # (1,) ki: N*m per rad*s of integrated joint-1 error (LQI)
    weights: DampingWeights | None = None   # the LQR weights of the damping design
    bank: ScheduleBank | None = None  # all cyclic tables, interpolated together once per cycle

    def __post_init__(self) -> None:
        if self.bank is None:
            tables = {"ad": self.estimator.ad, "bd": self.estimator.bd, "gain": self.estimator.gain,
                      "k": self.damping.gains, "j1": self.joint1_inertia, "modal_gain": self.modal_gain}
            if self.integral_gain is not None:
                tables["ki"] = self.integral_gain
            self.bank = ScheduleBank(self.grid, tables)


def design_loop(cfg: RobotConfig, rate_hz: float | None = None, weights: DampingWeights | None = None,
                noise: NoiseModel | None = None, grid: ScheduleGrid | None = None, model=None) -> LoopDesign:
    """Tabulate models, Kalman gains and LQR gains over the schedule grid."""
    rate = rate_hz or cfg.bus.rate_hz
    period = 1.0 / rate
    modes = modes_for(cfg.beam)
    if cfg.kind == "fivebar" and model is None:
        from .model.flexible import FlexibleFiveBar

        model = FlexibleFiveBar(cfg, simplified=True)
    grid = grid or default_grid(cfg)
    weights = weights or DampingWeights()
    noise = noise or noise_model(cfg)
    r = noise.measurement_cov()
    shape = (len(grid.q2), len(grid.q3))
    ad, bd, gain, qd, k, ki, j1, mg = [], [], [], [], [], [], [], []
    discrete: list[DiscreteJoint1] = []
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
            kk, kki = lqi_gain(d, weights)
            k.append(kk)
            ki.append(np.array([kki]))
            j1.append(np.array([m.mass[0, 0]]))
            mg.append(-m.mass[1:, 0] / modes.omega ** 2)
            discrete.append(d)
            c, tip = d.c, d.tip_row

    def tab(items: list) -> Scheduled:
        arr = np.array(items)
        return Scheduled(grid, arr.reshape(shape + arr.shape[1:]))

    est = EstimatorDesign(grid, tab(ad), tab(bd), tab(gain), tab(qd), c, r, tip, 1 + modes.n_modes)
    return LoopDesign(cfg, modes, period, grid, est, DampingController(tab(k), 1 + modes.n_modes), tab(j1),
                      tab(mg), discrete, tab(ki), weights)
