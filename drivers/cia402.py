"""The CiA 402 drive driver: start-up in cyclic synchronous torque, and the cyclic power state machine.

Start-up (:meth:`Cia402Drive.startup`, or its pieces driven by the master):
NMT reset and boot-up; identity (0x1000 profile 402, 0x1018 reported and
optionally checked); CST supported (0x6502 bit 9); rated torque 0x6076 must
equal the configuration's (the torque scaling depends on it); then, each
written and read back: modes of operation 0x6060 = 10 (and 0x6061 polled
until it shows 10), max torque 0x6072, communication cycle period 0x1006,
sync window 0x1007, producer heartbeat 0x1017, consumer heartbeat of the
master 0x1016:01, abort connection option 0x6007; PDO mapping written
(harness layout) or verified (``verify_only``); NMT start.

The power state machine is never driven over SDO: :class:`PowerControl`
gives the controlword for each cycle's RPDO from the statusword of that
cycle's TPDO, one transition per cycle, with a timeout per transition.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import canopen
from canopen.objectdictionary import ObjectDictionary

from .cia402_states import (
    CW_DISABLE_VOLTAGE,
    CW_ENABLE_OPERATION,
    CW_QUICK_STOP,
    CW_SHUTDOWN,
    State,
    controlword_towards,
    decode_statusword,
)
from .device import DRIVE_EDS, CanopenDevice, DevicePdo, DeviceReport, StartupOptions, describe_layout
from .errors import ConfigurationError, DeviceError, StateTimeout
from .objects import MODE_CST, SUPPORTED_MODES_CST_BIT, MappingMode, Obj, PdoSpec, TpdoLayout, drive_rpdos, drive_tpdos
from .units import JointScaling

#: TPDO objects the cyclic path reads from each drive: (index, sub) -> name
FEEDBACK_OBJECTS: dict[tuple[int, int], str] = {
    (Obj.STATUSWORD, 0): "statusword",
    (Obj.POSITION_ACTUAL, 0): "position actual value",
    (Obj.VELOCITY_ACTUAL, 0): "velocity actual value",
    (Obj.TORQUE_ACTUAL, 0): "torque actual value",
}
#: feedback objects that may come in an event-driven TPDO (sent on a change, with an event timer)
STATUS_OBJECTS = ((Obj.STATUSWORD, 0),)
#: feedback objects only logged, not supervised: a layout may leave them out (the log's column is then empty)
LOG_ONLY_OBJECTS = ((Obj.TORQUE_ACTUAL, 0),)
#: RPDO objects the master writes each cycle
COMMAND_OBJECTS: dict[tuple[int, int], str] = {
    (Obj.CONTROLWORD, 0): "controlword",
    (Obj.TARGET_TORQUE, 0): "target torque",
}
#: RPDO objects a vendor mapping may carry besides those; the master sends them with these fixed values
FIXED_COMMAND_VALUES: dict[tuple[int, int], int] = {
    (Obj.MODES_OF_OPERATION, 0): MODE_CST,
}
#: how a drive's PDO mapping is set up: written by the harness, or the drive's own verified and used
#: CiA 402 abort connection option codes (0x6007)
ABORT_CONNECTION_OPTIONS = {0: "no action", 1: "fault signal", 2: "disable voltage", 3: "quick stop"}


@dataclass(frozen=True)
class DriveSetup:
    """What the harness configures on one drive.

    ``scaling`` converts joint SI units to the drive's; ``cycle_period_us``
    goes to 0x1006, ``sync_window_us`` to 0x1007, ``heartbeat_ms`` to 0x1017;
    the drive consumes the master's heartbeat (node ``master_node_id``) with
    ``master_heartbeat_timeout_ms`` (0x1016:01) and reacts to its loss with
    ``abort_connection_option`` (0x6007, see :data:`ABORT_CONNECTION_OPTIONS`).
    ``shared_rpdo``: the drive's torque is slot ``slot`` of the shared RPDO of
    ``n_drives`` slots, its controlword an event-driven RPDO2.
    ``expected_vendor`` / ``expected_product``: 0x1018:01 / :02 the drive must
    show (``None``: not checked); ``eds``: the drive's EDS (path or
    :class:`ObjectDictionary`).  ``mapping``: ``"write"`` (the harness writes
    its PDO layout) or ``"verify"`` (the drive's own mapping is read and used
    if the cyclic path can work with it).  ``tpdos`` / ``rpdos``: the PDOs to
    write, in place of :meth:`default_layout` (PDO number from the name,
    ``"tpdo3"`` -> TPDO3; empty: the default).
    ``tpdo_layout``: ``"compact"`` (position + velocity every SYNC, statusword
    event-driven with ``statusword_inhibit_us`` and ``statusword_event_ms``) or
    ``"classic"`` (:func:`drivers.objects.drive_tpdos`).
    """

    node_id: int
    scaling: JointScaling
    cycle_period_us: int
    sync_window_us: int = 0
    heartbeat_ms: int = 100
    master_node_id: int = 127
    master_heartbeat_timeout_ms: int = 300
    abort_connection_option: int = 3
    shared_rpdo: bool = False
    tpdo_layout: TpdoLayout = TpdoLayout.CLASSIC
    statusword_inhibit_us: int = 5000
    statusword_event_ms: int = 100
    slot: int = 0
    n_drives: int = 1
    expected_vendor: int | None = None
    expected_product: int | None = None
    eds: Any = DRIVE_EDS
    mapping: MappingMode = MappingMode.WRITE
    tpdos: tuple[PdoSpec, ...] = ()
    rpdos: tuple[PdoSpec, ...] = ()

    def __post_init__(self) -> None:
        if self.abort_connection_option not in ABORT_CONNECTION_OPTIONS:
            raise ValueError(f"abort connection option {self.abort_connection_option}: must be one of "
                             + ", ".join(f"{k} ({v})" for k, v in ABORT_CONNECTION_OPTIONS.items()))
        try:
            object.__setattr__(self, "mapping", MappingMode(self.mapping))
        except ValueError:
            raise ValueError(f"mapping {self.mapping!r}: must be one of "
                             f"{', '.join(m.value for m in MappingMode)}") from None

    def default_layout(self) -> tuple[tuple[PdoSpec, ...], tuple[PdoSpec, ...]]:
        """The harness's PDO layout for this drive on the predefined connection set: (TPDOs, RPDOs)."""
        return (drive_tpdos(self.node_id, self.tpdo_layout, self.statusword_inhibit_us, self.statusword_event_ms),
                drive_rpdos(self.node_id, shared=self.shared_rpdo, slot=self.slot, n_drives=self.n_drives))

    def layout(self) -> tuple[tuple[PdoSpec, ...], tuple[PdoSpec, ...]]:
        """The PDO layout the harness writes (or, with ``mapping = "verify"``, compares with): (TPDOs, RPDOs)."""
        tp, rp = self.default_layout()
        return (self.tpdos or tp, self.rpdos or rp)


