"""``fivebar-hil run``: the closed loop against the embedded plant, a plant on a bus, or real drives.

With no ``-i/-c`` it starts the embedded plant simulator on a python-can
``virtual`` bus in this process and runs in lockstep (deterministic for a seed,
as fast as the machine allows) unless ``--realtime``: then the plant runs as a
process of its own on a local bus (:mod:`fivebar_hil.machine.localbus`), so that it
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
from typing import TYPE_CHECKING

from fivebar_hil.commands import bus as cmdbus
from fivebar_hil.commands import values
from fivebar_hil.errors import UserError
from fivebar_hil.faults import FaultKind

if TYPE_CHECKING:
    from fivebar_hil.runners.session import Session, SessionOptions, StopSignals


#: --max-missing-cycles: a whole number of cycles
MISSING_CYCLES = values.whole("--max-missing-cycles", 1, 1000, "a whole number of cycles")


def configure(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options of ``fivebar-hil run`` on its parser ``p``."""
    p.description = __doc__.splitlines()[0]
    cmdbus.add_arguments(p, embedded=True)
    p.add_argument("--config", default=None, help="robot description (TOML file, or 'fivebar' / 'single_link')")
    p.add_argument("--plant-config", default=None, metavar="FILE",
                   help="embedded plant: its own robot description (TOML file or builtin name); the controller "
                        "keeps --config (default: the same as --config)")
    p.add_argument("--rate", type=values.number("--rate", 0, 10000, unit="Hz"),
                   default=None, help="loop = SYNC rate in Hz (default: the config's)")
    p.add_argument("--controller", default=None, metavar="NAME|MODULE:CLASS",
                   help="the controller: a registered name (default, lqi, pd-gravity, ...) or module:Class "
                        "(default: the config's [controller] table, else 'default')")
    p.add_argument("--duration", type=values.number("--duration", 0, unit="seconds"),
                   default=None, help="run length in s (default: the trajectory's)")
    p.add_argument("--trajectory", default="pick-and-place", help="a named trajectory or a CSV file (t,q1,q2,q3)")
    p.add_argument("--no-damping", action="store_true",
                   help="joint 1 without vibration damping (rigid control only): the controller's damping = false")
    p.add_argument("--realtime", action="store_true",
                   help="pace the embedded plant by the wall clock too (the plant then runs as its own process "
                        "on a local bus: the q*_true, tip_true and tau*_plant columns stay empty)")
    # the virtual channel of the embedded plant in this process (a test's second handle on the run's bus)
    p.add_argument("--embedded-channel", default=None, metavar="NAME", help=argparse.SUPPRESS)
    p.add_argument("--plant-in-process", action="store_true",
                   help="with --realtime: the embedded plant in this process (on a virtual bus), as in "
                        "lockstep; it then shares the loop's interpreter, and the truth columns are filled")
    values.add_torque_limit(p)
    p.add_argument("--seed", type=values.whole("--seed", 0),
                   default=0, help="seed of the embedded plant's sensor noise (integer >= 0)")
    p.add_argument("--log-dir", default=None,
                   help="run directory (default: a new runs/<date-time>); refused if it already holds a run")
    p.add_argument("--overwrite", action="store_true", help="--log-dir may hold a run: its files are replaced")
    p.add_argument("--estimator", choices=("fast", "filterpy"), default="fast",
                   help="steady-state Kalman gain (fast) or filterpy's full predict/update")
    p.add_argument("--force", action="store_true", help="run even if the bus load exceeds the budget")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots at the end")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--max-missing-cycles", type=MISSING_CYCLES,
                   default=3, metavar="N",
                   help="stop when the feedback is unusable (a TPDO missing, the gauge saturated, an encoder "
                        "glitch) for N cycles in a row; the cycles before hold the last command (default 3)")
    return _embedded_plant_options(p)


