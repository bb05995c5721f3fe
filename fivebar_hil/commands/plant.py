"""``fivebar-hil plant``: run the simulated drives and strain-gauge node on a CAN bus.

The bus is opened as python-can opens it: ``-i/-c/-b`` where given, the rest from
python-can's configuration file and the ``CAN_INTERFACE``/``CAN_CHANNEL``/``CAN_BITRATE``
environment variables (only the options given are passed to ``can.Bus``).  The plant
powers on (boot-up messages), prints a ``ready`` line on stderr and serves the bus
until SIGINT or SIGTERM; it then stops, shuts the bus down and prints one summary
line on stderr (``key=value`` counters, see :class:`~fivebar_hil.plant.simulator.PlantCounters`),
exit status 0.  A bus that cannot be opened is reported in one line, exit status 2.

``--fault SPEC`` (repeatable) injects a fault into the run (:mod:`fivebar_hil.plant.faults`:
e.g. ``heartbeat-stop:node=2:at=1.5``, ``tpdo-drop:node=1:rate=0.2``, ``babble:rate=500``);
the specs are checked before the bus is opened (a bad one: one line, exit status 2), and
each injection is printed on stderr when the plant stops (``fault:`` lines).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from fivebar_hil.commands import bus as cmdbus
from fivebar_hil.commands import values
from fivebar_hil.config import RobotConfig, load_config
from fivebar_hil.errors import UserError
from fivebar_hil.plant.events import check_changes, parse_events
from fivebar_hil.plant.faults import KINDS, parse_faults
from fivebar_hil.runners.session import check_seed

PROG = "fivebar-hil plant"
#: how long a plant stopped by SIGTERM waits to learn whether its run is gone (s)
PARENT_GONE_WAIT_S = 2.0


def configure(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options of ``fivebar-hil plant`` on its parser ``p``."""
    p.description = ("Run the simulated robot as CANopen slaves on a CAN bus until SIGINT/SIGTERM. "
                     "The mechanics advance one cycle per SYNC (lockstep).")
    cmdbus.add_arguments(p)
    p.add_argument("--config", metavar="FILE", help="robot description (TOML file, or 'fivebar'/'single_link'; "
                                                    "default: the packaged 5-bar)")
    p.add_argument("--seed", type=values.whole("--seed", 0),
                   default=0, help="seed of the strain-gauge noise (integer >= 0, default 0)")
    p.add_argument("--tpdo-delay-us", type=values.number("--tpdo-delay-us", 0, unit="us", open_lo=False),
                   default=0.0, metavar="N",
                   help="hold the TPDOs N us after each SYNC (default 0)")
    p.add_argument("--fault", action="append", metavar="SPEC", default=None,
                   help="inject a fault, KIND[:key=value]... (repeatable); kinds: " + ", ".join(KINDS)
                        + "; times on the run clock (s), e.g. heartbeat-stop:node=2:at=1.5")
    p.add_argument("--event", action="append", metavar="SPEC", default=None,
                   help="change the tip body (a part gripped or released), payload:mass=KG[:inertia=KGM2]:at=S "
                        "(repeatable; times on the run clock, s)")
    p.add_argument("--late-rpdo-limit", type=values.whole("--late-rpdo-limit", 0, what="an integer (0 = never)"),
                   default=None, metavar="N",
                   help="late synchronous RPDOs in a row after which an enabled drive faults with EMCY 0x8250 "
                        "(0 = never; default: the simulator's, 10)")
    p.add_argument("--results", metavar="FILE", default=None,
                   help="when stopped, write the plant's results as JSON: injected faults, RPDO arrival times "
                        "after SYNC (us), counters, the final true state")
    p.add_argument("--cpus", metavar="LIST", default=None,
                   help="pin the simulator to these CPUs (comma-separated numbers, e.g. 0 or 0,2)")
    p.add_argument("--config-record", metavar="FILE", default=None, help=argparse.SUPPRESS)
    # a run's embedded plant: the pipe whose end-of-file says the run is gone, and the run's temporary folder,
    # removed then (fivebar_hil.machine.lifeline)
    p.add_argument("--lifeline", metavar="FD:PID", default=None, help=argparse.SUPPRESS)
    p.add_argument("--owner-folder", metavar="DIR", default=None, help=argparse.SUPPRESS)
    p.add_argument("--realtime", action="store_true",
                   help="SCHED_FIFO (priority 70) for the simulator's threads where permitted, so that it answers "
                        "SYNC at once on a loaded machine")
    p.add_argument("--live", metavar="[HOST:]PORT", default=None,
                   help="serve the plant's true state over the Foxglove WebSocket protocol while it runs, on PORT "
                        "of HOST (default 127.0.0.1: loopback; port 0: a free one, named on stderr)")
    p.add_argument("--live-rate", type=values.number("--live-rate", 0, 1000, unit="Hz"), default=50.0,
                   metavar="HZ", help="the live view's rate, messages a second per topic (default 50)")
    return p


