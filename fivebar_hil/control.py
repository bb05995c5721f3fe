"""The controller host: one cycle's estimate -> controller -> checks, for any controller.

The control law itself is a controller of :mod:`controllers.interface` (the
built-in ones in :mod:`controllers.standard`, or the user's own), named by
``--controller NAME`` / ``--controller module:Class`` or the ``[controller]``
table of the robot description; :func:`load_controller` resolves the name
through the entry-point group ``fivebar_hil.controllers``.

Per cycle (the loop calls :meth:`ControllerHost.update` once per SYNC):

1. the Kalman filter corrects the joint-1 + modal state with the SYNC-time
   joint-1 angle and root strain; an estimate that is not finite or 0.5 rad
   off the encoder stops the run;
2. the controller gets a :class:`~controllers.interface.Cycle` (with the
   estimate if it wants it) and returns the joint torques;
3. checks: the right number of torques, all finite, within the drives' limits;
   a controller that raises stops the run too (:class:`UnsafeCommand`, one line);
4. after the cycle's commands are sent, :meth:`ControllerHost.finish`: the filter
   predicts with the joint-1 torque just commanded (it acts from the next SYNC, the
   drives' one-cycle delay), and a controller with an ``ahead(reference)`` method is
   given the next cycle's reference, so that the work that depends only on the
   reference (feed-forward) is done before that cycle's feedback arrives.  What lies
   between the feedback and the command is 1-3 only.

No I/O and no clock: the time is the cycle number times the period.
"""
from __future__ import annotations

import importlib
import math
import os
import sys
import traceback
from dataclasses import dataclass
from importlib import metadata
from typing import Any, Callable, Mapping

import numpy as np

from controllers.errors import InputError
from controllers.interface import (ControllerSetup, Cycle, Joint1Schedule, JointLimits, ModalEstimate, Reference,
                                   StaleCycle)

from .config import RobotConfig
from .design import LoopDesign
from .errors import UserError
from .estimator import ModalEstimator
from .devices import joint_scaling

#: the entry-point group in which controllers are registered (``name = "module:Class"``)
ENTRY_POINT_GROUP = "fivebar_hil.controllers"
#: the controller a run uses when none is named
DEFAULT_CONTROLLER = "default"
#: torque beyond the drive's limit by this fraction (round-off) is still accepted
TORQUE_SLACK = 1e-9
#: references are precomputed this many cycles at a time (ahead of the loop, after a cycle's commands)
REF_CHUNK = 512


class UnsafeCommand(Exception):
    """A check failed: the loop must stop the robot. ``reason`` is one line; ``traceback`` of an exception."""

    def __init__(self, reason: str, tb: str | None = None):
        self.reason = reason
        self.traceback = tb
        super().__init__(reason)


@dataclass
class StepResult:
    """What one update produced (SI)."""

    tau: np.ndarray          # commanded joint torques (N*m)
    q_ref: np.ndarray        # references at this SYNC (rad)
    tip_estimate: float      # m
    estimate: np.ndarray     # joint-1 + modal posterior state


# ---------------------------------------------------------------------- registry

#: registered controllers already loaded in this process, by name
_LOADED: dict[str, Callable[..., Any]] = {}


def registered_controllers() -> dict[str, metadata.EntryPoint]:
    """The controllers registered in :data:`ENTRY_POINT_GROUP` by the installed distributions."""
    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def _import_module(modname: str, spec: str) -> Any:
    """Import ``modname``; a module in the current directory is found too (as ``python -m`` would)."""
    cwd = os.getcwd()
    added = cwd not in sys.path
    if added:
        sys.path.append(cwd)
    try:
        return importlib.import_module(modname)
    except ModuleNotFoundError as e:
        if e.name is not None and modname.startswith(e.name) and modname[len(e.name):][:1] in ("", "."):
            raise InputError(f"--controller {spec!r}: no module named {e.name!r} (looked on sys.path and in "
                             f"{cwd})") from None
        raise InputError(f"--controller {spec!r}: importing {modname!r} failed: {_one_line(e)}") from None
    finally:
        if added and cwd in sys.path:
            sys.path.remove(cwd)