def _embedded_plant_options(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """What happens to the embedded plant during a run: faults, tip changes, its drives' late-RPDO limit."""
    p.add_argument("--fault", action="append", default=[], metavar="SPEC",
                   help="inject a fault into the embedded plant, e.g. heartbeat-stop:node=2:at=1.5 (repeatable; "
                        "kinds: heartbeat-stop, node-crash, tpdo-drop, tpdo-delay, emcy, fault-state, "
                        "encoder-glitch, strain-saturate, bus-error, babble)")
    p.add_argument("--event", action="append", default=[], metavar="SPEC",
                   help="change the embedded plant's tip body at a time, payload:mass=KG[:inertia=KGM2]:at=S "
                        "(repeatable; the run clock of --fault; the controller is not told)")
    p.add_argument("--pick-mass", type=values.number("--pick-mass", 0, unit="kg", open_lo=False), default=None,
                   metavar="KG",
                   help="the pick-and-place grips a part of KG kg at its start pose and releases it at its place "
                        "pose (the embedded plant's tip body; the controller is not told)")
    add_file_options(p)
    p.add_argument("--plant-late-rpdo-limit", type=values.whole("--plant-late-rpdo-limit", 0,
                                                                   what="a whole number (0 = never)"),
                   default=None, metavar="N",
                   help="embedded plant: a drive faults (EMCY 0x8250) after N RPDOs in a row outside the sync "
                        "window (0 = never; default: the plant's in real time, never in lockstep)")
    return p


def add_file_options(p: argparse.ArgumentParser) -> None:
    """The live view's and the extra files' options (``run`` and ``timing``)."""
    p.add_argument("--live", metavar="[HOST:]PORT", default=None,
                   help="serve the run's signals over the Foxglove WebSocket protocol while it runs, on PORT of "
                        "HOST (default 127.0.0.1: loopback; port 0: a free one, named on stderr)")
    p.add_argument("--live-rate", type=values.number("--live-rate", 0, 1000, unit="Hz"), default=50.0,
                   metavar="HZ", help="the live view's rate, messages a second per topic (default 50)")
    p.add_argument("--no-extra-files", action="store_true",
                   help="write no bus.dbc, cycles.mf4 or run.mcap (fivebar-hil export RUN_DIR writes them later)")


def file_options(args: argparse.Namespace) -> dict:
    """SessionOptions of the live view and the extra files from the command line."""
    from fivebar_hil.records.extra_files import FORMATS
    from fivebar_hil.records.live_feed import parse_address

    live = parse_address(args.live, "--live") if args.live is not None else None
    return {"live": live, "live_rate": args.live_rate, "extra_files": () if args.no_extra_files else FORMATS}


#: what each file of a run directory is, by role (docs/run-files.md)
RUN_FILE_ROLES = {"cycles": "cycles.csv", "can_log": "can.log", "summary": "summary.json", "record": "run.json",
                  "error": "error.txt", "joints_plot": "joints.png", "tip_plot": "tip.png",
                  "torques_plot": "torques.png", "dbc": "bus.dbc", "mf4": "cycles.mf4", "mcap": "run.mcap"}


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
              force=args.force, controller=args.controller, overwrite=getattr(args, "overwrite", False),
              bus_origin=None if args.bus.embedded else args.bus.describe(), torque_limit=args.torque_limit)
    kw.update(overrides)
    from fivebar_hil.runners.session import SessionOptions

    return SessionOptions(**kw)


def run(args: argparse.Namespace) -> int:
    from fivebar_hil.runners.session import StopRequested, StopSignals, exit_status

    with StopSignals() as signals:
        try:
            return _run(args, signals)
        except StopRequested as e:   # before the bus was opened: nothing moved, nothing to stop
            print(f"fivebar-hil run: stopped by {e.signame} before the start-up", file=sys.stderr)
            return exit_status(e.signame)


