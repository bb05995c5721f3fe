"""Option values checked as argparse reads them: a bad one is refused at once, in one line naming the option.

The same rules hold again where the values are used (:class:`~fivebar_hil.runners.session.SessionOptions`
checks them for callers of the library); these give the command line its answer before anything is imported.
"""
from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def number(option: str, lo: float | None = None, hi: float | None = None, *, unit: str = "",
           open_lo: bool = True, what: str = "a number") -> Callable[[str], float]:
    """A float in (lo, hi] (``open_lo``) or [lo, hi]; the message names ``option`` (``what`` it must be)."""
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            v = math.nan
        bad = not math.isfinite(v) or (lo is not None and (v <= lo if open_lo else v < lo)) or \
            (hi is not None and v > hi)
        if bad:
            left = "(" if open_lo else "["
            span = f" in {left}{lo:g}, {hi:g}]" if lo is not None and hi is not None else \
                (f" {'>' if open_lo else '>='} {lo:g}" if lo is not None else "")
            of = f" of {unit}" if unit else ""
            raise argparse.ArgumentTypeError(f"{option} {text}: must be {what}{of}{span}")
        return v
    return parse


def whole(option: str, lo: int, hi: int | None = None, what: str = "") -> Callable[[str], int]:
    """An integer in [lo, hi] (no upper bound without ``hi``); the message names ``option``."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            v = None
        if v is None or v < lo or (hi is not None and v > hi):
            span = f" in [{lo}, {hi}]" if hi is not None else f" >= {lo}"
            raise argparse.ArgumentTypeError(f"{option} {text}: must be {what or 'an integer'}{span}")
        return v
    return parse


def add_torque_limit(p: argparse.ArgumentParser) -> None:
    """``--torque-limit FRACTION`` (0-1, default 1), shared by the commands that power the drives (run, timing)."""
    p.add_argument("--torque-limit",
                   type=number("--torque-limit", 0, 1, what="the fraction of each drive's limit"),
                   default=1.0, metavar="FRACTION",
                   help="cut every drive's torque limit (0x6072) to this fraction of the configured one, for a first "
                        "power-on: the drives enforce it, the controller and the checks use it (default 1)")
