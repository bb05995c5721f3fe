"""The plant's mechanics, advanced one communication cycle per SYNC (lockstep).

On SYNC k the simulator (1) takes the torques received before SYNC k as the applied
torques, (2) samples the sensors at the state of time ``t_k`` and sends the TPDOs,
(3) calls :meth:`Mechanics.step` to integrate from ``t_k`` to ``t_k + P`` with those
torques held (zero-order hold), ``P`` = the cycle period 0x1006.  Nothing moves
between SYNCs, so a run is deterministic and as fast as the master sends SYNCs.

Two implementations of :class:`Mechanics`:

* :class:`FiveBarMechanics`: :class:`fivebar_hil.model.flexible.FlexibleFiveBar`
  (joints q1-q3 with gravity and joint friction, the strip's modes with modal damping).
* :class:`SingleLinkMechanics`: the single-link rig, ``M q'' + D q' + K q = B (T + T_f)``
  from :func:`fivebar_hil.model.single_link.single_link_matrices` (coordinates
  ``[theta, eta_1 .. eta_N]``), modal damping ``2 zeta omega_i`` on the modes and hub
  friction ``T_f = -viscous theta' - coulomb tanh(theta' / eps)`` (the same smoothed
  Coulomb law as the 5-bar model).  The link turns in a horizontal plane: no gravity.

Both integrate with the fixed-step RK4 of :mod:`fivebar_hil.model.integrate`, splitting
each cycle into ``substeps`` steps of ``h = P / substeps``.  The number is chosen from the
eigenvalues of the right-hand side's Jacobian at the initial state (finite differences;
at rest, where the smoothed friction is stiffest):

* oscillatory eigenvalues (the modes): ``|lambda| h <= 0.5``.  An undamped mode of
  frequency ``omega`` then loses at most ``(omega h)^6 / 144 = 1.1e-4`` of its amplitude
  per step (a numerical damping ratio of 2e-4, against the strip's physical 5e-3) and
  errs in phase by ``(omega h)^4 / 120 = 5e-4`` relative; the highest retained mode is the
  fastest of them.
* real eigenvalues (the smoothed Coulomb friction at rest, slope ``coulomb / eps`` over
  the joint's inertia, a creep that dies out in a few ms): ``|lambda| h <= 2``, inside
  RK4's stability interval (-2.78, 0) where its decay factor stays in (0, 1).

Default robots at 500 Hz: single link, highest mode 726 rad/s and friction 995 1/s ->
3 substeps; 5-bar, third mode 614 rad/s and friction 1333 1/s -> 3 substeps.

Joint limits are not modelled as end stops: the joints move freely beyond
``position_min``/``position_max`` (the harness supervises them).
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np

from fivebar_hil.config import RobotConfig, RobotKind
from fivebar_hil.model.beam import modes_for
from fivebar_hil.model.integrate import rk4_list
from fivebar_hil.model.rigid import COULOMB_EPS
from fivebar_hil.model.single_link import single_link_matrices

__all__ = ["Mechanics", "FiveBarMechanics", "SingleLinkMechanics", "make_mechanics", "substeps_for",
           "jacobian_rates", "OSC_H_MAX", "REAL_H_MAX"]

#: bound of |lambda| h for the oscillatory eigenvalues (accuracy of the modes)
OSC_H_MAX = 0.5
#: bound of |lambda| h for the real eigenvalues (stable, monotone decay)
REAL_H_MAX = 2.0

RhsList = Callable[[list, float, float, float], list]


class Mechanics(Protocol):
    """The mechanics as the simulator uses them (SI: rad, rad/s, m, s, N*m)."""

    n_joints: int

    def reset(self, q0: Sequence[float]) -> None:
        """Joint angles ``q0`` (rad), at rest, strip undeflected, time 0."""

    def step(self, tau_joint: np.ndarray, dt: float) -> None:
        """Advance ``dt`` (s) with the joint torques ``tau_joint`` (N*m) held."""

    def advance(self, t1: float, t2: float, t3: float, dt: float, held: Sequence[int] = ()) -> bool:
        """Advance ``dt`` (s) with joint torques (N*m) held, the joints in ``held`` braked; False if it diverged."""

    @property
    def state_list(self) -> list[float]:
        """The full state as the list the kernels step (read only)."""

    @property
    def t(self) -> float:
        """Simulated time (s)."""

    @property
    def q(self) -> np.ndarray:
        """Joint angles (rad), (n_joints,)."""

    @property
    def qd(self) -> np.ndarray:
        """Joint velocities (rad/s), (n_joints,)."""

    @property
    def tip_deflection(self) -> float:
        """Elastic deflection of the strip's tip (m), positive with joint 1."""

    @property
    def root_strain(self) -> float:
        """Surface strain at the gauge (``cfg.beam.gauge_position`` from the root), dimensionless."""

    def joint_sample(self) -> tuple[list[float], list[float]]:
        """Joint angles (rad) and velocities (rad/s) as plain floats."""

    def strain_of(self, x: Sequence[float]) -> float:
        """Surface strain at the gauge (-) of a state list ``x``."""

    def tip_of(self, x: Sequence[float]) -> float:
        """Elastic tip deflection (m) of a state list ``x``."""

    @property
    def state(self) -> np.ndarray:
        """The full state vector (implementation-defined layout, for save/restore)."""

    def set_state(self, x: np.ndarray) -> None:
        """Restore a state saved from :attr:`state` (the time is kept)."""