class Cia402Drive(CanopenDevice):
    """One CiA 402 servo drive on ``network``, configured for cyclic synchronous torque.

    After :meth:`configure`, :attr:`tpdos` and :attr:`rpdos` hold the PDOs of
    the cyclic path as read back from the drive.
    """

    profile = 402
    kind_name = "CiA 402 drive"

    def __init__(self, network: canopen.Network, setup: DriveSetup, options: StartupOptions = StartupOptions()):
        eds: str | Path | ObjectDictionary = setup.eds
        super().__init__(network, setup.node_id, eds, options, setup.expected_vendor, setup.expected_product)
        self.setup = setup
        self.scaling = setup.scaling
        self.tpdos: tuple[PdoSpec, ...] = ()
        self.rpdos: tuple[PdoSpec, ...] = ()
        self.initial_state: State | None = None

    def configure(self) -> DeviceReport:
        """Everything between boot-up and NMT start (the drive must be PRE-OPERATIONAL)."""
        s, o = self.setup, self.options
        self.read_identity()
        modes = self.read(Obj.SUPPORTED_MODES)
        if not modes >> SUPPORTED_MODES_CST_BIT & 1:
            raise self.fail(f"supported drive modes 0x6502 = 0x{modes:08X}: bit {SUPPORTED_MODES_CST_BIT} (cyclic "
                            "synchronous torque) is not set; the harness drives in CST only", ConfigurationError)
        rated = self.read(Obj.RATED_TORQUE)
        want = s.scaling.rated_torque_mnm
        if rated != want:
            raise self.fail(f"motor rated torque 0x6076:00 = {rated} mN*m, but the configuration says "
                            f"{s.scaling.rated_torque:g} N*m ({want} mN*m); torques would be scaled wrong: set "
                            f"rated_torque = {rated / 1000:g} for this drive", ConfigurationError)
        self.write_verified(Obj.MODES_OF_OPERATION, 0, MODE_CST)
        self._wait_mode(MODE_CST, time.monotonic() + o.mode_timeout)
        self.write_verified(Obj.MAX_TORQUE, 0, s.scaling.max_torque_permille, "{} per-mille")
        self.write_optional(Obj.COMM_CYCLE_PERIOD, 0, s.cycle_period_us, "the cycle period", "{} us")
        self.write_optional(Obj.SYNC_WINDOW, 0, s.sync_window_us, "the sync window", "{} us")
        self.write_verified(Obj.PRODUCER_HEARTBEAT, 0, s.heartbeat_ms, "{} ms")
        hb = (s.master_node_id << 16) | s.master_heartbeat_timeout_ms
        self.write_optional(Obj.CONSUMER_HEARTBEAT, 1, hb, "supervision of the master's heartbeat", "0x{:08X}")
        self.write_optional(Obj.ABORT_CONNECTION, 0, s.abort_connection_option,
                            "the reaction to a lost master heartbeat")
        try:
            self.initial_state = decode_statusword(self.read(Obj.STATUSWORD))
        except DeviceError:
            self.initial_state = None
        verify = o.verify_only or s.mapping is MappingMode.VERIFY
        if verify:
            tp, rp = self.read_pdos("tpdo"), self.read_pdos("rpdo")
        else:
            want_t, want_r = s.layout()
            tp, rp = self.apply_layout("tpdo", want_t), self.apply_layout("rpdo", want_r)
        self.tpdos, self.rpdos = self.accept_mapping(tp, rp, verify)
        self.report.tpdos, self.report.rpdos = self.tpdos, self.rpdos
        return self.report

    def accept_mapping(self, tp: list[DevicePdo], rp: list[DevicePdo],
                       own: bool = True) -> tuple[tuple[PdoSpec, ...], tuple[PdoSpec, ...]]:
        """The rule for a drive's PDOs, the start-up's and ``fivebar-hil check``'s alike: the TPDOs and RPDOs of
        the cyclic path among the enabled ones read from the drive (``tp``, ``rp``), or a
        :class:`~drivers.errors.MappingError` naming what the cyclic path cannot use.

        Feedback: statusword (in a TPDO sent every SYNC, or an event-driven one), position and velocity actual
        in TPDOs sent every SYNC, torque actual optional; commands: controlword and target torque each in exactly
        one enabled RPDO, besides them only dummies and objects the master fills with fixed values (modes of
        operation = CST); every PDO byte-aligned 8/16/32-bit objects (REAL32 too), at most 8 bytes, 11-bit
        COB-IDs.  ``own``: the drive's own mapping (a note says which PDOs are used when they differ from the
        harness's layout)."""
        tpdos = self.select_tpdos(tp, FEEDBACK_OBJECTS, event_ok=STATUS_OBJECTS, optional=LOG_ONLY_OBJECTS)
        rpdos = self.select_rpdos(rp, COMMAND_OBJECTS, {k: "fixed" for k in FIXED_COMMAND_VALUES})
        if own:
            want_t, want_r = self.setup.layout()
            for used, wanted in ((tpdos, want_t), (rpdos, want_r)):
                if [describe_layout(x) for x in used] != [describe_layout(x) for x in wanted]:
                    self.report.notes.append("using the device's own mapping: "
                                             + "; ".join(f"{x.name} {describe_layout(x)}" for x in used))
        return tpdos, rpdos

    def _wait_mode(self, mode: int, deadline: float) -> None:
        while True:
            shown = self.read(Obj.MODES_DISPLAY)
            if shown == mode:
                return
            if time.monotonic() > deadline:
                raise self.fail(f"modes of operation display 0x6061:00 = {shown} {self.options.mode_timeout:g} s "
                                f"after writing 0x6060 = {mode}; the drive did not enter the mode", StateTimeout)
            time.sleep(0.005)


