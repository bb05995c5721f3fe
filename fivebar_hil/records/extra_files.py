"""The files a run directory holds for other tools, written from its records after the run.

* ``bus.dbc`` (:mod:`.bus_dbc`): the bus's CAN database, from ``run.json``'s description and PDO layout;
* ``cycles.mf4`` (:mod:`.cycles_mdf`): ``cycles.csv`` and ``can.log`` as ASAM MDF 4;
* ``run.mcap`` (:mod:`.run_mcap`): the cycles' signals and the frames for Foxglove.

:func:`write_extra_files` writes the ones asked for from ``cycles.csv``, ``can.log`` and ``run.json``
(``fivebar-hil export RUN_DIR`` does it for any run directory; a run has it done by a process of its
own, :mod:`fivebar_hil.runners.extra_files`).  A file that cannot be written is a warning, never an
error of the run: its records are safe.
"""
from __future__ import annotations

import sys
from pathlib import Path

from fivebar_hil.errors import UserError

#: the formats, in the order they are written, and their files (roles as summary.json names them)
FORMATS = ("dbc", "mf4", "mcap")
FILES = {"dbc": "bus.dbc", "mf4": "cycles.mf4", "mcap": "run.mcap"}


def parse_formats(text: str, option: str = "--formats") -> tuple[str, ...]:
    """``dbc,mf4,mcap`` (any of them, comma-separated; ``none`` for none) as a tuple in :data:`FORMATS`' order."""
    words = [w.strip().lower() for w in text.split(",") if w.strip()]
    if words == ["none"]:
        return ()
    bad = [w for w in words if w not in FORMATS]
    if bad or not words:
        raise UserError(f"{option} {text!r}: a comma-separated list of {', '.join(FORMATS)} (or none)")
    return tuple(f for f in FORMATS if f in words)


def _dbc(run_dir: Path, record: dict | None) -> Path:
    from fivebar_hil.records.bus_dbc import write_dbc
    from fivebar_hil.records.runrecord import config_from_record

    if record is None:
        raise ValueError("no run.json (the bus's description and PDO layout)")
    cfg = config_from_record(record["config"], str(run_dir / "run.json"))
    return write_dbc(run_dir / FILES["dbc"], cfg, record.get("layout"))


def _open_writers(run_dir: Path, formats: tuple[str, ...], record: dict | None, frames: Path | None,
                  for_writing: bool) -> dict:
    """The MDF and MCAP writers asked for (a writer that cannot start: a warning, the other goes on)."""
    writers: dict = {}
    for fmt in formats:
        try:
            if fmt == "mf4":
                from fivebar_hil.records.cycles_mdf import MdfWriter, start_time

                dbc = run_dir / FILES["dbc"]
                writers[fmt] = MdfWriter(run_dir / FILES[fmt], start_time(frames, run_dir / "cycles.csv"),
                                         dbc if dbc.is_file() else None, for_writing=for_writing)
            elif fmt == "mcap":
                from fivebar_hil.records.run_mcap import McapWriter

                writers[fmt] = McapWriter(run_dir / FILES[fmt], record=record,
                                          attachments={n: run_dir / n for n in ("run.json", FILES["dbc"])})
        except Exception as e:  # noqa: BLE001
            _warn(run_dir / FILES[fmt], e)
    return writers


def _warn(target: Path, e: BaseException) -> None:
    text = " ".join(str(e).split())
    print(f"warning: {target.name} not written: {type(e).__name__}: {text}", file=sys.stderr)


def write_extra_files(run_dir: Path, formats: tuple[str, ...] = FORMATS, *, for_writing: bool = False) \
        -> dict[str, str]:
    """Write ``formats``' files into ``run_dir``; returns the files written by format (a failure: a warning).

    ``cycles.csv`` and ``can.log`` are read once, block by block, for both ``cycles.mf4`` and ``run.mcap``;
    ``for_writing``: this process only writes (asammdf's import without what reading needs,
    :func:`~fivebar_hil.records.cycles_mdf.import_asammdf`)."""
    from fivebar_hil.records.canlog import frame_blocks
    from fivebar_hil.records.run_mcap import interleave, record_of
    from fivebar_hil.records.runlog import cycle_blocks

    run_dir = Path(run_dir)
    cycles, can_log = run_dir / "cycles.csv", run_dir / "can.log"
    if not cycles.is_file():
        raise UserError(f"{run_dir}: no cycles.csv (is this a run directory?)")
    record = record_of(run_dir)
    frames = can_log if can_log.is_file() else None
    done: dict[str, str] = {}
    if "dbc" in formats:
        try:
            _dbc(run_dir, record)
            done["dbc"] = str(run_dir / FILES["dbc"])
        except Exception as e:  # noqa: BLE001 - the run's records are safe; a viewer's file is not worth more
            _warn(run_dir / FILES["dbc"], e)
    writers = _open_writers(run_dir, formats, record, frames, for_writing)
    blocks = interleave(cycle_blocks(cycles), frame_blocks(frames) if frames is not None else iter(()))
    for kind, item in blocks:
        for fmt, w in list(writers.items()):
            try:
                if kind == "cycles":
                    w.cycles(*item)
                else:
                    w.frames(item)
            except Exception as e:  # noqa: BLE001
                _warn(run_dir / FILES[fmt], e)
                del writers[fmt]
    for fmt, w in writers.items():
        try:
            w.close()
            done[fmt] = str(run_dir / FILES[fmt])
        except Exception as e:  # noqa: BLE001
            _warn(run_dir / FILES[fmt], e)
    return {f: done[f] for f in FORMATS if f in done}


def prepare(formats: tuple[str, ...] = FORMATS) -> None:
    """Import what the writers of ``formats`` need (a run's writer does it while the run goes on)."""
    if "dbc" in formats:
        from fivebar_hil.records import bus_dbc  # noqa: F401
    if "mf4" in formats:
        from fivebar_hil.records.cycles_mdf import import_asammdf

        import_asammdf(for_writing=True)
    if "mcap" in formats:
        import foxglove  # noqa: F401

        from fivebar_hil.records import run_mcap  # noqa: F401


def main(argv: list[str] | None = None) -> int:
    """A run's writer of its extra files (``python -m fivebar_hil.records.extra_files``): the imports first, then
    the run directory from standard input (its end without one: nothing written), the files, one JSON line
    ``{"files": {...}}`` on standard output."""
    import argparse
    import json

    p = argparse.ArgumentParser(prog="python -m fivebar_hil.records.extra_files")
    p.add_argument("--formats", default=",".join(FORMATS))
    formats = parse_formats(p.parse_args(argv).formats)
    prepare(formats)
    line = sys.stdin.readline().strip()
    if not line:                        # the run ended without records, or is gone
        return 0
    try:
        done = write_extra_files(Path(line), formats, for_writing=True)
    except UserError as e:
        print(f"warning: the run's extra files: {e}", file=sys.stderr)
        return 1
    print(json.dumps({"files": done}), flush=True)
    return 0 if len(done) == len(formats) else 1


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
