"""The joint-1 design over the tip payload and the strip's stiffness: tables a controller schedules on line.

A controller that declares ``joint1_axes = ("payload", "stiffness")`` (the default controller,
:class:`controllers.adaptive.AdaptiveDampedController`) gets, as ``setup.joint1``, an :class:`AdaptiveTables`
instead of the description's (q2, q3) tables: the Kalman filter (its gain and its measurement matrix: the
gauge's mode shapes depend on the payload) and the controller's LQI (on its ``adaptive_weights``), designed at
every (payload, stiffness scale, q2, q3) of a grid (:func:`design_adaptive`), with the coefficients the
controller's on-line estimators need.  The controller gives the point it estimates with ``set_point(payload,
stiffness)`` each cycle; the tables are blended over (payload, stiffness) into a (q2, q3) slab when that point
has moved, and over (q2, q3) once per cycle, in one product for the filter and the controller.

The payload axis of the filter's and the LQI's tables is the first clamped frequency (at the description's
EI), the stiffness axis ``sqrt(scale)``: they are interpolated along the first mode's frequency, which the
payload moves far from linearly.  The coefficients that do not depend on EI are tabulated along the payload
itself (the joint-1 inertia M11 and ``1 / w1^2`` are linear in it).

Designing the tables solves some 2500 pairs of Riccati equations (~15 s); they are kept in
``$XDG_CACHE_HOME/fivebar-hil/designs`` (:mod:`fivebar_hil.cache`) keyed by what they depend on.
"""
from __future__ import annotations

import bisect
import dataclasses
import hashlib
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from controllers.adaptive import TipGeometry
from controllers.damping import DampingWeights, lqi_gain
from controllers.errors import InputError
from controllers.interface import Joint1Point
from fivebar_hil.cache import cache_dir
from fivebar_hil.config import RobotConfig, RobotKind
from fivebar_hil.control.design import LoopDesign, default_grid, joint1_model, noise_model
from fivebar_hil.control.estimator import NoiseModel, steady_state_gain
from fivebar_hil.model.beam import modes_for
from fivebar_hil.model.joint1 import ScheduleGrid, discretise

#: bumped whenever what the adaptive tables hold changes (it keys their cache files)
TABLES_VERSION = "adaptive-v5"
#: tip payloads (kg) of the tables: denser where the first mode moves fastest with the payload
PAYLOADS = (0.0, 0.015, 0.035, 0.065, 0.11, 0.17, 0.26, 0.38, 0.55, 0.8)
#: stiffness scales (EI over the description's) of the tables: geometric, 6 % apart in frequency
STIFFNESS = tuple(round(0.55 * 1.125 ** k, 6) for k in range(10))
#: the filter's and the LQI's tables, per (payload, stiffness, q2, q3)
BANK_NAMES = ("ad", "bd", "gain", "cmat", "tip", "k", "ki")
#: the coefficients along (payload, q2, q3), none depending on EI
COEF_NAMES = ("j1", "modal_gain0", "beta", "g23", "quad", "kquad", "w1")


#: designs made in this process, by their key (a sweep's points share a description)
_MADE: dict[str, AdaptiveDesign] = {}


