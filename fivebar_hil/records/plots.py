"""The plots of a run directory, for an engineer who looks rather than reads.

* ``joints.png``: per joint the angle against its reference (rad) and, on its own scale, the tracking error (mrad);
* ``tip.png``: the tip deflection over the run (mm) and, on its own scale, the residual vibration in the second
  after the last move (um, its RMS written on it) -- or "move not finished" where the run ended before;
* ``torques.png``: per joint the commanded torque with the drive's limits (N*m).

Every title names the run's controller, seed and plant.  Drawn from the log's decimated copy
(:meth:`~fivebar_hil.records.runlog.CycleLog.plot_data`): every cycle of a short run, every stride-th of a
long one (the titles say so).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

#: what each joint is, for the axes
JOINT_NAMES = ("joint 1 (q1, about the vertical axis)", "joint 2 (q2, link 1)", "joint 3 (q3, link 2)")


@dataclass(frozen=True)
class PlotInfo:
    """What the plots say about the run: ``controller`` (name), ``seed``, ``plant`` (the plant's description),
    ``torque_max`` (N*m per joint), ``last_move_end`` (s: the residual window starts there), ``window_s``."""

    controller: str
    seed: int
    plant: str
    torque_max: Sequence[float]
    last_move_end: float
    window_s: float = 1.0

    def title(self, what: str, every: str) -> str:
        return f"{what}{every}\ncontroller {self.controller}, seed {self.seed}, plant {self.plant}"


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _joint_name(j: int, n: int) -> str:
    return JOINT_NAMES[j] if n > 1 else "joint 1 (the hub)"


def plot_joints(d: dict[str, np.ndarray], n: int, info: PlotInfo, every: str, path: Path) -> Path:
    plt = _pyplot()
    t = d["t"]
    fig, axes = plt.subplots(n, 2, figsize=(11, 2.4 * n), sharex=True, squeeze=False)
    for j in range(n):
        q, ref = d[f"q{j + 1}"], d[f"q{j + 1}_ref"]
        ax = axes[j, 0]
        ax.plot(t, q, label="measured")
        ax.plot(t, ref, "--", label="reference")
        ax.set_ylabel(f"{_joint_name(j, n)}\nangle (rad)", fontsize=8)
        ax.legend(loc="best", fontsize=7)
        ax.grid(alpha=0.3)
        ax = axes[j, 1]
        ax.plot(t, 1e3 * (q - ref), color="C3")
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_ylabel("tracking error (mrad)", fontsize=8)
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    fig.suptitle(info.title("Joint angles and tracking error", every), fontsize=9)
    return _save(plt, fig, path)


def plot_tip(d: dict[str, np.ndarray], info: PlotInfo, every: str, summary: dict, path: Path) -> Path:
    plt = _pyplot()
    t = d["t"]
    true = d.get("tip_true")
    if true is not None and np.all(np.isnan(true)):
        true = None                    # no plant truth (real drives, a plant process)
    fig, (top, low) = plt.subplots(2, 1, figsize=(9, 5.2))
    if true is not None:
        top.plot(t, 1e3 * true, label="true (plant)")
    top.plot(t, 1e3 * d["tip_est"], "--", label="estimated (Kalman filter)")
    top.axvspan(info.last_move_end, info.last_move_end + info.window_s, color="C2", alpha=0.12,
                label="residual window")
    top.set_ylabel("tip deflection (mm)")
    top.set_xlabel("t (s)")
    top.legend(loc="best", fontsize=7)
    top.grid(alpha=0.3)
    w = (t >= info.last_move_end) & (t < info.last_move_end + info.window_s)
    if summary.get("move_finished") and w.any():
        x = true if true is not None else d["tip_est"]
        low.plot(t[w], 1e6 * x[w], color="C0" if true is not None else "C1")
        rms = summary.get("residual_vibration_rms_m")
        text = f"residual RMS {rms * 1e6:.1f} um" if rms is not None else "residual (estimated)"
        low.set_title(f"the second after the last move: {text}", fontsize=8)
        low.set_ylabel("tip deflection (um)")
        low.set_xlabel("t (s)")
        low.grid(alpha=0.3)
    else:
        stopped = summary.get("move_stopped_s")
        low.axis("off")
        low.text(0.5, 0.5, "move not finished" + (f": the run ended at t = {stopped:.3f} s" if stopped is not None
                                                   else "") + "\n(no residual vibration to show)",
                 ha="center", va="center", fontsize=10)
    fig.suptitle(info.title("Tip deflection", every), fontsize=9)
    return _save(plt, fig, path)


def plot_torques(d: dict[str, np.ndarray], n: int, info: PlotInfo, every: str, path: Path) -> Path:
    plt = _pyplot()
    t = d["t"]
    fig, axes = plt.subplots(n, 1, figsize=(9, 2.2 * n), sharex=True, squeeze=False)
    for j in range(n):
        ax = axes[j, 0]
        ax.plot(t, d[f"tau{j + 1}"], label="commanded")
        lim = float(info.torque_max[j])
        for s in (1, -1):
            ax.axhline(s * lim, color="r", ls="--", lw=1, label="the drive's limit" if s > 0 else None)
        ax.set_ylabel(f"{_joint_name(j, n)}\ntorque (N*m)", fontsize=8)
        ax.legend(loc="best", fontsize=7)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("t (s)")
    fig.suptitle(info.title("Commanded torques", every), fontsize=9)
    return _save(plt, fig, path)


def plot_run(log: Any, n_joints: int, directory: Path, info: PlotInfo, summary: dict) -> list[Path]:
    """``joints.png``, ``tip.png`` and ``torques.png`` in ``directory`` (see the module docstring)."""
    d, stride = log.plot_data()
    every = "" if stride == 1 else f" (every {stride}th cycle)"
    directory = Path(directory)
    return [plot_joints(d, n_joints, info, every, directory / "joints.png"),
            plot_tip(d, info, every, summary, directory / "tip.png"),
            plot_torques(d, n_joints, info, every, directory / "torques.png")]


def _save(plt: Any, fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