def resolve_controller(spec: str) -> Callable[..., Any]:
    """The controller factory (a class) named by ``spec``: a registered name or ``module:Class``.

    Raises :class:`InputError` (one line) for a name not registered, a module that
    does not import or an attribute that is missing.
    """
    if not isinstance(spec, str) or not spec.strip():
        raise InputError(f"--controller {spec!r}: give a registered name or module:Class")
    spec = spec.strip()
    if ":" in spec:
        modname, _, attr = spec.partition(":")
        if not modname or not attr:
            raise InputError(f"--controller {spec!r}: expected module:Class")
        try:
            mod = _import_module(modname, spec)
        except InputError:
            raise
        except Exception as e:  # noqa: BLE001 - the user's module failed while importing: one line
            raise InputError(f"--controller {spec!r}: importing {modname!r} failed: {type(e).__name__}: "
                             f"{' '.join(str(e).split())}") from None
        obj: Any = mod
        for part in attr.split("."):
            if not hasattr(obj, part):
                raise InputError(f"--controller {spec!r}: module {modname!r} has no attribute {attr!r}")
            obj = getattr(obj, part)
        if not callable(obj):
            raise InputError(f"--controller {spec!r}: {attr!r} is not a class or factory")
        return obj
    known = _LOADED.get(spec)
    if known is not None:                # scanning the installed distributions costs ~10 ms a time: kept
        return known
    eps = registered_controllers()
    if spec not in eps:
        if not eps:
            raise InputError(f"--controller {spec!r}: no controllers are registered (entry-point group "
                             f"{ENTRY_POINT_GROUP!r} is empty: reinstall the package, pip install -e .)")
        raise InputError(f"--controller {spec!r}: not a registered controller ({', '.join(sorted(eps))}) "
                         "nor module:Class")
    try:
        factory = eps[spec].load()
    except Exception as e:  # noqa: BLE001 - a broken registration: one line
        raise InputError(f"--controller {spec!r}: loading {eps[spec].value!r} failed: {type(e).__name__}: "
                         f"{' '.join(str(e).split())}") from None
    _LOADED[spec] = factory
    return factory


def load_controller(spec: str, params: Mapping[str, Any] | None = None) -> Any:
    """An instance of the controller ``spec`` built with ``params`` (keyword arguments); one-line errors."""
    factory = resolve_controller(spec)
    try:
        ctl = factory(**dict(params or {}))
    except (InputError, UserError) as e:
        raise InputError(f"controller {spec!r}: {e}") from None
    except (TypeError, ValueError) as e:
        raise InputError(f"controller {spec!r}: bad parameters {dict(params or {})!r}: "
                         f"{' '.join(str(e).split())}") from None
    if not callable(getattr(ctl, "step", None)):
        raise InputError(f"controller {spec!r}: {type(ctl).__name__} has no step(cycle) method")
    return ctl