class MultiBank:
    """Tables on a rectangular grid of any number of axes, interpolated multilinearly in one product.

    ``axes``: increasing coordinates per axis (at least two each); ``tables``: name -> array of shape
    ``(len(axes[0]), ..., len(axes[-1])) + shape``.  :meth:`at` returns name -> array (views into one
    buffer, overwritten by the next call); coordinates beyond an axis are clamped to its ends.
    """

    def __init__(self, axes: Sequence[Sequence[float] | np.ndarray], tables: Mapping[str, np.ndarray]):
        self.axes = [[float(v) for v in a] for a in axes]
        dims = tuple(len(a) for a in self.axes)
        if any(n < 2 for n in dims):
            raise ValueError("every axis of a MultiBank needs at least two points")
        self.layout: list[tuple[str, slice, tuple[int, ...]]] = []
        flat, o = [], 0
        for name, table in tables.items():
            t = np.asarray(table, dtype=float)
            f = t.reshape(dims + (-1,))
            self.layout.append((name, slice(o, o + f.shape[-1]), t.shape[len(dims):]))
            o += f.shape[-1]
            flat.append(f)
        self.flat = np.ascontiguousarray(np.concatenate(flat, axis=-1))
        self._out = np.empty(o)
        self._views = {name: self._out[sl].reshape(shape) for name, sl, shape in self.layout}

    def cell(self, axis: int, v: float) -> tuple[int, float]:
        """The cell (lower index) and fraction of ``v`` on axis ``axis`` (clamped to the ends)."""
        g = self.axes[axis]
        if v <= g[0]:
            return 0, 0.0
        if v >= g[-1]:
            return len(g) - 2, 1.0
        i = bisect.bisect_right(g, v) - 1
        return i, (v - g[i]) / (g[i + 1] - g[i])

    def column(self, name: str) -> slice:
        """The columns of table ``name`` in the flat rows."""
        for n, sl, _ in self.layout:
            if n == name:
                return sl
        raise KeyError(name)

    def at(self, *x: float) -> dict[str, np.ndarray]:
        """Every table at the point ``x`` (one coordinate per axis)."""
        cells = [self.cell(i, v) for i, v in enumerate(x)]
        w = [1.0]
        for _, f in cells:                   # weights in the row-major order of the 2 x 2 x ... corner block
            w = [a * b for a in w for b in (1.0 - f, f)]
        block = self.flat[tuple(slice(i, i + 2) for i, _ in cells)].reshape(len(w), -1)
        np.dot(np.array(w), block, out=self._out)
        return self._views


@dataclass
class AdaptiveDesign:
    """The joint-1 design over (payload kg, stiffness scale, q2, q3), and what the estimators need.

    ``bank`` (axes ``-w1`` rad/s at the description's EI, ``sqrt(scale)``, q2, q3): :data:`BANK_NAMES` --
    the Kalman filter's ``ad``, ``bd``, ``gain``, ``cmat`` (its measurement matrix), ``tip`` (tip deflection
    row, m per unit state), and the LQI's ``k`` (dim,), ``ki`` (1,).  ``coef`` (axes payload, q2, q3, on a
    finer grid): :data:`COEF_NAMES` -- ``j1`` (M11 + hub, kg*m^2), ``modal_gain0`` (``-c / w^2`` at the
    description's EI: divide by the stiffness scale), ``beta`` (gauge strain of mode 1 per rad/s^2 of joint 1,
    ``s1 c1``), ``g23`` (quasi-static gauge strain of modes 2.. per rad/s^2 at the description's EI), ``quad``
    (the first mode's Coriolis forcing in strain units, ``qd^T Q qd`` with the upper triangle of Q as 11, 12,
    13, 22, 23, 33), ``kquad`` (the first mode's stiffness change with the joint rates, 1/s^2, the same form),
    ``w1`` (``1 / w1^2``, s^2, of the first clamped frequency at the description's EI).
    """

    cfg: RobotConfig
    period: float
    payloads: tuple[float, ...]
    stiffness: tuple[float, ...]
    bank: MultiBank
    coef: MultiBank
    n_modes: int
    weights: DampingWeights

    @property
    def geometry(self) -> TipGeometry:
        """Where a tip point mass sits (link 1, the strip, gravity)."""
        return TipGeometry(self.cfg.links[0].length, self.cfg.beam.length, self.cfg.gravity)

    @property
    def zeta(self) -> float:
        """The strip's modal damping ratio."""
        return float(self.cfg.beam.damping_ratio)


def _quadratic(f: Callable[[np.ndarray], float]) -> np.ndarray:
    """The upper triangle (11, 12, 13, 22, 23, 33) of the quadratic form ``f(v) = v^T Q v`` in 3 rates."""
    e = np.eye(3)
    d = [f(e[i]) for i in range(3)]
    o = {(i, j): 0.5 * (f(e[i] + e[j]) - d[i] - d[j]) for i in range(3) for j in range(i + 1, 3)}
    return np.array([d[0], 2 * o[(0, 1)], 2 * o[(0, 2)], d[1], 2 * o[(1, 2)], d[2]])


