"""Faults injected into the plant simulator: the ``--fault SPEC`` language and the injector.

A spec is ``KIND[:key=value]...``; numbers are decimal or ``0x`` hex, times are on the
run clock (s) and a fault given ``at=T`` starts at the first SYNC whose run time is
``>= T``.  ``at`` is required for the kinds that happen at a moment (:data:`TIME_BOUND`:
all but ``tpdo-drop``, ``tpdo-delay`` and ``babble``, which default to 0: the first SYNC).
The run clock of SYNC ``k`` (1-based) is
``(k - 1) * P``: the SYNCs processed before it times the cycle period ``P`` (0x1006),
i.e. the plant's mechanics time ``mechanics.t`` at that SYNC (the time of the state the
SYNC samples).  Nothing is injected before the first SYNC, so a master's start-up is
never disturbed.

======================  =======================================  ===========================================
kind                    keys (required; optional)                effect on the plant
======================  =======================================  ===========================================
``heartbeat-stop``      node; at, until                          the node's heartbeat producer stops (its
                                                                 other services go on); resumes at ``until``
``node-crash``          node; at, until                          the node goes silent and deaf: no heartbeat,
                                                                 TPDO, EMCY or SDO answer, every frame
                                                                 ignored; a drive's power stage is off (no
                                                                 torque).  At ``until`` it reboots (boot-up,
                                                                 PRE-OPERATIONAL, defaults), as after a
                                                                 watchdog reset
``tpdo-drop``           node, rate; at, until                    each TPDO of the node is dropped with
                                                                 probability ``rate`` (seeded)
``tpdo-delay``          node, us; at, until                      the node's TPDOs are sent ``us`` us after
                                                                 the SYNC was received
``emcy``                node, code; at                           a drive sends EMCY ``code`` and goes to
                                                                 FAULT with 0x603F = ``code``; the gauge
                                                                 sends the EMCY only
``fault-state``         node; at                                 a drive faults with the generic error
                                                                 0x1000 (FAULT, 0x603F, EMCY)
``encoder-glitch``      node; at, counts                         one cycle's position actual 0x6064 of a
                                                                 drive is off by ``counts`` increments
                                                                 (default 2**20), the next is right again
``strain-saturate``     -; at, until, node                       the gauge reads ADC full scale (positive)
``bus-error``           -; at, frames                            a burst of ``frames`` error frames
                                                                 (default 16) on the bus
``babble``              rate; at, until                          random data frames at ``rate`` Hz: random
                                                                 11-bit IDs, DLC and data, avoiding nothing
======================  =======================================  ===========================================

``until`` (> ``at``) ends the continuous faults (the first six rows but the one-shots
``emcy``, ``fault-state``, ``encoder-glitch`` and ``bus-error``).

Each kind is defined once, in :data:`KINDS`: its keys, whether it lasts, what it applies
to, whether it is time-bound (:attr:`KindDef.time_bound`: ``at=`` required), and what it
does when it starts, while it is active (the
TPDO routing, the sensor override, a thread of its own) and when it ends.  The random draws
(``tpdo-drop``, ``babble``) come from generators seeded with the plant's seed and the
fault's position in the list, so a run repeats; they leave the gauge noise's generator
alone.

The babbler and the error frames are another device on the bus: their frames go out on
the plant's bus handle and are also handed to the plant's own receiver, since a bus
handle does not receive what it sends itself -- so the simulated nodes see them as every
other node does, and a babbled frame that happens to be a valid command (an RPDO of the
right length on a drive's COB-ID, an NMT command, a SYNC) is obeyed: CAN has no sender
authentication.
"""
from __future__ import annotations

import logging
import math
import random
import re
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, replace
from enum import StrEnum
from typing import TYPE_CHECKING

import can

from drivers.objects import Obj, emcy_meaning
from fivebar_hil.errors import UserError

if TYPE_CHECKING:  # pragma: no cover - the spec language stays light to import (the CLI parses first)
    from fivebar_hil.config import RobotConfig
    from fivebar_hil.plant.drive import SimulatedDrive
    from fivebar_hil.plant.gauge import SimulatedGauge
    from fivebar_hil.plant.node import SimulatedNode

