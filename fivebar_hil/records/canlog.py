"""``can.log`` read back in blocks of frames as arrays, for the files written from it after a run.

The run log writes python-can's candump log format (``CanutilsLogWriter``): one frame a line,
``(<epoch s>) <channel> <ID>#<data> <T|R>`` -- three hex digits for an 11-bit identifier, eight
for a 29-bit one (an error frame: the CAN_ERR_FLAG 0x20000000 set, no direction), ``R`` as the
data of a remote frame, ``##<flags><data>`` for CAN FD.  :func:`frame_blocks` reads it in
blocks of at most ``block`` frames (the memory of a long run's files stays bounded); a line it
cannot read is skipped and counted (``FrameBlock.skipped``).
"""
from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: frames of a block
BLOCK_FRAMES = 65536
#: the error flag of a candump identifier (linux/can.h)
CAN_ERR_FLAG = 0x20000000


@dataclass
class FrameBlock:
    """Frames of ``can.log`` as arrays (one entry a frame, in the file's order).

    ``t``: timestamp (s since 1970); ``can_id``: arbitration id (the error flag removed);
    ``extended``, ``remote``, ``error``, ``fd``; ``rx``: received (``R``) rather than sent
    (``T``); ``dlc``: data length in bytes; ``data``: the bytes, zero-padded to 64;
    ``skipped``: lines of the block that were not a frame.
    """

    t: np.ndarray
    can_id: np.ndarray
    extended: np.ndarray
    remote: np.ndarray
    error: np.ndarray
    fd: np.ndarray
    rx: np.ndarray
    dlc: np.ndarray
    data: np.ndarray
    skipped: int = 0

    def __len__(self) -> int:
        return len(self.t)


def _parse(line: str) -> tuple | None:
    """One line as (t, id, extended, remote, error, fd, rx, data bytes), None when it is not a frame."""
    parts = line.split()
    if len(parts) < 3 or not parts[0].startswith("(") or "#" not in parts[2]:
        return None
    try:
        t = float(parts[0][1:-1])
        ident, _, payload = parts[2].partition("#")
        can_id = int(ident, 16)
        fd = payload.startswith("#")
        if fd:
            payload = payload[2:]          # the flags' nibble
        remote = payload.startswith("R")
        data = b"" if remote else bytes.fromhex(payload)
    except ValueError:
        return None
    error = bool(can_id & CAN_ERR_FLAG) and len(ident) == 8
    rx = len(parts) > 3 and parts[3] == "R"
    return t, can_id & 0x1FFFFFFF, len(ident) == 8, remote, error, fd, rx, data


def _block(rows: list[tuple], skipped: int) -> FrameBlock:
    n = len(rows)
    data = np.zeros((n, 64), dtype=np.uint8)
    dlc = np.zeros(n, dtype=np.uint8)
    for i, r in enumerate(rows):
        d = r[7]
        if d:
            data[i, :len(d)] = np.frombuffer(d, dtype=np.uint8)
            dlc[i] = len(d)
    cols = list(zip(*rows, strict=True)) if rows else [()] * 8
    return FrameBlock(np.array(cols[0], dtype=float), np.array(cols[1], dtype=np.uint32),
                      np.array(cols[2], dtype=bool), np.array(cols[3], dtype=bool), np.array(cols[4], dtype=bool),
                      np.array(cols[5], dtype=bool), np.array(cols[6], dtype=bool), dlc, data, skipped)


def frame_blocks(path: Path, block: int = BLOCK_FRAMES) -> Iterator[FrameBlock]:
    """The frames of the candump log ``path`` in blocks of at most ``block`` frames."""
    rows: list[tuple] = []
    skipped = 0
    with open(path, encoding="ascii", errors="replace") as f:
        for line in f:
            r = _parse(line)
            if r is None:
                skipped += bool(line.strip())
                continue
            rows.append(r)
            if len(rows) >= block:
                yield _block(rows, skipped)
                rows, skipped = [], 0
    if rows or skipped:
        yield _block(rows, skipped)


def first_timestamp(path: Path) -> float | None:
    """The timestamp of the first frame of ``path`` (s since 1970), None without one."""
    with open(path, encoding="ascii", errors="replace") as f:
        for line in f:
            r = _parse(line)
            if r is not None:
                return float(r[0])
    return None