def _design_key(cfg: RobotConfig, *parts: Any) -> str:
    """What the tables depend on: the mechanics, the drives' and gauge's scaling (the noise), the joint limits
    (the schedule grid) and ``parts``; not the name, the starting pose, the bus (the rate is in ``parts``) nor
    the description's payload (the payload axis is absolute)."""
    from fivebar_hil.records.runrecord import config_to_dict

    d = config_to_dict(cfg)
    beam = {k: v for k, v in d["beam"].items() if k != "payload_mass"}
    joints = [{k: v for k, v in j.items() if k not in ("initial_position", "velocity_max", "brake")}
              for j in d["joints"]]
    keep = (d["kind"], d["gravity"], sorted(beam.items()), d["links"], joints, d["drives"], d["gauge"])
    return hashlib.sha256(repr((keep, parts, TABLES_VERSION)).encode()).hexdigest()[:24]


def design_adaptive(cfg: RobotConfig, rate_hz: float | None = None, weights: DampingWeights | None = None,
                    noise: NoiseModel | None = None, payloads: Sequence[float] = PAYLOADS,
                    stiffness: Sequence[float] = STIFFNESS, n2: int = 5, n3: int = 5, n2_coef: int = 9,
                    n3_coef: int = 9, cache: bool = True) -> AdaptiveDesign:
    """Kalman and LQI gains of the joint-1 + modal model for every (payload, stiffness scale, q2, q3) of a grid.

    The payload replaces ``cfg.beam.payload_mass`` (the tip body's rotary inertia stays the description's);
    the stiffness scale multiplies EI, i.e. every ``w_i^2`` (the mode shapes do not depend on EI).  ``weights``:
    the LQI's (default :class:`~controllers.damping.DampingWeights`).  The tables are kept in a cache file keyed
    by the description, the rate and the grids (``cache=False``: neither read nor written).
    """
    if cfg.kind is not RobotKind.FIVEBAR:
        raise InputError("the adaptive design is for the 5-bar")
    period = 1.0 / (rate_hz or cfg.bus.rate_hz)
    weights = weights or DampingWeights()
    noise = noise or noise_model(cfg)
    payloads, stiffness = tuple(float(v) for v in payloads), tuple(float(v) for v in stiffness)
    grid, cgrid = default_grid(cfg, n2, n3), default_grid(cfg, n2_coef, n3_coef)
    key = _design_key(cfg, 1.0 / period, weights, noise, payloads, stiffness, n2, n3, n2_coef, n3_coef)
    known = _MADE.get(key) if cache else None
    if known is not None:
        return known
    where = cache_dir("designs") if cache else None
    path = None if where is None else where / f"{key}.npz"
    tables = coefs = None
    if path is not None and path.exists():
        try:
            with np.load(path) as z:
                tables = {k: z[f"b_{k}"] for k in BANK_NAMES}
                coefs = {k: z[f"c_{k}"] for k in COEF_NAMES}
        except (OSError, ValueError, KeyError):
            tables = coefs = None               # unreadable: made again
    if tables is None or coefs is None:
        tables, coefs = _tables(cfg, period, weights, noise, payloads, stiffness, grid, cgrid)
        if path is not None:
            tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
            try:
                np.savez(tmp, **{f"b_{k}": v for k, v in tables.items()}, **{f"c_{k}": v for k, v in coefs.items()})
                os.replace(tmp, path)
            except OSError:
                pass                            # no cache: the next run designs again
    w1_axis = [-1.0 / math.sqrt(v) for v in coefs["w1"][:, 0, 0, 0]]
    bank = MultiBank([w1_axis, [math.sqrt(v) for v in stiffness], grid.q2, grid.q3], tables)
    coef = MultiBank([payloads, cgrid.q2, cgrid.q3], coefs)
    made = AdaptiveDesign(cfg, period, payloads, stiffness, bank, coef, cfg.beam.n_modes, weights)
    if cache:
        if len(_MADE) >= 8:
            _MADE.clear()
        _MADE[key] = made
    return made