log = logging.getLogger(__name__)

__all__ = ["FaultSpec", "FaultInjector", "parse_fault", "parse_faults", "check_targets", "check_in_run", "KINDS",
           "KindDef", "PlantFaultKind", "Target", "TIME_BOUND", "GENERIC_ERROR", "GLITCH_COUNTS", "ERROR_BURST",
           "BABBLE_MAX_HZ"]

#: 0x603F / EMCY code of ``fault-state`` (CiA 301: generic error)
GENERIC_ERROR = 0x1000
#: default jump of ``encoder-glitch`` (increments)
GLITCH_COUNTS = 1 << 20
#: default number of error frames of ``bus-error``
ERROR_BURST = 16
#: highest ``babble`` rate: about what a 1 Mbit/s CAN bus carries (shortest frames, ~50 bit each)
BABBLE_MAX_HZ = 20_000.0
#: largest ``tpdo-delay`` (us)
MAX_DELAY_US = 1_000_000.0
#: largest ``bus-error`` burst
MAX_BURST = 1000
#: run-clock comparisons tolerate the rounding of summed periods (s)
_EPS = 1e-9
#: SocketCAN error-frame class and detail (linux/can/error.h): protocol violation, bus error, bit stuffing
_CAN_ERR_PROT, _CAN_ERR_BUSERROR, _CAN_ERR_PROT_STUFF = 0x08, 0x80, 0x04
_INT32 = 1 << 32


class PlantFaultKind(StrEnum):
    """The fault kinds of ``--fault`` (the values are the names in specs, JSON and logs)."""

    HEARTBEAT_STOP = "heartbeat-stop"
    NODE_CRASH = "node-crash"
    TPDO_DROP = "tpdo-drop"
    TPDO_DELAY = "tpdo-delay"
    EMCY = "emcy"
    FAULT_STATE = "fault-state"
    ENCODER_GLITCH = "encoder-glitch"
    STRAIN_SATURATE = "strain-saturate"
    BUS_ERROR = "bus-error"
    BABBLE = "babble"


class Target(StrEnum):
    """What a fault kind applies to."""

    NODE = "node"        #: any node of the robot (node= required)
    DRIVE = "drive"      #: a drive (node= required)
    GAUGE = "gauge"      #: the strain gauge (node= optional)
    BUS = "bus"          #: the bus itself (no node)


@dataclass(frozen=True)
class Param:
    """A kind's own key: ``integer`` (else real) values, ``valid(v)`` with ``rule`` saying what is allowed."""

    integer: bool
    valid: Callable[[float], bool]
    rule: str


Hook = Callable[["FaultInjector", "_Live"], str]


@dataclass(frozen=True)
class KindDef:
    """One fault kind, defined once.

    ``required`` / ``optional``: its keys (``until`` only for ``continuous`` kinds);
    ``target``: what it applies to; ``time_bound``: an event at a moment of the run
    (meant to be given ``at=``) rather than a condition that may hold from the first SYNC;
    ``params``: the rules of its own keys; ``defaults``: values of keys not given;
    ``seeded``: draws from a generator seeded with the plant's seed; ``effect``: one line
    for the docs.  Behaviour: ``begin`` / ``end`` (return the detail line of the
    injection log), ``route`` (this SYNC's TPDOs of its node -> (kept, delay in us or
    None)), ``after_sample`` (override a sampled value), ``thread`` (runs for the whole
    plant run, e.g. the babbler).
    """

    kind: PlantFaultKind
    required: tuple[str, ...]
    optional: tuple[str, ...]
    continuous: bool
    target: Target
    time_bound: bool
    effect: str
    begin: Hook
    end: Hook | None = None
    params: dict[str, Param] = field(default_factory=dict)
    defaults: dict[str, int] = field(default_factory=dict)
    seeded: bool = False
    route: Callable[[FaultInjector, _Live, list], tuple[list, float | None]] | None = None
    after_sample: Callable[[FaultInjector, _Live], None] | None = None
    thread: Callable[[FaultInjector, _Live], None] | None = None

    @property
    def keys(self) -> tuple[str, ...]:
        return self.required + self.optional