class PowerControl:
    """The master's side of one drive's CiA 402 power state machine, advanced once per cycle.

    Call :meth:`update` each cycle with the statusword just received (``None``
    if its frame is missing) and put the returned controlword in the RPDO.
    A target is set with :meth:`request`; each transition must happen within
    ``transition_timeout`` s or :class:`~drivers.errors.StateTimeout` is raised.
    Each :meth:`request` allows one fault reset (rising edge of controlword
    bit 7) on the way; a further fault, or one after the target was reached,
    is latched (:attr:`fault_latched`, controlword 0x0000) until the next
    :meth:`request`.
    """

    _HOLD = {State.OPERATION_ENABLED: CW_ENABLE_OPERATION, State.READY_TO_SWITCH_ON: CW_SHUTDOWN,
             State.SWITCH_ON_DISABLED: CW_DISABLE_VOLTAGE, State.QUICK_STOP_ACTIVE: CW_QUICK_STOP}

    def __init__(self, node_id: int, transition_timeout: float = 0.5):
        self.node_id = node_id
        self.transition_timeout = transition_timeout
        self.target = State.SWITCH_ON_DISABLED
        self.state: State | None = None
        self.statusword: int | None = None
        self.controlword = CW_DISABLE_VOLTAGE
        self._since: float | None = None
        self._may_reset_fault = False
        #: a fault appeared that this controller will not reset by itself
        self.fault_latched = False
        #: times the drive left FAULT (a fault reset of this controller took)
        self.faults_cleared = 0

    def request(self, target: State, now: float | None = None) -> None:
        """Go to ``target``: OPERATION ENABLED, READY TO SWITCH ON, SWITCH ON DISABLED or QUICK STOP ACTIVE."""
        if target not in self._HOLD:
            raise ValueError(f"unsupported target state {target}")
        self.target = target
        self._since = time.monotonic() if now is None else now
        self._may_reset_fault = True
        self.fault_latched = False

    @property
    def reached(self) -> bool:
        """The last statusword shows the target state (quick stop: also once the drive is SWITCH ON DISABLED)."""
        if self.state is None:
            return False
        if self.target is State.QUICK_STOP_ACTIVE:
            return self.state in (State.QUICK_STOP_ACTIVE, State.SWITCH_ON_DISABLED)
        return self.state is self.target

    @property
    def operation_enabled(self) -> bool:
        return self.state is State.OPERATION_ENABLED

    def update(self, statusword: int | None, now: float | None = None) -> int:
        """The controlword for this cycle, from this cycle's statusword."""
        now = time.monotonic() if now is None else now
        if self._since is None:
            self._since = now
        if statusword is None:
            self._check_timeout(now)
            return self.controlword
        state = decode_statusword(statusword)
        self.statusword = statusword
        if state is not self.state:
            if state is State.FAULT and not self._may_reset_fault:
                self.fault_latched = True
            if self.state is State.FAULT:  # left FAULT: the one fault reset of this request is used up
                self._may_reset_fault = False
                self.faults_cleared += 1
            self.state = state
            self._since = now
        if state is State.FAULT and self.fault_latched:
            self.controlword = CW_DISABLE_VOLTAGE
            return self.controlword
        if self.reached:
            self.controlword = self._HOLD[self.target]
            self._may_reset_fault = False
            self._since = now
            return self.controlword
        self._check_timeout(now)
        if self.target is State.QUICK_STOP_ACTIVE:
            cw = CW_QUICK_STOP if state in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE) else CW_DISABLE_VOLTAGE
            if state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                cw = CW_DISABLE_VOLTAGE
        else:
            cw = controlword_towards(state, self.target, self.controlword)
        self.controlword = cw
        return cw

    def _check_timeout(self, now: float) -> None:
        if self.reached or self._since is None:
            return
        if now - self._since > self.transition_timeout:
            shown = "no statusword" if self.statusword is None else f"statusword 0x{self.statusword:04X}"
            where = self.state.value if self.state is not None else "unknown state"
            raise StateTimeout(self.node_id, f"CiA 402: no transition from {where} towards {self.target.value} "
                                             f"within {self.transition_timeout:g} s (controlword "
                                             f"0x{self.controlword:04X}, {shown})")