def run(args: argparse.Namespace) -> int:
    cfg, faults, tips, cpus = _checked(args)

    where = cmdbus.command_bus(args, joins=False)
    live = _live(args, cfg)                        # a port in use: refused before the bus is opened
    try:
        return _run(args, cfg, (faults, tips), cpus, where, live)
    finally:
        if live is not None:
            live.close()


def _live(args: argparse.Namespace, cfg: RobotConfig):
    """The live view's server (``--live``), listening; None without the option."""
    if args.live is None:
        return None
    from fivebar_hil.records.live_feed import LiveFeed, parse_address, plant_columns

    live = LiveFeed(plant_columns(cfg.n_joints), parse_address(args.live, "--live"), None, args.live_rate,
                    name=f"fivebar-hil plant ({cfg.name})")
    live.start()
    print(f"{PROG}: live: {live.wait_ready()} (Foxglove WebSocket, {live.rate_hz:g} Hz: the true state)",
          file=sys.stderr, flush=True)
    return live


def _run(args: argparse.Namespace, cfg: RobotConfig, armed: tuple, cpus: set[int], where: Any, live: Any) -> int:
    """The plant on its bus until a signal; ``armed``: (faults, tip changes)."""
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)          # before any thread: they all inherit it
        except OSError as e:
            raise UserError(f"--cpus {args.cpus}: {e.strerror}") from None
    bus = cmdbus.open_command_bus(where)
    stop = threading.Event()
    orphaned = threading.Event()
    got: list[int] = []

    def on_signal(num: int, frame: Any) -> None:
        got.append(num)
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        return _serve(args, cfg, armed, bus, where, stop, orphaned, got, live)
    finally:
        # last: the kernel sends the parent-death SIGTERM again for each thread of a dying run, so the handlers
        # stay until the work after the stop is done
        for s, h in previous.items():
            signal.signal(s, h)


def _serve(args: argparse.Namespace, cfg: RobotConfig, armed: tuple, bus: Any, where: Any, stop: threading.Event,
           orphaned: threading.Event, got: list[int], live: Any = None) -> int:
    """The plant on ``bus`` until ``stop``; then its report (or, when its run is gone, its folder removed).
    ``armed``: (faults, tip changes)."""
    from fivebar_hil.plant.simulator import PlantSimulator

    faults, tips = armed

    entry = _watch_parent(args, stop, orphaned, f"{where.interface} {where.channel}")
    sim = None
    try:
        limit = {} if args.late_rpdo_limit is None else {"late_rpdo_limit": args.late_rpdo_limit}
        sim = PlantSimulator(bus, cfg, seed=args.seed, tpdo_delay_us=args.tpdo_delay_us, faults=faults,
                             tip_changes=tips, **limit)
        if live is not None:
            _watch(sim, live)
        sim.start()
        _ready(args, cfg, sim, faults, f"{where.interface} {where.channel}")
        while not stop.wait(0.5):
            pass
    finally:
        if sim is not None:
            sim.stop()
        bus.shutdown()
        if entry is not None:
            entry.unlink(missing_ok=True)
            if signal.SIGTERM in got:
                # the kernel's SIGTERM for the parent's death comes when its thread ends, a moment before the
                # process is gone and the lifeline's end-of-file arrives: wait for it a little
                orphaned.wait(PARENT_GONE_WAIT_S)
        if orphaned.is_set() and args.owner_folder:
            shutil.rmtree(args.owner_folder, ignore_errors=True)     # the run that owned it is gone
    if orphaned.is_set():
        print(f"{PROG}: stopped: the run that started it is gone", file=sys.stderr, flush=True)
        return 0
    _stopped(args, sim)
    return 0


def _watch(sim, live) -> None:
    """The plant's true state to the live view, at the live rate on the plant's clock (the SYNCs it gets), once a
    SYNC's TPDOs are out."""
    from fivebar_hil.records.live_feed import plant_row

    put = live.put
    sim.watch_period = 1.0 / live.rate_hz
    sim.watch = lambda truth: put(plant_row(truth))


def _watch_parent(args: argparse.Namespace, stop: threading.Event, orphaned: threading.Event,
                  channel: str) -> Path | None:
    """With ``--lifeline``: stop when the run that started this plant is gone, whatever ended it; the plant in the
    registry of running plants (the file to remove at the end)."""
    if args.lifeline is None:
        return None
    from fivebar_hil.machine.lifeline import parse_lifeline, watch_parent
    from fivebar_hil.machine.sharing import register_plant

    try:
        fd, parent = parse_lifeline(args.lifeline)
    except ValueError:
        raise UserError(f"--lifeline {args.lifeline!r}: expected FD:PID") from None

    def gone() -> None:
        orphaned.set()
        stop.set()

    args.parent_pid = parent
    watch_parent(fd, parent, gone)
    return register_plant(parent, channel, args.owner_folder or "")