@dataclass(frozen=True)
class FaultSpec:
    """One fault of a run (parsed from ``--fault``; see the module docstring for the kinds).

    ``kind``: a :class:`PlantFaultKind` (its name as a string is taken too); ``node``: node
    ID it applies to (``None`` for the bus faults, and for ``strain-saturate`` until bound
    to the gauge by :func:`check_targets`); ``at`` / ``until``: run-clock start / end (s;
    ``until`` ``None`` = to the end of the run); ``rate``: drop probability (``tpdo-drop``, 0-1) or frames
    per second (``babble``, Hz); ``us``: TPDO hold after SYNC (``tpdo-delay``, us);
    ``code``: EMCY / 0x603F error code (``emcy``; ``fault-state``: 0x1000); ``counts``:
    position jump (``encoder-glitch``, increments); ``frames``: error frames in the burst
    (``bus-error``); ``text``: the spec as written.
    """

    kind: PlantFaultKind
    node: int | None = None
    at: float = 0.0
    until: float | None = None
    rate: float | None = None
    us: float | None = None
    code: int | None = None
    counts: int | None = None
    frames: int | None = None
    text: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.kind, PlantFaultKind):
            object.__setattr__(self, "kind", PlantFaultKind(self.kind))

    @property
    def definition(self) -> KindDef:
        return KINDS[self.kind]

    @property
    def continuous(self) -> bool:
        """True for the faults that last (from ``at`` to ``until``), False for the one-shots."""
        return KINDS[self.kind].continuous

    @property
    def time_bound(self) -> bool:
        """The kind is an event at a moment of the run (see :attr:`KindDef.time_bound`)."""
        return KINDS[self.kind].time_bound

    def __str__(self) -> str:
        return self.text or self.kind.value

    @property
    def target(self) -> int:
        """The node the fault acts on (set for every kind that has one: :func:`check_targets`)."""
        if self.node is None:
            raise ValueError(f"fault {self}: no node")
        return self.node


# --------------------------------------------------------------------------- what each kind does
def _node(inj: FaultInjector, lv: _Live) -> SimulatedNode:
    return inj._nodes[lv.spec.target]


def _heartbeat_stop(inj: FaultInjector, lv: _Live) -> str:
    _node(inj, lv).mute_heartbeat(True)
    return "heartbeat producer stopped"


def _heartbeat_resume(inj: FaultInjector, lv: _Live) -> str:
    _node(inj, lv).mute_heartbeat(False)
    return "heartbeat producer resumed"


def _crash(inj: FaultInjector, lv: _Live) -> str:
    _node(inj, lv).crash()
    return "node silent: no heartbeat, TPDO, EMCY or SDO answer; every frame ignored"


def _reboot(inj: FaultInjector, lv: _Live) -> str:
    _node(inj, lv).restart()
    return "node rebooted (boot-up, PRE-OPERATIONAL)"


def _drop_begin(inj: FaultInjector, lv: _Live) -> str:
    return f"each TPDO dropped with probability {lv.spec.rate:g}"


def _drop_end(inj: FaultInjector, lv: _Live) -> str:
    return f"ended: {lv.hit} of {lv.seen} TPDOs dropped"


def _drop_route(inj: FaultInjector, lv: _Live, frames: list) -> tuple[list, float | None]:
    assert lv.rng is not None and lv.spec.rate is not None
    kept = []
    for fr in frames:
        lv.seen += 1
        if lv.rng.random() < lv.spec.rate:
            lv.hit += 1
        else:
            kept.append(fr)
    return kept, None


def _delay_begin(inj: FaultInjector, lv: _Live) -> str:
    return f"TPDOs held {lv.spec.us:g} us after SYNC"


def _delay_route(inj: FaultInjector, lv: _Live, frames: list) -> tuple[list, float | None]:
    return frames, lv.spec.us


def _ended(inj: FaultInjector, lv: _Live) -> str:
    return "ended"


