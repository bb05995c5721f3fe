"""``run.mcap``: the run for Foxglove (and every MCAP reader), written with foxglove-sdk after the run.

One message per cycle on each topic of :mod:`fivebar_hil.records.foxglove_topics` (``/joints``,
``/tip``, ``/torques``, ``/timing``, ``/drives``: JSON with a JSON schema) and one on ``/can`` per
frame of ``can.log``, in time order, log times on the wall clock (the SYNC's ``t_epoch`` for a
cycle, the frame's ``can.log`` timestamp for a frame, ns since 1970).  The file also holds
``run.json`` and ``bus.dbc`` as attachments (where they exist) and a ``run`` metadata record
(description, rate, controller, trajectory).  Chunks are zstd-compressed.
"""
from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from fivebar_hil.records.canlog import FrameBlock, frame_blocks
from fivebar_hil.records.foxglove_topics import CAN_TOPIC, Topics, can_message, can_schema
from fivebar_hil.records.runlog import cycle_blocks

#: the file's name in a run directory
MCAP_FILE = "run.mcap"


def _run_metadata(record: dict | None) -> dict[str, str]:
    if not record:
        return {}
    cfg = record.get("config") or {}
    keys = {"config": cfg.get("name"), "rate_hz": record.get("rate_hz"), "controller": record.get("controller"),
            "trajectory": record.get("trajectory"), "seed": record.get("seed"), "embedded": record.get("embedded"),
            "loop_start_sync": record.get("loop_start_sync")}
    return {k: str(v) for k, v in keys.items() if v is not None}


class McapWriter:
    """``run.mcap`` written block by block: :meth:`cycles` and :meth:`frames` (each in time order), then
    :meth:`close`.  Rows wait until the frames of their time have come (or :meth:`close`), so the file's
    messages are in time order when the blocks are given as :func:`interleave` gives them."""

    def __init__(self, path: Path, *, record: dict | None = None, attachments: dict[str, Path] | None = None):
        import foxglove
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        self.path = Path(path)
        self._tmp = self.path.with_name(self.path.name + ".part")
        self._fox = foxglove
        self.ctx = foxglove.Context()
        opts = MCAPWriteOptions(compression=MCAPCompression.Zstd, compression_threads=0)
        self.writer = foxglove.open_mcap(self._tmp, allow_overwrite=True, context=self.ctx, writer_options=opts)
        self.record = record
        self.attachments = dict(attachments or {})
        self.counts: dict[str, int] = {}
        self._channels: dict[str, Any] = {}
        self._topics: Topics | None = None
        self._rows: list[list[float]] = []         # waiting rows and their log times (ns)
        self._ns: list[int] = []

    def _channel(self, topic: str, schema: Callable[[], dict]):
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = self._fox.Channel(topic, schema=schema(), context=self.ctx)
            self.counts[topic] = 0
        return ch

    def cycles(self, header: list[str], block: np.ndarray) -> None:
        """Rows of cycles.csv (``header``'s columns); written with the frames of their time."""
        if self._topics is None:
            self._topics = Topics(header)
        topics = self._topics
        for row in block.tolist():
            ns = topics.log_time_ns(row)
            if ns is not None:
                self._rows.append(row)
                self._ns.append(ns)

    def _log_rows(self, rows: list[list[float]], stamps: list[int]) -> None:
        """Each topic's message of each of ``rows`` (log times ``stamps``, ns)."""
        topics = self._topics
        if topics is None or not rows:
            return
        chans = [self._channel(t.name, t.schema) for t in topics.topics]
        for row, ns in zip(rows, stamps, strict=True):
            for ch, (_, payload) in zip(chans, topics.messages(row), strict=True):
                ch.log(payload, log_time=ns)
        for t in topics.topics:
            self.counts[t.name] += len(rows)

    def frames(self, b: FrameBlock) -> None:
        """A block of can.log's frames, merged in time with the waiting rows (a row after the frames of its
        microsecond: its SYNC first)."""
        if not len(b):
            return
        ch = self._channel(CAN_TOPIC, can_schema)
        ns = (b.t * 1e9).round().astype("int64")
        n_rows = int(np.searchsorted(np.asarray(self._ns, dtype="int64"), ns[-1], side="right"))
        rows, row_ns = self._rows[:n_rows], self._ns[:n_rows]
        del self._rows[:n_rows], self._ns[:n_rows]
        ids, ext, rtr, err, rx, dlc = (a.tolist() for a in (b.can_id, b.extended, b.remote, b.error, b.rx, b.dlc))
        stamps, data = ns.tolist(), b.data
        k = 0
        for i, t in enumerate(stamps):
            if k < n_rows and row_ns[k] < t:
                j = k
                while j < n_rows and row_ns[j] < t:
                    j += 1
                self._log_rows(rows[k:j], row_ns[k:j])
                k = j
            ch.log(can_message(ids[i], ext[i], rtr[i], err[i], rx[i], data[i, :dlc[i]].tobytes()), log_time=t)
        self._log_rows(rows[k:], row_ns[k:])
        self.counts[CAN_TOPIC] += len(b)

    def close(self) -> dict[str, int]:
        """The rows still waiting, the metadata and attachments; the file closed.  Messages per topic."""
        try:
            self._log_rows(self._rows, self._ns)
            self._rows, self._ns = [], []
            meta = _run_metadata(self.record)
            if meta:
                self.writer.write_metadata("run", meta)
            for name, file in self.attachments.items():
                file = Path(file)
                if file.is_file():
                    when = int(file.stat().st_mtime_ns)
                    self.writer.attach(log_time=when, create_time=when, name=name,
                                       media_type="application/json" if name.endswith(".json") else "text/plain",
                                       data=file.read_bytes())
        finally:
            self.writer.close()
        self._tmp.replace(self.path)
        return dict(self.counts)


def interleave(cycles: Iterable[tuple[list[str], np.ndarray]], frames: Iterable[FrameBlock]) \
        -> Iterator[tuple[str, Any]]:
    """The blocks of both files in the order a :class:`McapWriter` writes in time order: ``("cycles", (header,
    block))`` and ``("frames", block)``, the rows of a time before the frames of that time."""
    last = -math.inf
    cyc = iter(cycles)
    for fb in frames:
        while len(fb) and last < fb.t[-1]:
            nxt = next(cyc, None)
            if nxt is None:
                last = math.inf
                break
            header, block = nxt
            if "t_epoch" in header and len(block):
                last = float(np.nanmax(block[:, header.index("t_epoch")]))
            yield "cycles", nxt
        yield "frames", fb
    for rest in cyc:
        yield "cycles", rest


def write_mcap(path: Path, cycles: Path, can_log: Path | None, *, record: dict | None = None,
               attachments: dict[str, Path] | None = None) -> dict[str, int]:
    """Write ``run.mcap`` at ``path`` from ``cycles`` (cycles.csv) and ``can_log``; returns messages per topic.

    ``record``: run.json's content (metadata); ``attachments``: name -> file stored in the MCAP."""
    w = McapWriter(path, record=record, attachments=attachments)
    frames = frame_blocks(Path(can_log)) if can_log is not None and Path(can_log).is_file() else iter(())
    for kind, item in interleave(cycle_blocks(Path(cycles)), frames):
        if kind == "cycles":
            w.cycles(*item)
        else:
            w.frames(item)
    return w.close()


def record_of(run_dir: Path) -> dict | None:
    """``run.json`` of ``run_dir`` as a dict, None when there is none or it does not read."""
    try:
        return json.loads((Path(run_dir) / "run.json").read_text())
    except (OSError, ValueError):
        return None
