"""The drivers' cyclic PDO codecs without a bus, for the ports that have none (bus-less simulation, replay).

:func:`cyclic_io_for` builds the master's :class:`~drivers.cyclic_io.CyclicIO` from a robot description and a
PDO layout (``run.json``'s, or the harness's default): the same encoders, decoders and unit scaling the CAN
path runs, so the bus-less values are those of the bus, bit for bit.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from drivers.cyclic_io import CyclicIO
from drivers.pdo_codec import PdoCodec
from drivers.units import GaugeScaling, JointScaling
from fivebar_hil.config import RobotConfig
from fivebar_hil.devices import gauge_scaling, joint_scaling
from fivebar_hil.errors import UserError
from fivebar_hil.records.runrecord import default_layout, pdo_from_dict

#: the target torque and the controlword (CiA 402), as the RPDOs map them
TARGET_TORQUE = (0x6071, 0)
CONTROLWORD = (0x6040, 0)


class _Notifier:
    def add_listener(self, listener) -> None:
        pass

    def remove_listener(self, listener) -> None:
        pass


class _NoBus:
    """Stands for the bus: the codecs are used, nothing is ever sent."""

    def send(self, msg, timeout=None) -> None:
        raise RuntimeError("a port without a bus sends no frames")


class _Net:
    """What :class:`~drivers.cyclic_io.CyclicIO` needs of a network to build its codecs (no bus traffic)."""

    def __init__(self) -> None:
        self.bus = _NoBus()
        self.notifier = _Notifier()


class SyncTime:
    """The SYNC producer of a bus-less CyclicIO: :meth:`send` returns :attr:`t` (s; NaN: no clock)."""

    def __init__(self) -> None:
        self.t = math.nan
        #: a bus-less cycle never follows a SYNC producer of its own (:attr:`drivers.sync.SyncProducer.external`)
        self.external = None

    def send(self) -> float:
        return self.t


@dataclass
class _DriveView:
    node_id: int
    scaling: JointScaling
    tpdos: tuple
    rpdos: tuple


@dataclass
class _GaugeView:
    node_id: int
    scaling: GaugeScaling
    tpdos: tuple


def cyclic_io_for(cfg: RobotConfig, layout: dict | None = None, sync: SyncTime | None = None) -> CyclicIO:
    """The master's cyclic codecs for ``cfg`` with ``layout`` (``run.json``'s, default: the harness's)."""
    layout = layout or default_layout(cfg)
    drives = [_DriveView(d["node_id"], joint_scaling(cfg.drives[j]),
                         tuple(pdo_from_dict(p) for p in d["tpdos"]), tuple(pdo_from_dict(p) for p in d["rpdos"]))
              for j, d in enumerate(layout["drives"])]
    g = layout.get("gauge")
    gauge = None if g is None else _GaugeView(g["node_id"], gauge_scaling(cfg.gauge),
                                              tuple(pdo_from_dict(p) for p in g["tpdos"]))
    net = _Net()
    return CyclicIO(net, drives, gauge, sync=sync or SyncTime())  # type: ignore[arg-type]


@dataclass(frozen=True)
class RpdoField:
    """Where an RPDO carries one value: its COB-ID, its codec and the value's position in the decoded tuple."""

    cob_id: int
    codec: PdoCodec
    position: int

    def value(self, data: bytes) -> int:
        return self.codec.decode(data)[self.position]


def rpdo_fields(io: CyclicIO, key: tuple[int, int]) -> list[RpdoField | None]:
    """Per drive (joint order): the RPDO field mapping ``key`` (index, sub-index), None where no RPDO maps it."""
    out: list[RpdoField | None] = []
    for d in io.drives:
        found = None
        for spec in d.rpdos:
            codec = PdoCodec.compile(spec)
            if key in codec.keys:
                found = RpdoField(spec.cob_id, codec, codec.keys.index(key))
                break
        out.append(found)
    return out


def torque_fields(io: CyclicIO) -> list[RpdoField]:
    """Per drive: the RPDO field of its target torque (0x6071); a one-line UserError for a drive without one."""
    fields = rpdo_fields(io, TARGET_TORQUE)
    for d, f in zip(io.drives, fields, strict=True):
        if f is None:
            raise UserError(f"node {d.node_id}: no RPDO of the layout maps the target torque 0x6071")
    return [f for f in fields if f is not None]
