"""What a controller sees of the robot before the run: its limits, the rigid-body model and the joint-1 + modal
design (:class:`~controllers.interface.ControllerSetup`), with the cycle's blend of the tabulated design."""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from controllers.errors import InputError
from controllers.interface import ControllerSetup, Joint1Point, JointLimits
from fivebar_hil.config import RobotConfig, RobotKind
from fivebar_hil.control.design import LoopDesign
from fivebar_hil.devices import joint_scaling
from fivebar_hil.model.joint1 import Scheduled


def _floats(v: Any) -> list[float]:
    """A joint vector as Python floats."""
    return v.tolist() if type(v) is np.ndarray and v.dtype.char == "d" else [float(x) for x in v]


class RigidModel:
    """The rigid-body model of :mod:`controllers.interface` (``RobotModel``) for a robot description.

    5-bar: :class:`~fivebar_hil.model.rigid.RigidFiveBar` (gravity, Coriolis; the hub
    inertias are in its mass matrix); single link: the hub + beam inertia at rest, no
    gravity (the hub axis is vertical).
    """

    def __init__(self, cfg: RobotConfig, design: LoopDesign):
        self.n = cfg.n_joints
        self.viscous = np.array([j.viscous for j in cfg.joints[:self.n]])
        self.coulomb = np.array([j.coulomb for j in cfg.joints[:self.n]])
        self.hubs = np.array([j.hub_inertia for j in cfg.joints[:self.n]])
        if cfg.kind is RobotKind.FIVEBAR:
            from fivebar_hil.model.rigid import RigidFiveBar

            self.rigid: Any = RigidFiveBar(cfg)
        else:
            self.rigid = None
            self._j1 = float(design.joint1_inertia.at(0.0, 0.0)[0])

    # read by the controllers every cycle: the joint vectors go to the rigid model as Python floats
    # (a float of a list element is cheap, a float of an array element is not)

    def gravity(self, q: np.ndarray) -> np.ndarray:
        if self.rigid is None:
            return np.zeros(self.n)
        ql = _floats(q)
        return self.rigid.gravity(ql[1], ql[2])

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        if self.rigid is None:
            return np.array([[self._j1]])
        ql = _floats(q)
        return self.rigid.mass_matrix(ql[1], ql[2])      # hub inertias included

    def coriolis(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Coriolis and centrifugal torques C(q, qd) qd (N*m)."""
        if self.rigid is None:
            return np.zeros(self.n)
        return self.rigid.coriolis(_floats(q), _floats(qd))

    def friction(self, qd: np.ndarray) -> np.ndarray:
        from fivebar_hil.model.rigid import COULOMB_EPS

        v = np.asarray(qd, dtype=float)
        return self.viscous * v + self.coulomb * np.tanh(v / COULOMB_EPS)

    def inverse_dynamics(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        q, qd, qdd = (np.asarray(a, dtype=float) for a in (q, qd, qdd))
        return self.mass_matrix(q) @ qdd + self.coriolis(q, qd) + self.gravity(q) + self.friction(qd)


class Blend:
    """The cyclic tables blended at (q2, q3), once per configuration: the harness's (the estimator's
    :class:`~fivebar_hil.control.estimator.Schedule`) and those a controller added (:meth:`add`), in one
    product.  The same (q2, q3) again returns the same blend (views, overwritten by the next blend)."""

    def __init__(self, design: LoopDesign):
        self.design = design
        self.extra: dict[str, Scheduled] = {}
        self.bank = design.bank()
        self._key: tuple[float, float] | None = None
        self._sched: dict[str, np.ndarray] = {}

    def add(self, tables: Mapping[str, Sequence[np.ndarray]]) -> None:
        """Tables of a controller: name -> one array per grid point (row-major); before the run."""
        for name, values in tables.items():
            if name in self.design.tables:
                raise InputError(f"table {name!r}: the harness's own (choose another name)")
            self.extra[name] = self.design.tabulate(values)
        self.bank = self.design.bank(self.extra)
        self._key = None

    def at(self, q2: float, q3: float) -> dict[str, np.ndarray]:
        key = (q2, q3)
        if key != self._key:
            self._sched = self.bank.at(q2, q3)
            self._key = key
        return self._sched


class Joint1Tables:
    """The harness's joint-1 + modal design as controllers see it (``Joint1Design`` of
    :mod:`controllers.interface`): the models of the grid points, and the cycle's blend."""

    def __init__(self, design: LoopDesign, blend: Blend):
        self.design = design
        self.blend = blend
        self.n_modes = design.modes.n_modes
        self.points: Sequence[Joint1Point] = design.points

    def schedule(self, tables: Mapping[str, Sequence[np.ndarray]]) -> None:
        self.blend.add(tables)

    def at(self, q2: float, q3: float) -> Mapping[str, np.ndarray]:
        return self.blend.at(q2, q3)


def controller_setup(cfg: RobotConfig, design: LoopDesign, blend: Blend | None = None) -> ControllerSetup:
    """The :class:`ControllerSetup` of a robot description and its loop design (``blend``: the cycle's blend of
    the tables, shared with the estimator; default: a blend of its own)."""
    n = cfg.n_joints
    js = cfg.joints[:n]
    return ControllerSetup(
        kind=cfg.kind, n_joints=n, period=design.period,
        torque_max=np.array([joint_scaling(d).max_torque for d in cfg.drives[:n]]),
        joints=tuple(JointLimits(j.position_min, j.position_max, j.velocity_max, j.initial_position) for j in js),
        viscous=np.array([j.viscous for j in js]), coulomb=np.array([j.coulomb for j in js]),
        model=RigidModel(cfg, design), joint1=Joint1Tables(design, blend if blend is not None else Blend(design)))