def _error(inj: FaultInjector, lv: _Live) -> str:
    """``emcy`` and ``fault-state``: a drive faults (or records a further error); the gauge sends the EMCY."""
    spec, node = lv.spec, _node(inj, lv)
    assert spec.code is not None
    sent = node.counters.emcys
    if isinstance(node, inj._drive_type) and node.in_fault:
        # a further error of a faulted drive: recorded in 0x603F (the last error) and signalled
        node.set_value(Obj.ERROR_CODE, 0, spec.code)
        node.error_register |= inj._err_generic
        node.emcy(spec.code)
        what = f"already in FAULT; 0x603F = 0x{spec.code:04X}"
    elif isinstance(node, inj._drive_type):
        node.fault(spec.code)
        what = f"FAULT with 0x603F = 0x{spec.code:04X}"
    else:
        node.emcy(spec.code)
        what = "EMCY only (not a drive)"
    if node.counters.emcys > sent:
        tx = "sent"
    else:
        tx = "not sent (node crashed)" if node.crashed else f"not sent (NMT {node.nmt_state_name})"
    return f"EMCY 0x{spec.code:04X} ({emcy_meaning(spec.code)}) {tx}; {what}"


def _glitch_begin(inj: FaultInjector, lv: _Live) -> str:
    return f"position actual off by {lv.spec.counts:+d} increments for one cycle"


def _glitch_sample(inj: FaultInjector, lv: _Live) -> None:
    if lv.fired_at != inj.syncs:           # a one-shot: only the SYNC it started on
        return
    drive = inj._drive(lv.spec)
    pos = drive.value(Obj.POSITION_ACTUAL)
    glitched = (pos + int(lv.spec.counts or 0) + (1 << 31)) % _INT32 - (1 << 31)   # int32 counter wraps
    drive.set_value(Obj.POSITION_ACTUAL, 0, glitched)


def _saturate_begin(inj: FaultInjector, lv: _Live) -> str:
    return f"ADC at full scale ({inj._gauge.sensor.scaling.count_max} counts)"


def _saturate_sample(inj: FaultInjector, lv: _Live) -> None:
    if lv.state == "active":
        g = inj._gauge
        g.set_value(*inj._counts_key, g.sensor.scaling.count_max)


def _bus_error(inj: FaultInjector, lv: _Live) -> str:
    spec = lv.spec
    sent = 0
    for _ in range(spec.frames or 0):
        msg = can.Message(is_error_frame=True, arbitration_id=_CAN_ERR_PROT | _CAN_ERR_BUSERROR,
                          is_extended_id=True, dlc=8, data=bytes([0, 0, _CAN_ERR_PROT_STUFF, 0, 0, 0, 0, 0]))
        sent += inj._send(msg)
        inj._receive(msg)
    return f"{sent} of {spec.frames} error frames sent"


def _babble_begin(inj: FaultInjector, lv: _Live) -> str:
    assert lv.on is not None
    lv.on.set()
    return f"random frames at {lv.spec.rate:g} Hz"


def _babble_end(inj: FaultInjector, lv: _Live) -> str:
    assert lv.on is not None
    lv.on.clear()
    return f"ended: {lv.seen} frames sent"


def _babbler(inj: FaultInjector, lv: _Live) -> None:
    """A babbling node: random frames at ``rate`` per second while the fault is active."""
    assert lv.rng is not None and lv.on is not None and lv.spec.rate is not None
    rng, rate = lv.rng, lv.spec.rate
    backlog_max = max(1, int(rate * 0.1))           # after a stall, catch up at most 100 ms of frames
    while not inj._stop.is_set():
        if not lv.on.wait(0.05):
            continue
        t0, sent = time.perf_counter(), 0
        while lv.on.is_set() and not inj._stop.is_set():
            due = int((time.perf_counter() - t0) * rate) + 1
            if due - sent > backlog_max:
                sent = due - backlog_max                # frames the babbler never got out
            while sent < due and lv.on.is_set():        # a backlog is not sent after the fault's end
                n = rng.randrange(9)
                msg = can.Message(arbitration_id=rng.randrange(0x800), is_extended_id=False,
                                  data=bytes(rng.randrange(256) for _ in range(n)), timestamp=time.time())
                inj._send(msg)
                inj._receive(msg)
                lv.seen += 1
                sent += 1
            wait = t0 + sent / rate - time.perf_counter()
            if wait > 0:
                time.sleep(wait)


