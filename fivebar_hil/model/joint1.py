"""The joint-1 + modal subsystem of the simplified model (paper eqs. 29 and 32), linear at fixed (q2, q3).

With joints 2-3 held by their rigid controller, eqs. 29 and 32 leave a linear
system in z = [q1, eta_1..eta_N] (rad, sqrt(kg)*m) driven by the joint-1 torque:

    M(q2, q3) z'' + D z' + K z = b * tau1

M is the joint-1/modal block of the simplified mass matrix (M11 + hub inertia,
the coupling column of eq. 32, the modal identity), K = diag(0, omega_i^2),
D = diag(viscous friction of joint 1, 2 zeta omega_i), b = e_1.

Discrete form at the loop period P, with the drive's one-cycle delay (a torque
sent after SYNC k acts from SYNC k+1): the state is augmented with the torque
acting now, s_k = [z_k, z'_k, u_{k-1}], and

    s_{k+1} = Ad s_k + Bd u_k,   y_k = C s_k  (joint-1 angle rad, root strain).
"""
from __future__ import annotations

import bisect
import copy
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import expm


@dataclass(frozen=True)
class Joint1Model:
    """Continuous joint-1 + modal model at one (q2, q3).

    ``mass`` (n, n), ``damping`` (n, n), ``stiffness`` (n, n) with n = 1 + N;
    ``strain_row`` (N,) maps modal coordinates to the gauge's surface strain;
    ``tip_row`` (N,) maps them to the tip deflection (m).
    """

    mass: np.ndarray
    damping: np.ndarray
    stiffness: np.ndarray
    strain_row: np.ndarray
    tip_row: np.ndarray

    @property
    def n(self) -> int:
        return self.mass.shape[0]

    def continuous(self) -> tuple[np.ndarray, np.ndarray]:
        """(A, B) of x' = A x + B tau1 with x = [z, z'] (2n states)."""
        n = self.n
        minv = np.linalg.inv(self.mass)
        a = np.zeros((2 * n, 2 * n))
        a[:n, n:] = np.eye(n)
        a[n:, :n] = -minv @ self.stiffness
        a[n:, n:] = -minv @ self.damping
        b = np.zeros((2 * n, 1))
        b[n:, 0] = minv[:, 0]
        return a, b

    def output_matrix(self) -> np.ndarray:
        """C (2, 2n): rows = joint-1 angle (rad), gauge strain (-)."""
        n = self.n
        c = np.zeros((2, 2 * n))
        c[0, 0] = 1.0
        c[1, 1:n] = self.strain_row
        return c


@dataclass(frozen=True)
class DiscreteJoint1:
    """The augmented discrete model: s = [z, z', u_prev] (2n + 1 states)."""

    ad: np.ndarray
    bd: np.ndarray
    c: np.ndarray
    period: float
    tip_row: np.ndarray  # (2n + 1,): tip deflection from s
    n: int

    @property
    def dim(self) -> int:
        return self.ad.shape[0]


def discretise(model: Joint1Model, period: float, delay: bool = True) -> DiscreteJoint1:
    """Zero-order-hold discretisation at ``period`` (s), with the one-cycle actuation delay if ``delay``."""
    a, b = model.continuous()
    n2 = a.shape[0]
    big = np.zeros((n2 + 1, n2 + 1))
    big[:n2, :n2] = a
    big[:n2, n2:] = b
    e = expm(big * period)
    phi, gam = e[:n2, :n2], e[:n2, n2:]
    c = model.output_matrix()
    tip = np.zeros(n2 + (1 if delay else 0))
    tip[1:model.n] = model.tip_row
    if not delay:
        return DiscreteJoint1(phi, gam, c, period, tip, model.n)
    ad = np.zeros((n2 + 1, n2 + 1))
    ad[:n2, :n2] = phi
    ad[:n2, n2:] = gam
    bd = np.zeros((n2 + 1, 1))
    bd[n2, 0] = 1.0
    cd = np.hstack([c, np.zeros((2, 1))])
    return DiscreteJoint1(ad, bd, cd, period, tip, model.n)


