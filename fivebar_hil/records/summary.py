"""The summary of a run (the ``--json`` object and ``summary.json``), from its records and the loop's result."""
from __future__ import annotations

from pathlib import Path
from typing import Any

from fivebar_hil.config import RobotConfig


def summarize(log: Any, res: Any, cfg: RobotConfig, traj: Any, rate: float, damping: bool,
              log_dir: Path | None, description: str | None = None) -> dict:
    """The run's summary (the --json object); ``log`` None when the run stopped before the log was opened.

    The statistics are the log's running ones (:class:`~fivebar_hil.records.runlog.RunStats`), exact over
    every recorded cycle however long the run.
    """
    n = cfg.n_joints
    stats = getattr(log, "stats", None)
    if stats is None and log is not None:          # a table in memory (the bus-less path): the same sums
        from fivebar_hil.records.runlog import stats_of

        stats = stats_of(log.columns, log.data, n, float(traj.t_end_of_last_move))
    out = {
        "cycles": int(res.cycles),
        "duration_s": float(res.cycles / rate),
        "rate_hz": float(rate),
        "deadline_misses": int(res.deadline_misses),
        "tracking_rms_rad": stats.tracking_rms() if stats is not None else [None] * n,
        "final_error_rad": stats.final_errors() if stats is not None else [None] * n,
        "damping": bool(damping),
        "controller_description": description,
        "log_dir": None if log_dir is None else str(log_dir),
        "stopped_by": res.stopped_by,
        "stop_time_s": res.stop_time_s,
        "wall_s": round(res.wall_s, 3),
        "loop_start_s": res.loop_start_s,
        "held_cycles": int(res.held_cycles),
        "skipped_syncs": int(getattr(res, "skipped_syncs", 0)),
        "malformed_frames": int(res.malformed_frames),
        "faults": res.faults,
    }
    if stats is not None:
        out.update(_tip(stats, res, float(traj.t_end_of_last_move), rate))
    return out


def _tip(stats: Any, res: Any, window_start: float, rate: float) -> dict:
    """Tip statistics; the residual vibration only for a move that finished (the run completed and covered the
    whole second after the last move), else ``move_finished`` false, the time the run stopped, and the RMS of
    its last second under its own name."""
    tip = stats.tip()
    if not tip:
        return {}
    end = window_start + stats.window_s
    finished = res.stopped_by == "completed" and stats.t_last + 1.0 / rate >= end - 1e-9
    tip["move_finished"] = finished
    if not finished:
        tip["last_second_rms_m"] = tip.pop("residual_vibration_rms_m")
        tip["residual_vibration_rms_m"] = None
        tip["move_stopped_s"] = stats.t_last
    return tip
