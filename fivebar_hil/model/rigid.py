"""Rigid 5-bar parallelogram linkage (paper eq. 1): mass matrix, Coriolis, gravity, accelerations.

Coordinates ``q = (q1, q2, q3)`` (rad): q1 turns the linkage plane about the vertical axis,
q2 is the angle of links 1 and 3, q3 the angle of links 2 and 4, both from the horizontal
radial axis, positive upwards (frames: :mod:`fivebar_hil.config`, :mod:`fivebar_hil.model.derive`).
Torques ``tau`` (N m) act at the three joints.  Equations of motion::

    M(q2, q3) qdd + C(q, qd) qd + g(q2, q3) = tau - friction(qd)

Link 4 here is one rigid body: its rigid part (``cfg.links[3]``), the undeformed elastic strip
(line mass ``rho h4`` from A along ``-u(q3)`` plus the strip's section inertia) and the tip
payload (point mass, and ``payload_inertia`` about the bending axis = link 4's in-plane normal).
Motor hub inertias add to the diagonal of M.  The expressions come from the symbolic
derivation in :mod:`fivebar_hil.model.derive` (generated code, no sympy at run time).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fivebar_hil.config import ConfigError, RobotConfig, RobotKind
from fivebar_hil.model import _generated_fivebar as _gen
from fivebar_hil.model.kernels import build_kernels

__all__ = ["RigidFiveBar", "linkage_parameters", "link4_composite", "Link4Composite",
           "strip_section_inertia", "COULOMB_EPS"]

#: velocity scale (rad/s) of the smoothed Coulomb friction ``coulomb * tanh(qd / COULOMB_EPS)``
COULOMB_EPS = 1e-3


def _require_fivebar(cfg: RobotConfig) -> None:
    if cfg.kind is not RobotKind.FIVEBAR:
        raise ConfigError(f"{cfg.source}: kind = {cfg.kind!r}: the 5-bar model needs kind = \"fivebar\"")


def strip_section_inertia(cfg: RobotConfig) -> tuple[float, float, float]:
    """Section inertia of the strip about its CoG beyond the line mass (kg m^2), link-4 body axes.

    Axes (plane normal, in-plane normal, strip axis); the width lies in the plane, the
    thickness along the plane normal: ``m (width^2, thickness^2, width^2 + thickness^2) / 12``.
    """
    b = cfg.beam
    m = b.mass
    return (m * b.width ** 2 / 12.0, m * b.thickness ** 2 / 12.0,
            m * (b.width ** 2 + b.thickness ** 2) / 12.0)


def linkage_parameters(cfg: RobotConfig) -> tuple[float, ...]:
    """Parameter values in the order of ``_generated_fivebar.PARAMS`` (SI)."""
    _require_fivebar(cfg)
    L = cfg.links
    b = cfg.beam
    vals = {
        "l1": L[0].length, "l2": L[1].length,
        "lc1": L[0].com, "lc2": L[1].com, "lc3": L[2].com, "lc4": L[3].com,
        "m1": L[0].mass, "m2": L[1].mass, "m3": L[2].mass, "m4": L[3].mass,
        "rho": b.rho, "h4": b.length, "mp": b.payload_mass, "Jp": b.payload_inertia,
        "Ih1": cfg.joints[0].hub_inertia, "Ih2": cfg.joints[1].hub_inertia, "Ih3": cfg.joints[2].hub_inertia,
        "g": cfg.gravity,
    }
    for k in range(4):
        for j, ax in enumerate(("11", "22", "33")):
            vals[f"I{k + 1}_{ax}"] = float(L[k].inertia[j])
    vals["Is11"], vals["Is22"], vals["Is33"] = strip_section_inertia(cfg)
    return tuple(float(vals[name]) for name in _gen.PARAMS)


@dataclass(frozen=True)
class Link4Composite:
    """Link 4 as one rigid body: rigid part + undeformed strip + payload.

    mass (kg); com (m) from A along ``-u(q3)`` (the same convention as ``links[3].com``);
    inertia (I11, I22, I33) about the composite CoG in link-4 body axes (kg m^2).
    """

    mass: float
    com: float
    inertia: tuple[float, float, float]


def link4_composite(cfg: RobotConfig) -> Link4Composite:
    """The composite link 4 of the decoupling condition ``m3 l2 lc3 = m4 l1 lc4``."""
    _require_fivebar(cfg)
    lk, b = cfg.links[3], cfg.beam
    ms, mp, h4 = b.mass, b.payload_mass, b.length
    parts = [  # (mass, position along -u(q3) from A, (I11, I22, I33) about own CoG)
        (lk.mass, lk.com, tuple(lk.inertia)),
        (ms, h4 / 2.0, tuple(a + c for a, c in zip(strip_section_inertia(cfg),
                                                    (ms * h4 ** 2 / 12.0, ms * h4 ** 2 / 12.0, 0.0), strict=False))),
        (mp, h4, (0.0, b.payload_inertia, 0.0)),
    ]
    m = sum(p[0] for p in parts)
    c = sum(p[0] * p[1] for p in parts) / m
    i11 = sum(p[2][0] + p[0] * (p[1] - c) ** 2 for p in parts)
    i22 = sum(p[2][1] + p[0] * (p[1] - c) ** 2 for p in parts)
    i33 = sum(p[2][2] for p in parts)
    return Link4Composite(m, c, (i11, i22, i33))


class RigidFiveBar:
    """Rigid 5-bar linkage dynamics.

    ``mass_matrix(q2, q3)`` (3, 3) kg m^2; ``coriolis(q, qd)`` = C(q, qd) qd (3,) N m;
    ``gravity(q2, q3)`` (3,) N m; ``accel(q, qd, tau)`` (3,) rad/s^2.  With ``friction=True``
    the joint friction of ``cfg.joints`` (viscous + Coulomb smoothed by ``tanh(qd / 1e-3)``)
    opposes the motion; by default there is none.
    """

    n = 3

    def __init__(self, cfg: RobotConfig, *, friction: bool = False) -> None:
        self.cfg = cfg
        self.friction = bool(friction)
        self.params = linkage_parameters(cfg)
        self._mass, self._cor, self._grav, self._pot = _gen.make_rigid(self.params)
        f = [(j.viscous, j.coulomb) for j in cfg.joints[:3]] if self.friction else [(0.0, 0.0)] * 3
        self._fric = tuple(v for v, _ in f) + tuple(c for _, c in f)
        # the flexible model's kernel without modes is this rigid model
        _, self._rhs, self._step = build_kernels("full", self.params, (0.0,) * 6, ((),) * 5,
                                                 self._fric + (COULOMB_EPS,))

    # ---- terms
    def mass_matrix(self, q2: float, q3: float) -> np.ndarray:
        """Mass matrix M(q2, q3) (3, 3), kg m^2 (hub inertias included)."""
        return np.array(self._mass(float(q2), float(q3)))

    def coriolis(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Coriolis/centrifugal torques C(q, qd) qd (3,), N m."""
        return np.array(self._cor(float(q[1]), float(q[2]), float(qd[0]), float(qd[1]), float(qd[2])))

    def gravity(self, q2: float, q3: float) -> np.ndarray:
        """Gravity torques dV/dq (3,), N m (the first is zero)."""
        return np.array(self._grav(float(q2), float(q3)))

    def potential(self, q: np.ndarray) -> float:
        """Gravitational potential energy (J), zero with every CoG at the height of the base joints."""
        return float(self._pot(float(q[1]), float(q[2])))

    def friction_torque(self, qd: np.ndarray) -> np.ndarray:
        """Friction torques (3,), N m (zeros unless ``friction=True``)."""
        v = np.array(self._fric[:3])
        c = np.array(self._fric[3:])
        return v * np.asarray(qd, float) + c * np.tanh(np.asarray(qd, float) / COULOMB_EPS)

    def forces(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """h(q, qd) = C qd + g + friction, so that M qdd + h = tau (3,), N m."""
        return self.coriolis(q, qd) + self.gravity(q[1], q[2]) + self.friction_torque(qd)

    def accel(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Joint accelerations (3,), rad/s^2, under torques ``tau`` (3,), N m."""
        return np.linalg.solve(self.mass_matrix(q[1], q[2]), np.asarray(tau, float) - self.forces(q, qd))

    def energy(self, x: np.ndarray) -> tuple[float, float]:
        """(kinetic, potential) energy (J) of the state ``x = [q, qd]``."""
        q, qd = np.asarray(x[:3], float), np.asarray(x[3:6], float)
        return 0.5 * float(qd @ self.mass_matrix(q[1], q[2]) @ qd), self.potential(q)

    # ---- state derivative
    def rhs(self, t: float, x: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """dx/dt for ``x = [q, qd]`` (6,), under constant torques ``tau`` (3,)."""
        x = np.asarray(x, float)
        return np.concatenate([x[3:], self.accel(x[:3], x[3:], tau)])

    def rhs_list(self, x: list, tau1: float, tau2: float, tau3: float) -> list:
        """Plain-Python dx/dt (list of 6 floats in, list out)."""
        return self._rhs(x, tau1, tau2, tau3)

    def step_list(self, x: list, tau1: float, tau2: float, tau3: float, h: float, nsteps: int) -> list:
        """``nsteps`` classical RK4 steps of ``h`` (s) under constant torques (N m); list in, list out."""
        return self._step(x, tau1, tau2, tau3, h, nsteps)
