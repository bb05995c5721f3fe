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
import signal
import sys
import threading
from typing import Any

from drivers.network import open_bus

from ..config import load_config
from ..errors import UserError
from ..plant.faults import KINDS, parse_faults
from ..session import check_seed
from . import bus as cmdbus

PROG = "fivebar-hil plant"


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "plant", help="run the simulated robot (CiA 402 drives + strain-gauge node) on a CAN bus",
        description="Run the simulated robot as CANopen slaves on a CAN bus until SIGINT/SIGTERM. "
                    "The mechanics advance one cycle per SYNC (lockstep).")
    cmdbus.add_arguments(p)
    p.add_argument("--config", metavar="FILE", help="robot description (TOML file, or 'fivebar'/'single_link'; "
                                                    "default: the packaged 5-bar)")
    p.add_argument("--seed", type=int, default=0, help="seed of the strain-gauge noise (integer >= 0, default 0)")
    p.add_argument("--tpdo-delay-us", type=float, default=0.0, metavar="N",
                   help="hold the TPDOs N us after each SYNC (default 0)")
    p.add_argument("--fault", action="append", metavar="SPEC", default=None,
                   help="inject a fault, KIND[:key=value]... (repeatable); kinds: " + ", ".join(KINDS)
                        + "; times on the run clock (s), e.g. heartbeat-stop:node=2:at=1.5")
    p.add_argument("--late-rpdo-limit", type=int, default=None, metavar="N",
                   help="late synchronous RPDOs in a row after which an enabled drive faults with EMCY 0x8250 "
                        "(0 = never; default: the simulator's, 10)")
    p.add_argument("--results", metavar="FILE", default=None,
                   help="when stopped, write the plant's results as JSON: injected faults, RPDO arrival times "
                        "after SYNC (us), counters, the final true state")
    p.add_argument("--cpus", metavar="LIST", default=None,
                   help="pin the simulator to these CPUs (comma-separated numbers, e.g. 0 or 0,2)")
    p.add_argument("--config-record", metavar="FILE", default=None, help=argparse.SUPPRESS)
    p.add_argument("--realtime", action="store_true",
                   help="SCHED_FIFO (priority 70) for the simulator's threads where permitted, so that it answers "
                        "SYNC at once on a loaded machine")
    return p


def run(args: argparse.Namespace) -> int:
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

    from ..plant.simulator import PlantSimulator

    where = cmdbus.command_bus(args)
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)          # before any thread: they all inherit it
        except OSError as e:
            raise UserError(f"--cpus {args.cpus}: {e.strerror}") from None
    bus = open_bus(args.interface, args.channel, args.bitrate)
    resolved = f"{where.interface} {where.channel}"
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    sim = None
    try:
        limit = {} if args.late_rpdo_limit is None else {"late_rpdo_limit": args.late_rpdo_limit}
        sim = PlantSimulator(bus, cfg, seed=args.seed, tpdo_delay_us=args.tpdo_delay_us, faults=faults, **limit)
        sim.start()
        ids = ", ".join(str(d.id) for d in sim.drives)
        armed = f"; faults: {', '.join(map(str, faults))}" if faults else ""
        if args.realtime:
            from ..realtime import realtime_threads

            armed += f"; {realtime_threads()}"
        print(f"{PROG}: ready: {cfg.name} ({cfg.kind}), drives {ids}, gauge {sim.gauge.id} on "
              f"{resolved}; seed {args.seed}{armed}", file=sys.stderr, flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        if sim is not None:
            sim.stop()
        bus.shutdown()
        for s, h in previous.items():
            signal.signal(s, h)
    t = sim.truth()
    if args.results:
        _write_results(args.results, sim, t)
    for inj in sim.injected():
        node = "" if inj["node"] is None else f" node {inj['node']}"
        print(f"{PROG}: fault: t={inj['t']:.4f}s {inj['kind']}{node}: {inj['detail']}", file=sys.stderr, flush=True)
    print(f"{PROG}: stopped: t={t.t:.3f}s {sim.counters().summary()}", file=sys.stderr, flush=True)
    return 0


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
    from ..runrecord import config_from_record

    try:
        data = json.loads(open(path, encoding="utf-8").read())
    except (OSError, ValueError) as e:
        raise UserError(f"--config-record {path}: cannot read a robot description: {e}") from None
    return config_from_record(data, path)


def _write_results(path: str, sim, t) -> None:
    """The plant's results as JSON (what a session reads of a plant process)."""
    out = {"injected": sim.injected(), "rpdo_arrivals_us": sim.rpdo_arrivals_us(),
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