@dataclass(frozen=True)
class ScheduleGrid:
    """A rectangular (q2, q3) grid (rad) over which designs are tabulated and bilinearly interpolated."""

    q2: np.ndarray
    q3: np.ndarray
    #: the grid as plain floats for the interpolation's fast path (set in __post_init__)
    _g2: list[float] = field(init=False, repr=False, compare=False, default_factory=list)
    _g3: list[float] = field(init=False, repr=False, compare=False, default_factory=list)

    @classmethod
    def over(cls, q2_range: tuple[float, float], q3_range: tuple[float, float], n2: int = 5,
             n3: int = 5) -> ScheduleGrid:
        return cls(np.linspace(*q2_range, n2), np.linspace(*q3_range, n3))

    def locate(self, q2: float, q3: float) -> tuple[int, int, float, float]:
        """Cell indices and fractional position (clamped to the grid)."""
        i, fx = _cell(self._g2, q2)
        j, fy = _cell(self._g3, q3)
        return i, j, fx, fy

    def __post_init__(self) -> None:
        object.__setattr__(self, "_g2", [float(v) for v in self.q2])
        object.__setattr__(self, "_g3", [float(v) for v in self.q3])


def _cell(grid, v: float) -> tuple[int, float]:
    n = len(grid)
    if n == 1 or v <= grid[0]:
        return 0, 0.0
    if v >= grid[-1]:
        return n - 2, 1.0
    i = bisect.bisect_right(grid, v) - 1
    return i, (v - grid[i]) / (grid[i + 1] - grid[i])


class Scheduled:
    """Arrays tabulated on a :class:`ScheduleGrid`, interpolated bilinearly in (q2, q3).

    ``table`` has shape (len(q2), len(q3), *shape).  ``at(q2, q3)`` returns an
    array of ``shape``; only four table entries are touched per call.
    """

    def __init__(self, grid: ScheduleGrid, table: np.ndarray):
        self.grid = grid
        self.table = np.ascontiguousarray(table)

    def at(self, q2: float, q3: float) -> np.ndarray:
        t = self.table
        if t.shape[0] == 1 and t.shape[1] == 1:
            return t[0, 0]
        i, j, fx, fy = self.grid.locate(q2, q3)
        i1 = min(i + 1, t.shape[0] - 1)
        j1 = min(j + 1, t.shape[1] - 1)
        return ((1 - fx) * (1 - fy)) * t[i, j] + (fx * (1 - fy)) * t[i1, j] \
            + ((1 - fx) * fy) * t[i, j1] + (fx * fy) * t[i1, j1]


class ScheduleBank:
    """Several tables on one grid, interpolated together: one cell lookup and one blend per cycle.

    ``at(q2, q3)`` returns a dict name -> array (views into one blended vector, overwritten by
    the next call: copy what must outlive the cycle).
    The four corner rows of every cell are stacked ahead of time, so the blend
    is a single (4,) x (4, total) product.
    """

    def __init__(self, grid: ScheduleGrid, tables: dict[str, Scheduled]):
        self.grid = grid
        self.names = list(tables)
        n2, n3 = len(grid.q2), len(grid.q3)
        flat = [tables[k].table.reshape(n2, n3, -1) for k in self.names]
        self.layout = []
        o = 0
        for name, f in zip(self.names, flat, strict=False):
            shape = tables[name].table.shape[2:]
            self.layout.append((name, slice(o, o + f.shape[2]), shape))
            o += f.shape[2]
        self.flat = np.ascontiguousarray(np.concatenate(flat, axis=2))
        self._single = n2 == 1 and n3 == 1
        if self._single:
            self._fixed = self._split(self.flat[0, 0])
            return
        if n2 < 2 or n3 < 2:
            raise ValueError("a schedule grid needs one point, or at least two points on both axes")
        self._cells = [[np.ascontiguousarray(np.stack([self.flat[i, j], self.flat[i + 1, j],
                                                       self.flat[i, j + 1], self.flat[i + 1, j + 1]]))
                        for j in range(n3 - 1)] for i in range(n2 - 1)]
        # one output buffer and fixed views into it: a blend allocates nothing but the weights
        self._out = np.empty(self.flat.shape[2])
        self._views = self._split(self._out)

    def _split(self, v: np.ndarray) -> dict[str, np.ndarray]:
        return {name: v[sl].reshape(shape) for name, sl, shape in self.layout}

    def fork(self) -> ScheduleBank:
        """The same tables with an output buffer of its own: another user's blends do not overwrite its views."""
        f = copy.copy(self)
        if not self._single:
            f._out = np.empty_like(self._out)
            f._views = f._split(f._out)
        return f

    def at(self, q2: float, q3: float) -> dict[str, np.ndarray]:
        if self._single:
            return self._fixed
        i, j, fx, fy = self.grid.locate(q2, q3)
        w = np.array([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy])
        np.dot(w, self._cells[i][j], out=self._out)
        return self._views