_TIME = ("at", "until")
_CODE = Param(True, lambda v: 0x0001 <= v <= 0xFFFF, "must be an EMCY error code 0x0001-0xFFFF "
                                                      "(0x0000 is the error reset)")
K = PlantFaultKind

#: every fault kind, defined once (keys, duration, target, time-bound, behaviour)
KINDS: dict[PlantFaultKind, KindDef] = {d.kind: d for d in (
    KindDef(K.HEARTBEAT_STOP, ("node",), _TIME, True, Target.NODE, True,
            "the node's heartbeat producer stops (its other services go on); resumes at until",
            _heartbeat_stop, _heartbeat_resume),
    KindDef(K.NODE_CRASH, ("node",), _TIME, True, Target.NODE, True,
            "the node goes silent and deaf; at until it reboots", _crash, _reboot),
    KindDef(K.TPDO_DROP, ("node", "rate"), _TIME, True, Target.NODE, False,
            "each TPDO of the node is dropped with probability rate (seeded)", _drop_begin, _drop_end,
            params={"rate": Param(False, lambda v: 0.0 <= v <= 1.0, "must be a probability within [0, 1]")},
            seeded=True, route=_drop_route),
    KindDef(K.TPDO_DELAY, ("node", "us"), _TIME, True, Target.NODE, False,
            "the node's TPDOs are sent us after the SYNC was received", _delay_begin, _ended,
            params={"us": Param(False, lambda v: 0.0 < v <= MAX_DELAY_US,
                                f"must be > 0 and <= {MAX_DELAY_US:g} (us after SYNC)")},
            route=_delay_route),
    KindDef(K.EMCY, ("node", "code"), ("at",), False, Target.NODE, True,
            "a drive sends EMCY code and goes to FAULT with 0x603F = code; the gauge sends the EMCY only",
            _error, params={"code": _CODE}),
    KindDef(K.FAULT_STATE, ("node",), ("at",), False, Target.DRIVE, True,
            "a drive faults with the generic error 0x1000 (FAULT, 0x603F, EMCY)", _error,
            defaults={"code": GENERIC_ERROR}),
    KindDef(K.ENCODER_GLITCH, ("node",), ("at", "counts"), False, Target.DRIVE, True,
            "one cycle's position actual 0x6064 of a drive is off by counts increments", _glitch_begin,
            params={"counts": Param(True, lambda v: v != 0 and -(1 << 31) < v < (1 << 31),
                                    "must be a non-zero jump within +/-(2^31 - 1) (increments)")},
            defaults={"counts": GLITCH_COUNTS}, after_sample=_glitch_sample),
    KindDef(K.STRAIN_SATURATE, (), ("at", "until", "node"), True, Target.GAUGE, True,
            "the gauge reads ADC full scale (positive)", _saturate_begin, _ended,
            after_sample=_saturate_sample),
    KindDef(K.BUS_ERROR, (), ("at", "frames"), False, Target.BUS, True,
            "a burst of frames error frames on the bus", _bus_error,
            params={"frames": Param(True, lambda v: 1 <= v <= MAX_BURST,
                                    f"must be 1-{MAX_BURST} (error frames in the burst)")},
            defaults={"frames": ERROR_BURST}),
    KindDef(K.BABBLE, ("rate",), _TIME, True, Target.BUS, False,
            "random data frames at rate Hz: random 11-bit IDs, DLC and data", _babble_begin, _babble_end,
            params={"rate": Param(False, lambda v: 0.0 < v <= BABBLE_MAX_HZ,
                                  f"must be > 0 and <= {BABBLE_MAX_HZ:g} (frames/s)")},
            seeded=True, thread=_babbler),
)}
del K

#: the kinds that happen at a moment of the run: ``at=`` is required (no silent "at the first SYNC");
#: the others (a drop rate, a delay, a babbler) may run from the start
TIME_BOUND = tuple(k for k, d in KINDS.items() if d.time_bound)


# --------------------------------------------------------------------------- parsing
_HEX = re.compile(r"[+-]?0[xX][0-9a-fA-F]+\Z")
_DEC_INT = re.compile(r"[+-]?[0-9]+\Z")