def _run(args: argparse.Namespace, signals: StopSignals) -> int:
    from fivebar_hil.runners.session import Session

    _check_args(args)
    opts = options_from_args(args, trajectory=args.trajectory, damping=not args.no_damping,
                             realtime=args.realtime, estimator=args.estimator, faults=tuple(args.fault),
                             events=tuple(args.event), pick_mass=args.pick_mass,
                             max_missing_cycles=args.max_missing_cycles,
                             plant_late_rpdo_limit=args.plant_late_rpdo_limit,
                             plant_config=args.plant_config,
                             plant_process=False if args.plant_in_process else None,
                             embedded_channel=args.embedded_channel, **file_options(args))
    status = _StatusLine(0, 0.0, quiet=args.json)

    def startup() -> None:
        where = args.bus.describe(opts.uses_plant_process)
        print(f"start-up: {session.cfg.n_joints} drives and the strain gauge ({where})", file=sys.stderr,
              flush=True)

    def loop_started() -> None:
        for line in session.device_notes():
            print(f"note: {line}", file=sys.stderr)
        print(f"loop started: {session.n_cycles} cycles at {session.rate:g} Hz", file=sys.stderr, flush=True)

    def live_line() -> None:
        if session.live is not None:
            print(f"live: {session.live.url} (Foxglove WebSocket, {session.live.rate_hz:g} Hz)", file=sys.stderr,
                  flush=True)

    session = Session(opts, status=status, on_startup=startup, on_loop_start=loop_started, signals=signals)
    status.n, status.rate = session.n_cycles, session.rate
    live_line()
    if session.warning:
        print(f"warning: {session.warning}", file=sys.stderr)
    try:
        res = session.execute()
    finally:
        status.done()
    summary = run_summary(session, res, getattr(args, "argv", None))
    if session.log_dir_created:
        _write_files(session, summary, plots=not args.no_plots)
    else:
        session.extra_files_done()
    if args.json:
        print(json.dumps(summary))
    else:
        _print_summary(summary)
    return _exit_code(session, res, args.json)


def _check_args(args: argparse.Namespace) -> None:
    """The options that go together (one-line UserError)."""
    if args.plant_in_process and (args.interface is not None or args.channel is not None):
        raise UserError("--plant-in-process works on the embedded plant only (no -i/-c)")
    if args.embedded_channel is not None and args.realtime and not args.plant_in_process:
        raise UserError("--embedded-channel names the embedded plant's channel in this process: with --realtime "
                        "it needs --plant-in-process")
    if args.plant_in_process and not args.realtime:
        raise UserError("--plant-in-process goes with --realtime (a lockstep run has its plant in-process anyway)")


def run_summary(session: Session, res, argv: list[str] | None) -> dict:
    """The run's summary: provenance, the loop's result and statistics, the safe stop."""
    from fivebar_hil.records.summary import summarize

    summary = session.provenance(argv)
    summary.update(summarize(session.log, res, session.cfg, session.trajectory, session.rate,
                             session.manager.damps, session.log_dir, session.manager.description))
    summary["safe_stop_s"] = session.safe_stop_s
    applied = getattr(session.plant, "tip_changes_applied", None)
    if session.tip_changes:
        # what the plant made of the run's --event / --pick-mass (t: the step's start on the run clock)
        summary["tip_changes"] = applied() if applied is not None else []
    if session.live_report is not None:
        summary["live"] = session.live_report
    rep = session.stop_report
    if rep is not None:
        summary["safe_stop"] = {"cycles": rep.cycles, "complete": rep.complete, "states": rep.states,
                                "silent": rep.silent, "coasted": rep.coasted}
    summary["sync_producer"] = session.producer_summary()
    summary["files"] = {}
    return summary


def _write_files(session: Session, summary: dict, plots: bool) -> None:
    """summary.json, then the plots (a plot that fails is a warning: the records are safe)."""
    from fivebar_hil.records.plots import plot_run
    from fivebar_hil.records.runlog import write_summary

    log, d = session.log, session.run_path
    summary["files"] = run_files(d)
    write_summary(d, summary)
    if plots and log is not None and log.n:
        try:
            plot_run(log, session.cfg.n_joints, d, session.plot_info(), summary)
        except Exception as e:  # noqa: BLE001 - the records are safe; a plot is not worth a traceback
            print(f"warning: plots not written: {e}", file=sys.stderr)
    if session.extra_files_done() or plots:     # the extra files were written meanwhile (another process)
        summary["files"] = run_files(d)
        write_summary(d, summary)


