"""``cycles.mf4``: ``cycles.csv`` and the bus as an ASAM MDF 4.10 measurement file, written with asammdf.

* channel group ``cycles`` (acquisition name ``fivebar-hil``): one channel per column of ``cycles.csv``,
  with its unit and meaning (:mod:`fivebar_hil.records.columns`), float64, empty cells NaN; its time
  channel is the SYNC's wall-clock time (``t_epoch``) relative to the file's start time;
* the frames of ``can.log`` as MDF bus logging (ASAM MDF 4 bus logging, as python-can's MF4 writer
  and CAN loggers write it): channel group ``CAN_DataFrame`` (and ``CAN_RemoteFrame``,
  ``CAN_ErrorFrame`` when the log has such frames) with the ``CAN_DataFrame.ID``, ``.IDE``, ``.DLC``,
  ``.DataLength``, ``.DataBytes``, ``.Dir`` (0 received, 1 sent by the master) channels, ``bus.dbc``
  attached, so ``MDF.extract_bus_logging({"CAN": [("bus.dbc", 0)]})`` decodes the signals inside asammdf
  (and CANape or the like with the DBC).

Both groups have one time base: the header's start time is the first frame's ``can.log`` timestamp
(to the microsecond), a time ``t`` of either group is the instant ``start + t`` on the wall clock.
The file is written in blocks (bounded memory whatever the run's length).
"""
from __future__ import annotations

import datetime
import hashlib
import math
import sys
import types
from pathlib import Path
from typing import Any

import numpy as np

from fivebar_hil.records.canlog import FrameBlock, first_timestamp, frame_blocks
from fivebar_hil.records.columns import column
from fivebar_hil.records.runlog import cycle_blocks

#: the file's name in a run directory
MDF_FILE = "cycles.mf4"

_BUS = {
    "CAN_DataFrame": ["BusChannel:u1", "ID:<u4", "IDE:u1", "DLC:u1", "DataLength:u1", "DataBytes:(64,)u1",
                      "Dir:u1", "EDL:u1", "BRS:u1", "ESI:u1"],
    "CAN_RemoteFrame": ["BusChannel:u1", "ID:<u4", "IDE:u1", "DLC:u1", "DataLength:u1", "Dir:u1"],
    "CAN_ErrorFrame": ["BusChannel:u1", "ID:<u4", "IDE:u1", "DLC:u1", "DataLength:u1", "DataBytes:(64,)u1",
                       "Dir:u1", "EDL:u1", "BRS:u1", "ESI:u1"],
}


def _dtype(name: str) -> np.dtype:
    return np.dtype([(f"{name}.{f.split(':')[0]}", f.split(":")[1]) for f in _BUS[name]])


def _stub(name: str, **attrs: Any) -> types.ModuleType:
    m = types.ModuleType(name, "a stand-in while asammdf imports for writing (fivebar_hil.records.cycles_mdf)")
    m.__dict__.update(attrs)
    m.__path__ = []  # a package: its submodules resolve
    return m


def _stand_ins() -> dict[str, types.ModuleType | None]:
    """What asammdf's import takes of pandas and canmatrix (class names only: writing uses neither), and sympy
    as absent (asammdf's import of it is optional)."""
    def cls(name: str) -> type:
        return type(name, (), {})

    cm = _stub("canmatrix", CanMatrix=cls("CanMatrix"), Frame=cls("Frame"), Signal=cls("Signal"))
    cmm = _stub("canmatrix.canmatrix", CanMatrix=cm.CanMatrix, matrix_class=cls("matrix_class"))
    fmt = _stub("canmatrix.formats")
    cm.canmatrix, cm.formats = cmm, fmt          # type: ignore[attr-defined]
    pd = _stub("pandas", DataFrame=cls("DataFrame"), Series=cls("Series"), Index=cls("Index"))
    return {"pandas": pd, "canmatrix": cm, "canmatrix.canmatrix": cmm, "canmatrix.formats": fmt, "sympy": None}


def import_asammdf(for_writing: bool = False) -> Any:
    """asammdf; ``for_writing`` (a process that only writes MDF files): imported in 0.1 s instead of about 0.8.

    asammdf imports pandas, canmatrix and sympy at its own import, for reading into data frames, decoding bus
    logging and algebraic conversions; writing channels and bus-logging records uses none of them.  So in a
    writer's process (``fivebar_hil.records.extra_files``'s main, ``fivebar-hil export``), where none of them is
    imported yet, asammdf is imported with stand-ins for them, which are then removed again (a later import of
    pandas gets pandas; asammdf's reading and bus-logging functions are not for that process).  Should that
    import fail (another asammdf), asammdf is imported as usual.  Otherwise sympy alone is left out (its import
    is optional for asammdf: 0.5 s)."""
    if "asammdf" in sys.modules:
        return sys.modules["asammdf"]
    heavy = ("pandas", "canmatrix", "sympy")
    stand_ins = _stand_ins() if for_writing and not any(h in sys.modules for h in heavy) else \
        ({} if "sympy" in sys.modules else {"sympy": None})
    sys.modules.update(stand_ins)                # type: ignore[arg-type]
    try:
        import asammdf
    except Exception:  # noqa: BLE001 - the stand-ins did not do: asammdf as usual
        for k in [k for k in sys.modules if k == "asammdf" or k.startswith("asammdf.")]:
            del sys.modules[k]
        for k in stand_ins:
            sys.modules.pop(k, None)
        import asammdf
    finally:
        for k, m in stand_ins.items():
            if sys.modules.get(k, 0) is m:
                del sys.modules[k]
    return asammdf


