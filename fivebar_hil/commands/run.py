"""``fivebar-hil run``: the closed loop against the embedded plant, a plant on a bus, or real drives.

With no ``-i/-c`` it starts the embedded plant simulator on a python-can
``virtual`` bus in this process and runs in lockstep (deterministic for a seed,
as fast as the machine allows) unless ``--realtime``: then the plant runs as a
process of its own on a local bus (:mod:`fivebar_hil.localbus`), so that it
does not take the loop's interpreter and CPU (``--plant-in-process`` keeps it
here).  With ``-i/-c`` it talks to
whatever is on that bus (the plant process on vcan0, or real drives on can0),
runs the drivers' start-up first, and is paced by the wall clock.

Any fault the master detects (heartbeat lost, EMCY, drive fault, feedback
missing, bus errors, the estimate diverging, a joint out of its limits, torque
saturated too long, an exception), SIGINT or SIGTERM stops the robot safely
(quick stop, then disable voltage) and ends the command with the reason:
exit status 1 for a fault, 130 for SIGINT, 143 for SIGTERM, 2 for bad input or
a failed start-up, 0 when the run completed.  ``--fault SPEC`` (repeatable)
injects faults into the embedded plant (see ``fivebar_hil.plant.faults``).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


from ..config import RobotConfig
from ..errors import UserError
from ..hardware import FaultKind
from ..session import Session, SessionOptions, StopRequested, StopSignals, exit_status
from . import bus as cmdbus


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("run", help="run the closed loop (embedded plant by default)",
                       description=__doc__.splitlines()[0])
    cmdbus.add_arguments(p, embedded=True)
    p.add_argument("--config", default=None, help="robot description (TOML file, or 'fivebar' / 'single_link')")
    p.add_argument("--plant-config", default=None, metavar="FILE",
                   help="embedded plant: its own robot description (TOML file or builtin name); the controller "
                        "keeps --config (default: the same as --config)")
    p.add_argument("--rate", type=float, default=None, help="loop = SYNC rate in Hz (default: the config's)")
    p.add_argument("--controller", default=None, metavar="NAME|MODULE:CLASS",
                   help="the controller: a registered name (default, pd-gravity, ...) or module:Class "
                        "(default: the config's [controller] table, else 'default')")
    p.add_argument("--duration", type=float, default=None, help="run length in s (default: the trajectory's)")
    p.add_argument("--trajectory", default="pick-and-place", help="a named trajectory or a CSV file (t,q1,q2,q3)")
    p.add_argument("--no-damping", action="store_true",
                   help="joint 1 without vibration damping (rigid control only): the controller's damping = false")
    p.add_argument("--realtime", action="store_true",
                   help="pace the embedded plant by the wall clock too (the plant then runs as its own process "
                        "on a local bus: the q*_true, tip_true and tau*_plant columns stay empty)")
    p.add_argument("--plant-in-process", action="store_true",
                   help="with --realtime: the embedded plant in this process (on a virtual bus), as in "
                        "lockstep; it then shares the loop's interpreter, and the truth columns are filled")
    p.add_argument("--seed", type=int, default=0, help="seed of the embedded plant's sensor noise (integer >= 0)")
    p.add_argument("--log-dir", default=None,
                   help="run directory (default: a new runs/<date-time>); refused if it already holds a run")
    p.add_argument("--overwrite", action="store_true", help="--log-dir may hold a run: its files are replaced")
    p.add_argument("--estimator", choices=("fast", "filterpy"), default="fast",
                   help="steady-state Kalman gain (fast) or filterpy's full predict/update")
    p.add_argument("--force", action="store_true", help="run even if the bus load exceeds the budget")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots at the end")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--max-missing-cycles", type=int, default=3, metavar="N",
                   help="stop when the feedback is unusable (a TPDO missing, the gauge saturated, an encoder "
                        "glitch) for N cycles in a row; the cycles before hold the last command (default 3)")
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="inject a fault into the embedded plant, e.g. heartbeat-stop:node=2:at=1.5 (repeatable; "
                        "kinds: heartbeat-stop, node-crash, tpdo-drop, tpdo-delay, emcy, fault-state, "
                        "encoder-glitch, strain-saturate, bus-error, babble)")
    p.add_argument("--plant-late-rpdo-limit", type=int, default=None, metavar="N",
                   help="embedded plant: a drive faults (EMCY 0x8250) after N RPDOs in a row outside the sync "
                        "window (0 = never; default: the plant's in real time, never in lockstep)")
    return p


def summarize(log, res, cfg: RobotConfig, traj, rate: float, damping: bool, log_dir: Path | None) -> dict:
    """The run's summary (the --json object); ``log`` None when the run stopped before the log was opened.

    The statistics are the log's running ones (:class:`~fivebar_hil.runlog.RunStats`), exact over
    every recorded cycle however long the run.
    """
    n = cfg.n_joints
    stats = getattr(log, "stats", None)
    if stats is None and log is not None:          # a table in memory (the bus-less path): the same sums
        from ..runlog import stats_of

        stats = stats_of(log.columns, log.data, n, float(traj.t_end_of_last_move))
    out = {
        "cycles": int(res.cycles),
        "duration_s": float(res.cycles / rate),
        "rate_hz": float(rate),
        "deadline_misses": int(res.deadline_misses),
        "tracking_rms_rad": stats.tracking_rms() if stats is not None else [None] * n,
        "final_error_rad": stats.final_errors() if stats is not None else [None] * n,
        "damping": bool(damping),
        "log_dir": None if log_dir is None else str(log_dir),
        "stopped_by": res.stopped_by,
        "stop_time_s": res.stop_time_s,
        "wall_s": round(res.wall_s, 3),
        "loop_start_s": res.loop_start_s,
        "held_cycles": int(res.held_cycles),
        "malformed_frames": int(res.malformed_frames),
        "faults": res.faults,
    }
    if stats is not None:
        out.update(stats.tip())
    return out


#: what each file of a run directory is, by role (docs/run-files.md)
RUN_FILE_ROLES = {"cycles": "cycles.csv", "can_log": "can.log", "summary": "summary.json", "record": "run.json",
                  "error": "error.txt", "joints_plot": "joints.png", "tip_plot": "tip.png",
                  "torques_plot": "torques.png"}


def run_files(log_dir: Path) -> dict[str, str]:
    """The files of the run directory by role (``summary`` included: it is written with this list)."""
    d = Path(log_dir)
    return {role: str(d / name) for role, name in RUN_FILE_ROLES.items()
            if role == "summary" or (d / name).exists()}


def options_from_args(args: argparse.Namespace, **overrides) -> SessionOptions:
    """Session options from the command line (shared with ``timing``); ``args.bus`` becomes the command's bus
    (:func:`fivebar_hil.commands.bus.command_bus`: the options given, else python-can's configuration, else
    the embedded plant)."""
    args.bus = cmdbus.command_bus(args, allow_embedded=True)
    kw = dict(config=args.config, rate=args.rate, interface=args.bus.interface, channel=args.bus.channel,
              bitrate=args.bus.bitrate, duration=args.duration, seed=args.seed, log_dir=args.log_dir,
              force=args.force, controller=args.controller, overwrite=getattr(args, "overwrite", False))
    kw.update(overrides)
    return SessionOptions(**kw)


def run(args: argparse.Namespace) -> int:
    with StopSignals() as signals:
        try:
            return _run(args, signals)
        except StopRequested as e:   # before the bus was opened: nothing moved, nothing to stop
            print(f"fivebar-hil run: stopped by {e.signame} before the start-up", file=sys.stderr)
            return exit_status(e.signame)


def _run(args: argparse.Namespace, signals: StopSignals) -> int:
    from ..runlog import plot_run, write_summary

    if args.plant_in_process and (args.interface is not None or args.channel is not None):
        raise UserError("--plant-in-process works on the embedded plant only (no -i/-c)")
    if args.plant_in_process and not args.realtime:
        raise UserError("--plant-in-process goes with --realtime (a lockstep run has its plant in-process anyway)")

    opts = options_from_args(args, trajectory=args.trajectory, damping=not args.no_damping,
                             realtime=args.realtime, estimator=args.estimator, faults=tuple(args.fault),
                             max_missing_cycles=args.max_missing_cycles,
                             plant_late_rpdo_limit=args.plant_late_rpdo_limit,
                             plant_config=args.plant_config,
                             plant_process=False if args.plant_in_process else None)
    status = _StatusLine(0, 0.0, quiet=args.json)

    def startup() -> None:
        where = args.bus.describe(opts.uses_plant_process)
        print(f"start-up: {session.cfg.n_joints} drives and the strain gauge ({where})", file=sys.stderr,
              flush=True)

    def loop_started() -> None:
        print(f"loop started: {session.n_cycles} cycles at {session.rate:g} Hz", file=sys.stderr, flush=True)

    session = Session(opts, status=status, on_startup=startup, on_loop_start=loop_started, signals=signals)
    status.n, status.rate = session.n_cycles, session.rate
    if session.warning:
        print(f"warning: {session.warning}", file=sys.stderr)
    try:
        res = session.execute()
    finally:
        status.done()
    log = session.log
    summary = session.provenance(getattr(args, "argv", None))
    summary.update(summarize(log, res, session.cfg, session.trajectory, session.rate, opts.damping,
                             session.log_dir))
    summary["safe_stop_s"] = session.safe_stop_s
    rep = session.stop_report
    if rep is not None:
        summary["safe_stop"] = {"cycles": rep.cycles, "complete": rep.complete, "states": rep.states,
                                "silent": rep.silent, "coasted": rep.coasted}
    summary["files"] = {}
    if session.log_dir_created:
        summary["files"] = run_files(session.log_dir)
        write_summary(session.log_dir, summary)
        if not args.no_plots and log is not None and log.n:
            try:
                plot_run(log, session.cfg.n_joints, session.log_dir)
            except Exception as e:  # noqa: BLE001 - the records are safe; a plot is not worth a traceback
                print(f"warning: plots not written: {e}", file=sys.stderr)
            else:
                summary["files"] = run_files(session.log_dir)
                write_summary(session.log_dir, summary)
    if args.json:
        print(json.dumps(summary))
    else:
        _print_summary(summary)
    if session.startup_error:
        print(f"fivebar-hil run: error: {session.startup_error}", file=sys.stderr)
        return 2
    fault = res.fault
    if fault is None:
        return 0
    if fault.kind is FaultKind.SIGNAL:
        return exit_status(fault.detail)
    print(f"fivebar-hil run: stopped: {fault.detail}", file=sys.stderr)
    return 1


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
    print("final error (q - q_ref): " + ", ".join(f"q{j + 1} {v * 1e3:+.3f} mrad" if v is not None else
                                                  f"q{j + 1} n/a" for j, v in enumerate(s["final_error_rad"])))
    if "residual_vibration_rms_m" in s:
        print(f"tip: peak {mm(s['peak_vibration_m'])}, residual RMS (1 s after the last move) "
              f"{mm(s['residual_vibration_rms_m'])}, estimation error RMS {mm(s['estimation_rms_m'])}")
    print(f"damping: {'on' if s['damping'] else 'off'}; log: {s['log_dir']}")
    if s["stopped_by"] != "completed":
        t = s["stop_time_s"]
        print(f"stopped by: {s['stopped_by']}" + (f" at t = {t:.3f} s (run clock)" if t is not None else ""))
        for f in s["faults"]:
            named = f.get("node") is not None and f"node {f['node']}" not in f["detail"]
            where = f"node {f['node']}: " if named else ""
            when = f"t = {f['t']:.3f} s" if f.get("t") is not None else "t = ?"
            print(f"  {f['source']} {f['kind']} ({when}): {where}{f['detail']}")
