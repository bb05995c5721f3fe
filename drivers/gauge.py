"""The strain-gauge node driver (CiA 401 analogue input or CiA 404 measuring device): start-up and its TPDO.

Start-up: NMT reset and boot-up, identity (0x1000 profile 401 or 404, :attr:`GaugeSetup.profile`), producer
heartbeat 0x1017, and where the device has them the cycle period 0x1006 and the
consumer heartbeat of the master 0x1016:01; TPDO1 = the measured value (:attr:`GaugeSetup.value`: by default
0x6401:01, INTEGER16 ADC counts, for CiA 401; 0x7130:01 for CiA 404; INTEGER16, INTEGER32 or REAL32) on every
SYNC, written (``mapping = "write"``) or the node's own mapping verified and used (``"verify"``); NMT start.
:attr:`GaugeSetup.scaling` turns the value into strain.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import canopen

from .device import GAUGE_EDS, CanopenDevice, DevicePdo, DeviceReport, StartupOptions
from .errors import MappingError
from .objects import PROFILE_IO, MappingMode, Obj, PdoSpec, gauge_tpdos, value_entry
from .units import GaugeScaling

#: TPDO objects the cyclic path reads from the default (CiA 401) gauge node
GAUGE_FEEDBACK_OBJECTS: dict[tuple[int, int], str] = {(Obj.ANALOG_INPUT_16, 1): "analogue input 1 (strain counts)"}


@dataclass(frozen=True)
class GaugeSetup:
    """What the harness configures on the gauge node (see :class:`~drivers.cia402.DriveSetup`).

    ``profile``: the device profile 0x1000 must show (401 analogue I/O, 404 measuring device); ``value``: the
    (index, sub-index) of the measured value the TPDO carries, of data type ``value_type`` ("INTEGER16",
    "INTEGER32", "REAL32"); ``scaling``: strain per unit of that value and its saturation; ``mapping``: write the
    TPDO, or verify and use the node's own."""

    node_id: int
    scaling: GaugeScaling
    cycle_period_us: int
    heartbeat_ms: int = 100
    master_node_id: int = 127
    master_heartbeat_timeout_ms: int = 300
    expected_vendor: int | None = None
    expected_product: int | None = None
    eds: Any = GAUGE_EDS
    profile: int = PROFILE_IO
    value: tuple[int, int] = (Obj.ANALOG_INPUT_16, 1)
    value_type: str = "INTEGER16"
    mapping: MappingMode = MappingMode.WRITE

    def __post_init__(self) -> None:
        value_entry(*self.value, self.value_type)          # a ValueError for an unknown type
        object.__setattr__(self, "mapping", MappingMode(self.mapping))

    def layout(self) -> tuple[PdoSpec, ...]:
        return gauge_tpdos(self.node_id, value_entry(*self.value, self.value_type))


class StrainGauge(CanopenDevice):
    """The strain-gauge node.  After :meth:`configure`, :attr:`tpdos` holds its cyclic TPDO(s) as read back."""

    profile = PROFILE_IO
    kind_name = "CiA 401 strain-gauge node"

    def __init__(self, network: canopen.Network, setup: GaugeSetup, options: StartupOptions = StartupOptions()):
        super().__init__(network, setup.node_id, setup.eds, options, setup.expected_vendor, setup.expected_product)
        self.setup = setup
        self.scaling = setup.scaling
        self.profile = setup.profile
        self.kind_name = f"CiA {setup.profile} strain-gauge node"
        self.tpdos: tuple[PdoSpec, ...] = ()

    @property
    def value_key(self) -> tuple[int, int]:
        """(index, sub-index) of the measured value (the cyclic path's strain)."""
        return self.setup.value

    def feedback_objects(self) -> dict[tuple[int, int], str]:
        index, sub = self.setup.value
        return {(index, sub): f"measured value {self.label(index, sub)} ({self.setup.value_type})"}

    def configure(self) -> DeviceReport:
        s = self.setup
        self.read_identity()
        self.write_verified(Obj.PRODUCER_HEARTBEAT, 0, s.heartbeat_ms, "{} ms")
        self.write_optional(Obj.COMM_CYCLE_PERIOD, 0, s.cycle_period_us, "the cycle period", "{} us")
        self.write_optional(Obj.CONSUMER_HEARTBEAT, 1, (s.master_node_id << 16) | s.master_heartbeat_timeout_ms,
                            "supervision of the master's heartbeat", "0x{:08X}")
        if self.options.verify_only or s.mapping is MappingMode.VERIFY:
            tp = self.read_pdos("tpdo")
        else:
            tp = self.apply_layout("tpdo", s.layout())
            self.apply_layout("rpdo", ())  # the harness sends the gauge no PDOs
        self.tpdos = self.accept_mapping(tp)
        self.report.tpdos = self.tpdos
        return self.report

    def accept_mapping(self, tp: list[DevicePdo], rp: list[DevicePdo] | None = None) -> tuple[PdoSpec, ...]:
        """The start-up's and ``fivebar-hil check``'s rule for the gauge's TPDOs: the measured value in an enabled
        TPDO sent every SYNC, of the configured type (a :class:`~drivers.errors.MappingError` otherwise)."""
        tpdos = self.select_tpdos(tp, self.feedback_objects())
        index, sub = self.setup.value
        want = value_entry(index, sub, self.setup.value_type)
        for spec in tpdos:
            for e in spec.entries:
                if (e.index, e.subindex) == self.setup.value and (e.bits, e.real) != (want.bits, want.real):
                    raise self.fail(f"{spec.name} maps the measured value 0x{e.index:04X}:{e.subindex:02X} with "
                                    f"{e.bits} bits{' (REAL32)' if e.real else ''}; the description says "
                                    f"{self.setup.value_type}", MappingError)
        return tpdos

