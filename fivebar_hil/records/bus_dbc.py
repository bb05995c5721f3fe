"""``bus.dbc``: a CAN database (DBC) of the run's bus, from the PDO layout the run used.

The database is built with cantools from a robot description and a PDO layout
(``run.json``'s ``layout``: the mapping read back from the devices, as the replay uses it;
without one, the layout the harness configures, :func:`~fivebar_hil.records.runrecord.default_layout`):

* every PDO is a message on its COB-ID (a PDO several drives share, the shared RPDO with a
  torque slot each, is one message with every drive's slots); every mapped object a signal
  ``node<N>_<object>`` (``node2_position_actual``, ``node4_strain``; an object the harness does
  not know: ``node<N>_obj_<index>_<sub>``), little-endian at its place in the frame, signed as
  mapped, scaled to SI by the drivers' own factors (:class:`drivers.units.JointScaling`,
  :class:`drivers.units.GaugeScaling`): rad, rad/s, N*m at the joint, strain (m/m); offsets are 0;
  the comment names the object (``0x6064:00``) and its device unit;
* NMT (0x000), SYNC (0x080, no data), each node's EMCY (0x080 + N: error code with the CiA 301/402
  meanings, error register, manufacturer bytes), heartbeat (0x700 + N, the master's too: NMT state),
  and SDO request/response (0x600 + N / 0x580 + N: command byte, index, sub-index, data).

``cantools decode bus.dbc < can.log`` (or :func:`cantools.database.load_file` and
``decode_message``) then gives the values of ``cycles.csv`` to the drivers' quantum.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cantools.database as cdb
from cantools.database.conversion import LinearConversion

from drivers.objects import (
    EMCY_BASE,
    EMCY_MEANINGS,
    HEARTBEAT_BASE,
    NMT_COB_ID,
    SDO_RX_BASE,
    SDO_TX_BASE,
    SYNC_COB_ID,
    MapEntry,
    Nmt,
    NmtState,
    Obj,
    PdoSpec,
)
from drivers.pdo_codec import is_dummy
from drivers.units import GaugeScaling, JointScaling
from fivebar_hil.config import RobotConfig
from fivebar_hil.devices import gauge_scaling, joint_scaling
from fivebar_hil.records.runrecord import default_layout, pdo_from_dict

#: the file's name in a run directory
DBC_FILE = "bus.dbc"
#: the master's node name in the database
MASTER = "master"


@dataclass(frozen=True)
class _Quantity:
    """How a mapped object reads in SI: its signal name, factor, unit and comment."""

    name: str
    factor: float
    unit: str
    comment: str


def _quantity(entry: MapEntry, scaling: JointScaling | GaugeScaling) -> _Quantity:
    """The SI reading of ``entry`` on a device with ``scaling`` (the drivers' factors; raw for other objects)."""
    key = (entry.index, entry.subindex)
    where = f"0x{entry.index:04X}:{entry.subindex:02X}"
    if isinstance(scaling, JointScaling):
        joint = {
            (Obj.STATUSWORD, 0): _Quantity("statusword", 1.0, "", f"{where} statusword (CiA 402), raw"),
            (Obj.CONTROLWORD, 0): _Quantity("controlword", 1.0, "", f"{where} controlword (CiA 402), raw"),
            (Obj.POSITION_ACTUAL, 0): _Quantity("position_actual", scaling.rad_per_increment, "rad",
                                                f"{where} position actual value: encoder increments as the "
                                                "joint angle"),
            (Obj.VELOCITY_ACTUAL, 0): _Quantity("velocity_actual", scaling.rad_s_per_velocity_unit, "rad/s",
                                                f"{where} velocity actual value as the joint speed"),
            (Obj.TORQUE_ACTUAL, 0): _Quantity("torque_actual", scaling.nm_per_permille, "N*m",
                                              f"{where} torque actual value: per mille of the rated torque as "
                                              "joint torque"),
            (Obj.TARGET_TORQUE, 0): _Quantity("target_torque", scaling.nm_per_permille, "N*m",
                                              f"{where} target torque: per mille of the rated torque as joint "
                                              "torque"),
        }
        if key in joint:
            return joint[key]
    elif key == (Obj.ANALOG_INPUT_16, 1):
        return _Quantity("strain", scaling.strain_per_count, "m/m",
                         f"{where} analogue input 1: the strain gauge's ADC counts as surface strain")
    return _Quantity(f"obj_{entry.index:04X}_{entry.subindex:02X}", 1.0, "", f"{where}, raw")


def _range(bits: int, signed: bool, factor: float) -> tuple[float, float]:
    lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else (0, (1 << bits) - 1)
    return (lo * factor, hi * factor) if factor >= 0 else (hi * factor, lo * factor)


def _signal(name: str, start_byte: int, entry: MapEntry, q: _Quantity, receivers: Sequence[str] = ()) -> cdb.Signal:
    lo, hi = _range(entry.bits, entry.signed, q.factor)
    return cdb.Signal(name, start_byte * 8, entry.bits, "little_endian", entry.signed,
                      conversion=LinearConversion(scale=q.factor, offset=0.0, is_float=False),
                      minimum=lo, maximum=hi, unit=q.unit or None, comment=q.comment,
                      receivers=list(receivers) or None)


@dataclass
class _Frame:
    """A PDO's COB-ID as one message: its signals from every device that maps it."""

    cob_id: int
    pdo: str
    length: int
    synchronous: bool
    senders: list[str]
    nodes: list[int] = field(default_factory=list)
    signals: list[cdb.Signal] = field(default_factory=list)
    timing: str = ""


def _add_pdo(frames: dict[int, _Frame], node: int, spec: PdoSpec, scaling: JointScaling | GaugeScaling,
             rx: bool) -> None:
    """The signals of PDO ``spec`` of ``node`` into its COB-ID's frame (``rx``: an RPDO, sent by the master)."""
    sender = MASTER if rx else f"node{node}"
    f = frames.setdefault(spec.cob_id, _Frame(spec.cob_id, spec.name, spec.dlc, spec.synchronous, [sender]))
    if f.length != spec.dlc:
        raise ValueError(f"COB-ID 0x{spec.cob_id:03X}: {spec.dlc} bytes on node {node}, {f.length} on "
                         f"node(s) {f.nodes}")
    f.nodes.append(node)
    if spec.inhibit_100us or spec.event_timer_ms:
        f.timing = (f"event-driven (inhibit time {spec.inhibit_100us / 10:g} ms, event timer "
                    f"{spec.event_timer_ms} ms)")
    offset = 0
    for e in spec.entries:
        if not is_dummy(e):
            q = _quantity(e, scaling)
            f.signals.append(_signal(f"node{node}_{q.name}", offset, e, q, [f"node{node}"] if rx else [MASTER]))
        offset += e.bits // 8


def _pdo_message(f: _Frame, period_ms: float) -> cdb.Message:
    shared = len(f.nodes) > 1
    name = f"{f.pdo}_shared" if shared else f"node{f.nodes[0]}_{f.pdo}"
    owners = ", ".join(f"node {n}" for n in f.nodes)
    how = "synchronous (every SYNC)" if f.synchronous else (f.timing or "event-driven")
    kind = "RPDO" if f.senders == [MASTER] else "TPDO"
    return cdb.Message(f.cob_id, name, f.length, sorted(f.signals, key=lambda s: s.start), senders=f.senders,
                       comment=f"{kind} {f.pdo} of {owners}, {how}",
                       cycle_time=int(round(period_ms)) if f.synchronous and period_ms >= 1 else None)


def _choices(table: dict[int, str]) -> dict[int, Any]:
    return dict(sorted(table.items()))


def _nmt_messages(node_ids: Sequence[int], master_id: int, period_ms: float) -> list[cdb.Message]:
    """NMT, SYNC, and per node EMCY, heartbeat and SDO; the master's heartbeat."""
    u8 = MapEntry(0, 0, 8, False)
    u16, u32 = MapEntry(0, 0, 16, False), MapEntry(0, 0, 32, False)

    def sig(name: str, byte: int, entry: MapEntry, comment: str, choices: dict[int, str] | None = None):
        s = _signal(name, byte, entry, _Quantity(name, 1.0, "", comment))
        if choices:
            s.choices = _choices(choices)     # type: ignore[assignment]
        return s

    nmt_names = {int(c): c.name for c in Nmt}
    states = {int(s): s.name for s in NmtState}
    out = [cdb.Message(NMT_COB_ID, "NMT", 2, [sig("nmt_command", 0, u8, "NMT command specifier", nmt_names),
                                              sig("nmt_node_id", 1, u8, "addressed node (0: all)")],
                       senders=[MASTER], comment="NMT node control (CiA 301)"),
           cdb.Message(SYNC_COB_ID, "SYNC", 0, [], senders=[MASTER],
                       comment="SYNC: one a control cycle", cycle_time=int(round(period_ms)) or None),
           cdb.Message(HEARTBEAT_BASE + master_id, "master_heartbeat", 1,
                       [sig("master_nmt_state", 0, u8, "the master's NMT state", states)], senders=[MASTER],
                       comment=f"heartbeat of the master (node {master_id})")]
    for n in node_ids:
        p, me = f"node{n}", [f"node{n}"]
        emcy = [sig(f"{p}_emcy_error_code", 0, u16, "EMCY error code (CiA 301/402)", EMCY_MEANINGS),
                sig(f"{p}_emcy_error_register", 2, u8, "error register 0x1001"),
                sig(f"{p}_emcy_manufacturer", 3, MapEntry(0, 0, 40, False), "manufacturer-specific bytes")]
        out += [cdb.Message(EMCY_BASE + n, f"{p}_emcy", 8, emcy, senders=me, comment=f"EMCY of node {n}"),
                cdb.Message(HEARTBEAT_BASE + n, f"{p}_heartbeat", 1,
                            [sig(f"{p}_nmt_state", 0, u8, "NMT state (0: boot-up)", states)], senders=me,
                            comment=f"heartbeat (boot-up) of node {n}")]
        for base, way, who in ((SDO_RX_BASE, "request", [MASTER]), (SDO_TX_BASE, "response", me)):
            q = f"{p}_sdo_{way}"
            out.append(cdb.Message(base + n, q, 8, [sig(f"{q}_command", 0, u8, "SDO command specifier"),
                                                    sig(f"{q}_index", 1, u16, "object index"),
                                                    sig(f"{q}_subindex", 3, u8, "sub-index"),
                                                    sig(f"{q}_data", 4, u32, "data (expedited)")],
                                   senders=who, comment=f"SDO {way} of node {n}"))
    return out


def bus_database(cfg: RobotConfig, layout: dict | None = None) -> cdb.Database:
    """The bus of ``cfg`` with PDO ``layout`` (``run.json``'s; default: the layout the harness configures)."""
    layout = layout or default_layout(cfg)
    frames: dict[int, _Frame] = {}
    nodes = [cdb.Node(MASTER, comment=f"the CANopen master (node {cfg.bus.master_node_id}): the harness")]
    ids = []
    for j, d in enumerate(layout["drives"]):
        scale = joint_scaling(cfg.drives[j])
        for p in d["tpdos"]:
            _add_pdo(frames, d["node_id"], pdo_from_dict(p), scale, rx=False)
        for p in d["rpdos"]:
            _add_pdo(frames, d["node_id"], pdo_from_dict(p), scale, rx=True)
        ids.append(d["node_id"])
        nodes.append(cdb.Node(f"node{d['node_id']}", comment=f"CiA 402 drive of joint {j + 1}"))
    g = layout.get("gauge")
    if g is not None:
        for p in g["tpdos"]:
            _add_pdo(frames, g["node_id"], pdo_from_dict(p), gauge_scaling(cfg.gauge), rx=False)
        ids.append(g["node_id"])
        nodes.append(cdb.Node(f"node{g['node_id']}", comment="CiA 401 strain-gauge node"))
    period_ms = 1e3 / cfg.bus.rate_hz
    messages = _nmt_messages(ids, cfg.bus.master_node_id, period_ms)
    messages += [_pdo_message(frames[c], period_ms) for c in sorted(frames)]
    return cdb.Database(messages=sorted(messages, key=lambda m: m.frame_id), nodes=nodes, version="")


def write_dbc(path: Path, cfg: RobotConfig, layout: dict | None = None) -> Path:
    """``bus_database(cfg, layout)`` as a DBC file at ``path``."""
    path = Path(path)
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(bus_database(cfg, layout).as_dbc_string())
    tmp.replace(path)
    return path