def _records(b: FrameBlock, name: str, mask: np.ndarray) -> np.ndarray:
    """The frames of ``b`` where ``mask`` as the records of bus-logging group ``name``."""
    rec = np.zeros(int(mask.sum()), dtype=_dtype(name))
    rec[f"{name}.ID"] = b.can_id[mask]
    rec[f"{name}.IDE"] = b.extended[mask]
    rec[f"{name}.DLC"] = b.dlc[mask]
    rec[f"{name}.DataLength"] = b.dlc[mask]
    rec[f"{name}.Dir"] = ~b.rx[mask]
    if name != "CAN_RemoteFrame":
        rec[f"{name}.DataBytes"] = b.data[mask]
    return rec


class _Writer:
    """Appends blocks to an MDF: the first block of a group creates it, the next ones extend it."""

    def __init__(self, mdf: Any, asammdf: Any):
        self.mdf = mdf
        self.asammdf = asammdf
        self.groups: dict[str, int] = {}
        self.samples: dict[str, int] = {}

    def add(self, group: str, t: np.ndarray, signals: list[tuple[str, np.ndarray, str, str]], comment: str,
            signal_kw: dict | None = None, source: Any = None) -> None:
        """Samples at times ``t`` (s) of ``signals`` (name, values, unit, comment) to ``group`` (``comment``,
        ``source``: the group's; ``signal_kw``: for each new signal)."""
        if group in self.groups:
            self.mdf.extend(self.groups[group], [(t, None)] + [(v, None) for _, v, _, _ in signals])
        else:
            sigs = [self.asammdf.Signal(samples=v, timestamps=t, name=n, unit=u, comment=c, **(signal_kw or {}))
                    for n, v, u, c in signals]
            self.mdf.append(sigs, acq_name=group, acq_source=source, comment=comment)
            self.groups[group] = len(self.mdf.groups) - 1
        self.samples[group] = self.samples.get(group, 0) + len(t)


def _bus_source(asammdf: Any) -> Any:
    from asammdf.blocks.v4_blocks import SourceInformation
    from asammdf.blocks.v4_constants import BUS_TYPE_CAN, SOURCE_BUS

    return SourceInformation(source_type=SOURCE_BUS, bus_type=BUS_TYPE_CAN)


def start_time(can_log: Path | None, cycles: Path) -> float:
    """The file's start (s since 1970, whole microseconds): the first frame, else the first cycle's SYNC."""
    t = first_timestamp(can_log) if can_log is not None and Path(can_log).is_file() else None
    if t is None:
        for header, block in cycle_blocks(cycles, rows=1):
            if "t_epoch" in header and len(block) and math.isfinite(block[0, header.index("t_epoch")]):
                t = float(block[0, header.index("t_epoch")])
            break
    return math.floor((t or 0.0) * 1e6) / 1e6


class MdfWriter:
    """``cycles.mf4`` written block by block: :meth:`cycles` and :meth:`frames` in any order, then :meth:`close`.

    ``start``: the file's start time (s since 1970, :func:`start_time`); ``dbc``: the CAN database attached to
    the bus-logging groups."""

    def __init__(self, path: Path, start: float, dbc: Path | None = None, *, for_writing: bool = False):
        self.path = Path(path)
        self.asammdf = asammdf = import_asammdf(for_writing)
        self.start = start
        self.mdf = asammdf.MDF(version="4.10")
        self.mdf.header.start_time = datetime.datetime.fromtimestamp(start, datetime.timezone.utc)
        self.mdf.header.comment = "fivebar-hil run: cycles.csv and can.log"
        self._w = _Writer(self.mdf, asammdf)
        self._bus: dict = {"source": _bus_source(asammdf)}
        if dbc is not None and Path(dbc).is_file():
            data = Path(dbc).read_bytes()
            self._bus["attachment"] = (data, Path(dbc).name, hashlib.md5(data).digest())

    def cycles(self, header: list[str], block: np.ndarray) -> None:
        """Rows of cycles.csv (``header``'s columns) to the ``cycles`` group."""
        if "t_epoch" not in header:
            raise ValueError("cycles.csv has no t_epoch column")
        t = block[:, header.index("t_epoch")] - self.start
        keep = np.isfinite(t)
        sigs = [(c, np.ascontiguousarray(block[keep, i]), column(c).unit, column(c).comment)
                for i, c in enumerate(header)]
        self._w.add("cycles", t[keep], sigs, "cycles.csv: one sample a control cycle, at its SYNC")

    def frames(self, b: FrameBlock) -> None:
        """A block of can.log's frames to the bus-logging groups."""
        t = b.t - self.start
        for name, mask in (("CAN_DataFrame", ~b.remote & ~b.error), ("CAN_RemoteFrame", b.remote),
                           ("CAN_ErrorFrame", b.error)):
            if mask.any():
                self._w.add(name, t[mask], [(name, _records(b, name, mask), "", "")],
                            f"can.log: {name} (MDF bus logging)", signal_kw=self._bus, source=self._bus["source"])

    def close(self) -> dict[str, int]:
        """Save the file (deflate-compressed); the samples written per channel group."""
        tmp = self.path.with_name(self.path.name + ".part.mf4")
        self.mdf.save(tmp, overwrite=True, compression=1)
        self.mdf.close()
        tmp.replace(self.path)
        return dict(self._w.samples)


def write_mdf(path: Path, cycles: Path, can_log: Path | None = None, dbc: Path | None = None) -> dict[str, int]:
    """Write ``cycles.mf4`` at ``path`` from ``cycles`` and ``can_log``; returns the samples per channel group."""
    w = MdfWriter(path, start_time(can_log, cycles), dbc)
    for header, block in cycle_blocks(Path(cycles)):
        w.cycles(header, block)
    if can_log is not None and Path(can_log).is_file():
        for b in frame_blocks(Path(can_log)):
            w.frames(b)
    return w.close()