def _exit_code(session: Session, res, json_out: bool) -> int:
    """0 completed, 1 stopped by a fault, 2 a failed start-up, 128 + N stopped by signal N."""
    from fivebar_hil.runners.session import exit_status

    if session.startup_error:
        print(f"fivebar-hil run: error: {session.startup_error}", file=sys.stderr)
        return 2
    fault = res.fault
    if fault is None:
        return 0
    if fault.kind is FaultKind.SIGNAL:
        return exit_status(fault.detail)
    if json_out:       # the text summary says it; the JSON goes to stdout, so one line here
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
    """The summary as a person reads it: each number true of the run, the stop reason once."""
    def mm(v):
        return "n/a" if v is None else f"{v * 1e3:.3f} mm"

    how = "completed" if s["stopped_by"] == "completed" else "stopped"
    print(f"run: {s['cycles']} cycles at {s['rate_hz']:g} Hz ({s['duration_s']:.2f} s, wall {s['wall_s']:.2f} s), "
          f"deadline misses {s['deadline_misses']}, {how}")
    print(f"controller: {s.get('controller')}: {s.get('controller_description', '')}")
    print("tracking RMS: " + ", ".join(f"q{j + 1} {v * 1e3:.3f} mrad" if v is not None else f"q{j + 1} n/a"
                                       for j, v in enumerate(s["tracking_rms_rad"])))
    print("final error (q - q_ref): " + ", ".join(f"q{j + 1} {v * 1e3:+.3f} mrad" if v is not None else
                                                  f"q{j + 1} n/a" for j, v in enumerate(s["final_error_rad"])))
    if "move_finished" in s:
        if s["move_finished"]:
            residual = f"residual RMS (the second after the last move) {mm(s['residual_vibration_rms_m'])}"
        else:
            residual = (f"move not finished (the run ended at t = {s['move_stopped_s']:.3f} s): no residual "
                        "vibration")
        print(f"tip: peak {mm(s['peak_vibration_m'])}, {residual}, estimation error RMS {mm(s['estimation_rms_m'])}")
    if s["stopped_by"] != "completed":
        t = s["stop_time_s"]
        print(f"stopped by: {s['stopped_by']}" + (f" (t = {t:.3f} s, run clock)" if t is not None else ""))
    others = [f for f in s["faults"] if not (f["source"] == "master" and f["detail"] == s["stopped_by"])]
    for f in others:
        named = f.get("node") is not None and f"node {f['node']}" not in f["detail"]
        where = f"node {f['node']}: " if named else ""
        when = f"t = {f['t']:.3f} s" if f.get("t") is not None else "t = ?"
        print(f"  {f['source']} {f['kind']} ({when}): {where}{f['detail']}")
    for c in s.get("tip_changes", ()):
        print(f"  plant tip body (t = {c['t']:.3f} s, {c['source']}): mass {c['mass']:g} kg, inertia "
              f"{c['inertia']:g} kg*m^2")
    _print_safe_stop(s)
    print(f"log: {s['log_dir']}")


def _print_safe_stop(s: dict) -> None:
    stop = s.get("safe_stop")
    if stop is None:
        if s.get("cycles"):
            print("safe stop: not run (the drives were never enabled)" if s.get("safe_stop_s") is None else
                  "safe stop: no report")
        return
    took = f"{stop['cycles']} cycles" + (f", {s['safe_stop_s']:.3f} s" if s.get("safe_stop_s") is not None else "")
    if stop["complete"]:
        print(f"safe stop: complete ({took}): every drive quick-stopped and disabled")
    else:
        print(f"safe stop: NOT complete ({took}): silent {stop['silent']}, coasted {stop['coasted']}")