def _coefficients(cp: RobotConfig, modes: Any, model: Any, full: Any, q2: float, q3: float) -> dict[str, Any]:
    """The EI-free coefficients (:data:`COEF_NAMES`) at payload ``cp.beam.payload_mass`` and (q2, q3)."""
    w0 = np.asarray(modes.omega, dtype=float)
    srow = 0.5 * cp.beam.thickness * modes.phi(cp.beam.gauge_position, 2)
    m = joint1_model(cp, q2, q3, modes, model)
    coup = m.mass[1:, 0]
    qv = np.zeros(full.n)
    qv[1], qv[2] = q2, q3
    qe = qv.copy()
    qe[3] = 1e-4                                # a small first-mode deflection (sqrt(kg) m)

    def h1(qd3: np.ndarray, at: np.ndarray) -> float:
        qd = np.zeros(full.n)
        qd[:3] = qd3
        return float(full.forces(at, qd)[3] - full.forces(at, np.zeros(full.n))[3])

    return {"j1": [m.mass[0, 0]], "modal_gain0": -coup / w0 ** 2, "beta": [srow[0] * coup[0]],
            "g23": [-float(np.sum(srow[1:] * coup[1:] / w0[1:] ** 2))],
            "quad": srow[0] * _quadratic(lambda v: h1(v, qv)),
            "kquad": _quadratic(lambda v: (h1(v, qe) - h1(v, qv)) / qe[3]),
            "w1": [1.0 / w0[0] ** 2]}


def _tables(cfg: RobotConfig, period: float, weights: DampingWeights, noise: NoiseModel, payloads: tuple,
            stiffness: tuple, grid: ScheduleGrid, cgrid: ScheduleGrid) -> tuple[dict, dict]:
    from fivebar_hil.model.flexible import FlexibleFiveBar

    r = noise.measurement_cov()
    zeta = cfg.beam.damping_ratio
    out: dict[str, list] = {k: [] for k in BANK_NAMES}
    co: dict[str, list] = {k: [] for k in COEF_NAMES}
    for p in payloads:
        cp = dataclasses.replace(cfg, beam=dataclasses.replace(cfg.beam, payload_mass=float(p)))
        modes = modes_for(cp.beam)
        model = FlexibleFiveBar(cp, simplified=True, friction=False, damping=False)
        full = FlexibleFiveBar(cp, friction=False, damping=False)       # the estimator's forcing terms
        for a in cgrid.q2:
            for b in cgrid.q3:
                for k, v in _coefficients(cp, modes, model, full, float(a), float(b)).items():
                    co[k].append(v)
        w0 = np.asarray(modes.omega, dtype=float)
        per_q = [joint1_model(cp, float(a), float(b), modes, model) for a in grid.q2 for b in grid.q3]
        for sc in stiffness:
            for m in per_q:
                stiff = np.zeros((m.n, m.n))
                stiff[1:, 1:] = np.diag(sc * w0 ** 2)
                damp = m.damping.copy()
                damp[1:, 1:] = np.diag(2.0 * zeta * np.sqrt(sc) * w0)
                ms = dataclasses.replace(m, stiffness=stiff, damping=damp)
                d = discretise(ms, period, delay=True)
                g, _ = steady_state_gain(d, noise.process_cov(d, np.linalg.inv(ms.mass)[:, 0]), r)
                kk, kki = lqi_gain(d, weights)
                for name, v in (("ad", d.ad), ("bd", d.bd), ("gain", g), ("cmat", d.c), ("tip", d.tip_row),
                                ("k", kk[0]), ("ki", [kki])):
                    out[name].append(v)
    shape = (len(payloads), len(stiffness), len(grid.q2), len(grid.q3))
    cshape = (len(payloads), len(cgrid.q2), len(cgrid.q3))
    tables = {k: np.array(v).reshape(shape + np.asarray(v[0]).shape) for k, v in out.items()}
    coefs = {k: np.array(v).reshape(cshape + np.asarray(v[0]).shape) for k, v in co.items()}
    return tables, coefs