# ---------------------------------------------------------------------- what controllers see of the robot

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
        if cfg.kind == "fivebar":
            from .model.rigid import RigidFiveBar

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
        from .model.rigid import COULOMB_EPS

        v = np.asarray(qd, dtype=float)
        return self.viscous * v + self.coulomb * np.tanh(v / COULOMB_EPS)

    def inverse_dynamics(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        q, qd, qdd = (np.asarray(a, dtype=float) for a in (q, qd, qdd))
        return self.mass_matrix(q) @ qdd + self.coriolis(q, qd) + self.gravity(q) + self.friction(qd)


class Joint1Tables:
    """The design's joint-1 tables (``Joint1Design`` of :mod:`controllers.interface`), blended once per (q2, q3).

    :meth:`bank_at` is what the estimator uses; :meth:`at` reuses the same blend
    when the controller asks for the same configuration in the same cycle.
    """

    def __init__(self, design: LoopDesign):
        self.design = design
        self.bank = design.bank.fork()       # its own blend buffer: hosts of one design do not share it
        self.n_modes = design.modes.n_modes
        self._key: tuple[float, float] | None = None
        self._sched: dict[str, np.ndarray] = {}
        self._j1s: Joint1Schedule | None = None

    def bank_at(self, q2: float, q3: float) -> dict[str, np.ndarray]:
        key = (q2, q3)
        if key != self._key:
            self._sched = self.bank.at(q2, q3)
            self._key = key
            self._j1s = None
        return self._sched

    def at(self, q2: float, q3: float) -> Joint1Schedule:
        s = self.bank_at(q2, q3)
        if self._j1s is None:
            ki = s.get("ki")
            self._j1s = Joint1Schedule(np.array(s["k"][0]), float(ki[0]) if ki is not None else 0.0,
                                       float(s["j1"][0]), np.array(s["modal_gain"]))
        return self._j1s


def controller_setup(cfg: RobotConfig, design: LoopDesign) -> ControllerSetup:
    """The :class:`ControllerSetup` of a robot description and its loop design."""
    n = cfg.n_joints
    js = cfg.joints[:n]
    return ControllerSetup(
        kind=cfg.kind, n_joints=n, period=design.period,
        torque_max=np.array([joint_scaling(d).max_torque for d in cfg.drives[:n]]),
        joints=tuple(JointLimits(j.position_min, j.position_max, j.velocity_max, j.initial_position) for j in js),
        viscous=np.array([j.viscous for j in js]), coulomb=np.array([j.coulomb for j in js]),
        model=RigidModel(cfg, design), joint1=Joint1Tables(design))


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return f"{type(e).__name__}" + (f": {text}" if text else "")


class ControllerHost:
    """Runs one controller against the loop: estimator, the controller's calls, the checks.

    ``controller`` is an object of :mod:`controllers.interface` (already built,
    not yet prepared); ``name`` is how messages call it.  The constructor calls
    its ``prepare`` (before any bus is opened); errors there are one-line
    :class:`InputError`.
    """

    def __init__(self, cfg: RobotConfig, design: LoopDesign, trajectory: Any, controller: Any, *,
                 name: str = DEFAULT_CONTROLLER, estimator_mode: str = "fast"):
        self.cfg = cfg
        self.design = design
        self.trajectory = trajectory
        self.controller = controller
        self.name = name
        self.n = cfg.n_joints
        self.period = design.period
        self.setup = controller_setup(cfg, design)
        self.tau_max = self.setup.torque_max
        self._lim = [float(t) * (1.0 + TORQUE_SLACK) for t in self.tau_max]
        q0 = self.setup.q_initial
        x0 = np.zeros(design.estimator.c.shape[1])
        x0[0] = q0[0]
        self.estimator = ModalEstimator(design.estimator, x0=x0, mode=estimator_mode)
        self._tables: Joint1Tables = self.setup.joint1   # type: ignore[assignment]
        self.n_modes = design.modes.n_modes
        self.wants_estimate = bool(getattr(controller, "wants_estimate", False))
        prepare = getattr(controller, "prepare", None)
        if prepare is not None:
            try:
                prepare(self.setup)
            except (InputError, UserError) as e:
                raise InputError(f"controller {name!r}: {e}") from None
            except Exception as e:  # noqa: BLE001 - a controller that cannot prepare: one line, nothing moves
                raise InputError(f"controller {name!r}: prepare failed: {_one_line(e)}") from None
        self._last: tuple[dict, float, float] | None = None
        ahead = getattr(controller, "ahead", None)
        self._ahead: Callable[[Reference], Any] | None = ahead if callable(ahead) else None
        #: the cycle whose commands are out but whose :meth:`finish` has not run:
        #: (k, (joint-1 torque N*m, q2 rad, q3 rad) to predict with, or None, its result)
        self._open: tuple[int, tuple | None, StepResult] | None = None
        self._ref_memo: tuple[int, Reference] | None = None
        self._ref: tuple[np.ndarray, ...] | None = None
        self._ref_base = 0
        self._n_ref = 0

    # ------------------------------------------------------------------ checks
    def _checked(self, what: str, value: Any) -> np.ndarray:
        """``value`` as n torques (N*m) if it passes the checks, else :class:`UnsafeCommand`."""
        try:
            tau = np.array(value, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            raise UnsafeCommand(f"controller {self.name!r}: {what} returned {type(value).__name__}, not "
                                f"{self.n} numbers") from None
        if tau.size != self.n:
            raise UnsafeCommand(f"controller {self.name!r}: {what} returned {tau.size} torque(s) for "
                                f"{self.n} joints")
        tl = tau.tolist()
        for j in range(self.n):
            t = tl[j]
            if not math.isfinite(t):
                raise UnsafeCommand(f"controller {self.name!r}: {what}: torque of joint {j + 1} not finite ({t})")
            if abs(t) > self._lim[j]:
                raise UnsafeCommand(f"controller {self.name!r}: {what}: torque of joint {j + 1} {t:.4g} N*m beyond "
                                    f"the drive's limit {float(self.tau_max[j]):g} N*m")
        return tau

    def _call(self, what: str, fn: Callable[..., Any], arg: Any) -> np.ndarray:
        try:
            value = fn(arg)
        except UnsafeCommand:
            raise
        except Exception as e:  # noqa: BLE001 - any error of the controller: stop safely, one line, traceback kept
            raise UnsafeCommand(f"controller {self.name!r} raised in {what}: {_one_line(e)}",
                                traceback.format_exc()) from None
        return self._checked(what, value)

    # ------------------------------------------------------------------ before the loop
    def holding_torque(self, q: np.ndarray) -> np.ndarray:
        """Torques (N*m) that hold the arm still at ``q`` (rad): the controller's, checked; default gravity."""
        fn = getattr(self.controller, "holding_torque", None)
        if fn is None:
            fn = self.setup.model.gravity
        return self._call("holding_torque", fn, np.asarray(q, dtype=float))

    def prepare(self, n_cycles: int) -> None:
        """Sample the trajectory at the first SYNC times k*P before the loop starts (at most :data:`REF_CHUNK` x 2).

        The references of later cycles are sampled ahead by :meth:`refill`, a chunk at a
        time, so that their memory does not grow with the run's length.
        """
        self._n_ref = n_cycles + 2
        self._ref_base = 0
        self._ref = None
        self._ref_memo = None
        self._open = None
        self._fill(0, min(self._n_ref, 2 * REF_CHUNK))
        self._call_ahead(1)          # the first cycle's reference-only work, before the first SYNC

    def _fill(self, start: int, end: int) -> None:
        """Precomputed references for SYNCs ``start``..``end - 1``, dropping those before the current cycle."""
        ts = np.arange(start, end) * self.period
        q, qd, qdd = self.trajectory.sample_many(ts)
        # the jerk at a chunk's first SYNC is exact for a piecewise polynomial (differenced otherwise)
        new: tuple[np.ndarray, ...] = (np.asarray(q, dtype=float), np.asarray(qd, dtype=float),
                                       np.asarray(qdd, dtype=float),
                                       np.asarray(_jerk(self.trajectory, ts, qdd), dtype=float))
        old = self._ref
        if old is not None:
            keep = max(0, start - REF_CHUNK - self._ref_base)       # the last chunk stays (k - 1 is still read)
            new = tuple(np.concatenate([a[keep:], b]) for a, b in zip(old, new))
            self._ref_base += keep
        ref = tuple(np.ascontiguousarray(a) for a in new)
        for a in ref:
            a.flags.writeable = False
        self._ref = ref

    def refill(self, k: int) -> None:
        """After cycle ``k``'s commands: sample the next chunk of references when fewer than a chunk are left."""
        ref = self._ref
        if ref is None:
            return
        end = self._ref_base + len(ref[0])
        if end - k <= REF_CHUNK and end < self._n_ref:
            self._fill(end, min(self._n_ref, end + REF_CHUNK))

    def reference(self, k: int) -> Reference:
        """The reference at SYNC k, t = k*P (precomputed by :meth:`prepare` / :meth:`refill`, else sampled).

        The last one asked for is kept: :meth:`finish` and the next cycle's controller get the same object.
        """
        memo = self._ref_memo
        if memo is not None and memo[0] == k:
            return memo[1]
        ref = self._ref
        r = None
        if ref is not None:
            i = k - self._ref_base
            if 0 <= i < len(ref[0]):
                r = Reference(k * self.period, ref[0][i], ref[1][i], ref[2][i], ref[3][i])
        if r is None:
            t = k * self.period
            q, qd, qdd = self.trajectory.sample(t)
            jerk = _jerk(self.trajectory, np.array([t]), np.atleast_2d(qdd))[0]
            r = Reference(t, q, qd, qdd, jerk)
        self._ref_memo = (k, r)
        return r

    # ------------------------------------------------------------------ cycles
    def _estimate(self) -> ModalEstimate:
        x = self.estimator.x.copy()
        x.flags.writeable = False
        return ModalEstimate(x, self.n_modes, self.estimator.tip_deflection())

    def update(self, k: int, q: np.ndarray, qd: np.ndarray, strain: float) -> StepResult:
        """Cycle k (SYNC at t = k*P) with the SYNC-time measurements (rad, rad/s, strain): the torques.

        Call :meth:`finish` once they are sent (the result's ``tip_estimate`` is set then); a cycle left
        unfinished is finished here first, so a caller without a bus may skip it.
        """
        self.finish()
        ql, qdl = q.tolist(), qd.tolist()
        if not (all(map(math.isfinite, ql)) and all(map(math.isfinite, qdl)) and math.isfinite(strain)):
            raise UnsafeCommand("measurement not finite")
        q2, q3 = (ql[1], ql[2]) if self.n > 1 else (0.0, 0.0)
        fast = self.estimator.mode == "fast"
        sched = self._tables.bank_at(q2, q3)
        y = np.array([ql[0], strain])
        s_hat = self.estimator.correct_with(y, sched["gain"]) if fast else self.estimator.correct(y, q2, q3)
        sl = s_hat.tolist()
        if not all(map(math.isfinite, sl)) or abs(sl[0] - ql[0]) > 0.5:
            raise UnsafeCommand("estimate diverged (not finite or joint-1 estimate 0.5 rad off the encoder)")
        est = None
        if self.wants_estimate:
            st = s_hat.copy()
            st.flags.writeable = False
            est = ModalEstimate(st, self.n_modes, float(self.design.estimator.tip_row @ st))
        qv, qdv = q.copy(), qd.copy()
        qv.flags.writeable = qdv.flags.writeable = False
        cyc = Cycle(k, k * self.period, qv, qdv, float(strain), self.reference(k + 1), est)
        tau = self._call("step", self.controller.step, cyc)
        ref = self._ref
        i = k - self._ref_base if ref is not None else -1
        q_ref = ref[0][i] if ref is not None and 0 <= i < len(ref[0]) else self.reference(k).q
        out = StepResult(tau, q_ref, math.nan, s_hat)
        self._open = (k, (float(tau[0]), q2, q3), out)
        return out

    def finish(self) -> None:
        """The rest of the cycle whose commands were just sent (between cycles, off the feedback-to-command path).

        The filter predicts one period with the joint-1 torque commanded (scheduled at the cycle's
        (q2, q3)), the result's ``tip_estimate`` (m) is the predicted tip deflection, and the
        controller's ``ahead`` gets the reference of the next cycle.  Raises :class:`UnsafeCommand`
        when ``ahead`` raises.
        """
        open_ = self._open
        if open_ is None:
            return
        self._open = None
        k, pending, out = open_
        if pending is not None:
            t1, q2, q3 = pending
            sched = self._tables.bank_at(q2, q3)       # the cycle's blend unless the controller asked for another
            if self.estimator.mode == "fast":
                self.estimator.predict_with(t1, sched["ad"], sched["bd"])
            else:
                self.estimator.predict(t1, q2, q3)
            self._last = (sched, q2, q3)
            out.tip_estimate = self.estimator.tip_deflection()
        self._call_ahead(k + 2)

    def _call_ahead(self, k: int) -> None:
        """The controller's ``ahead`` with the reference at SYNC ``k`` (that of cycle ``k - 1``'s step)."""
        ahead = self._ahead
        if ahead is None:
            return
        try:
            ahead(self.reference(k))
        except Exception as e:  # noqa: BLE001 - any error of the controller: stop safely, one line, traceback kept
            raise UnsafeCommand(f"controller {self.name!r} raised in ahead: {_one_line(e)}",
                                traceback.format_exc()) from None

    def hold(self, k: int, tau: np.ndarray) -> StepResult:
        """Cycle k without usable measurements: the controller's ``stale`` decides (default: ``tau`` again).

        Nothing is computed from the stale feedback: the filter only predicts one
        period with the joint-1 torque that acts (no correction), scheduled at the
        configuration of the last good cycle.
        """
        self.finish()
        last = self._last
        t1 = float(tau[0])
        if last is not None:
            _, q2, q3 = last
            if self.estimator.mode == "fast":
                sched = self._tables.bank_at(q2, q3)
                self.estimator.predict_with(t1, sched["ad"], sched["bd"])
            else:
                self.estimator.predict(t1, q2, q3)
        fn = getattr(self.controller, "stale", None)
        out = np.asarray(tau, dtype=float)
        if fn is not None:
            last_tau = out.copy()
            last_tau.flags.writeable = False
            cyc = StaleCycle(k, k * self.period, self.reference(k + 1), last_tau,
                             self._estimate() if self.wants_estimate else None)
            out = self._call("stale", fn, cyc)
        res = StepResult(out, self.reference(k).q, self.estimator.tip_deflection(), self.estimator.x.copy())
        self._open = (k, None, res)            # finish: the controller's ahead for the next cycle
        return res


def _jerk(trajectory: Any, ts: np.ndarray, qdd: np.ndarray) -> np.ndarray:
    """The reference's third derivative (rad/s^3) at ``ts``: exact for a piecewise polynomial, else differenced."""
    pp = getattr(trajectory, "pp", None)
    if pp is not None and hasattr(pp, "derivative"):
        tc = np.clip(ts, 0.0, float(trajectory.duration))
        j = np.asarray(pp.derivative(3)(tc), dtype=float).reshape(len(ts), -1)
        inside = ((ts >= 0.0) & (ts <= float(trajectory.duration)))[:, None]
        return np.where(inside, j, 0.0)
    qdd = np.asarray(qdd, dtype=float).reshape(len(ts), -1)
    if len(ts) < 2:
        return np.zeros_like(qdd)
    return np.asarray(np.gradient(qdd, ts, axis=0))


def build_host(cfg: RobotConfig, design: LoopDesign, trajectory: Any, spec: str | None = None,
               params: Mapping[str, Any] | None = None, *, estimator_mode: str = "fast") -> ControllerHost:
    """The host of controller ``spec`` (default :data:`DEFAULT_CONTROLLER`) built with ``params``."""
    name = spec or DEFAULT_CONTROLLER
    ctl = load_controller(name, params)
    return ControllerHost(cfg, design, trajectory, ctl, name=name, estimator_mode=estimator_mode)
