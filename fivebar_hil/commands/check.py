"""``fivebar-hil check``: a read-only pre-flight of the bus before anything can apply torque.

For every device of the robot description (the drives of ``[[drives]]`` and the
gauge of ``[gauge]``) it reads over SDO, and only reads (SDO uploads, and the
SDO abort a client sends after a timeout: no SDO download, no NMT command, no
PDO, no SYNC, no heartbeat; the nodes stay in the NMT state they are in and no
drive is enabled):

* device type 0x1000 (CiA 402 for a drive, 401 for the gauge);
* identity 0x1018 (vendor ID, product code, revision, serial), against
  ``vendor_id`` / ``product_code`` where the description sets them;
* drives: supported drive modes 0x6502 (bit 9: cyclic synchronous torque),
  motor rated torque 0x6076 against ``rated_torque`` (the torque scaling
  depends on it), and where the EDS has them the position encoder resolution
  0x608F and the gear ratio 0x6091 against ``encoder_increments`` and
  ``gear_ratio``;
* the PDO mapping found, against the layout the description asks for: with
  ``mapping = "verify"`` the drive's own mapping must be that layout (PDO numbers,
  COB-IDs, transmission types, mapped objects); with ``"write"`` the start-up
  writes the layout, so the device must have those PDOs and enough mapping
  entries, and a different mapping found is only noted;
* producer heartbeat 0x1017 and sync window 0x1007 (written by the start-up:
  noted when they differ), and the NMT state of the node's next heartbeat
  (listened to: a node whose 0x1017 promises heartbeats but sends none is a
  problem);

and the worst-case bus load of the layout at the configured rate and bitrate
(``-b`` / python-can's configuration, else ``[bus] bitrate``).

Output: a table, or with ``--json`` one object ``{"ok", "nodes": [{"node",
"role", "ok", "problems": [...], ...}], "busload": {...}}``.  Each problem is
one line naming the node, the object, what was expected and what was found.
Exit status: 0 everything matches, 1 something does not, 2 bad input or no bus.
"""
from __future__ import annotations

import argparse
import json
import logging
import time
from typing import TYPE_CHECKING, Any

from fivebar_hil.commands import bus as cmdbus
from fivebar_hil.commands import values
from fivebar_hil.errors import UserError

if TYPE_CHECKING:
    from fivebar_hil.config import RobotConfig

PROG = "fivebar-hil check"


def configure(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options of ``fivebar-hil check`` on its parser ``p``."""
    p.description = ("A read-only pre-flight of the bus (SDO uploads only: no NMT command, no SDO "
                                  "download, no PDO): per node device type, identity, CST support, rated torque "
                                  "and scaling, PDO mapping against the configured layout, heartbeat, sync "
                                  "window; and the bus load. Exit status 0: everything matches; 1: something "
                                  "does not (one line per problem); 2: bad input or no bus.")
    cmdbus.add_arguments(p)
    p.add_argument("--config", default=None, help="robot description (TOML file, or 'fivebar' / 'single_link')")
    p.add_argument("--rate", type=values.number("--rate", 0, 10000, unit="Hz"),
                   default=None, help="loop = SYNC rate in Hz (default: the config's)")
    p.add_argument("--sdo-timeout", type=float, default=0.5, metavar="S",
                   help="how long to wait for each SDO answer (s, default 0.5)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument("--verbose", action="store_true",
                   help="every note (what differs from the description but the start-up sets anyway, objects "
                        "the device lacks that are only checked where present); default: a count per node")
    return p


def run(args: argparse.Namespace) -> int:
    from drivers.network import open_network
    from fivebar_hil.analysis.busload import check_rate
    from fivebar_hil.analysis.preflight import run_check
    from fivebar_hil.config import load_config
    from fivebar_hil.runners.session import with_rate

    if not (args.sdo_timeout > 0 and args.sdo_timeout <= 10):
        raise UserError(f"--sdo-timeout {args.sdo_timeout:g}: must be in (0, 10] s")
    cfg = with_rate(load_config(args.config), args.rate)
    bus_choice = cmdbus.command_bus(args)
    report = check_rate(cfg, bitrate=bus_choice.bitrate)
    busload = report.as_dict()
    bus = cmdbus.open_command_bus(bus_choice)
    network = open_network(bus)
    t0 = time.monotonic()
    quiet = logging.getLogger("canopen")
    level, quiet.level = quiet.level, logging.CRITICAL    # its SDO aborts are said here, node by node
    try:
        nodes = run_check(network, cfg, args.sdo_timeout)
    finally:
        quiet.setLevel(level)
        network.disconnect()
    if all(n.get("device_type") is None for n in nodes):
        raise UserError(f"no device answered on {bus_choice.describe()} (nodes "
                        f"{', '.join(str(n['node']) for n in nodes)}): is the bus up, its bitrate right, are the "
                        "devices powered?")
    ok = all(n["ok"] for n in nodes) and report.fits
    if args.json:
        print(json.dumps({"ok": ok, "nodes": nodes, "busload": busload, "files": {}}))   # it writes no file
    else:
        _print_table(cfg, bus_choice, nodes, report, time.monotonic() - t0, args.verbose)
    return 0 if ok else 1


def _print_table(cfg: RobotConfig, bus_choice: cmdbus.CommandBus, nodes: list[dict[str, Any]], report,
                 seconds: float, verbose: bool = False) -> None:
    print(f"check of {cfg.name} ({cfg.source}) on {bus_choice.describe()}: read only, {seconds:.2f} s")
    print(f"{'node':>4}  {'role':<8} {'device type':<11} {'vendor':<10} {'product':<10} {'revision':<10} "
          f"{'serial':>10}  {'CST':<3} {'rated mN*m':>10}  {'mapping':<7} verdict")
    for n in nodes:
        ident = n.get("identity", {})
        rated = n.get("rated_torque_mnm", {}).get("found")
        cst = n.get("cst_supported")
        print(f"{n['node']:>4}  {n['role']:<8} {n.get('device_type') or '?':<11} {ident.get('vendor_id') or '?':<10} "
              f"{ident.get('product_code') or '?':<10} {ident.get('revision') or '-':<10} "
              f"{ident.get('serial') if ident.get('serial') is not None else '-':>10}  "
              f"{'-' if cst is None else 'yes' if cst else 'NO':<3} {'-' if rated is None else rated:>10}  "
              f"{n.get('mapping', {}).get('mode', '-'):<7} {'ok' if n['ok'] else 'PROBLEM'}")
    problems = [p for n in nodes for p in n["problems"]]
    if verbose:
        notes = [f"node {n['node']} ({n['role']}): {x}" for n in nodes for x in n["notes"]]
    else:
        notes = [f"node {n['node']} ({n['role']}): {len(n['notes'])} note(s): what differs from the description "
                 "that the start-up sets anyway, or objects only checked where the device has them (--verbose lists "
                 "them)" for n in nodes if n["notes"]]
    print(f"bus load: {report.load_worst * 100:.1f} % worst case at {report.rate_hz:g} Hz and "
          f"{report.bitrate} bit/s (budget {report.budget * 100:g} %): {'fits' if report.fits else 'OVER BUDGET'}")
    for x in notes:
        print(f"  note: {x}")
    for p in problems:
        print(f"problem: {p}")
    if not report.fits:
        print(f"problem: bus load {report.load_worst * 100:.1f} % over the {report.budget * 100:g} % budget")
    count = len(problems) + (not report.fits)
    print(f"verdict: {'everything matches' if not count else f'{count} problem(s)'}")