def _fail(spec: str, why: str) -> UserError:
    return UserError(f"fault {spec!r}: {why}")


def _integer(spec: str, key: str, text: str) -> int:
    if _HEX.match(text):
        return int(text, 16)
    if _DEC_INT.match(text):
        return int(text, 10)
    raise _fail(spec, f"{key}={text}: must be an integer (decimal or 0x hex)")


def _real(spec: str, key: str, text: str) -> float:
    if _HEX.match(text):
        return float(int(text, 16))
    try:
        v = float(text)
    except ValueError:
        raise _fail(spec, f"{key}={text}: must be a number (decimal or 0x hex)") from None
    if not math.isfinite(v):
        raise _fail(spec, f"{key}={text}: must be a finite number")
    return v


def parse_fault(spec: str, cfg: RobotConfig | None = None) -> FaultSpec:
    """One ``--fault`` spec -> :class:`FaultSpec`; raises :class:`~fivebar_hil.errors.UserError` (one line).

    With ``cfg`` the node is also checked against the robot (:func:`check_targets`);
    without it only its range (1-127).
    """
    if not isinstance(spec, str):
        raise UserError(f"fault {spec!r}: must be a string KIND[:key=value]...")
    text = spec.strip()
    parts = [p.strip() for p in text.split(":")]
    kind_name = parts[0]
    kind = _fault_kind(spec, kind_name)
    raw = _fault_keys(spec, kind, kind_name, parts[1:])
    f: dict[str, object] = {"kind": kind.kind, "text": text, **_fault_values(spec, kind, raw)}
    for key, v in kind.defaults.items():
        f.setdefault(key, v)
    fault = FaultSpec(**f)  # type: ignore[arg-type]
    if cfg is not None:
        fault = check_targets(fault, cfg)
    if kind.time_bound and "at" not in raw:
        raise _fail(spec, f"missing at=: {kind_name} happens at a time of the run (s, run clock), e.g. "
                          f"{text}:at=1.5")
    return fault


def _fault_kind(spec: str, kind_name: str) -> KindDef:
    """The definition of fault kind ``kind_name`` (the spec's first part); UserError for none or an unknown one."""
    kinds = ", ".join(KINDS)
    if not kind_name:
        raise _fail(spec, f"no fault kind; kinds: {kinds}")
    try:
        return KINDS[PlantFaultKind(kind_name)]
    except ValueError:
        raise _fail(spec, f"unknown kind {kind_name!r}; kinds: {kinds}") from None


def _fault_keys(spec: str, kind: KindDef, kind_name: str, items: list[str]) -> dict[str, str]:
    """The spec's ``key=value`` parts (text) for a fault of ``kind``: each a key the kind takes, once; every
    required key present.  UserError (one line) otherwise."""
    allowed = kind.keys
    takes = f"{kind_name} takes {', '.join(allowed)}" if allowed else f"{kind_name} takes no keys"
    raw: dict[str, str] = {}
    for item in items:
        key, eq, value = item.partition("=")
        key, value = key.strip(), value.strip()
        if not eq or not key or not value:
            raise _fail(spec, f"{item!r} is not key=value")
        if key == "until" and not kind.continuous:
            cont = ", ".join(k for k, v in KINDS.items() if v.continuous)
            raise _fail(spec, f"until: {kind_name} is a one-shot fault (until applies to {cont})")
        if key not in allowed:
            raise _fail(spec, f"unknown key {key!r}; {takes}")
        if key in raw:
            raise _fail(spec, f"{key} given twice")
        raw[key] = value
    missing = [k for k in kind.required if k not in raw]
    if missing:
        raise _fail(spec, f"missing {', '.join(k + '=' for k in missing)}; {takes}")
    return raw


