"""``fivebar-hil timing``: does the real-time loop meet its deadlines on this machine and bus?

Runs the loop paced by the wall clock (the embedded plant, as its own process
on a local bus, when no ``-i/-c``; else the plant or the drives on the bus), holding the robot still with the
full controller running, and measures every cycle against its schedule.
Exit status: 0 within budget, 1 over budget, 2 bad input.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys

import numpy as np

from ..errors import UserError
from ..realtime import cpu_times, steal_fraction
from ..session import Session, SessionOptions
from ..timing import default_budget, evaluate, format_table, load_budget, plot_histograms
from . import bus as cmdbus

#: CPU steal (share of the run's CPU time) from which the report notes it
STEAL_NOTE = 0.02


#: the cycles.csv columns the report measures (kept in memory over the run: the percentiles need all of them)
METRICS = ("sync_lateness_us", "feedback_latency_us", "compute_us", "command_latency_us")


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("timing", help="measure loop timing against its deadlines",
                       description=__doc__.splitlines()[0])
    cmdbus.add_arguments(p, embedded=True)
    p.add_argument("--config", default=None, help="robot description (TOML file, or 'fivebar' / 'single_link')")
    p.add_argument("--rate", type=float, default=None, help="loop = SYNC rate in Hz (default: the config's)")
    p.add_argument("--controller", default=None, metavar="NAME|MODULE:CLASS",
                   help="the controller: a registered name (default, pd-gravity, ...) or module:Class "
                        "(default: the config's [controller] table, else 'default')")
    p.add_argument("--duration", type=float, default=10.0, help="measurement length in s (default 10)")
    p.add_argument("--plant-tpdo-delay-us", type=float, default=0.0, dest="tpdo_delay_us",
                   help="embedded plant: hold the TPDOs this long after SYNC (proves the measurement)")
    p.add_argument("--plant-in-process", action="store_true",
                   help="the embedded plant in this process (virtual bus) instead of its own process (local bus)")
    p.add_argument("--budget", default=None, help="TOML file with a [budget] table overriding the defaults")
    p.add_argument("--report", default=None,
                   help="report directory (default: a new runs/timing-<date-time>); refused if it already holds a run")
    p.add_argument("--overwrite", action="store_true", help="--report may hold a run: its files are replaced")
    p.add_argument("--seed", type=int, default=0, help="seed of the embedded plant's sensor noise")
    p.add_argument("--force", action="store_true", help="run even if the bus load exceeds the budget")
    p.add_argument("--max-missing-cycles", type=int, default=25, metavar="N",
                   help="stop when the feedback is unusable for N cycles in a row (default 25: timing counts "
                        "misses rather than stopping at the first burst; faults still stop the robot)")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    return p


def run(args: argparse.Namespace) -> int:
    bus = cmdbus.command_bus(args, allow_embedded=True)
    if args.plant_in_process and not bus.embedded:
        raise UserError("--plant-in-process works on the embedded plant only (no -i/-c)")
    opts = SessionOptions(config=args.config, rate=args.rate, interface=bus.interface, channel=bus.channel,
                          bitrate=bus.bitrate, trajectory="hold", duration=args.duration, damping=True,
                          realtime=True, seed=args.seed, log_dir=args.report, force=args.force,
                          overwrite=args.overwrite, log_dir_option="--report", log_prefix="timing-",
                          tpdo_delay_us=args.tpdo_delay_us, max_missing_cycles=args.max_missing_cycles,
                          # the embedded drives count late RPDOs (reported) instead of faulting on them
                          plant_late_rpdo_limit=0 if bus.embedded else None,
                          truth=False, controller=args.controller, keep_columns=METRICS,
                          plant_process=False if args.plant_in_process else None)
    where = bus.describe(opts.uses_plant_process)

    def startup() -> None:              # once the bus is open (a bus that does not open: one error line only)
        if not args.json:
            print(f"timing: {session.n_cycles} cycles at {session.rate:g} Hz ({where}) ...", file=sys.stderr,
                  flush=True)

    session = Session(opts, on_startup=startup)
    order = session.busload.order
    budget = default_budget(1.0 / session.rate, order.rpdo_s, order.sync_tpdo_s, n_cycles=session.n_cycles)
    if args.budget:
        budget = load_budget(args.budget, budget)
    if session.warning:
        print(f"warning: {session.warning}", file=sys.stderr)
    times0 = cpu_times()
    res = session.execute()
    steal = steal_fraction(times0, cpu_times())
    steal_notes = []
    if steal is not None and steal >= STEAL_NOTE:
        steal_notes.append(f"the hypervisor took {100 * steal:.0f} % of the CPUs' time during the run (steal): "
                           "threads that were due ran late whatever their priority")
    report_dir = session.log_dir
    if session.startup_error:
        print(f"fivebar-hil timing: error: {session.startup_error}", file=sys.stderr)
        return 2
    log = session.log
    cols = {m: log.column(m) for m in METRICS}
    if session.plant is not None:
        cols["rpdo_arrival_us"] = np.asarray(session.plant.rpdo_arrivals_us(), dtype=float)
    rc = res.conditions
    conditions = {
        "kernel": f"{platform.system()} {platform.release()}",
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
        "policy": rc.policy if rc else "SCHED_OTHER",
        "priority": rc.priority if rc else 0,
        "affinity": rc.affinity if rc else [],
        "mlockall": rc.mlockall if rc else False,
        "gc_frozen": rc.gc_frozen if rc else False,
        "feedback_busy_wait_us": round(getattr(session.hardware, "busy_wait_s", 0.0) * 1e6, 1) if rc else 0.0,
        "notes": (rc.notes if rc else []) + steal_notes,
        "cpu_steal": None if steal is None else round(steal, 4),
        "rate_hz": session.rate,
        "interface": ("local (embedded plant process)" if opts.uses_plant_process else
                      "virtual (embedded plant in-process)" if opts.embedded else where),
        "plant_tpdo_delay_us": args.tpdo_delay_us,
        "run_length_s": res.cycles / session.rate,
        "stopped_by": res.stopped_by,
    }
    rep = evaluate(cols, res.deadline_misses, session.rate, budget, conditions)
    if res.stopped_by != "completed":
        rep.violations.append(f"run stopped early: {res.stopped_by}")
    out = rep.as_dict()
    out["run"] = session.provenance(getattr(args, "argv", None))
    plot_histograms(cols, rep, report_dir / "timing.png")
    out["files"] = {role: str(report_dir / name) for role, name in
                    (("report", "timing.json"), ("histograms", "timing.png"), ("cycles", "cycles.csv"),
                     ("can_log", "can.log"), ("record", "run.json"))
                    if role == "report" or (report_dir / name).exists()}
    (report_dir / "timing.json").write_text(json.dumps(out, indent=2) + "\n")
    if args.json:
        print(json.dumps(out))
    else:
        print(format_table(rep))
        print(f"report: {report_dir / 'timing.png'}, {report_dir / 'timing.json'}")
    return 0 if rep.verdict == "pass" else 1