def jacobian_rates(f: RhsList, x: Sequence[float], n_tau: int = 3) -> tuple[float, float]:
    """(largest |lambda| of the oscillatory, largest |lambda| of the real eigenvalues) of d f / d x, 1/s.

    Central differences at ``x`` with zero torques; an eigenvalue counts as oscillatory when
    its imaginary part exceeds 1e-3 of its modulus.
    """
    x0 = np.asarray(x, float)
    n = len(x0)
    jac = np.empty((n, n))
    zero = (0.0,) * n_tau
    for j in range(n):
        d = 1e-6 * max(1.0, abs(x0[j]))
        xp, xm = x0.copy(), x0.copy()
        xp[j] += d
        xm[j] -= d
        jac[:, j] = (np.asarray(f(xp.tolist(), *zero)) - np.asarray(f(xm.tolist(), *zero))) / (2 * d)
    ev = np.linalg.eigvals(jac)
    osc = np.abs(ev.imag) > 1e-3 * np.abs(ev)
    return (float(np.max(np.abs(ev[osc]), initial=0.0)), float(np.max(np.abs(ev[~osc]), initial=0.0)))


def substeps_for(rates: tuple[float, float], dt: float) -> int:
    """RK4 substeps per cycle ``dt`` (s) for the (oscillatory, real) rates (1/s) of :func:`jacobian_rates`."""
    if not dt > 0 or not math.isfinite(dt):
        raise ValueError(f"cycle period must be > 0 s, got {dt!r}")
    osc, real = rates
    n = max(osc * dt / OSC_H_MAX, real * dt / REAL_H_MAX)
    return max(1, int(math.ceil(n - 1e-12)))


