"""How good is the paper's simplified model (eqs. 29-32)?  Numbers for ``docs/simplification.md``.

Run ``python -m fivebar_hil.model.simplification`` to print the tables (markdown).

Study 1, a pick-and-place move: q1 swings 90 degrees in 1 s (quintic) while q2 and q3 move
within the default joint limits, then everything holds for 1 s.  A PD controller with gravity
compensation and rigid-model acceleration feed-forward tracks the move on the *full* model
(2 ms cycle, torques held over the cycle); along that trajectory every term the simplified model
drops is evaluated and compared with the terms it keeps.  The same torque sequence is then
replayed open-loop on the simplified model, and the same controller is also run closed-loop
on it; the tip deflections are compared.

Study 2, near the straight-up/straight-down configurations: the coupling column
``M[0, 3 + i] = l1 cos q2 c0_i - cos q3 gamma_i`` (our sign of w) loses its rotational part as
link 4 turns vertical (q3 -> pi/2) and vanishes when link 1 is vertical too (q2 -> pi/2: the
strip then lies on the q1 axis), while the dropped M12 = l1 sin q2 int w and
M13 = -sin q3 int a w are largest there.  A small move about each configuration compares
full and simplified responses.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fivebar_hil.config import RobotConfig, load_config
from fivebar_hil.model.flexible import FlexibleFiveBar
from fivebar_hil.model.integrate import simulate
from fivebar_hil.model.rigid import RigidFiveBar

__all__ = ["Move", "PICK_AND_PLACE", "quintic", "PDTracker", "run_move", "term_breakdown", "HybridModel",
           "ResponseComparison", "compare_responses", "NEAR_VERTICAL", "near_vertical_study", "main"]


@dataclass(frozen=True)
class Move:
    """A joint-space point-to-point move: quintic from ``start`` to ``end`` (rad) in ``duration`` (s),
    then ``hold`` (s) at the end."""

    start: tuple[float, float, float]
    end: tuple[float, float, float]
    duration: float = 1.0
    hold: float = 1.0

    @property
    def t_end(self) -> float:
        return self.duration + self.hold

    def reference(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q, qd, qdd) of the reference at time ``t`` (s)."""
        s, sd, sdd = quintic(t, self.duration)
        a, b = np.array(self.start), np.array(self.end)
        return a + (b - a) * s, (b - a) * sd, (b - a) * sdd


#: 90 degrees of q1 in 1 s; q2 0.5 -> 1.0 rad, q3 2.6 -> 2.0 rad (default limits 0.2..1.3, 1.85..2.9)
PICK_AND_PLACE = Move(start=(0.0, 0.5, 2.6), end=(math.pi / 2, 1.0, 2.0))


def quintic(t: float, T: float) -> tuple[float, float, float]:
    """Rest-to-rest quintic s(t) in [0, 1] over ``T`` (s) and its first two derivatives."""
    if t <= 0.0:
        return 0.0, 0.0, 0.0
    if t >= T:
        return 1.0, 0.0, 0.0
    x = t / T
    return (10 * x ** 3 - 15 * x ** 4 + 6 * x ** 5, (30 * x ** 2 - 60 * x ** 3 + 30 * x ** 4) / T,
            (60 * x - 180 * x ** 2 + 120 * x ** 3) / T ** 2)


class PDTracker:
    """``tau = g(q) + diag(M_rigid(q_ref)) qdd_ref + Kp e + Kd e_dot`` on the joints (N m).

    Gains from the rigid diagonal inertias at the start: ``Kp = M_ii wc^2``, ``Kd = 2 M_ii wc``
    (critically damped, ``wc`` = 15 rad/s, below the first coupled mode near 40 rad/s).
    """

    def __init__(self, cfg: RobotConfig, move: Move, wc: float = 15.0) -> None:
        self.rigid = RigidFiveBar(cfg)
        self.move = move
        m = np.diag(self.rigid.mass_matrix(move.start[1], move.start[2]))
        self.kp = m * wc ** 2
        self.kd = 2.0 * m * wc

    def __call__(self, t: float, x: Sequence[float], n: int) -> tuple[float, float, float]:
        q = np.array(x[:3])
        qd = np.array(x[n:n + 3])
        qr, qdr, qddr = self.move.reference(t)
        mdiag = np.diag(self.rigid.mass_matrix(qr[1], qr[2]))
        tau = self.rigid.gravity(q[1], q[2]) + mdiag * qddr + self.kp * (qr - q) + self.kd * (qdr - qd)
        return float(tau[0]), float(tau[1]), float(tau[2])


