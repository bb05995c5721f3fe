"""The controller interface: what a controller receives each cycle, what it returns, what it may provide.

A controller is any object with a ``step(cycle) -> torques`` method; deriving from
:class:`ControllerBase` gives the optional parts their defaults.  The harness
(``fivebar-hil run --controller NAME`` or ``--controller module:Class``, or a
``[controller]`` table in the robot's TOML) drives it through this life cycle:

1. **construction**: ``Class(**params)``, ``params`` being the keys of the
   ``[controller]`` table other than ``name`` (plain TOML values).  Raise
   :class:`~controllers.errors.InputError` (or ``ValueError``/``TypeError``) for
   bad parameters: the run ends with that one line, exit status 2, before the
   bus is opened.
2. **preparation**, ``prepare(setup)``, once, before the bus is opened: the robot
   (:class:`ControllerSetup`: joint count, loop period, torque limits, joint
   limits, a rigid-body model, the joint-1 + modal models over the schedule grid).  Design work that
   takes time belongs here; errors end the run as in 1.
3. **holding torque**, ``holding_torque(q) -> torques``: sent with the drives'
   enable sequence, before the first cycle, so that an arm does not drop when its
   brakes release.  Default: the model's gravity torque at ``q``.
4. **every cycle with usable feedback**, ``step(cycle) -> torques``: a
   :class:`Cycle` (run time ``t`` = k * period in s, cycle number ``k`` from 0,
   joint positions ``q`` rad, velocities ``qd`` rad/s, the root ``strain``, the
   ``reference`` at the SYNC where the torque computed now takes effect, and,
   for a controller with ``wants_estimate = True``, the Kalman filter's
   joint-1 + modal ``estimate``).  Returns one torque per joint, N*m, as any
   sequence of floats; it acts from the next SYNC (the drives' one-cycle delay).
5. **between cycles**, optional ``ahead(reference)``: once a cycle's commands are
   sent (and once before the first cycle), the :class:`Reference` that the next
   ``step`` or ``stale`` will receive (the same ``reference.t``).  Work that
   depends only on the reference (inverse-dynamics feed-forward, reference
   filters) belongs here: it is then done before that cycle's feedback arrives,
   not between the feedback and the command.  It must not change what the
   controller returns: the same torques to the last bit whether ``ahead`` was
   called or not (replaying a run may not call it), so keep its results keyed
   by ``reference.t`` and compute them in ``step`` when they are missing.  An
   exception raised here stops the robot like one raised in ``step``.
6. optional ``describe() -> str``: what the controller does in one line, for the run's summary
   (:class:`ControllerBase`: its class docstring's first line); ``damping`` (bool attribute): whether it
   damps the link's vibration (``--no-damping`` sets a ``damping`` parameter to false where the constructor has
   one, and is refused for a controller without).
7. **a cycle with stale feedback** (a TPDO missing, the gauge saturated, an
   encoder glitch: at most ``max_missing_cycles - 1`` of them in a row),
   ``stale(cycle) -> torques`` with a :class:`StaleCycle`.  Default: repeat the
   last torque (``cycle.last_torque``); nothing from the bad frame reaches it.

Rules.  A controller must be a pure function of what it is given and of its own
state: no wall clock, no randomness that is not seeded from its parameters, no
I/O.  The same calls in the same order give the same torques to the last bit,
which is what replaying a recorded run relies on.  Arrays passed in are
read-only views; copy what you keep.

What the harness checks on every value returned (``holding_torque``, ``step``,
``stale``): exactly ``n_joints`` numbers, all finite, ``|tau_j| <= torque_max_j``.
A value that fails, or an exception raised by the controller, stops the robot
(quick stop, disable) with the reason as one line in the run summary's
``stopped_by`` (e.g. ``controller 'mod:Pd' returned 2 torques for 3 joints``).
A controller that wants to respect the limits clips its own output (see
:func:`clip_torque`); the harness never does it silently.

Frames and units: joints as in the robot description (``q1`` about the
vertical axis, ``q2``/``q3`` in the linkage plane), SI throughout.  Nothing in
``controllers/`` imports the harness; the harness maps its configuration onto
these dataclasses.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

#: what a controller returns: one torque per joint (N*m), as a sequence of floats or an array
Torques = Sequence[float] | np.ndarray

__all__ = ["Torques", "Reference", "ModalEstimate", "Cycle", "StaleCycle", "JointLimits", "RobotModel",
           "Joint1Point", "Joint1Design", "ControllerSetup", "Controller", "ControllerBase", "clip_torque"]


@dataclass(frozen=True)
class Reference:
    """The reference at time ``t`` (s): position ``q`` (rad), ``qd`` (rad/s), ``qdd`` (rad/s^2),
    ``qddd`` (rad/s^3), each of shape (n_joints,)."""

    t: float
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    qddd: np.ndarray


@dataclass(frozen=True)
class ModalEstimate:
    """The Kalman filter's posterior of the joint-1 + modal subsystem at this SYNC.

    ``state`` = ``[q1, eta_1..eta_N, qd1, etad_1..etad_N, u_prev]``: joint-1 angle (rad),
    modal coordinates (sqrt(kg)*m), their rates, and the joint-1 torque acting since
    this SYNC (N*m, the command of the cycle before).  ``tip_deflection`` (m) is the
    estimated elastic deflection of the tip.
    """

    state: np.ndarray
    n_modes: int
    tip_deflection: float

    @property
    def q1(self) -> float:
        """Joint-1 angle (rad)."""
        return float(self.state[0])

    @property
    def eta(self) -> np.ndarray:
        """Modal coordinates (N,)."""
        return self.state[1:1 + self.n_modes]

    @property
    def qd1(self) -> float:
        """Joint-1 rate (rad/s)."""
        return float(self.state[1 + self.n_modes])

    @property
    def etad(self) -> np.ndarray:
        """Modal rates (N,)."""
        return self.state[2 + self.n_modes:2 + 2 * self.n_modes]


@dataclass(frozen=True)
class Cycle:
    """One cycle with usable feedback, as the controller sees it.

    ``k``: cycle number (0 = the loop's first SYNC); ``t`` = k * period (s, the
    loop's clock); ``q`` (rad), ``qd`` (rad/s): the joints at this SYNC, shape
    (n_joints,); ``strain``: root surface strain of the flexible link (-);
    ``reference``: the reference at ``t + period``, the SYNC from which the
    torque returned now acts; ``estimate``: the filter's posterior for a
    controller with ``wants_estimate``, else ``None``.
    """

    k: int
    t: float
    q: np.ndarray
    qd: np.ndarray
    strain: float
    reference: Reference
    estimate: ModalEstimate | None = None


@dataclass(frozen=True)
class StaleCycle:
    """A cycle without usable feedback: no measurements, only what the controller may act on.

    ``last_torque`` (N*m): the torque acting now (the last command); ``estimate``:
    the filter's prediction (no correction) for a controller with ``wants_estimate``.
    """

    k: int
    t: float
    reference: Reference
    last_torque: np.ndarray
    estimate: ModalEstimate | None = None


@dataclass(frozen=True)
class JointLimits:
    """One joint's limits (rad, rad/s) and starting position (rad)."""

    position_min: float
    position_max: float
    velocity_max: float
    initial_position: float


@runtime_checkable
class RobotModel(Protocol):
    """The rigid-body model of the robot (joint space, SI), for feed-forward and gravity holding."""

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Gravity torque g(q) (N*m, (n_joints,)) that holds the robot still at ``q`` (rad)."""
        ...

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """Joint-space inertia including the motor hubs (kg*m^2, (n_joints, n_joints)) at ``q``."""
        ...

    def coriolis(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """Coriolis and centrifugal torques C(q, qd) qd (N*m, (n_joints,))."""
        ...

    def friction(self, qd: np.ndarray) -> np.ndarray:
        """Joint friction torque (N*m) at velocities ``qd`` (rad/s): viscous plus smoothed Coulomb."""
        ...

    def inverse_dynamics(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """Torque (N*m) that moves the rigid robot along (q, qd, qdd): M qdd + C qd + g + friction."""
        ...


@dataclass(frozen=True)
class Joint1Point:
    """The joint-1 + modal model at one point (q2, q3) (rad) of the harness's schedule grid.

    ``model``: the augmented discrete model (``ad``, ``bd``, ``c``, ``tip_row``, ``n``, ``period``, ``dim``:
    the :class:`controllers.damping.DiscreteModel` protocol, state ``[q1, eta, qd1, etad, u_prev]``, the drives'
    one-cycle delay included); ``inertia``: J1 = M11 + hub (kg*m^2); ``modal_gain``: the quasi-static modal
    deflection per rad/s^2 of joint 1, ``-c / omega^2`` (N,); ``omega``: the modal frequencies (rad/s, (N,)).
    """

    q2: float
    q3: float
    model: Any
    inertia: float
    modal_gain: np.ndarray
    omega: np.ndarray


class Joint1Design(Protocol):
    """The harness's joint-1 + modal models over its (q2, q3) schedule grid, and the blend of tables on it.

    A controller designs from :attr:`points` (its own functions on these plain models, in ``prepare``), gives
    the harness its per-point tables with :meth:`schedule`, and reads them back each cycle with :meth:`at`:
    every table is blended bilinearly in (q2, q3) in one product with the estimator's, once per cycle.
    """

    n_modes: int
    points: Sequence[Joint1Point]       # the grid, row-major in (q2, q3)

    def schedule(self, tables: Mapping[str, Sequence[np.ndarray]]) -> None:
        """Add tables to the blend: name -> one array per point of :attr:`points` (before the run)."""
        ...

    def at(self, q2: float, q3: float) -> Mapping[str, np.ndarray]:
        """Every table at (q2, q3): ``inertia`` (1,), ``modal_gain`` (N,) and the ones :meth:`schedule` added
        (views valid until the next cycle's blend: copy what must outlive the cycle)."""
        ...


@dataclass(frozen=True)
class ControllerSetup:
    """What a controller knows about the robot before the run (SI).

    ``kind``: ``"fivebar"`` or ``"single_link"``; ``period`` (s) the loop period;
    ``torque_max`` (N*m, (n_joints,)) the drives' limits (the harness stops a run
    that commands more); ``joints`` the joint limits; ``viscous`` (N*m*s/rad) and
    ``coulomb`` (N*m) the joints' friction; ``model`` the rigid-body model;
    ``joint1`` the harness's joint-1 + modal models and table blend (``None`` if it has none).
    """

    kind: str
    n_joints: int
    period: float
    torque_max: np.ndarray
    joints: tuple[JointLimits, ...]
    viscous: np.ndarray
    coulomb: np.ndarray
    model: RobotModel
    joint1: Joint1Design | None = None

    @property
    def q_initial(self) -> np.ndarray:
        """The joints' starting positions (rad)."""
        return np.array([j.initial_position for j in self.joints])


@runtime_checkable
class Controller(Protocol):
    """The one method a controller must have (see the module docstring for the optional ones)."""

    def step(self, cycle: Cycle) -> Torques:
        """Joint torques (N*m, n_joints values) for this cycle."""
        ...


class ControllerBase:
    """Defaults for the optional parts of the interface; subclasses implement :meth:`step`.

    ``wants_estimate``: set True to receive the filter's :class:`ModalEstimate`.
    After :meth:`prepare`, ``self.setup`` is the :class:`ControllerSetup`.
    """

    wants_estimate: ClassVar[bool] = False
    setup: ControllerSetup

    def prepare(self, setup: ControllerSetup) -> None:
        """Called once before the bus is opened; keep what the run needs."""
        self.setup = setup

    def holding_torque(self, q: np.ndarray) -> Torques:
        """Torque (N*m) that holds the robot still at ``q`` (rad) while the drives are enabled: gravity."""
        return self.setup.model.gravity(np.asarray(q, dtype=float))

    def step(self, cycle: Cycle) -> Torques:
        """Joint torques (N*m) for this cycle."""
        raise NotImplementedError

    def stale(self, cycle: StaleCycle) -> Torques:
        """Torques for a cycle without usable feedback: repeat the last command."""
        return cycle.last_torque

    def describe(self) -> str:
        """What this controller does, in one line, for the run's summary (default: the class docstring's
        first line)."""
        doc = (type(self).__doc__ or type(self).__name__).strip().splitlines()[0]
        return doc.rstrip(".")


def clip_torque(tau: ArrayLike, torque_max: ArrayLike) -> np.ndarray:
    """``tau`` (N*m) clipped to ``[-torque_max, torque_max]`` per joint."""
    lim = np.asarray(torque_max, dtype=float)
    return np.clip(np.asarray(tau, dtype=float), -lim, lim)
