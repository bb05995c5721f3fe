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

from fivebar_hil.commands import bus as cmdbus
from fivebar_hil.commands import values
from fivebar_hil.errors import UserError

#: CPU steal (share of the run's CPU time) from which the report notes it
STEAL_NOTE = 0.02


#: the cycles.csv columns the report measures (kept in memory over the run: the percentiles need all of them)
METRICS = ("sync_lateness_us", "feedback_latency_us", "compute_us", "command_latency_us")


#: --max-missing-cycles: a whole number of cycles
MISSING_CYCLES = values.whole("--max-missing-cycles", 1, 1000, "a whole number of cycles")


def configure(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options of ``fivebar-hil timing`` on its parser ``p``."""
    p.description = __doc__.splitlines()[0]
    cmdbus.add_arguments(p, embedded=True)
    p.add_argument("--config", default=None, help="robot description (TOML file, or 'fivebar' / 'single_link')")
    p.add_argument("--rate", type=values.number("--rate", 0, 10000, unit="Hz"),
                   default=None, help="loop = SYNC rate in Hz (default: the config's)")
    p.add_argument("--controller", default=None, metavar="NAME|MODULE:CLASS",
                   help="the controller: a registered name (default, lqi, pd-gravity, ...) or module:Class "
                        "(default: the config's [controller] table, else 'default')")
    p.add_argument("--duration", type=values.number("--duration", 0, unit="seconds"),
                   default=10.0, help="measurement length in s (default 10)")
    p.add_argument("--plant-tpdo-delay-us", type=values.number("--plant-tpdo-delay-us", 0, unit="us", open_lo=False),
                   default=0.0, dest="tpdo_delay_us",
                   help="embedded plant: hold the TPDOs this long after SYNC (proves the measurement)")
    p.add_argument("--plant-in-process", action="store_true",
                   help="the embedded plant in this process (virtual bus) instead of its own process (local bus)")
    p.add_argument("--budget", default=None, help="TOML file with a [budget] table overriding the defaults")
    p.add_argument("--report", default=None,
                   help="report directory (default: a new runs/timing-<date-time>); refused if it already holds a run")
    p.add_argument("--overwrite", action="store_true", help="--report may hold a run: its files are replaced")
    values.add_torque_limit(p)
    p.add_argument("--seed", type=values.whole("--seed", 0),
                   default=0, help="seed of the embedded plant's sensor noise")
    p.add_argument("--force", action="store_true", help="run even if the bus load exceeds the budget")
    p.add_argument("--max-missing-cycles", type=MISSING_CYCLES,
                   default=25, metavar="N",
                   help="stop when the feedback is unusable for N cycles in a row (default 25: timing counts "
                        "misses rather than stopping at the first burst; faults still stop the robot)")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    from fivebar_hil.commands.run import add_file_options

    add_file_options(p)
    return p


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from fivebar_hil.analysis.timing import default_budget, evaluate, load_budget
    from fivebar_hil.commands.run import file_options
    from fivebar_hil.machine.realtime import cpu_times, steal_fraction
    from fivebar_hil.runners.session import Session, SessionOptions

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
                          plant_process=False if args.plant_in_process else None,
                           bus_origin=None if bus.embedded else bus.describe(), torque_limit=args.torque_limit,
                           **file_options(args))
    where = bus.describe(opts.uses_plant_process)

    def startup() -> None:              # once the bus is open (a bus that does not open: one error line only)
        if not args.json:
            print(f"timing: {session.n_cycles} cycles at {session.rate:g} Hz ({where}) ...", file=sys.stderr,
                  flush=True)

    session = Session(opts, on_startup=startup)
    if session.live is not None:
        print(f"live: {session.live.url} (Foxglove WebSocket, {session.live.rate_hz:g} Hz)", file=sys.stderr,
              flush=True)
    order = session.busload.order
    budget = default_budget(1.0 / session.rate, order.rpdo_s, order.sync_tpdo_s, n_cycles=session.n_cycles)
    if args.budget:
        try:
            budget = load_budget(args.budget, budget)
        except BaseException:
            session.close()            # the real-time lock and the processes the session started let go of now
            raise
    if session.warning:
        print(f"warning: {session.warning}", file=sys.stderr)
    times0 = cpu_times()
    res = session.execute()
    steal = steal_fraction(times0, cpu_times())
    if session.startup_error:
        session.extra_files_done()
        print(f"fivebar-hil timing: error: {session.startup_error}", file=sys.stderr)
        return 2
    cols = {m: session.log.column(m) for m in METRICS}
    if session.plant is not None:
        cols["rpdo_arrival_us"] = np.asarray(session.plant.rpdo_arrivals_us(), dtype=float)
    rep = evaluate(cols, res.deadline_misses, session.rate, budget, _conditions(session, res, args, where, steal),
                   skipped_syncs=res.skipped_syncs)
    if res.stopped_by != "completed":
        rep.violations.append(f"run stopped early: {res.stopped_by}")
    _report(session, rep, cols, args)
    return 0 if rep.verdict == "pass" else 1


def _conditions(session, res, args: argparse.Namespace, where: str, steal: float | None) -> dict:
    """What the timing was measured under: kernel, scheduling obtained, CPUs, memory locking, the bus."""
    opts = session.opts
    notes = []
    if steal is not None and steal >= STEAL_NOTE:
        notes.append(f"the hypervisor took {100 * steal:.0f} % of the CPUs' time during the run (steal): "
                     "threads that were due ran late whatever their priority")
    rc = res.conditions
    return {
        "kernel": f"{platform.system()} {platform.release()}",
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
        "policy": rc.policy if rc else "SCHED_OTHER",
        "priority": rc.priority if rc else 0,
        "affinity": rc.affinity if rc else [],
        "mlockall": rc.mlockall if rc else False,
        "gc_frozen": rc.gc_frozen if rc else False,
        "feedback_busy_wait_us": round(session.hardware.busy_wait_s * 1e6, 1)
        if rc and session.hardware is not None else 0.0,
        "notes": (rc.notes if rc else []) + notes,
        "cpu_steal": None if steal is None else round(steal, 4),
        "rate_hz": session.rate,
        "interface": ("local (embedded plant process)" if opts.uses_plant_process else
                      "virtual (embedded plant in-process)" if opts.embedded else where),
        "plant_tpdo_delay_us": args.tpdo_delay_us,
        "run_length_s": res.cycles / session.rate,
        "stopped_by": res.stopped_by,
    }


def _report(session, rep, cols: dict, args: argparse.Namespace) -> None:
    """timing.json and timing.png in the report directory; the table (or the JSON) on stdout."""
    from fivebar_hil.analysis.timing import format_table, plot_histograms

    report_dir = session.log_dir
    out = rep.as_dict()
    out["run"] = session.provenance(getattr(args, "argv", None))
    if session.live_report is not None:
        out["live"] = session.live_report
    plot_histograms(cols, rep, report_dir / "timing.png")
    session.extra_files_done()
    out["files"] = {role: str(report_dir / name) for role, name in
                    (("report", "timing.json"), ("histograms", "timing.png"), ("cycles", "cycles.csv"),
                     ("can_log", "can.log"), ("record", "run.json"), ("dbc", "bus.dbc"), ("mf4", "cycles.mf4"),
                     ("mcap", "run.mcap"))
                    if role == "report" or (report_dir / name).exists()}
    (report_dir / "timing.json").write_text(json.dumps(out, indent=2) + "\n")
    if args.json:
        print(json.dumps(out))
    else:
        print(format_table(rep))
        print(f"report: {report_dir / 'timing.png'}, {report_dir / 'timing.json'}")