class _Slab:
    """A (q2, q3) blend of tables whose other axes are fixed for a while.

    ``stack`` (..., n2 - 1, n3 - 1, 4, W): the four corner rows of every (q2, q3) cell, for every point of the
    other axes (made once); :meth:`fill` blends the cells of the given corners of those axes (when the
    schedule point moves); :meth:`at` blends one cell at (q2, q3) into one buffer of fixed views.
    """

    def __init__(self, q2: Sequence[float] | np.ndarray, q3: Sequence[float] | np.ndarray, bank: MultiBank):
        self.grid = ScheduleGrid(np.asarray(q2, float), np.asarray(q3, float))
        t = bank.flat                          # (..., n2, n3, W)
        self.stack = np.ascontiguousarray(np.stack([t[..., :-1, :-1, :], t[..., 1:, :-1, :],
                                                    t[..., :-1, 1:, :], t[..., 1:, 1:, :]], axis=-2))
        self.cells = np.zeros(self.stack.shape[-4:])
        self.out = np.empty(t.shape[-1])
        self.views = {name: self.out[sl].reshape(shape) for name, sl, shape in bank.layout}

    def fill(self, corners: list[tuple[tuple[int, ...], float]]) -> None:
        """cells = the sum of weight * stack[index] over ``corners`` ((index on the other axes, weight), ...)."""
        (i0, w0), *rest = corners
        np.multiply(self.stack[i0], w0, out=self.cells)
        for idx, w in rest:
            if w:
                self.cells += w * self.stack[idx]

    def at(self, q2: float, q3: float) -> None:
        i, j, fx, fy = self.grid.locate(q2, q3)
        w = np.array([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy])
        np.dot(w, self.cells[i, j], out=self.out)