def _checked(args: argparse.Namespace) -> tuple[RobotConfig, tuple, tuple, set[int]]:
    """The plant's description, faults, tip changes and CPUs from the options (one-line UserError for a bad
    one)."""
    check_seed(args.seed)
    if not math.isfinite(args.tpdo_delay_us) or args.tpdo_delay_us < 0:
        raise UserError(f"--tpdo-delay-us {args.tpdo_delay_us:g}: must be a finite number >= 0 (us)")
    if args.bitrate is not None and args.bitrate <= 0:
        raise UserError(f"--bitrate {args.bitrate}: must be > 0 (bit/s)")
    if args.late_rpdo_limit is not None and args.late_rpdo_limit < 0:
        raise UserError(f"--late-rpdo-limit {args.late_rpdo_limit}: must be an integer >= 0 (0 = never)")
    cpus = _cpus(args.cpus)
    if args.config_record is not None:
        if args.config is not None:
            raise UserError("--config and --config-record: give one of them")
        cfg = _config_record(args.config_record)
    else:
        cfg = load_config(args.config)
    try:
        faults = parse_faults(args.fault, cfg)
    except UserError as e:
        raise UserError(f"--{e}") from None            # "--fault 'SPEC': ..."
    return cfg, faults, check_changes(cfg, parse_events(args.event)), cpus


def _ready(args: argparse.Namespace, cfg: RobotConfig, sim, faults: tuple, resolved: str) -> None:
    """The ``ready`` line a parent waits for (after the real-time set-up, when asked for)."""
    ids = ", ".join(str(d.id) for d in sim.drives)
    armed = f"; faults: {', '.join(map(str, faults))}" if faults else ""
    if args.realtime:
        from fivebar_hil.machine.realtime import realtime_threads

        armed += f"; {realtime_threads()}"
    print(f"{PROG}: ready: {cfg.name} ({cfg.kind}), drives {ids}, gauge {sim.gauge.id} on "
          f"{resolved}; seed {args.seed}{armed}", file=sys.stderr, flush=True)


def _stopped(args: argparse.Namespace, sim) -> None:
    """The results file (``--results``), the faults injected and the plant's counters."""
    t = sim.truth()
    if args.results:
        _write_results(args.results, sim, t)
    for inj in sim.injected():
        node = "" if inj["node"] is None else f" node {inj['node']}"
        print(f"{PROG}: fault: t={inj['t']:.4f}s {inj['kind']}{node}: {inj['detail']}", file=sys.stderr, flush=True)
    for ch in sim.tips.applied:
        print(f"{PROG}: tip body: t={ch['t']:.4f}s mass {ch['mass']:g} kg, inertia {ch['inertia']:g} kg*m^2"
              f"{' (' + ch['source'] + ')' if ch['source'] else ''}", file=sys.stderr, flush=True)
    print(f"{PROG}: stopped: t={t.t:.3f}s {sim.counters().summary()}", file=sys.stderr, flush=True)


def _cpus(text: str | None) -> set[int]:
    """``--cpus 0,2`` as a set of CPUs this process may use."""
    if text is None:
        return set()
    try:
        cpus = {int(x) for x in text.split(",") if x.strip()}
    except ValueError:
        raise UserError(f"--cpus {text!r}: comma-separated CPU numbers, e.g. 0 or 0,2") from None
    allowed = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if not cpus or (allowed and not cpus <= set(allowed)):
        raise UserError(f"--cpus {text!r}: this process may use CPUs {','.join(map(str, allowed))}")
    return cpus


def _config_record(path: str):
    from fivebar_hil.records.runrecord import config_from_record

    try:
        data = json.loads(open(path, encoding="utf-8").read())
    except (OSError, ValueError) as e:
        raise UserError(f"--config-record {path}: cannot read a robot description: {e}") from None
    return config_from_record(data, path)


def _write_results(path: str, sim, t) -> None:
    """The plant's results as JSON (what a session reads of a plant process)."""
    out = {"injected": sim.injected(), "tip_changes": sim.tips.applied, "rpdo_arrivals_us": sim.rpdo_arrivals_us(),
           "counters": sim.counters().as_dict(), "peak_torque": sim.peak_torque().tolist(),
           "truth": {"t": float(t.t), "q": t.q.tolist(), "qd": t.qd.tolist(),
                     "tip_deflection": float(t.tip_deflection), "strain": float(t.strain),
                     "torque": t.torque.tolist(), "syncs": int(t.syncs)}}
    tmp = f"{path}.part"
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(out, f)
        os.replace(tmp, path)
    except OSError as e:
        print(f"{PROG}: cannot write --results {path}: {e.strerror}", file=sys.stderr, flush=True)
