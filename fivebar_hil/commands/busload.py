"""``fivebar-hil busload``: worst-case CAN bus load of the configured control cycle.

Exit status: 0 when the worst-case load fits the budget, 1 when it does not,
2 for bad input (config, arguments).
"""
from __future__ import annotations

import argparse
import json
import math
from typing import TYPE_CHECKING

from fivebar_hil.commands import values

if TYPE_CHECKING:
    from fivebar_hil.analysis.busload import BusLoadReport, FrameLoad

_WHEN = {
    "sync": "every cycle",
    "tpdo": "every cycle",
    "rpdo": "every cycle",
}


def configure(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options of ``fivebar-hil busload`` on its parser ``p``."""
    p.description = ("Count the bits of every frame of one control cycle (worst-case bit stuffing, 11-bit IDs) "
                     "and say whether the rate fits the bus-load budget. Exit status 0: fits; 1: over budget; "
                     "2: bad input.")
    p.add_argument("--config", metavar="FILE", default=None,
                   help="robot description (TOML file, or 'fivebar' / 'single_link'; default: fivebar)")
    p.add_argument("--rate", metavar="HZ", type=values.number("--rate", 0, 10000, unit="Hz"),
                   default=None, help="control (SYNC) rate in Hz (default: config)")
    p.add_argument("--bitrate", metavar="BPS", type=int, default=None, help="CAN bitrate in bit/s (default: config)")
    p.add_argument("--shared-rpdo", action=argparse.BooleanOptionalAction, default=None,
                   help="one RPDO shared by all drives, one torque slot each; controlword in an event-driven RPDO2 "
                        "(default: config)")
    p.add_argument("--tpdo-layout", choices=("compact", "classic"), default=None,
                   help="drive TPDOs: compact = position + velocity every SYNC, statusword event-driven; classic = "
                        "statusword + position + torque, then velocity, every SYNC (default: config)")
    p.add_argument("--budget", metavar="FRACTION", type=float, default=None,
                   help="worst-case load allowed, a fraction of the bitrate in (0, 1] (default: config, 0.7)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    return p


def _row(f: FrameLoad, bitrate: int, when: str) -> str:

    return (f"{f.name:<32} 0x{f.cob_id:03X} {f.dlc:>4} {f.bits_worst:>6} {f.bits_nominal:>8} "
            f"{f.wire_time(bitrate) * 1e6:>9.1f}  {when}")


def _us(seconds: float) -> str:
    """A duration in microseconds, to 0.1 us, without a trailing '.0'."""
    text = f"{seconds * 1e6:.1f}"
    return text[:-2] if text.endswith(".0") else text


def format_report(r: BusLoadReport) -> str:
    from fivebar_hil.analysis.busload import format_bitrate, over_budget_message, percent

    """The human-readable table, summary lines and verdict."""
    o = r.order
    layout = ("shared RPDO" if r.shared_rpdo else "per-drive RPDOs") + f", {r.tpdo_layout} TPDOs"
    lines = [f"bus load of {r.config}: {r.rate_hz:g} Hz at {format_bitrate(r.bitrate)}, {layout}, "
             f"budget {percent(r.budget)} (worst case: 11-bit IDs, worst bit stuffing, 3-bit interframe space)",
             "",
             f"{'frame':<32} {'COB-ID':<5} {'DLC':>4} {'worst':>6} {'nominal':>8} {'wire us':>9}  sent",
             "-" * 96]
    for f in r.frames:
        lines.append(_row(f, r.bitrate, _WHEN[f.group]))
    for f in r.events:
        lines.append(_row(f, r.bitrate, "on controlword changes only: not counted per cycle"))
    for f in r.heartbeats:
        period = f.frame.period_s or 1.0 / r.rate_hz            # a heartbeat always has its producer time
        per_cycle = f.bits_worst / period / r.rate_hz
        lines.append(_row(f, r.bitrate, f"every {period * 1e3:g} ms: averaged, {per_cycle:.2f} bits per cycle"))
    for f in r.status:
        spacing = f.frame.period_s or 1.0 / r.rate_hz
        per_cycle = f.bits_worst / spacing / r.rate_hz
        lines.append(_row(f, r.bitrate, f"on change, >= {spacing * 1e3:g} ms apart: averaged, "
                                        f"{per_cycle:.2f} bits per cycle"))
    lines.append("-" * 96)
    n = len(r.frames)
    lines.append(f"bits per cycle: {r.bits_per_cycle_worst} worst case, {r.bits_per_cycle_nominal} nominal "
                 f"({n} frames every cycle)")
    what = f"{len(r.heartbeats)} heartbeats" + (f" + {len(r.status)} statusword TPDOs" if r.status else "")
    lines.append(f"background: {what}, {r.background_bits_per_s_worst:g} bit/s worst case, "
                 f"{r.background_load * 100:.2f} % as an averaged load "
                 f"({r.background_bits_per_s_worst / r.rate_hz:.2f} bits per cycle)")
    lines.append(f"load at {r.rate_hz:g} Hz: {r.load_worst * 100:.1f} % worst case "
                 f"({r.load_cyclic_worst * 100:.1f} % cycle + {r.background_load * 100:.2f} % background), "
                 f"{r.load_nominal * 100:.1f} % nominal")
    lines.append(f"max rate: {math.floor(r.max_rate_hz)} Hz at 100 %, {math.floor(r.max_rate_hz_at_budget)} Hz "
                 f"at the {percent(r.budget)} budget (worst case)")
    lines.append(f"in-cycle order (period {_us(o.period_s)} us): SYNC + TPDOs {_us(o.sync_tpdo_s)} us, "
                 f"then the master computes, then RPDOs {_us(o.rpdo_s)} us before the next SYNC")
    if o.compute_s > 0:
        burst = (f"{_us(o.compute_with_heartbeats_s)} us" if o.compute_with_heartbeats_s > 0
                 else f"none, {_us(-o.compute_with_heartbeats_s)} us short,")
        lines.append(f"  left for the master's compute: {_us(o.compute_s)} us "
                     f"({burst} if every heartbeat falls into the same cycle)")
    else:
        lines.append(f"  no time left for the master's compute: the frames need {_us(-o.compute_s)} us more "
                     "than the period")
    if o.sync_window_s and o.sync_tpdo_s > o.sync_window_s:
        lines.append(f"  note: SYNC + TPDOs need up to {_us(o.sync_tpdo_s)} us, longer than the "
                     f"{_us(o.sync_window_s)} us sync window (0x1007)")
    if r.events:
        lines.append(f"  event-driven controlwords: {r.event_bits} bits more in a cycle where all "
                     f"{len(r.events)} change")
    if r.fits:
        lines.append(f"verdict: fits: {r.load_worst * 100:.1f} % worst case is within the "
                     f"{percent(r.budget)} budget")
    else:
        lines.append(f"verdict: over budget: {over_budget_message(r, force_hint=None)}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from fivebar_hil.analysis.busload import check_rate
    from fivebar_hil.config import load_config

    cfg = load_config(args.config)
    report = check_rate(cfg, rate_hz=args.rate, bitrate=args.bitrate, shared_rpdo=args.shared_rpdo,
                        budget=args.budget, tpdo_layout=args.tpdo_layout)
    if args.json:
        print(json.dumps({**report.as_dict(), "files": {}}, indent=2))      # it writes no file
    else:
        print(format_report(report))
    return 0 if report.fits else 1
