"""The controller manager: one cycle's estimate -> control -> checks, as a pure step.

Per cycle (the loop calls :meth:`ControllerManager.update` once per SYNC):

1. the Kalman filter corrects the joint-1 + modal state with the SYNC-time
   joint-1 angle and root strain;
2. joint 1: scheduled LQR vibration damping around the joint-1 reference
   (or, with damping off, the same rigid PD as the other joints);
3. joints 2-3: the rigid-body controller (computed torque on the invariant
   M22, M33 + gravity compensation + PD);
4. checks: every torque finite and within the drives' limits, measurements
   finite, estimate finite;
5. the filter predicts with the joint-1 torque just commanded (it acts from the
   next SYNC, the drives' one-cycle delay).

No I/O and no clock: the time is an argument (the run's clock, s).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controllers.damping import reference_state
from controllers.rigid import RigidJointController
from drivers.units import JointScaling

from .config import RobotConfig
from .design import LoopDesign
from .estimator import ModalEstimator


class UnsafeCommand(Exception):
    """A check failed: the loop must stop the robot. ``reason`` is one line."""

    def __init__(self, reason: str):
        self.reason = reason
        super().__init__(reason)


@dataclass
class StepResult:
    """What one update produced (SI)."""

    tau: np.ndarray          # commanded joint torques (N*m)
    q_ref: np.ndarray        # references at this SYNC (rad)
    tip_estimate: float      # m
    estimate: np.ndarray     # joint-1 + modal posterior state


class ControllerManager:
    """Composes estimator, vibration damping on joint 1 and rigid control on the other joints."""

    def __init__(self, cfg: RobotConfig, design: LoopDesign, trajectory, *, damping: bool = True,
                 estimator_mode: str = "fast", bandwidth_hz: float | None = None, zeta: float = 0.9):
        self.cfg = cfg
        self.design = design
        self.trajectory = trajectory
        self.damping = damping
        self.n = cfg.n_joints
        self.period = design.period
        self.scaling = [JointScaling.from_params(d) for d in cfg.drives]
        self.tau_max = np.array([s.max_torque for s in self.scaling])
        q0 = np.array([j.initial_position for j in cfg.joints])
        x0 = np.zeros(design.estimator.c.shape[1])
        x0[0] = q0[0]
        self.estimator = ModalEstimator(design.estimator, x0=x0, mode=estimator_mode)
        rate = 1.0 / design.period
        # rigid PD bandwidths: 4 Hz (joints 2-3) and 1 Hz (joint 1 without damping), slower at low loop rates
        # so that omega_n * P stays small with the drives' one-cycle delay
        if bandwidth_hz is None:
            bandwidth_hz = min(4.0, rate / 25.0)
        bw1 = min(1.0, rate / 25.0)
        j1 = float(design.joint1_inertia.at(q0[1] if self.n > 1 else 0.0, q0[2] if self.n > 1 else 0.0)[0])
        self.inertia = np.zeros(self.n)
        self.inertia[0] = j1
        if cfg.kind == "fivebar":
            from .model.rigid import RigidFiveBar

            self.rigid = RigidFiveBar(cfg)
            m = self.rigid.mass_matrix(q0[1], q0[2])
            self.inertia[1] = m[1, 1] + cfg.joints[1].hub_inertia
            self.inertia[2] = m[2, 2] + cfg.joints[2].hub_inertia
            self.ctrl23 = RigidJointController.from_bandwidth(2 * math.pi * bandwidth_hz, zeta, self.inertia,
                                                              joints=(1, 2))
        else:
            self.rigid = None
            self.ctrl23 = None
        # joint 1 without damping: the same kind of rigid PD, on the joint-1 inertia
        self.ctrl1_pd = RigidJointController.from_bandwidth(2 * math.pi * bw1, 0.9, self.inertia, joints=(0,))
        self.viscous = np.array([j.viscous for j in cfg.joints])
        self.coulomb = np.array([j.coulomb for j in cfg.joints])
        self._zero_g = np.zeros(self.n)
        # plain-float copies for the per-cycle path
        self._visc = [float(v) for v in self.viscous]
        self._coul = [float(v) for v in self.coulomb]
        self._inertia = [float(v) for v in self.inertia]
        self._tau_max = [float(v) for v in self.tau_max]

    def holding_torque(self, q: np.ndarray) -> np.ndarray:
        """Torques (N*m) that hold the arm still at ``q`` (rad): gravity compensation of joints 2-3."""
        tau = np.zeros(self.n)
        if self.rigid is not None:
            g = self.rigid.gravity(float(q[1]), float(q[2]))
            tau[1:3] = np.clip(g[1:3], -self.tau_max[1:3], self.tau_max[1:3])
        return tau

    def prepare(self, n_cycles: int) -> None:
        """Sample the trajectory at every SYNC time k*P (k = 0..n_cycles) before the loop starts."""
        ts = np.arange(n_cycles + 2) * self.period
        q, qd, qdd = self.trajectory.sample_many(ts)
        self._ref = (np.ascontiguousarray(q), np.ascontiguousarray(qd), np.ascontiguousarray(qdd))
        self._jerk1 = np.gradient(qdd[:, 0], self.period).tolist()
        self._ref_lists = list(zip(q.tolist(), qd.tolist(), qdd.tolist()))

    def reference(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Reference (q, qd, qdd) at SYNC k (precomputed by :meth:`prepare`, else sampled)."""
        ref = getattr(self, "_ref", None)
        if ref is not None and k < len(ref[0]):
            return ref[0][k], ref[1][k], ref[2][k]
        return self.trajectory.sample(k * self.period)

    def _friction_ff(self, j: int, qd_ref: float) -> float:
        return self.viscous[j] * qd_ref + self.coulomb[j] * math.tanh(qd_ref / 0.01)

    def update(self, k: int, q: np.ndarray, qd: np.ndarray, strain: float) -> StepResult:
        """Cycle k (SYNC at t = k*P) with the SYNC-time measurements (rad, rad/s, strain)."""
        ql, qdl = q.tolist(), qd.tolist()
        if not (all(map(math.isfinite, ql)) and all(map(math.isfinite, qdl)) and math.isfinite(strain)):
            raise UnsafeCommand("measurement not finite")
        q2, q3 = (ql[1], ql[2]) if self.n > 1 else (0.0, 0.0)
        fast = self.estimator.mode == "fast"
        sched = self.design.bank.at(q2, q3)  # every scheduled table, interpolated once
        y = np.array([ql[0], strain])
        s_hat = self.estimator.correct_with(y, sched["gain"]) if fast else self.estimator.correct(y, q2, q3)
        if not math.isfinite(s_hat.sum()) or abs(s_hat[0] - ql[0]) > 0.5:
            raise UnsafeCommand("estimate diverged (not finite or joint-1 estimate 0.5 rad off the encoder)")
        q_ref = self.reference(k)[0]
        # the torque sent now acts from the next SYNC: feed forward the reference of that cycle
        refs = getattr(self, "_ref_lists", None)
        if refs is not None and k + 1 < len(refs):
            r_q, r_qd, r_qdd = refs[k + 1]
        else:
            r_q, r_qd, r_qdd = (a.tolist() for a in self.reference(k + 1))
        j1 = float(sched["j1"][0])
        vis, cou = self._visc, self._coul
        ff = [vis[j] * r_qd[j] + cou[j] * math.tanh(r_qd[j] * 100.0) for j in range(self.n)]
        u_ff = j1 * r_qdd[0] + ff[0]
        tau = [0.0] * self.n
        if self.ctrl23 is not None:
            g = self.rigid.gravity(q2, q3)
            c, m = self.ctrl23, self._inertia
            for i, j in enumerate((1, 2)):
                tau[j] = c.torque_of(i, ql[j], qdl[j], r_q[j], r_qd[j], r_qdd[j], float(g[j]), m[j]) + ff[j]
        if self.damping:
            jerk = self._jerk1[k + 1] if k + 1 < len(self._jerk1) else 0.0
            s_ref = reference_state(self.design.damping.n, r_q[0], r_qd[0], r_qdd[0], jerk,
                                    sched["modal_gain"], u_ff)
            tau[0] = u_ff - float(sched["k"][0] @ (s_hat - s_ref))
        else:
            tau[0] = self.ctrl1_pd.torque_of(0, ql[0], qdl[0], r_q[0], r_qd[0], r_qdd[0], 0.0, j1) + ff[0]
        lim = self._tau_max
        for j in range(self.n):
            t = tau[j]
            if not math.isfinite(t):
                raise UnsafeCommand(f"commanded torque of joint {j + 1} not finite")
            tau[j] = lim[j] if t > lim[j] else -lim[j] if t < -lim[j] else t
        if fast:
            self.estimator.predict_with(tau[0], sched["ad"], sched["bd"])
        else:
            self.estimator.predict(tau[0], q2, q3)
        self._last = (sched, q2, q3)
        return StepResult(np.array(tau), q_ref, self.estimator.tip_deflection(), s_hat)

    def hold(self, k: int, tau: np.ndarray) -> StepResult:
        """Cycle k without usable measurements: the torque ``tau`` (N*m) already commanded is kept.

        Nothing is computed from the stale feedback: the filter only predicts one
        period with the joint-1 torque that acts (no correction), scheduled at the
        configuration of the last good cycle.  Returns ``tau`` unchanged.
        """
        last = getattr(self, "_last", None)
        t1 = float(tau[0])
        if last is not None:
            sched, q2, q3 = last
            if self.estimator.mode == "fast":
                self.estimator.predict_with(t1, sched["ad"], sched["bd"])
            else:
                self.estimator.predict(t1, q2, q3)
        return StepResult(np.asarray(tau, dtype=float), self.reference(k)[0], self.estimator.tip_deflection(),
                          self.estimator.x.copy())