def _fault_values(spec: str, kind: KindDef, raw: dict[str, str]) -> dict[str, object]:
    """The values of the given keys, checked: ``node`` a node ID 1-127, ``at``/``until`` times >= 0 (s, run
    clock) with until after at, the kind's own parameters by their rules.  UserError (one line) otherwise."""
    f: dict[str, object] = {}
    if "node" in raw:
        node = _integer(spec, "node", raw["node"])
        if not 1 <= node <= 127:
            raise _fail(spec, f"node={raw['node']}: must be a CANopen node ID 1-127")
        f["node"] = node
    for key in _TIME:
        if key in raw:
            v = _real(spec, key, raw[key])
            if v < 0:
                raise _fail(spec, f"{key}={raw[key]}: must be a time >= 0 (s, run clock)")
            f[key] = v
    if "until" in f and f["until"] <= f.get("at", 0.0):  # type: ignore[operator]
        raise _fail(spec, f"until={raw['until']}: must be later than at={f.get('at', 0.0):g} (s)")
    for key, param in kind.params.items():
        if key not in raw:
            continue
        v = _integer(spec, key, raw[key]) if param.integer else _real(spec, key, raw[key])
        if not param.valid(v):
            raise _fail(spec, f"{key}={raw[key]}: {param.rule}")
        f[key] = v
    return f


def check_in_run(fault: FaultSpec, duration: float) -> None:
    """Refuse a fault whose start ``at`` is not within a run of ``duration`` s (it would never fire)."""
    if fault.at >= duration:
        raise _fail(str(fault), f"at={fault.at:g}: the run ends at {duration:g} s (run clock); "
                                              "the fault would never start")


def parse_faults(specs: Iterable[str] | None, cfg: RobotConfig | None = None) -> tuple[FaultSpec, ...]:
    """Every spec of a repeated ``--fault`` (``None``: none), in order; see :func:`parse_fault`."""
    return tuple(parse_fault(s, cfg) for s in (specs or ()))


def _robot_nodes(cfg: RobotConfig) -> tuple[list[int], int]:
    return [d.node_id for d in cfg.drives[:cfg.n_joints]], cfg.gauge.node_id


def check_targets(fault: FaultSpec, cfg: RobotConfig) -> FaultSpec:
    """The fault checked against the robot's nodes (``strain-saturate`` bound to the gauge); UserError if wrong."""
    drives, gauge = _robot_nodes(cfg)
    names = ", ".join(map(str, drives))
    nodes = f"drive{'s' if len(drives) > 1 else ''} {names}, strain gauge {gauge}"
    spec = str(fault)
    target = KINDS[fault.kind].target
    if target is Target.BUS:
        return fault
    if target is Target.GAUGE:
        if fault.node is None:
            return replace(fault, node=gauge)
        if fault.node != gauge:
            raise _fail(spec, f"node={fault.node}: {fault.kind} applies to the strain gauge, node {gauge} "
                              f"(nodes: {nodes})")
        return fault
    assert fault.node is not None
    if fault.node not in drives and fault.node != gauge:
        raise _fail(spec, f"node={fault.node}: not in the robot {cfg.name!r} (nodes: {nodes})")
    if target is Target.DRIVE and fault.node not in drives:
        raise _fail(spec, f"node={fault.node}: {fault.kind} needs a drive ({names}); node {gauge} is the "
                          f"strain gauge")
    return fault


# --------------------------------------------------------------------------- injection
@dataclass
class _Live:
    """The run-time state of one fault."""

    spec: FaultSpec
    index: int
    state: str = "pending"          # pending -> active -> ended (continuous) | done (one-shot)
    rng: random.Random | None = None
    seen: int = 0                   # tpdo-drop: TPDOs seen while active; babble: frames sent
    hit: int = 0                    # tpdo-drop: TPDOs dropped
    on: threading.Event | None = None
    fired_at: int = -1              # the SYNC (count) it started on

    @property
    def kind(self) -> KindDef:
        return KINDS[self.spec.kind]