class _Rk4Mechanics:
    """State ``x = [q, qd]`` (generalised coordinates: joints first, then modal) advanced by RK4."""

    n_joints: int

    def __init__(self, rhs_list: RhsList, n: int, n_joints: int, q0: Sequence[float],
                 step_list=None) -> None:
        self._f = rhs_list
        f = rhs_list

        def rk4(x: list[float], t1: float, t2: float, t3: float, h: float, n: int) -> list[float]:
            return rk4_list(f, x, [t1, t2, t3], h, n)
        # a fused RK4 kernel (x, t1, t2, t3, h, n) -> x when the model has one, else the generic RK4
        self._kernel = step_list if step_list is not None else rk4
        self.n = n
        self.n_joints = n_joints
        self._substeps: dict[float, int] = {}
        self.reset(q0)
        #: (oscillatory, real) eigenvalue moduli of the Jacobian at the initial state, 1/s
        self.rates = jacobian_rates(self._f, self._x)

    def reset(self, q0: Sequence[float]) -> None:
        q0 = [float(v) for v in q0]
        if len(q0) != self.n_joints:
            raise ValueError(f"expected {self.n_joints} joint angles, got {len(q0)}")
        self._x = q0 + [0.0] * (2 * self.n - self.n_joints)
        self._t = 0.0

    def substeps(self, dt: float) -> int:
        """RK4 substeps used for a cycle of ``dt`` (s)."""
        n = self._substeps.get(dt)
        if n is None:
            n = self._substeps[dt] = substeps_for(self.rates, dt)
        return n

    @property
    def step_kernel(self) -> Callable[[list[float], float, float, float, float, int], list[float]]:
        """``(x, t1, t2, t3, h, n) -> x``: ``n`` RK4 steps of ``h`` (s) from the state list ``x`` with the joint
        torques (N*m, padded to 3); the fused kernel when the model has one, else :func:`rk4_list`."""
        return self._kernel

    def step(self, tau_joint: np.ndarray, dt: float) -> None:
        tau = [float(v) for v in tau_joint] + [0.0] * (3 - self.n_joints)
        if len(tau) != 3 or not all(math.isfinite(v) for v in tau):
            raise ValueError(f"joint torques must be {self.n_joints} finite numbers (N*m), got {tau_joint!r}")
        n = self.substeps(dt)
        self._x = self._kernel(self._x, tau[0], tau[1], tau[2], dt / n, n)
        self._t += dt

    def advance(self, t1: float, t2: float, t3: float, dt: float, held: Sequence[int] = ()) -> bool:
        """One cycle of ``dt`` (s) with the joint torques ``t1, t2, t3`` (N*m; 0 for joints the robot lacks):
        the joints in ``held`` stay where they were with zero rate (their holding brakes).  False when the new
        state is not finite: the state then stays the last finite one and the time does not advance."""
        n = self._substeps.get(dt)
        if n is None:
            n = self.substeps(dt)
        x = self._x
        xn = self._kernel(x, t1, t2, t3, dt / n, n)
        for i in held:
            xn[i] = x[i]
            xn[self.n + i] = 0.0
        if not math.isfinite(sum(xn)):
            return False
        self._x = xn
        self._t += dt
        return True

    @property
    def state_list(self) -> list[float]:
        """The full state ``[q, qd]`` as the list the kernels step (do not change it: :meth:`set_state`)."""
        return self._x

    @property
    def t(self) -> float:
        return self._t

    @property
    def state(self) -> np.ndarray:
        """The full state ``[q, qd]`` (2 n,): joints (rad, rad/s) and modal coordinates (sqrt(kg), sqrt(kg)/s)."""
        return np.array(self._x)

    def set_state(self, x: np.ndarray) -> None:
        values = [float(v) for v in x]
        if len(values) != 2 * self.n:
            raise ValueError(f"expected a state of {2 * self.n} numbers, got {len(values)}")
        self._x = values

    @property
    def q(self) -> np.ndarray:
        return np.array(self._x[:self.n_joints])

    @property
    def qd(self) -> np.ndarray:
        return np.array(self._x[self.n:self.n + self.n_joints])

    @property
    def generalised_q(self) -> np.ndarray:
        return np.array(self._x[:self.n])

    def joint_sample(self) -> tuple[list[float], list[float]]:
        """Joint angles (rad) and velocities (rad/s) as plain floats (what the encoders sample each SYNC)."""
        x, nj = self._x, self.n_joints
        return x[:nj], x[self.n:self.n + nj]