def _initial_state(model: FlexibleFiveBar, move: Move) -> np.ndarray:
    x0 = np.zeros(2 * model.n)
    x0[:3] = move.start
    return x0


def run_move(model, move: Move, cfg: RobotConfig, *, torques: np.ndarray | None = None,
             dt: float = 0.002, substeps: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Simulate ``move``: closed loop with :class:`PDTracker`, or open loop replaying ``torques``.

    Returns ``(t, X, tau)``: times (m + 1,), states (m + 1, 2 n), torques applied in each cycle (m, 3).
    """
    if torques is None:
        ctl = PDTracker(cfg, move)
        log: list[tuple[float, float, float]] = []

        def tau_fn(t, x):
            tau = ctl(t, x, model.n)
            log.append(tau)
            return tau
    else:
        log = [tuple(row) for row in torques]

        def tau_fn(t, x):
            return log[int(round(t / dt))]
    t, X = simulate(model, _initial_state(model, move), tau_fn, move.t_end, dt, substeps)
    return t, X, np.array(log[:len(t) - 1])


def _rms(v: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(v))))


def term_breakdown(full: FlexibleFiveBar, simp: FlexibleFiveBar, X: np.ndarray, tau: np.ndarray) -> dict:
    """RMS (N m for joint equations, sqrt(kg) m/s^2 for modal ones) of kept and dropped terms.

    Evaluated at each cycle start of the full-model trajectory ``X`` with its accelerations
    under ``tau``.  Dropped terms are the residual of the full equations left by the simplified
    model, ``(M_full - M_simp) qdd + (h_full - h_simp)``, split by origin.
    """
    n = full.n
    cfg = full.cfg
    l1 = cfg.links[0].length
    c0 = full.mode_vectors[0]
    if full.modes is None:
        raise ValueError("the dropped terms exist with the flexible modes only (n_modes >= 1)")
    gamma = full.modes.gamma
    jp = cfg.beam.payload_inertia
    rows: dict[str, list[float]] = {}

    def add(key: str, value: float) -> None:
        rows.setdefault(key, []).append(value)

    for x, u in zip(X[:-1], tau, strict=False):
        q, qd = x[:n], x[n:]
        qdd = full.accel(q, qd, u)
        Mf, Ms = full.mass_matrix(q), simp.mass_matrix(q)
        hf, hs = full.forces(q, qd), simp.forces(q, qd)
        grav = full.forces(q, np.zeros(n))
        dM = Mf - Ms
        # q1 equation
        add("q1: M11 q1dd (kept)", Ms[0, 0] * qdd[0])
        add("q1: coupling sum b_i eta_i_dd (kept)", Ms[0, 3:] @ qdd[3:])
        add("q1: tau1", u[0])
        add("q1: M12 q2dd (dropped)", dM[0, 1] * qdd[1])
        add("q1: M13 q3dd (dropped)", dM[0, 2] * qdd[2])
        add("q1: rho int w^2 q1dd (dropped)", dM[0, 0] * qdd[0])
        add("q1: Coriolis of the dropped terms", hf[0] - hs[0])
        # q2, q3 equations
        t33 = l1 * math.sin(q[1]) * qd[0] * float(c0 @ qd[3:])
        t34 = -math.sin(q[2]) * qd[0] * float(gamma @ qd[3:])
        add("q2: M22 q2dd (kept)", Ms[1, 1] * qdd[1])
        add("q2: gravity (kept)", grav[1])
        add("q2: eq. 33 term q1d l1 sin q2 int rho wdot (kept)", t33)
        add("q2: M12 q1dd (dropped)", dM[1, 0] * qdd[0])
        add("q2: Coriolis of the dropped terms", hf[1] - hs[1])
        add("q3: M33 q3dd (kept)", Ms[2, 2] * qdd[2])
        add("q3: gravity (kept)", grav[2])
        add("q3: eq. 34 term -q1d sin q3 int rho a wdot (kept)", t34)
        add("q3: M13 q1dd (dropped)", dM[2, 0] * qdd[0])
        add("q3: Coriolis of the dropped terms", hf[2] - hs[2])
        # mode equations (Euclidean norm over the modes)
        eta, etad = q[3:], qd[3:]
        kept_gyro = hs[3:] - full.modal_stiffness * eta - full.modal_damping * etad
        centrifugal = -qd[0] ** 2 * (eta - jp * full.mode_vectors[2] * float(full.mode_vectors[2] @ eta))
        add("modes: stiffness omega^2 eta (kept)", float(np.linalg.norm(full.modal_stiffness * eta)))
        add("modes: coupling b q1dd (kept)", float(np.linalg.norm(Ms[3:, 0] * qdd[0])))
        add("modes: Coriolis forcing of eq. 32 (kept)", float(np.linalg.norm(kept_gyro)))
        add("modes: dropped Coriolis forcing", float(np.linalg.norm(hf[3:] - hs[3:] - centrifugal)))
        add("modes: dropped centrifugal -q1d^2 eta", float(np.linalg.norm(centrifugal)))
    return {k: _rms(np.array(v)) for k, v in rows.items()}


class HybridModel:
    """Diagnostic: the simplified joint equations (29-31) with the full mode equations.

    Not a Lagrangian model; it isolates the effect of the mode equations' dropped terms
    (the second half of the Coriolis forcing and the centrifugal term).  numpy, slow.
    """

    def __init__(self, cfg: RobotConfig, n_modes: int) -> None:
        self.full = FlexibleFiveBar(cfg, n_modes)
        self.simp = FlexibleFiveBar(cfg, n_modes, simplified=True)
        self.n = self.full.n
        self.modes = self.full.modes

    def rhs_list(self, x: list, tau1: float, tau2: float, tau3: float) -> list:
        n = self.n
        q, qd = np.array(x[:n]), np.array(x[n:])
        h = self.simp.forces(q, qd)
        h[3:] = self.full.forces(q, qd)[3:]
        qdd = np.linalg.solve(self.simp.mass_matrix(q), np.r_[tau1, tau2, tau3, np.zeros(n - 3)] - h)
        return x[n:] + qdd.tolist()


@dataclass(frozen=True)
class ResponseComparison:
    """Tip deflection (m) of full vs simplified models along a move."""

    tip_rms_full: float
    tip_max_full: float
    diff_rms_same_torques: float
    diff_rms_closed_loop: float
    joint_drift_same_torques: float       # max |q_simp - q_full| over joints 1-3 (rad), open loop
    diff_rms_hybrid: float | None = None  # HybridModel under the same torques, if computed


def _tip(model, X: np.ndarray) -> np.ndarray:
    return X[:, 3:model.n] @ model.modes.tip


def compare_responses(cfg: RobotConfig, move: Move, n_modes: int = 3, *, hybrid: bool = False,
                      **kw) -> tuple[ResponseComparison, dict]:
    """Run the move on both models (and the :class:`HybridModel` if asked); returns the
    comparison and the term breakdown."""
    full = FlexibleFiveBar(cfg, n_modes)
    simp = FlexibleFiveBar(cfg, n_modes, simplified=True)
    t, Xf, tau = run_move(full, move, cfg, **kw)
    _, Xs_open, _ = run_move(simp, move, cfg, torques=tau, **kw)
    _, Xs_closed, _ = run_move(simp, move, cfg, **kw)
    wf = _tip(full, Xf)
    diff_h = None
    if hybrid:
        hyb = HybridModel(cfg, n_modes)
        _, Xh, _ = run_move(hyb, move, cfg, torques=tau, **kw)
        diff_h = _rms(_tip(hyb, Xh) - wf)
    cmp = ResponseComparison(
        tip_rms_full=_rms(wf), tip_max_full=float(np.max(np.abs(wf))),
        diff_rms_same_torques=_rms(_tip(simp, Xs_open) - wf),
        diff_rms_closed_loop=_rms(_tip(simp, Xs_closed) - wf),
        joint_drift_same_torques=float(np.max(np.abs(Xs_open[:, :3] - Xf[:, :3]))), diff_rms_hybrid=diff_h)
    return cmp, term_breakdown(full, simp, Xf, tau)


#: (q2, q3) configurations of study 2: nominal, at the joint-3 limit, then towards vertical
NEAR_VERTICAL = (
    ("nominal (mid-range)", 0.75, 2.4),
    ("joint-3 limit (15 deg from vertical)", 0.75, 1.85),
    ("link 4 5 deg from vertical", 0.75, math.pi / 2 + math.radians(5)),
    ("links 1, 4 5 deg from vertical", math.pi / 2 - math.radians(5), math.pi / 2 + math.radians(5)),
    ("links 1, 4 1 deg from vertical", math.pi / 2 - math.radians(1), math.pi / 2 + math.radians(1)),
)


def near_vertical_study(cfg: RobotConfig, n_modes: int = 3) -> list[dict]:
    """For each configuration of :data:`NEAR_VERTICAL`: coupling gains and a small-move comparison.

    The move: q1 +0.5 rad, q2 -0.1 rad, q3 +0.1 rad in 0.5 s, then 0.5 s hold.  ``coupling`` is
    |b| = |M[0, 3:]| (sqrt(kg) m), ``dropped`` is |d(M12, M13)/d eta| = |l1 sin q2 c0| + |sin q3 d1|.
    """
    out = []
    full = FlexibleFiveBar(cfg, n_modes)
    V = full.mode_vectors
    l1 = cfg.links[0].length
    for name, q2, q3 in NEAR_VERTICAL:
        q = np.zeros(full.n)
        q[1], q[2] = q2, q3
        b = full.mass_matrix(q)[0, 3:]
        dropped = float(np.linalg.norm(l1 * math.sin(q2) * V[0]) + np.linalg.norm(math.sin(q3) * V[1]))
        move = Move(start=(0.0, q2, q3), end=(0.5, q2 - 0.1, q3 + 0.1), duration=0.5, hold=0.5)
        cmp, _ = compare_responses(cfg, move, n_modes)
        out.append({"name": name, "q2": q2, "q3": q3, "coupling": float(np.linalg.norm(b)), "dropped": dropped,
                    "tip_rms": cmp.tip_rms_full, "diff_rms": cmp.diff_rms_same_torques,
                    "diff_closed": cmp.diff_rms_closed_loop})
    return out


def _fmt(x: float) -> str:
    return f"{x:.3g}"


def main(argv: Sequence[str] | None = None) -> int:
    cfg = load_config()
    cmp, terms = compare_responses(cfg, PICK_AND_PLACE, hybrid=True)
    print("### Pick-and-place move: RMS of the terms along the full-model trajectory\n")
    print("| term | RMS |")
    print("|---|---|")
    for k, v in terms.items():
        unit = "sqrt(kg) m/s^2" if k.startswith("modes") else "N m"
        print(f"| {k} | {_fmt(v)} {unit} |")
    print("\n### Pick-and-place move: tip deflection, full vs simplified\n")
    print("| quantity | value |")
    print("|---|---|")
    print(f"| RMS tip deflection, full model | {_fmt(cmp.tip_rms_full * 1e3)} mm |")
    print(f"| max tip deflection, full model | {_fmt(cmp.tip_max_full * 1e3)} mm |")
    print(f"| RMS difference, same torques (open loop) | {_fmt(cmp.diff_rms_same_torques * 1e3)} mm |")
    print(f"| RMS difference, same PD closed loop | {_fmt(cmp.diff_rms_closed_loop * 1e3)} mm |")
    print(f"| max joint drift, same torques | {_fmt(cmp.joint_drift_same_torques * 1e3)} mrad |")
    print(f"| RMS difference, same torques, simplified joints + full mode equations "
          f"| {_fmt((cmp.diff_rms_hybrid or math.nan) * 1e3)} mm |")
    print("\n### Near the vertical: coupling vs dropped terms, small move\n")
    print("| configuration | q2 (rad) | q3 (rad) | abs(b) | abs(dM12/deta) + abs(dM13/deta) | ratio "
          "| RMS tip (mm) | RMS diff, same torques (mm) | relative |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in near_vertical_study(cfg):
        ratio = r["dropped"] / r["coupling"] if r["coupling"] > 0 else math.inf
        rel = r["diff_rms"] / r["tip_rms"] if r["tip_rms"] > 0 else math.inf
        print(f"| {r['name']} | {r['q2']:.3f} | {r['q3']:.3f} | {_fmt(r['coupling'])} | {_fmt(r['dropped'])} "
              f"| {_fmt(ratio)} | {_fmt(r['tip_rms'] * 1e3)} | {_fmt(r['diff_rms'] * 1e3)} | {_fmt(rel)} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
