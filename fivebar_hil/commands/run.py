"""``fivebar-hil run``: the closed loop against the embedded plant, a plant on a bus, or real drives.

With no ``-i/-c`` it starts the embedded plant simulator on a python-can
``virtual`` bus in this process and runs in lockstep (deterministic for a seed,
as fast as the machine allows) unless ``--realtime``.  With ``-i/-c`` it talks to
whatever is on that bus (the plant process on vcan0, or real drives on can0),
runs the drivers' start-up first, and is paced by the wall clock.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import signal
import sys
import time
import uuid
from pathlib import Path

import can
import numpy as np

from drivers.errors import DeviceError
from drivers.network import add_bus_arguments, open_bus, open_network

from ..busload import check_rate, require_fits
from ..config import RobotConfig, load_config
from ..errors import UserError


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


def _with_rate(cfg: RobotConfig, rate: float | None) -> RobotConfig:
    if rate is None:
        return cfg
    if not (math.isfinite(rate) and 0 < rate <= 10000):
        raise UserError(f"--rate {rate:g}: must be a number of Hz in (0, 10000]")
    period_us = 1e6 / rate
    window = min(cfg.bus.sync_window_us, int(0.9 * period_us))
    return dataclasses.replace(cfg, bus=dataclasses.replace(cfg.bus, rate_hz=rate, sync_window_us=window))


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


def run(args: argparse.Namespace) -> int:
    from ..control import ControllerManager
    from ..design import design_loop
    from ..hardware import CanopenHardware
    from ..loop import ControlLoop, log_columns
    from ..runlog import CycleLog, plot_run, write_summary
    from controllers.trajectory import trajectory_from_spec

    cfg = _with_rate(load_config(args.config), args.rate)
    rate = cfg.bus.rate_hz
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise UserError(f"--duration {args.duration:g}: must be a positive number of seconds")
    embedded = args.interface is None and args.channel is None
    warn = require_fits(check_rate(cfg), args.force)
    if warn:
        print(f"warning: {warn}", file=sys.stderr)

    torque_fn = limit = None
    if cfg.kind == "fivebar":
        from ..model.rigid import RigidFiveBar
        from drivers.units import JointScaling

        rigid = RigidFiveBar(cfg, friction=True)
        hubs = np.array([j.hub_inertia for j in cfg.joints])

        def torque_fn(q, qd, qdd):  # rigid-model inverse dynamics (N*m) for the limit check
            m = rigid.mass_matrix(q[1], q[2]) + np.diag(hubs)
            return m @ qdd + rigid.forces(q, qd)

        limit = np.array([JointScaling.from_params(d).max_torque for d in cfg.drives])
    traj, _ = trajectory_from_spec(args.trajectory, cfg, torque_fn, limit)
    duration = args.duration if args.duration is not None else traj.duration
    n_cycles = int(round(duration * rate))
    design = design_loop(cfg, rate)
    manager = ControllerManager(cfg, design, traj, damping=not args.no_damping, estimator_mode=args.estimator)

    log_dir = Path(args.log_dir) if args.log_dir else Path("runs") / time.strftime("%Y%m%d-%H%M%S")
    try:
        log_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"--log-dir {log_dir}: cannot create the run directory: {e.strerror}") from None

    plant = plant_bus = None
    if embedded:
        from ..plant.simulator import PlantSimulator

        channel = f"fivebar-embedded-{uuid.uuid4().hex[:8]}"
        plant_bus = can.Bus(interface="virtual", channel=channel)
        bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=True)
        plant = PlantSimulator(plant_bus, cfg, seed=args.seed)
        plant.start()
    else:
        # own frames come back so that the CAN trace holds both directions
        bus = open_bus(args.interface, args.channel, args.bitrate, receive_own_messages=True)
    network = open_network(bus)
    log = CycleLog(log_dir, log_columns(cfg.n_joints), capacity=n_cycles + 2)
    network.notifier.add_listener(_TraceListener(log))
    from drivers.master import Master

    hw = CanopenHardware(Master(network, cfg), plant)
    realtime = args.realtime or not embedded
    status = _StatusLine(n_cycles, rate, quiet=args.json)
    loop = ControlLoop(hw, manager, log, 1.0 / rate, realtime=realtime, status=status)
    old = {s: signal.signal(s, lambda num, frm: loop.request_stop(signal.Signals(num).name))
           for s in (signal.SIGINT, signal.SIGTERM)}
    res = None
    try:
        try:
            hw.start()
        except DeviceError as e:
            raise UserError(f"start-up failed: {e}") from None
        res = loop.run(n_cycles)
    finally:
        stop_s = None
        try:
            stop_s = hw.safe_stop()
        except Exception as e:  # the bus may be gone; the summary says so
            print(f"warning: safe stop incomplete: {e}", file=sys.stderr)
        for s, h in old.items():
            signal.signal(s, h)
        status.done()
        hw.close()
        network.disconnect()  # stops the notifier (and the trace) before the log closes
        log.close()
        if plant is not None:
            plant.stop()
            plant_bus.shutdown()
    summary = summarize(log, res, cfg, traj, rate, not args.no_damping, log_dir)
    summary["safe_stop_s"] = stop_s
    write_summary(log_dir, summary)
    if not args.no_plots and log.n:
        plot_run(log, cfg.n_joints, log_dir)
    if args.json:
        print(json.dumps(summary))
    else:
        _print_summary(summary)
    return 0 if res.stopped_by == "completed" else 1


class _TraceListener(can.Listener):
    """Feeds every frame on the bus to the run's candump log."""

    def __init__(self, log):
        self.log = log

    def on_message_received(self, msg: can.Message) -> None:
        self.log.on_message(msg)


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
