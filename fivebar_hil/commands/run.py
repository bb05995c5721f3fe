"""``fivebar-hil run``: the closed loop against the embedded plant, a plant on a bus, or real drives.

With no ``-i/-c`` it starts the embedded plant simulator on a python-can
``virtual`` bus in this process and runs in lockstep (deterministic for a seed,
as fast as the machine allows) unless ``--realtime``.  With ``-i/-c`` it talks to
whatever is on that bus (the plant process on vcan0, or real drives on can0),
runs the drivers' start-up first, and is paced by the wall clock.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from drivers.network import add_bus_arguments

from ..config import RobotConfig
from ..session import Session, SessionOptions


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("run", help="run the closed loop (embedded plant by default)",
                       description=__doc__.splitlines()[0])
    add_bus_arguments(p)
    p.add_argument("--config", default=None, help="robot description (TOML file, or 'fivebar' / 'single_link')")
    p.add_argument("--rate", type=float, default=None, help="loop = SYNC rate in Hz (default: the config's)")
    p.add_argument("--duration", type=float, default=None, help="run length in s (default: the trajectory's)")
    p.add_argument("--trajectory", default="pick-and-place", help="a named trajectory or a CSV file (t,q1,q2,q3)")
    p.add_argument("--no-damping", action="store_true", help="joint 1 without vibration damping (rigid PD only)")
    p.add_argument("--realtime", action="store_true", help="pace the embedded plant by the wall clock too")
    p.add_argument("--seed", type=int, default=0, help="seed of the embedded plant's sensor noise")
    p.add_argument("--log-dir", default=None, help="run directory (default: runs/<date-time>)")
    p.add_argument("--estimator", choices=("fast", "filterpy"), default="fast",
                   help="steady-state Kalman gain (fast) or filterpy's full predict/update")
    p.add_argument("--force", action="store_true", help="run even if the bus load exceeds the budget")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots at the end")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    return p


def _rms(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x * x))) if x.size else None


def summarize(log, res, cfg: RobotConfig, traj, rate: float, damping: bool, log_dir: Path) -> dict:
    """The run's summary (the --json object)."""
    n = cfg.n_joints
    t = log.column("t")
    track = [_rms(log.column(f"q{j}") - log.column(f"q{j}_ref")) for j in range(1, n + 1)]
    tip_true = log.column("tip_true")
    tip_est = log.column("tip_est")
    have_truth = np.any(np.isfinite(tip_true))
    out = {
        "cycles": int(res.cycles),
        "duration_s": float(res.cycles / rate),
        "rate_hz": float(rate),
        "deadline_misses": int(res.deadline_misses),
        "tracking_rms_rad": track,
        "damping": bool(damping),
        "log_dir": str(log_dir),
        "stopped_by": res.stopped_by,
        "stop_time_s": res.stop_time_s,
        "wall_s": round(res.wall_s, 3),
        "faults": res.faults,
    }
    if have_truth:
        t_end = traj.t_end_of_last_move
        win = (t >= t_end) & (t < t_end + 1.0)
        if not np.any(win):
            win = t >= (t[-1] - 1.0) if t.size else win
        out["residual_vibration_rms_m"] = _rms(tip_true[win])
        out["peak_vibration_m"] = float(np.nanmax(np.abs(tip_true)))
        out["estimation_rms_m"] = _rms(tip_est - tip_true)
    return out


def options_from_args(args: argparse.Namespace, **overrides) -> SessionOptions:
    """Session options from the command line (shared with ``timing``)."""
    kw = dict(config=args.config, rate=args.rate, interface=args.interface, channel=args.channel,
              bitrate=args.bitrate, duration=args.duration, seed=args.seed, log_dir=args.log_dir,
              force=args.force)
    kw.update(overrides)
    return SessionOptions(**kw)


def run(args: argparse.Namespace) -> int:
    from ..runlog import plot_run, write_summary

    opts = options_from_args(args, trajectory=args.trajectory, damping=not args.no_damping,
                             realtime=args.realtime, estimator=args.estimator)
    status = _StatusLine(0, 0.0, quiet=args.json)
    session = Session(opts, status=status)
    status.n, status.rate = session.n_cycles, session.rate
    if session.warning:
        print(f"warning: {session.warning}", file=sys.stderr)
    try:
        res = session.execute()
    finally:
        status.done()
    log = session.log
    summary = summarize(log, res, session.cfg, session.trajectory, session.rate, opts.damping, session.log_dir)
    summary["safe_stop_s"] = session.safe_stop_s
    write_summary(session.log_dir, summary)
    if not args.no_plots and log.n:
        plot_run(log, session.cfg.n_joints, session.log_dir)
    if args.json:
        print(json.dumps(summary))
    else:
        _print_summary(summary)
    if session.startup_error:
        print(f"fivebar-hil run: error: {session.startup_error}", file=sys.stderr)
        return 2
    return 0 if res.stopped_by == "completed" else 1


class _StatusLine:
    """A live status line on stderr (a terminal); progress lines every 10 % otherwise."""

    def __init__(self, n_cycles: int, rate: float, quiet: bool = False):
        self.n = n_cycles
        self.rate = rate
        self.tty = sys.stderr.isatty()
        self.quiet = quiet and not self.tty
        self.next_pct = 10
        self.shown = False

    def __call__(self, k: int, t: float, misses: int, tip: float) -> None:
        if self.quiet:
            return
        line = f"cycle {k + 1}/{self.n}  t {t:7.3f} s  misses {misses}  tip (est.) {tip * 1e3:+7.3f} mm"
        if self.tty:
            sys.stderr.write("\r" + line)
            sys.stderr.flush()
            self.shown = True
        elif 100 * (k + 1) >= self.next_pct * self.n:
            sys.stderr.write(line + "\n")
            self.next_pct += 10

    def done(self) -> None:
        if self.shown:
            sys.stderr.write("\n")


def _print_summary(s: dict) -> None:
    def mm(v):
        return "n/a" if v is None else f"{v * 1e3:.3f} mm"

    print(f"run: {s['cycles']} cycles at {s['rate_hz']:g} Hz ({s['duration_s']:.2f} s, wall {s['wall_s']:.2f} s), "
          f"deadline misses {s['deadline_misses']}, stopped by: {s['stopped_by']}")
    print("tracking RMS: " + ", ".join(f"q{j + 1} {v * 1e3:.3f} mrad" if v is not None else f"q{j + 1} n/a"
                                       for j, v in enumerate(s["tracking_rms_rad"])))
    if "residual_vibration_rms_m" in s:
        print(f"tip: peak {mm(s['peak_vibration_m'])}, residual RMS (1 s after the last move) "
              f"{mm(s['residual_vibration_rms_m'])}, estimation error RMS {mm(s['estimation_rms_m'])}")
    print(f"damping: {'on' if s['damping'] else 'off'}; log: {s['log_dir']}")
