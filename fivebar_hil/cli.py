"""The ``fivebar-hil`` command line.

Each sub-command lives in ``fivebar_hil/commands/<name>.py`` and provides
``configure(parser)`` (its description and options) and ``run(args) -> int``
(the exit status); it is imported only when it is the command given.  User mistakes raise
:class:`~fivebar_hil.errors.UserError` (an
:class:`~controllers.errors.InputError`) or :class:`~fivebar_hil.config.ConfigError`
and are printed here as one line, with exit status 2.
"""
from __future__ import annotations

import argparse
import importlib
import re
import sys
from typing import NoReturn

from fivebar_hil import __version__
from fivebar_hil.errors import INPUT_ERRORS

#: sub-command name -> (module implementing it, its one-line help): only the module of the command given is
#: imported, so the help and the refusal of a bad option come at once
COMMANDS: dict[str, tuple[str, str]] = {
    "modes": ("fivebar_hil.commands.modes",
             'natural frequencies of the single flexible link vs hub inertia (paper Fig. 6)'),
    "busload": ("fivebar_hil.commands.busload", 'worst-case CAN bus load of the control cycle'),
    "plant": ("fivebar_hil.commands.plant",
             'run the simulated robot (CiA 402 drives + strain-gauge node) on a CAN bus'),
    "run": ("fivebar_hil.commands.run", 'run the closed loop (embedded plant by default)'),
    "timing": ("fivebar_hil.commands.timing", 'measure loop timing against its deadlines'),
    "check": ("fivebar_hil.commands.check",
             "read-only pre-flight of the bus: identity, modes, scaling, PDO mapping, heartbeat, sync window, "
             "bus load"),
    "identify": ("fivebar_hil.commands.identify",
                "identify the flexible link's modes and EI from a run (trajectory chirp)"),
    "replay": ("fivebar_hil.commands.replay", "replay a controller on a run's recorded feedback (can.log)"),
    "sweep": ("fivebar_hil.commands.sweep", 'closed-loop simulations over plant parameters (process pool or Dask)'),
    "dbc": ("fivebar_hil.commands.dbc", "the CAN database (DBC) of the bus: PDO signals in SI, SYNC, NMT, EMCY, "
                                        "heartbeats"),
    "export": ("fivebar_hil.commands.export",
               "a run directory's files for other tools: bus.dbc, cycles.mf4 (asammdf), run.mcap (Foxglove)"),
}


class _Parser(argparse.ArgumentParser):
    """argparse that reports errors as one line naming the program and sub-command."""

    def error(self, message: str) -> NoReturn:
        # a value refused by its type (fivebar_hil.commands.values) names its option itself
        message = re.sub(r"^argument (?:-\w, )?(--[\w-]+): (\1 )", r"\2", message)
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The command line's parser, with the options of ``command`` (its module imported); the other commands are
    only named, with their help."""
    parser = _Parser(prog="fivebar-hil", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"fivebar-hil {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for name, (modname, text) in COMMANDS.items():
        p = sub.add_parser(name, help=text, add_help=name == command)
        if name == command:
            mod = importlib.import_module(modname)
            mod.configure(p)
            p.set_defaults(_run=mod.run)
            _plain(p)
    return parser


def _plain(p: argparse.ArgumentParser) -> None:
    """The help as plain text: the docstrings' reST roles and literals (``x``, :func:`x`) without their marks."""
    def plain(text: str | None) -> str | None:
        if text is None:
            return None
        return re.sub(r":[a-z]+:`~?([^`]+)`", r"\1", text).replace("``", "").replace("`", "")

    p.description = plain(p.description)
    for a in p._actions:
        a.help = plain(a.help)


def _command_of(argv: list[str]) -> str | None:
    """The sub-command named on the command line (its first word that is one), None without one."""
    return next((a for a in argv if a in COMMANDS), None)


def main(argv: list[str] | None = None) -> int:
    words = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(_command_of(words))
    try:
        args = parser.parse_args(words)
    except SystemExit as e:                  # --help, --version, a refused option: argparse has said so
        return e.code if isinstance(e.code, int) else 2
    # run and timing say so themselves (or are refused beside a real-time run); a run's own plant process is its
    if args.command not in ("run", "timing") and getattr(args, "lifeline", None) is None:
        from fivebar_hil.machine.sharing import note_realtime_run

        note_realtime_run()
    #: the command line as given (for the run's summary)
    args.argv = ["fivebar-hil", *words]
    from fivebar_hil.machine.blas import one_blas_thread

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
