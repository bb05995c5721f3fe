"""Rigid-body joint controllers, for joints 2 and 3 of the 5-bar (or the single-link hub).

With the decoupling condition of the parallelogram met, the inertia matrix of
the 5-bar is diagonal and its (2,2), (3,3) elements are constants, and once
the small Coriolis couplings to the beam are dropped, joints 2 and 3 obey
rigid-robot equations of their own (paper, eqs. 30-31):

    (M_ii + I_h^i) qdd_i + g_i(q) = tau_i,    i = 2, 3

A typical rigid-body controller therefore suffices for them, while joint 1
damps the beam.  Two such controllers, both pure functions of the
measurements, the reference and the model terms passed in:

* :class:`RigidJointController`, computed torque on the diagonal inertia,
  ``tau_i = m_i (qdd_ref_i + kp_i e_i + kd_i ed_i) + g_i(q) + f_i(qd_ref_i)``,
  which leaves the error ``e = q_ref - q`` obeying
  ``ed' + kd ed + kp e = 0``;
* :class:`PDGravityController`, ``tau_i = Kp_i e_i + Kd_i ed_i + g_i(q) + f_i(qd_ref_i)``,
  whose error obeys ``m_i e'' + Kd_i e' + Kp_i e = 0`` at a fixed reference.

``m_i`` is the diagonal inertia including the hub, ``inertia_diag[i]``
(kg*m^2); ``g_i(q)`` the gravity torque ``gravity[i]`` (N*m) at the measured
position; ``f_i`` an optional friction feed-forward (:class:`FrictionFeedforward`).
Vectors passed to and returned by ``torques`` are full joint vectors of shape
(n_joints,) (rad, rad/s, rad/s^2, N*m); a controller acts on its ``joints``
(0-based indices, default ``(1, 2)`` = q2, q3) and returns zero torque for
the others, so that controllers of disjoint joints add up.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .errors import InputError


def rigid_joints(cfg: Any) -> tuple[int, ...]:
    """The joints (0-based) a rigid-body controller drives: q2, q3 on the 5-bar, the hub on the single link."""
    return (1, 2) if cfg.kind == "fivebar" else (0,)


def _per_joint(value: ArrayLike, joints: tuple[int, ...], what: str) -> np.ndarray:
    a = np.asarray(value, dtype=float)
    try:
        a = np.broadcast_to(a, (len(joints),)).copy()
    except ValueError:
        raise ValueError(f"{what}: shape {a.shape} does not match the {len(joints)} controlled joints") from None
    return a


@dataclass(frozen=True, eq=False)
class FrictionFeedforward:
    """Friction torque ``viscous * v + coulomb * tanh(v / velocity_scale)`` (N*m) per controlled joint.

    ``viscous`` (N*m*s/rad) and ``coulomb`` (N*m) have one entry per
    controlled joint; ``velocity_scale`` (rad/s) smooths the sign of the
    Coulomb term (tanh reaches 0.76 at v = velocity_scale).
    """

    viscous: np.ndarray
    coulomb: np.ndarray
    velocity_scale: float = 0.05

    def __post_init__(self) -> None:
        object.__setattr__(self, "viscous", np.atleast_1d(np.asarray(self.viscous, dtype=float)))
        object.__setattr__(self, "coulomb", np.atleast_1d(np.asarray(self.coulomb, dtype=float)))
        if not self.velocity_scale > 0:
            raise InputError(f"friction velocity_scale = {self.velocity_scale!r} rad/s: must be > 0")

    @classmethod
    def from_config(cls, cfg: Any, joints: tuple[int, ...] | None = None,
                    velocity_scale: float = 0.05) -> FrictionFeedforward:
        """The viscous and Coulomb coefficients of ``cfg.joints`` for ``joints`` (default :func:`rigid_joints`)."""
        joints = rigid_joints(cfg) if joints is None else tuple(joints)
        return cls(np.array([cfg.joints[i].viscous for i in joints]),
                   np.array([cfg.joints[i].coulomb for i in joints]), velocity_scale)

    def torque(self, velocity: ArrayLike) -> np.ndarray:
        """Friction torque (N*m) at joint velocities ``velocity`` (rad/s), one per controlled joint."""
        v = np.asarray(velocity, dtype=float)
        return self.viscous * v + self.coulomb * np.tanh(v / self.velocity_scale)


@dataclass(frozen=True, eq=False)
class _JointSubsetController:
    joints: tuple[int, ...]
    kp: np.ndarray
    kd: np.ndarray
    friction: FrictionFeedforward | None = None

    def __post_init__(self) -> None:
        joints = tuple(int(i) for i in self.joints)
        if not joints or len(set(joints)) != len(joints) or min(joints) < 0:
            raise ValueError(f"joints = {self.joints!r}: must be distinct 0-based joint indices")
        object.__setattr__(self, "joints", joints)
        for name in ("kp", "kd"):
            a = _per_joint(getattr(self, name), joints, name)
            if not np.all(np.isfinite(a)) or np.any(a < 0):
                raise InputError(f"gain {name} = {a.tolist()}: must be finite and >= 0")
            object.__setattr__(self, name, a)
        if self.friction is not None and self.friction.viscous.size not in (1, len(joints)):
            raise ValueError("friction coefficients must have one entry per controlled joint")

    def _pick(self, *vectors: ArrayLike) -> list[np.ndarray]:
        j = self.joints
        idx = slice(j[0], j[-1] + 1) if list(j) == list(range(j[0], j[-1] + 1)) else list(j)
        return [np.asarray(v, dtype=float)[idx] for v in vectors]

    def _scatter(self, like: ArrayLike, tau_sub: np.ndarray) -> np.ndarray:
        tau = np.zeros(np.shape(like))
        tau[list(self.joints)] = tau_sub
        return tau

    def _friction(self, qd_ref_sub: np.ndarray) -> np.ndarray | float:
        return 0.0 if self.friction is None else self.friction.torque(qd_ref_sub)


def _check_design(wn_rad_s: ArrayLike, zeta: ArrayLike) -> None:
    if not (np.all(np.isfinite(wn_rad_s)) and np.all(np.asarray(wn_rad_s) > 0)):
        raise InputError(f"bandwidth wn = {wn_rad_s!r} rad/s: must be > 0")
    if not (np.all(np.isfinite(zeta)) and np.all(np.asarray(zeta) > 0)):
        raise InputError(f"damping ratio zeta = {zeta!r}: must be > 0")


@dataclass(frozen=True, eq=False)
class RigidJointController(_JointSubsetController):
    """Computed torque on the diagonal inertia, plus gravity compensation and PD.

    ``tau_i = m_i (qdd_ref_i + kp_i e_i + kd_i ed_i) + g_i(q) + f_i(qd_ref_i)``
    with ``e = q_ref - q`` (rad), ``ed = qd_ref - qd`` (rad/s).  ``kp`` (1/s^2)
    and ``kd`` (1/s) have one entry per controlled joint (scalars broadcast);
    ``friction`` is an optional :class:`FrictionFeedforward` evaluated at the
    reference velocity.  On the model, the error obeys
    ``e'' + kd e' + kp e = 0``: poles ``-zeta wn +- j wn sqrt(1 - zeta^2)``
    with ``kp = wn^2``, ``kd = 2 zeta wn``.
    """

    #: gains as plain floats for the per-joint fast path (set in __post_init__)
    _kp: list[float] = field(init=False, repr=False, compare=False, default_factory=list)
    _kd: list[float] = field(init=False, repr=False, compare=False, default_factory=list)

    @classmethod
    def from_bandwidth(cls, wn_rad_s: ArrayLike, zeta: ArrayLike = 1.0, inertia_diag: ArrayLike | None = None,
                       joints: tuple[int, ...] = (1, 2),
                       friction: FrictionFeedforward | None = None) -> RigidJointController:
        """Gains ``kp = wn^2``, ``kd = 2 zeta wn`` for natural frequency ``wn_rad_s`` (rad/s) and damping ``zeta``.

        The gains of computed torque do not depend on the inertia;
        ``inertia_diag`` is accepted for symmetry with
        :meth:`PDGravityController.from_bandwidth` and only checked to be positive.
        """
        _check_design(wn_rad_s, zeta)
        if inertia_diag is not None and not np.all(np.asarray(inertia_diag, dtype=float)[list(joints)] > 0):
            raise InputError(f"inertia_diag = {inertia_diag!r} kg*m^2: must be > 0 for the controlled joints")
        wn = _per_joint(wn_rad_s, tuple(joints), "wn_rad_s")
        z = _per_joint(zeta, tuple(joints), "zeta")
        return cls(tuple(joints), wn ** 2, 2.0 * z * wn, friction)

    def torques(self, q: ArrayLike, qd: ArrayLike, q_ref: ArrayLike, qd_ref: ArrayLike, qdd_ref: ArrayLike,
                gravity: ArrayLike, inertia_diag: ArrayLike) -> np.ndarray:
        """Joint torques (N*m, (n_joints,), zero outside ``joints``).

        ``q``, ``qd``: measured (or estimated) rad, rad/s; ``q_ref``, ``qd_ref``,
        ``qdd_ref``: reference rad, rad/s, rad/s^2; ``gravity``: g(q) (N*m) at the
        measured position; ``inertia_diag``: diagonal inertia with hubs (kg*m^2).
        All of shape (n_joints,).
        """
        qs, qds, qr, qdr, qddr, g, m = self._pick(q, qd, q_ref, qd_ref, qdd_ref, gravity, inertia_diag)
        tau = m * (qddr + self.kp * (qr - qs) + self.kd * (qdr - qds)) + g + self._friction(qdr)
        return self._scatter(q, tau)

    def torque_of(self, i: int, q: float, qd: float, q_ref: float, qd_ref: float, qdd_ref: float,
                  gravity: float, inertia: float) -> float:
        """The same law for the ``i``-th controlled joint, on plain floats (the loop's fast path; no friction)."""
        return inertia * (qdd_ref + self._kp[i] * (q_ref - q) + self._kd[i] * (qd_ref - qd)) + gravity

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "_kp", [float(v) for v in self.kp])
        object.__setattr__(self, "_kd", [float(v) for v in self.kd])

    def design_poles(self) -> np.ndarray:
        """Poles (1/s) of the error dynamics ``s^2 + kd s + kp``, shape (n_controlled, 2)."""
        return np.array([np.roots([1.0, kd, kp]) for kp, kd in zip(self.kp, self.kd, strict=False)])