class FiveBarMechanics(_Rk4Mechanics):
    """The 5-bar linkage with the flexible link 4 (:class:`~fivebar_hil.model.flexible.FlexibleFiveBar`)."""

    def __init__(self, cfg: RobotConfig, q0: Sequence[float] | None = None, **model_options: Any) -> None:
        from fivebar_hil.model.flexible import FlexibleFiveBar

        self.cfg = cfg
        model_options.setdefault("compiled", True)       # the compiled stepper when numba is there (.model.jit)
        self._options = dict(model_options)
        self.model = FlexibleFiveBar(cfg, **model_options)
        if q0 is None:
            q0 = [j.initial_position for j in cfg.joints]
        super().__init__(self.model.rhs_list, self.model.n, 3, q0, step_list=self.model.step_list)
        modes = self.model.modes
        #: each mode's tip deflection (m per modal coordinate); none without modes
        self._tip_row = np.zeros(0) if modes is None else modes.tip
        #: each mode's surface strain at the gauge (-)
        self._strain_row: tuple[float, ...] = (() if modes is None else tuple(
            float(v) for v in modes.surface_strain(cfg.beam.gauge_position, cfg.beam.thickness)))

    @property
    def tip_deflection(self) -> float:
        return self.model.tip_deflection(self.generalised_q)

    @property
    def root_strain(self) -> float:
        """Surface strain at the gauge (-): the modal coordinates times each mode's strain there."""
        return self.strain_of(self._x)

    def strain_of(self, x: Sequence[float]) -> float:
        """Surface strain at the gauge (-) of a state list ``x`` ([q1 q2 q3 eta..., velocities])."""
        strain = 0.0                        # plain floats: read every SYNC
        for i, r in enumerate(self._strain_row):
            strain += r * x[3 + i]
        return strain

    def tip_of(self, x: Sequence[float]) -> float:
        """Elastic tip deflection (m) of a state list ``x``, as :attr:`tip_deflection`."""
        return float(self._tip_row @ np.asarray(x[3:self.n], float))

    def with_tip(self, mass: float, inertia: float) -> FiveBarMechanics:
        """The mechanics of this robot with another tip body (``mass`` kg, ``inertia`` kg*m^2 about the bending
        axis: a part gripped or released), carrying on from this state and time
        (:func:`~fivebar_hil.model.payload.map_payload_change`)."""
        import dataclasses

        from fivebar_hil.model.payload import map_payload_change

        new = dataclasses.replace(self.cfg, beam=dataclasses.replace(self.cfg.beam, payload_mass=float(mass),
                                                                     payload_inertia=float(inertia)))
        x = map_payload_change(self.cfg, new, self._x)
        m = FiveBarMechanics(new, x[:3], **self._options)
        m.set_state(np.asarray(x))
        m._t = self._t
        return m


class SingleLinkMechanics(_Rk4Mechanics):
    """The single-link rig: a hub (joint 1) turning the clamped strip in a horizontal plane."""

    def __init__(self, cfg: RobotConfig, q0: Sequence[float] | None = None) -> None:
        self.cfg = cfg
        joint = cfg.joints[0]
        self.modes = modes_for(cfg.beam)
        M, K, B = single_link_matrices(self.modes, joint.hub_inertia)
        n = M.shape[0]
        D = np.diag(np.concatenate([[0.0], 2.0 * cfg.beam.damping_ratio * self.modes.omega]))
        minv = np.linalg.inv(M)
        a_q, a_qd, b = -minv @ K, -minv @ D, minv @ B
        viscous, coulomb = joint.viscous, joint.coulomb
        self._tip = np.asarray(self.modes.tip, float)
        self._gauge = np.asarray(self.modes.surface_strain(cfg.beam.gauge_position, cfg.beam.thickness), float)

        def rhs_list(x: list, t1: float, t2: float = 0.0, t3: float = 0.0) -> list:
            xa = np.asarray(x)
            qd = xa[n:]
            torque = t1 - viscous * qd[0] - coulomb * math.tanh(qd[0] / COULOMB_EPS)
            qdd = a_q @ xa[:n] + a_qd @ qd + b * torque
            return x[n:] + qdd.tolist()

        if q0 is None:
            q0 = [joint.initial_position]
        super().__init__(rhs_list, n, 1, q0)

    @property
    def tip_deflection(self) -> float:
        return self.tip_of(self._x)

    @property
    def root_strain(self) -> float:
        return self.strain_of(self._x)

    def tip_of(self, x: Sequence[float]) -> float:
        """Elastic tip deflection (m) of a state list ``x`` ([q1 eta..., velocities])."""
        return float(self._tip @ np.asarray(x[1:self.n]))

    def strain_of(self, x: Sequence[float]) -> float:
        """Surface strain at the gauge (-) of a state list ``x``."""
        return float(self._gauge @ np.asarray(x[1:self.n]))


def make_mechanics(cfg: RobotConfig) -> FiveBarMechanics | SingleLinkMechanics:
    """The mechanics of a robot description (``cfg.kind``), at its initial joint positions."""
    if cfg.kind is RobotKind.SINGLE_LINK:
        return SingleLinkMechanics(cfg)
    return FiveBarMechanics(cfg)
