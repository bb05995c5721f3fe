"""The Foxglove topics of a run: its cycles' signals as JSON messages, shared by ``run.mcap`` and the live view.

A row of ``cycles.csv`` (or of the plant's live state) becomes one JSON message per topic, each
with a JSON schema (``jsonschema`` encoding: Foxglove, Lichtblick and PlotJuggler plot any
numeric field, ``/joints.q[0]``); arrays are indexed by joint (0 = joint 1), a value that does
not exist is ``null``:

* ``/joints`` (``fivebar_hil.Joints``): ``q``, ``qd`` (measured), ``q_ref``, ``error`` (q - q_ref),
  ``q_true``, ``qd_true`` (the plant's), rad and rad/s;
* ``/tip`` (``fivebar_hil.Tip``): ``tip_est``, ``tip_true`` (m), ``strain``, ``strain_true`` (m/m);
* ``/torques`` (``fivebar_hil.Torques``): ``tau`` (commanded), ``tau_actual``, ``tau_plant`` (N*m);
* ``/timing`` (``fivebar_hil.Timing``): the cycle's latencies (us), ``miss``, ``held``;
* ``/drives`` (``fivebar_hil.Drives``): ``statusword`` and the CiA 402 ``state`` of each drive;
* ``/can`` (``fivebar_hil.CanFrame``, ``run.mcap`` only): every frame of ``can.log``.

Every message has ``t`` (s, the loop clock) and ``cycle``; its log time is the SYNC's wall-clock time
(``t_epoch``, ns), the time base of ``can.log``.  A topic has the fields whose columns the rows have
(the plant's live view: the true state only).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from drivers.cia402_states import decode_statusword
from fivebar_hil.records.columns import Column, column, joint_of, per_joint

#: topic -> (schema title, [(field, column pattern)]); a pattern with {j} is an array over the joints
TOPICS: dict[str, tuple[str, list[tuple[str, str]]]] = {
    "/joints": ("fivebar_hil.Joints", [("q", "q{j}"), ("qd", "qd{j}"), ("q_ref", "q{j}_ref"), ("q_true", "q{j}_true"),
                                       ("qd_true", "qd{j}_true")]),
    "/tip": ("fivebar_hil.Tip", [("tip_est", "tip_est"), ("tip_true", "tip_true"), ("strain", "strain"),
                                 ("strain_true", "strain_true")]),
    "/torques": ("fivebar_hil.Torques", [("tau", "tau{j}"), ("tau_actual", "tau{j}_actual"),
                                         ("tau_plant", "tau{j}_plant")]),
    "/timing": ("fivebar_hil.Timing", [("sync_lateness_us", "sync_lateness_us"),
                                       ("feedback_latency_us", "feedback_latency_us"), ("compute_us", "compute_us"),
                                       ("command_latency_us", "command_latency_us"), ("miss", "miss"),
                                       ("held", "held")]),
    "/drives": ("fivebar_hil.Drives", [("statusword", "statusword{j}")]),
}
#: the raw CAN frames' topic (run.mcap)
CAN_TOPIC = "/can"
_NUMBER = {"type": ["number", "null"]}


def number(v: float) -> str:
    """A float as a JSON number; NaN and infinities (no JSON number) as null."""
    return repr(v) if v - v == 0 else "null"


def integer(v: float) -> str:
    """A whole number (a float holding one) as a JSON integer; NaN as null."""
    return str(int(v)) if v - v == 0 else "null"


#: columns that hold whole numbers (written as JSON integers)
_WHOLE = {"miss", "held", "statusword{j}"}


@dataclass
class _Field:
    name: str
    index: int | list[int]         # one column, or one per joint
    description: str
    whole: bool = False

    @property
    def indexes(self) -> list[int]:
        return [self.index] if isinstance(self.index, int) else list(self.index)

    def template(self) -> str:
        if isinstance(self.index, int):
            return f'"{self.name}":%s'
        return f'"{self.name}":[' + ",".join(["%s"] * len(self.index)) + "]"


@dataclass
class Topic:
    """One topic: its name, schema and fields (columns of the rows).

    A message is one ``%`` of a template made once: the row's values picked, each formatted as a JSON
    number, integer or string (a few microseconds a message)."""

    name: str
    title: str
    fields: list[_Field]
    error: tuple[list[int], list[int]] | None = None        # /joints: q and q_ref, for q - q_ref
    states: list[int] | None = None                          # /drives: the statuswords, for their states

    def __post_init__(self) -> None:
        self.compile()

    def compile(self) -> None:
        """The message's template and what fills it (after a change of ``error`` or ``states``)."""
        parts = ['"t":%s', '"cycle":%s'] + [f.template() for f in self.fields]
        picks: list[tuple[int, object]] = []
        for f in self.fields:
            picks += [(i, integer if f.whole else number) for i in f.indexes]
        if self.error is not None:
            parts.append('"error":[' + ",".join(["%s"] * len(self.error[0])) + "]")
        if self.states is not None:
            parts.append('"state":[' + ",".join(["%s"] * len(self.states)) + "]")
        self._template = "{" + ",".join(parts) + "}"
        self._picks = picks

    def schema(self) -> dict:
        props: dict = {"t": {"type": "number", "description": "loop clock (s)"},
                       "cycle": {"type": "integer", "description": "cycle index, from 0"}}
        for f in self.fields:
            kind = {"type": ["integer", "null"]} if f.whole else _NUMBER
            props[f.name] = kind | {"description": f.description} if isinstance(f.index, int) else \
                {"type": "array", "items": kind, "description": f.description + " (index 0: joint 1)"}
        if self.error is not None:
            props["error"] = {"type": "array", "items": _NUMBER, "description": "q - q_ref (rad)"}
        if self.states is not None:
            props["state"] = {"type": "array", "items": {"type": ["string", "null"]},
                              "description": "CiA 402 power state of each drive's statusword"}
        return {"type": "object", "title": self.title, "properties": props}

    def message(self, row: Sequence[float], t: str, cycle: str) -> bytes:
        values = [t, cycle] + [fmt(row[i]) for i, fmt in self._picks]  # type: ignore[operator]
        if self.error is not None:
            q, r = self.error
            values += [number(row[a] - row[b]) for a, b in zip(q, r, strict=True)]
        if self.states is not None:
            values += [_state(row[i]) for i in self.states]
        return (self._template % tuple(values)).encode()