class FaultInjector:
    """Applies a run's faults to the simulated nodes, SYNC by SYNC (what each kind does: :data:`KINDS`).

    The plant calls :meth:`at_sync` first thing on every SYNC with the SYNC's run time,
    :meth:`after_sample` once the sensors are sampled, :meth:`route` for each node's
    TPDOs, and :meth:`start` / :meth:`stop` with its own start and stop.  Everything but
    the kinds' own threads (the babbler) runs in the plant's SYNC handler, under the
    plant's lock.

    ``nodes``: the simulated nodes by ID; ``gauge``: the strain-gauge node; ``send``:
    puts one frame on the bus (False if the interface refused it); ``receive``: hands a
    frame to the plant's own receiver; ``seed``: seeds the random draws.
    """

    def __init__(self, faults: Sequence[FaultSpec], nodes: dict[int, SimulatedNode], gauge: SimulatedGauge,
                 send: Callable[[can.Message], bool], receive: Callable[[can.Message], None], seed: int = 0) -> None:
        from fivebar_hil.plant.drive import SimulatedDrive
        from fivebar_hil.plant.gauge import COUNTS
        from fivebar_hil.plant.node import ERR_GENERIC

        self._drive_type = SimulatedDrive
        self._err_generic = ERR_GENERIC
        self._counts_key = COUNTS
        self.faults = tuple(faults)
        self._nodes = nodes
        self._gauge = gauge
        self._send = send
        self._receive = receive
        self._live = [_Live(f, i) for i, f in enumerate(self.faults)]
        for lv in self._live:
            if lv.kind.seeded:
                lv.rng = random.Random(f"fivebar-hil fault {seed} {lv.index} {lv.spec.kind.value}")
            if lv.kind.thread is not None:
                lv.on = threading.Event()
        self._log: list[dict] = []
        self._log_lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        #: SYNCs seen (the one-shot sensor overrides act on the SYNC they start on only)
        self.syncs = 0

    @property
    def delays_us(self) -> set[float]:
        """The TPDO delays (us) the ``tpdo-delay`` faults may need (one sender each)."""
        return {f.us for f in self.faults if f.kind is PlantFaultKind.TPDO_DELAY and f.us is not None}

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Start the kinds' own threads (the babblers: idle until their fault starts)."""
        for lv in self._live:
            body = lv.kind.thread
            if body is not None:
                t = threading.Thread(target=body, args=(self, lv), name=f"plant-{lv.spec.kind.value}-{lv.index}",
                                     daemon=True)
                self._threads.append(t)
                t.start()

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2.0)

    def injected(self) -> list[dict]:
        """Each injection as it happened: ``{"kind", "node", "t", "detail"}`` (``t``: run clock, s)."""
        with self._log_lock:
            return [dict(e) for e in self._log]

    def _record(self, spec: FaultSpec, t: float, detail: str) -> None:
        with self._log_lock:
            self._log.append({"kind": spec.kind.value, "node": spec.node, "t": round(t, 9), "detail": detail})
        log.info("fault %s at t = %.4f s: %s", spec, t, detail)

    # ------------------------------------------------------------------ per SYNC
    def at_sync(self, t: float) -> None:
        """SYNC with run time ``t`` (s): start the faults due, end those past ``until``."""
        self.syncs += 1
        for lv in self._live:
            spec = lv.spec
            if lv.state == "pending" and t >= spec.at - _EPS:
                lv.state = "active" if spec.continuous else "done"
                lv.fired_at = self.syncs
                self._record(spec, t, lv.kind.begin(self, lv))
            if lv.state == "active" and spec.until is not None and t >= spec.until - _EPS:
                lv.state = "ended"
                end = lv.kind.end or _ended
                self._record(spec, t, end(self, lv))

    def after_sample(self) -> None:
        """The sensors were sampled for this SYNC: override what the faults change."""
        for lv in self._live:
            hook = lv.kind.after_sample
            if hook is not None and lv.state != "pending":
                hook(self, lv)

    def route(self, node_id: int, frames: list[tuple[int, bytes]]) -> tuple[list[tuple[int, bytes]], float | None]:
        """This SYNC's TPDOs of ``node_id`` after the faults: (frames to send, delay in us or None = as usual)."""
        delay = None
        for lv in self._live:
            hook = lv.kind.route
            if hook is None or lv.state != "active" or lv.spec.node != node_id:
                continue
            frames, d = hook(self, lv, frames)
            if d is not None:
                delay = d
        return frames, delay

    def _drive(self, spec: FaultSpec) -> SimulatedDrive:
        node = self._nodes[spec.target]
        assert isinstance(node, self._drive_type)
        return node