class AdaptiveTables:
    """The adaptive design (:func:`design_adaptive`) as a controller's ``setup.joint1``, at a schedule point.

    ``set_point(payload kg, stiffness scale)``: the point the tables are blended at from then on (over
    (payload, stiffness) into a (q2, q3) slab only when the point has moved by more than ``payload_quantum`` kg
    or ``stiffness_quantum`` relative).  ``at(q2, q3)``: the controller's tables -- ``k``, ``ki``, ``inertia``
    (J1, (1,)), ``modal_gain`` (at the point's stiffness) and the estimators' coefficients (``beta``, ``g23``,
    ``quad``, ``kquad``, ``w1``) -- with the filter's (``ad``, ``bd``, ``gain``, ``cmat``, ``tip``); the filter
    reads its own with :meth:`filter_at`.  Views valid until the next blend.  ``points``: the description's
    (q2, q3) models (the tables of :meth:`schedule` are not blended here: a controller that schedules its own
    tables does not declare the adaptive axes).
    """

    def __init__(self, design: AdaptiveDesign, loop: LoopDesign, payload_quantum: float = 1e-4,
                 stiffness_quantum: float = 1e-3):
        self.design = design
        self.n_modes = design.n_modes
        self.points: Sequence[Joint1Point] = loop.points
        self.geometry = design.geometry
        self.payload0 = float(loop.cfg.beam.payload_mass)      # the description's (the design is shared)
        self.zeta = design.zeta
        self.payload_quantum = float(payload_quantum)
        self.stiffness_quantum = float(stiffness_quantum)
        self.point = (self.payload0, 1.0)
        self._payloads = [float(v) for v in design.payloads]
        self._inv_w2 = [float(v) for v in design.coef.flat[:, 0, 0, design.coef.column("w1")][:, 0]]
        bank, coef = design.bank, design.coef
        self._bslab = _Slab(bank.axes[2], bank.axes[3], bank)
        self._cslab = _Slab(coef.axes[1], coef.axes[2], coef)
        self._slab_point: tuple[float, float] | None = None
        self._mg_cols = coef.column("modal_gain0")
        self._key: tuple[float, float] | None = None
        self._ckey: tuple[float, float] | None = None
        b, c = self._bslab.views, self._cslab.views
        self._views: dict[str, np.ndarray] = {**b, "inertia": c["j1"], "modal_gain": c["modal_gain0"],
                                              **{k: c[k] for k in ("beta", "g23", "quad", "kquad", "w1")}}

    def schedule(self, tables: Mapping[str, Sequence[np.ndarray]]) -> None:
        raise InputError("the adaptive joint-1 tables take no tables of a controller (schedule() is for the "
                         "description's (q2, q3) tables: do not declare joint1_axes)")

    def set_point(self, payload: float, stiffness: float) -> None:
        """The schedule point: the estimated tip payload (kg) and stiffness scale (EI over the description's).
        A move within the quanta of the last blend's point changes nothing (a caller may skip such calls)."""
        self.point = (float(payload), float(stiffness))
        p, s = self.point
        last = self._slab_point
        if last is not None and abs(p - last[0]) <= self.payload_quantum \
                and abs(s - last[1]) <= self.stiffness_quantum * last[1]:
            return
        self._slab_point = (p, s)
        w1, ip, fp = self._frequency(p)
        bank = self.design.bank
        ia, fa = bank.cell(0, w1)
        ib, fb = bank.cell(1, math.sqrt(s))
        self._bslab.fill([((ia, ib), (1 - fa) * (1 - fb)), ((ia + 1, ib), fa * (1 - fb)),
                          ((ia, ib + 1), (1 - fa) * fb), ((ia + 1, ib + 1), fa * fb)])
        self._cslab.fill([((ip,), 1 - fp), ((ip + 1,), fp)])
        self._cslab.cells[..., self._mg_cols] /= s          # the quasi-static deflection at this stiffness
        self._key = self._ckey = None

    def _frequency(self, payload: float) -> tuple[float, int, float]:
        """The bank's first axis at ``payload``: ``-w1`` (rad/s) from ``1 / w1^2``, linear in the payload; and
        the payload's cell and fraction on the payload axis."""
        g, inv = self._payloads, self._inv_w2
        if payload <= g[0]:
            i, f = 0, 0.0
        elif payload >= g[-1]:
            i, f = len(g) - 2, 1.0
        else:
            i = bisect.bisect_right(g, payload) - 1
            f = (payload - g[i]) / (g[i + 1] - g[i])
        return -1.0 / math.sqrt(inv[i] + f * (inv[i + 1] - inv[i])), i, f

    def first_frequency(self, payload: float) -> float:
        """The strip's first clamped frequency (rad/s) with ``payload`` kg at its tip, at the description's EI."""
        return -self._frequency(payload)[0]

    def payload_of(self, frequency: float) -> float:
        """The payload (kg, within the tables' range) at whose tip the strip's first clamped frequency is
        ``frequency`` rad/s at the description's EI: :meth:`first_frequency` inverted (``1 / w1^2`` is linear in
        the payload between grid points)."""
        g, inv = self._payloads, self._inv_w2
        x = 1.0 / (frequency * frequency)
        if x <= inv[0]:
            return float(g[0])
        if x >= inv[-1]:
            return float(g[-1])
        i = bisect.bisect_right(inv, x) - 1
        return float(g[i] + (x - inv[i]) / (inv[i + 1] - inv[i]) * (g[i + 1] - g[i]))

    def filter_at(self, q2: float, q3: float) -> dict[str, np.ndarray]:
        """The filter's and the LQI's tables at (q2, q3) and the schedule point."""
        if self._slab_point is None:
            self.set_point(*self.point)
        key = (q2, q3)
        if key != self._key:
            self._bslab.at(q2, q3)
            self._key = key
        return self._bslab.views

    def at(self, q2: float, q3: float) -> Mapping[str, np.ndarray]:
        key = (q2, q3)
        if key == self._ckey and key == self._key:           # this cycle's blend (the filter's corrected here)
            return self._views
        self.filter_at(q2, q3)
        if key != self._ckey:
            self._cslab.at(q2, q3)
            self._ckey = key
        return self._views


class FilterSchedule:
    """The adaptive tables as the Kalman filter's schedule (``at``: the filter's tables)."""

    def __init__(self, tables: AdaptiveTables):
        self.at = tables.filter_at


def wants_adaptive(controller: Any, cfg: RobotConfig, period: float) -> bool:
    """Whether ``controller`` schedules on the adaptive axes here: it declares them, the robot is the 5-bar, and
    the loop is at least as fast as its ``min_rate_hz``."""
    axes = getattr(controller, "joint1_axes", None)
    if not axes:
        return False
    if tuple(axes) != ("payload", "stiffness"):
        raise InputError(f"joint1_axes {tuple(axes)!r}: the harness tabulates ('payload', 'stiffness') only")
    return cfg.kind is RobotKind.FIVEBAR and 1.0 / period >= float(getattr(controller, "min_rate_hz", 0.0))
