"""The CAN frames of one CANopen control cycle, and the background traffic around it.

Built from a :class:`~drivers.master.MasterSetup`: each drive's and the
gauge's PDO layout is the one its set-up writes (:meth:`DriveSetup.layout`,
:meth:`GaugeSetup.layout`, from :mod:`drivers.objects`), so identifiers are
never restated here.

One cycle (period ``setup.period_s``), in the order it crosses the bus:

1. ``sync``: the master's SYNC (DLC 0, no counter);
2. ``tpdo``: every synchronous TPDO of the drives and of the gauge node, sent
   on that SYNC (they arbitrate, so they are listed by ascending COB-ID);
3. the master computes;
4. ``rpdo``: the master's synchronous RPDOs, which must cross before the next
   SYNC (the drives apply them on it).  In the shared layout this is one
   frame, received by every drive.

Besides the cycle: ``event`` frames (the shared layout's per-drive controlword
RPDO2, sent only when a controlword changes), ``status`` frames (the compact TPDO
layout's event-driven statusword TPDO of each drive: on a change, at most once
per inhibit time, at least once per event timer) and ``heartbeat`` frames (every
device and the master, each every ``setup.heartbeat_ms``).  SDO, NMT and
EMCY traffic is not periodic and is not listed.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from .objects import HEARTBEAT_BASE, SYNC_COB_ID, TRANS_SYNC_EVERY, PdoSpec

if TYPE_CHECKING:  # pragma: no cover
    from .master import MasterSetup

#: Frame groups, in cycle order, then the traffic outside the cycle.
GROUPS = ("sync", "tpdo", "rpdo", "event", "status", "heartbeat")

#: Data bytes of a heartbeat (the NMT state, CiA 301).
HEARTBEAT_DLC = 1
#: Data bytes of the SYNC as the harness sends it (no SYNC counter, 0x1019 = 0).
SYNC_DLC = 0


@dataclass(frozen=True)
class CycleFrame:
    """One CAN frame (11-bit identifier) on the bus.

    ``group`` is one of :data:`GROUPS`.  ``spec`` is the PDO it carries
    (``None`` for SYNC and heartbeats).  ``nominal_period_s``: the interval in
    steady state (a ``status`` frame's event timer, a heartbeat's period; ``None``
    when never sent without a change).  ``period_s`` is the producer period, for
    ``status`` frames the inhibit time (their shortest spacing; ``None`` for none:
    one per cycle at most)
    in seconds for heartbeats, ``None`` for frames sent once per cycle or on
    events only.
    """

    name: str
    cob_id: int
    dlc: int
    sender: str
    group: str
    spec: PdoSpec | None = None
    period_s: float | None = None
    nominal_period_s: float | None = None


def _drive_label(i: int, node_id: int) -> str:
    return f"drive {i + 1} (node {node_id})"


def cycle_frames(setup: MasterSetup) -> tuple[CycleFrame, ...]:
    """The frames sent once per cycle: SYNC, then the TPDOs, then the RPDOs.

    In the shared-RPDO layout (``DriveSetup.shared_rpdo``) one RPDO with one
    16-bit torque slot per drive is received by all drives: one frame on the wire.
    """
    frames = [CycleFrame("SYNC", SYNC_COB_ID, SYNC_DLC, "master", "sync")]

    tpdos: list[CycleFrame] = []
    for i, d in enumerate(setup.drives):
        for spec in d.layout()[0]:
            if spec.transmission_type == TRANS_SYNC_EVERY:
                tpdos.append(CycleFrame(f"drive {i + 1} {spec.name.upper()}", spec.cob_id, spec.dlc,
                                        _drive_label(i, d.node_id), "tpdo", spec))
    if setup.gauge is not None:
        for spec in setup.gauge.layout():
            if spec.transmission_type == TRANS_SYNC_EVERY:
                tpdos.append(CycleFrame(f"gauge {spec.name.upper()}", spec.cob_id, spec.dlc,
                                        f"gauge (node {setup.gauge.node_id})", "tpdo", spec))
    frames += sorted(tpdos, key=lambda f: f.cob_id)

    rpdos: dict[int, CycleFrame] = {}
    n = len(setup.drives)
    for i, d in enumerate(setup.drives):
        for spec in d.layout()[1]:
            if spec.transmission_type != TRANS_SYNC_EVERY:
                continue
            if spec.cob_id in rpdos:  # the shared frame: one on the wire for all drives
                if rpdos[spec.cob_id].dlc != spec.dlc:
                    raise ValueError(f"RPDO 0x{spec.cob_id:03X} mapped with different lengths by the drives")
                continue
            name = (f"shared {spec.name.upper()} ({n} torque slots)" if d.shared_rpdo
                    else f"drive {i + 1} {spec.name.upper()}")
            rpdos[spec.cob_id] = CycleFrame(name, spec.cob_id, spec.dlc, "master", "rpdo", spec)
    frames += sorted(rpdos.values(), key=lambda f: f.cob_id)
    return tuple(frames)


def event_frames(setup: MasterSetup) -> tuple[CycleFrame, ...]:
    """Event-driven PDOs of the master (not sent every cycle).

    Shared layout: each drive's controlword RPDO2, sent when its controlword
    changes.  Default layout: none (the controlword rides in RPDO1 every cycle).
    """
    out = []
    for i, d in enumerate(setup.drives):
        for spec in d.layout()[1]:
            if spec.transmission_type != TRANS_SYNC_EVERY:
                out.append(CycleFrame(f"drive {i + 1} {spec.name.upper()} (controlword)", spec.cob_id, spec.dlc,
                                      "master", "event", spec))
    return tuple(out)


def heartbeat_frames(setup: MasterSetup) -> tuple[CycleFrame, ...]:
    """Heartbeats of every device (each at its set-up's ``heartbeat_ms``) and of the master (``setup.heartbeat_ms``)."""
    nodes = [(f"drive {i + 1}", d.node_id, d.heartbeat_ms) for i, d in enumerate(setup.drives)]
    if setup.gauge is not None:
        nodes.append(("gauge", setup.gauge.node_id, setup.gauge.heartbeat_ms))
    nodes.append(("master", setup.master_node_id, setup.heartbeat_ms))
    return tuple(CycleFrame(f"heartbeat {who}", HEARTBEAT_BASE + node, HEARTBEAT_DLC, f"{who} (node {node})",
                            "heartbeat", None, ms / 1000.0, ms / 1000.0) for who, node, ms in nodes)


def status_frames(setup: MasterSetup) -> tuple[CycleFrame, ...]:
    """The drives' event-driven TPDOs (compact layout: the statusword), with their worst-case spacing.

    ``period_s`` is the inhibit time (no two frames closer than that); ``None`` for
    an inhibit time of 0: a frame can then follow every SYNC (one per cycle).
    """
    out = []
    for i, d in enumerate(setup.drives):
        for spec in d.layout()[0]:
            if spec.synchronous:
                continue
            out.append(CycleFrame(f"drive {i + 1} {spec.name.upper()} (statusword)", spec.cob_id, spec.dlc,
                                  _drive_label(i, d.node_id), "status", spec, spec.inhibit_100us * 1e-4 or None,
                                  spec.event_timer_ms * 1e-3 or None))
    return tuple(out)
