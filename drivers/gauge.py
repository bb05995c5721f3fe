"""The strain-gauge node driver (CiA 401 analogue input): start-up and its TPDO.

Start-up: NMT reset and boot-up, identity (0x1000 profile 401), producer
heartbeat 0x1017, and where the EDS has them the cycle period 0x1006 and the
consumer heartbeat of the master 0x1016:01; TPDO1 = 0x6401:01 (INTEGER16
ADC counts) on every SYNC, written or verified; NMT start.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import canopen

from .device import GAUGE_EDS, CanopenDevice, DeviceReport, StartupOptions
from .objects import Obj, PdoSpec, gauge_tpdos
from .units import GaugeScaling

#: TPDO objects the cyclic path reads from the gauge node
GAUGE_FEEDBACK_OBJECTS: dict[tuple[int, int], str] = {(Obj.ANALOG_INPUT_16, 1): "analogue input 1 (strain counts)"}


@dataclass(frozen=True)
class GaugeSetup:
    """What the harness configures on the gauge node (see :class:`~drivers.cia402.DriveSetup`)."""

    node_id: int
    scaling: GaugeScaling
    cycle_period_us: int
    heartbeat_ms: int = 100
    master_node_id: int = 127
    master_heartbeat_timeout_ms: int = 300
    expected_vendor: int | None = None
    expected_product: int | None = None
    eds: Any = GAUGE_EDS

    def layout(self) -> tuple[PdoSpec, ...]:
        return gauge_tpdos(self.node_id)


class StrainGauge(CanopenDevice):
    """The CiA 401 strain-gauge node.  After :meth:`configure`, :attr:`tpdos` holds its cyclic TPDO(s) as read back."""

    profile = 401
    kind_name = "CiA 401 strain-gauge node"

    def __init__(self, network: canopen.Network, setup: GaugeSetup, options: StartupOptions = StartupOptions()):
        super().__init__(network, setup.node_id, setup.eds, options, setup.expected_vendor, setup.expected_product)
        self.setup = setup
        self.scaling = setup.scaling
        self.tpdos: tuple[PdoSpec, ...] = ()

    def configure(self) -> DeviceReport:
        s = self.setup
        self.read_identity()
        self.write_verified(Obj.PRODUCER_HEARTBEAT, 0, s.heartbeat_ms, "{} ms")
        self.write_optional(Obj.COMM_CYCLE_PERIOD, 0, s.cycle_period_us, "the cycle period", "{} us")
        self.write_optional(Obj.CONSUMER_HEARTBEAT, 1, (s.master_node_id << 16) | s.master_heartbeat_timeout_ms,
                            "supervision of the master's heartbeat", "0x{:08X}")
        if self.options.verify_only:
            tp = self.read_pdos("tpdo")
        else:
            tp = self.apply_layout("tpdo", s.layout())
            self.apply_layout("rpdo", ())  # the harness sends the gauge no PDOs
        self.tpdos = self.select_tpdos(tp, GAUGE_FEEDBACK_OBJECTS)
        self.report.tpdos = self.tpdos
        return self.report