def _state(sw: float) -> str:
    return "null" if not math.isfinite(sw) else f'"{decode_statusword(int(sw)).value}"'


def _field(name: str, pattern: str, index: dict[str, int]) -> _Field | None:
    """A topic's field from the columns matching ``pattern`` (None when the rows have none of them)."""
    if "{j}" not in pattern:
        return _Field(name, index[pattern], _described(column(pattern)), pattern in _WHOLE) \
            if pattern in index else None
    cols = []
    for c in index:
        m = joint_of(c)
        if m is not None and m[0] == pattern:
            cols.append((m[1], c))
    if not cols:
        return None
    return _Field(name, [index[c] for _, c in sorted(cols)], _described(per_joint(pattern)), pattern in _WHOLE)


def _described(c: Column) -> str:
    return c.comment + (f" ({c.unit})" if c.unit else "")


class Topics:
    """The topics of rows with ``columns`` (cycles.csv's header, or the plant's live state's)."""

    def __init__(self, columns: Sequence[str]):
        self.columns = list(columns)
        index = {c: i for i, c in enumerate(self.columns)}
        self._t = index.get("t")
        self._cycle = index.get("cycle")
        self._epoch = index.get("t_epoch")
        self.topics: list[Topic] = []
        for name, (title, specs) in TOPICS.items():
            fields = [f for f in (_field(n, p, index) for n, p in specs) if f is not None]
            if not fields:
                continue
            topic = Topic(name, title, fields)
            by = {f.name: f for f in fields}
            if name == "/joints" and "q" in by and "q_ref" in by:
                topic.error = (by["q"].indexes, by["q_ref"].indexes)
            if name == "/drives":
                topic.states = by["statusword"].indexes
            topic.compile()
            self.topics.append(topic)

    def log_time_ns(self, row: Sequence[float]) -> int | None:
        """The row's log time: its SYNC's wall-clock time (ns since 1970), None without one."""
        if self._epoch is None or not math.isfinite(row[self._epoch]):
            return None
        return int(round(row[self._epoch] * 1e9))

    def messages(self, row: Sequence[float]) -> list[tuple[Topic, bytes]]:
        """Each topic's message for one row."""
        t = number(row[self._t]) if self._t is not None else "null"
        cycle = integer(row[self._cycle] if self._cycle is not None else math.nan)
        return [(topic, topic.message(row, t, cycle)) for topic in self.topics]


def can_schema() -> dict:
    """The JSON schema of a raw CAN frame message."""
    return {"type": "object", "title": "fivebar_hil.CanFrame", "properties": {
        "id": {"type": "integer", "description": "arbitration id"},
        "extended": {"type": "boolean", "description": "29-bit identifier"},
        "remote": {"type": "boolean", "description": "remote frame"},
        "error": {"type": "boolean", "description": "error frame"},
        "rx": {"type": "boolean", "description": "received by the master's bus handle (false: sent by it)"},
        "dlc": {"type": "integer", "description": "data length (bytes)"},
        "data": {"type": "array", "items": {"type": "integer"}, "description": "data bytes"},
        "hex": {"type": "string", "description": "data bytes as hex"}}}


_CAN = '{"id":%d,"extended":%s,"remote":%s,"error":%s,"rx":%s,"dlc":%d,"data":[%s],"hex":"%s"}'
_BOOL = ("false", "true")


def can_message(can_id: int, extended: bool, remote: bool, error: bool, rx: bool, data: bytes) -> bytes:
    """A raw CAN frame as a ``fivebar_hil.CanFrame`` message (JSON)."""
    return (_CAN % (can_id, _BOOL[extended], _BOOL[remote], _BOOL[error], _BOOL[rx], len(data),
                    ",".join(map(str, data)), data.hex().upper())).encode()