@dataclass(frozen=True, eq=False)
class PDGravityController(_JointSubsetController):
    """PD with gravity compensation: ``tau_i = Kp_i e_i + Kd_i ed_i + g_i(q) + f_i(qd_ref_i)``.

    ``kp`` (N*m/rad) and ``kd`` (N*m*s/rad) are torque gains, one per
    controlled joint.  No acceleration feed-forward: the error lags a moving
    reference; it settles to zero at a fixed reference whatever the gravity
    load, since g(q) is cancelled at the measured position.
    """

    @classmethod
    def from_bandwidth(cls, wn_rad_s: ArrayLike, zeta: ArrayLike, inertia_diag: ArrayLike,
                       joints: tuple[int, ...] = (1, 2),
                       friction: FrictionFeedforward | None = None) -> PDGravityController:
        """``Kp = m wn^2``, ``Kd = 2 zeta wn m`` with ``m = inertia_diag[joints]`` (kg*m^2, full joint vector)."""
        _check_design(wn_rad_s, zeta)
        m = np.asarray(inertia_diag, dtype=float)[list(joints)]
        if not np.all(m > 0):
            raise InputError(f"inertia_diag = {inertia_diag!r} kg*m^2: must be > 0 for the controlled joints")
        wn = _per_joint(wn_rad_s, tuple(joints), "wn_rad_s")
        z = _per_joint(zeta, tuple(joints), "zeta")
        return cls(tuple(joints), m * wn ** 2, 2.0 * z * wn * m, friction)

    def torques(self, q: ArrayLike, qd: ArrayLike, q_ref: ArrayLike, qd_ref: ArrayLike,
                qdd_ref: ArrayLike | None = None, gravity: ArrayLike | None = None,
                inertia_diag: ArrayLike | None = None) -> np.ndarray:
        """Joint torques (N*m, (n_joints,), zero outside ``joints``); same arguments as
        :meth:`RigidJointController.torques` (``qdd_ref`` and ``inertia_diag`` unused;
        ``gravity`` None means no compensation)."""
        qs, qds, qr, qdr = self._pick(q, qd, q_ref, qd_ref)
        g = 0.0 if gravity is None else self._pick(gravity)[0]
        tau = self.kp * (qr - qs) + self.kd * (qdr - qds) + g + self._friction(qdr)
        return self._scatter(q, tau)
