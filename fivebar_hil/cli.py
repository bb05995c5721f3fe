"""The ``fivebar-hil`` command line.

Each sub-command lives in ``fivebar_hil/commands/<name>.py`` and provides
``add_parser(subparsers)`` (which registers its arguments) and
``run(args) -> int`` (the exit status).  User mistakes raise
:class:`~fivebar_hil.errors.UserError` (an
:class:`~controllers.errors.InputError`) or :class:`~fivebar_hil.config.ConfigError`
and are printed here as one line, with exit status 2.
"""
from __future__ import annotations

import argparse
import importlib
import sys
from typing import NoReturn

from . import __version__
from .errors import INPUT_ERRORS

#: sub-command name -> module implementing it
COMMANDS = {
    "modes": "fivebar_hil.commands.modes",
    "busload": "fivebar_hil.commands.busload",
    "plant": "fivebar_hil.commands.plant",
    "run": "fivebar_hil.commands.run",
    "timing": "fivebar_hil.commands.timing",
    "check": "fivebar_hil.commands.check",
    "identify": "fivebar_hil.commands.identify",
    "replay": "fivebar_hil.commands.replay",
    "sweep": "fivebar_hil.commands.sweep",
}


class _Parser(argparse.ArgumentParser):
    """argparse that reports errors as one line naming the program and sub-command."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="fivebar-hil", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"fivebar-hil {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for name, modname in COMMANDS.items():
        mod = importlib.import_module(modname)
        p = mod.add_parser(sub)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    #: the command line as given (for the run's summary)
    args.argv = ["fivebar-hil", *(sys.argv[1:] if argv is None else argv)]
    from .blas import one_blas_thread

    try:
        with one_blas_thread():              # the harness's matrices are tiny: spinning BLAS threads only cost
            return int(args._run(args) or 0)
    except INPUT_ERRORS as e:
        print(f"fivebar-hil {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"fivebar-hil {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
