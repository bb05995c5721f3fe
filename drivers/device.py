"""What every device's start-up needs: NMT reset and boot-up, identity, SDO with read-back, PDO set-up.

A :class:`CanopenDevice` wraps a :class:`canopen.RemoteNode` built from the
device's EDS (the EDS says which objects exist and their data types; for the
standard objects the harness uses, the CiA 301/402 types serve when an EDS
leaves one out).  Every SDO failure becomes a one-line
:class:`~drivers.errors.DeviceError` naming the node, the object and, for an
abort, the CiA 301 abort code and its meaning.

PDO set-up follows CiA 301 in PRE-OPERATIONAL: invalidate the COB-ID (bit
31), set the transmission type, set the mapping count to 0, write the
entries, set the count, validate the COB-ID; then everything is read back
and compared.  The cyclic codecs are always built from what was read back.
"""
from __future__ import annotations

import re
import struct
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import canopen
from canopen.objectdictionary import ObjectDictionary, ODVariable, datatypes
from canopen.sdo import SdoAbortedError, SdoCommunicationError
from canopen.sdo.exceptions import SdoError as CanopenSdoError

from .errors import BootupTimeout, DeviceError, IdentityError, MappingError, ReadbackError, SdoError, StateTimeout
from .network import PollingQueue, receiver_of
from .objects import HEARTBEAT_BASE, TRANS_SYNC_EVERY, MapEntry, Nmt, NmtState, Obj, PdoSpec
from .pdo_codec import PdoCodec, PdoLayoutError, entry_from_word, is_dummy

EDS_DIR = Path(__file__).resolve().parent / "eds"
DRIVE_EDS = EDS_DIR / "fivebar_drive.eds"
GAUGE_EDS = EDS_DIR / "strain_gauge.eds"

COB_INVALID = 1 << 31
COB_NO_RTR = 1 << 30
COB_EXTENDED = 1 << 29

_U8, _U16, _U32 = datatypes.UNSIGNED8, datatypes.UNSIGNED16, datatypes.UNSIGNED32
_I8, _I16, _I32 = datatypes.INTEGER8, datatypes.INTEGER16, datatypes.INTEGER32
_STRUCTS = {_U8: struct.Struct("<B"), _U16: struct.Struct("<H"), _U32: struct.Struct("<I"),
            _I8: struct.Struct("<b"), _I16: struct.Struct("<h"), _I32: struct.Struct("<i")}

#: CiA 301 / 402 data types and names of the objects the harness uses (index -> (type, name); sub-indices alike)
_STANDARD: dict[int, tuple[int, str]] = {
    Obj.DEVICE_TYPE: (_U32, "device type"), Obj.ERROR_REGISTER: (_U8, "error register"),
    Obj.COMM_CYCLE_PERIOD: (_U32, "communication cycle period"), Obj.SYNC_WINDOW: (_U32, "sync window"),
    Obj.CONSUMER_HEARTBEAT: (_U32, "consumer heartbeat time"),
    Obj.PRODUCER_HEARTBEAT: (_U16, "producer heartbeat time"), Obj.IDENTITY: (_U32, "identity"),
    Obj.ABORT_CONNECTION: (_I16, "abort connection option code"), Obj.ERROR_CODE: (_U16, "error code"),
    Obj.CONTROLWORD: (_U16, "controlword"), Obj.STATUSWORD: (_U16, "statusword"),
    Obj.QUICK_STOP_OPTION: (_I16, "quick stop option code"),
    Obj.MODES_OF_OPERATION: (_I8, "modes of operation"), Obj.MODES_DISPLAY: (_I8, "modes of operation display"),
    Obj.POSITION_ACTUAL: (_I32, "position actual value"), Obj.VELOCITY_ACTUAL: (_I32, "velocity actual value"),
    Obj.TARGET_TORQUE: (_I16, "target torque"), Obj.MAX_TORQUE: (_U16, "max torque"),
    Obj.RATED_TORQUE: (_U32, "motor rated torque"), Obj.TORQUE_ACTUAL: (_I16, "torque actual value"),
    Obj.SUPPORTED_MODES: (_U32, "supported drive modes"), Obj.ANALOG_INPUT_16: (_I16, "analogue input 16-bit"),
}

_PDO_KINDS = {"rpdo": (Obj.RPDO_COMM, Obj.RPDO_MAP), "tpdo": (Obj.TPDO_COMM, Obj.TPDO_MAP)}


def _standard(index: int, sub: int) -> tuple[int | None, str]:
    """(data type, name) of a standard object the harness knows, else (None, '')."""
    for kind, (comm, mapping) in _PDO_KINDS.items():
        if comm <= index < comm + 0x200:
            n = index - comm + 1
            if sub == 1:
                return _U32, f"{kind}{n} COB-ID"
            if sub in (0, 2, 6):
                return _U8, f"{kind}{n} " + ("highest sub-index" if sub == 0 else "transmission type" if sub == 2
                                               else "SYNC start value")
            return _U16, f"{kind}{n} " + ("inhibit time" if sub == 3 else "event timer" if sub == 5 else f"sub {sub}")
        if mapping <= index < mapping + 0x200:
            n = index - mapping + 1
            if sub == 0:
                return _U8, f"{kind}{n} mapping count"
            return _U32, f"{kind}{n} mapping entry {sub}"
    if index in _STANDARD:
        t, name = _STANDARD[index]
        if sub == 0 and index in (Obj.IDENTITY, Obj.CONSUMER_HEARTBEAT, Obj.ANALOG_INPUT_16):
            return _U8, f"{name} highest sub-index"
        return t, name
    return None, ""


#: SDO abort codes that say an object or sub-index does not exist (CiA 301): 0x06020000, 0x06090011
ABSENT_ABORTS = frozenset({0x06020000, 0x06090011})
#: SDO abort code "attempt to write a read only object" (CiA 301)
READ_ONLY_ABORT = 0x06010002


def sdo_abort_text(exc: SdoAbortedError) -> str:
    """'SDO abort 0x06090030 (Value range of parameter exceeded)' from canopen's exception."""
    meaning = SdoAbortedError.CODES.get(exc.code, "abort code not defined by CiA 301")
    return f"SDO abort 0x{exc.code:08X} ({meaning})"


@dataclass(frozen=True)
class StartupOptions:
    """Start-up behaviour common to all devices (times in s).

    ``reset``: ``"node"`` (NMT reset node 0x81: application and communication
    parameters back to power-on values) or ``"communication"`` (0x82).
    ``verify_only``: do not write PDO mappings; read the device's and check
    the cyclic path can use them.
    """

    reset: str = "node"
    bootup_timeout: float = 10.0
    sdo_timeout: float = 0.5
    mode_timeout: float = 1.0
    start_timeout: float = 1.0
    verify_only: bool = False

    def __post_init__(self) -> None:
        if self.reset not in ("node", "communication"):
            raise ValueError(f"reset = {self.reset!r}: must be 'node' or 'communication'")


@dataclass(frozen=True)
class Identity:
    """What a device says it is: 0x1000 and 0x1018 (revision/serial ``None`` if not provided)."""

    node_id: int
    device_type: int
    vendor_id: int
    product_code: int
    revision: int | None = None
    serial: int | None = None

    @property
    def profile(self) -> int:
        """Device profile number: low 16 bits of 0x1000 (402 drive, 401 I/O)."""
        return self.device_type & 0xFFFF

    def __str__(self) -> str:
        s = (f"node {self.node_id}: CiA {self.profile} device (0x1000 = 0x{self.device_type:08X}), "
             f"vendor 0x{self.vendor_id:08X}, product 0x{self.product_code:08X}")
        if self.revision is not None:
            s += f", revision 0x{self.revision:08X}"
        if self.serial is not None:
            s += f", serial {self.serial}"
        return s


@dataclass(frozen=True)
class DevicePdo:
    """A PDO as read from a device: its number (1-based), validity and layout."""

    kind: str
    number: int
    enabled: bool
    rtr_bit: bool
    spec: PdoSpec

    @property
    def label(self) -> str:
        comm, mapping = _PDO_KINDS[self.kind]
        return f"{self.kind}{self.number} (0x{comm + self.number - 1:04X}/0x{mapping + self.number - 1:04X})"


def describe_layout(spec: PdoSpec) -> str:
    """'COB-ID 0x181, type 1, [6041:00/16 6064:00/32]' (event-driven: inhibit time and event timer too)."""
    ents = " ".join(f"{e.index:04X}:{e.subindex:02X}/{e.bits}" for e in spec.entries)
    timing = ""
    if not spec.synchronous and (spec.inhibit_100us or spec.event_timer_ms):
        timing = f", inhibit {spec.inhibit_100us * 100} us, event timer {spec.event_timer_ms} ms"
    return f"COB-ID 0x{spec.cob_id:03X}, type {spec.transmission_type}{timing}, [{ents}]"


def _same_layout(a: PdoSpec, b: PdoSpec) -> bool:
    return (a.cob_id == b.cob_id and a.transmission_type == b.transmission_type
            and a.inhibit_100us == b.inhibit_100us and a.event_timer_ms == b.event_timer_ms
            and [(e.index, e.subindex, e.bits) for e in a.entries]
            == [(e.index, e.subindex, e.bits) for e in b.entries])


def _pdo_number(spec: PdoSpec, default: int) -> int:
    m = re.search(r"(\d+)$", spec.name)
    return int(m.group(1)) if m else default


@dataclass
class DeviceReport:
    """Outcome of a device's start-up: identity, the PDOs in use (read back), remarks."""

    node_id: int
    identity: Identity | None = None
    tpdos: tuple[PdoSpec, ...] = ()
    rpdos: tuple[PdoSpec, ...] = ()
    notes: list[str] = field(default_factory=list)


class CanopenDevice:
    """Start-up pieces shared by the drive and gauge drivers.

    ``eds``: path or :class:`ObjectDictionary` describing the device.
    """

    #: CiA profile number expected in the low 16 bits of 0x1000
    profile: int = 0
    kind_name: str = "device"
    #: the set-up the subclass configures (it has ``heartbeat_ms``); set by the subclass's constructor
    setup: Any

    def __init__(self, network: canopen.Network, node_id: int, eds: str | Path | ObjectDictionary,
                 options: StartupOptions = StartupOptions(),
                 expected_vendor: int | None = None, expected_product: int | None = None):
        self.network = network
        self.node_id = int(node_id)
        self.options = options
        self.expected_vendor = expected_vendor
        self.expected_product = expected_product
        if isinstance(eds, ObjectDictionary):
            od = eds
        else:
            try:
                od = canopen.import_od(str(eds), node_id=self.node_id)
            except Exception as e:  # a missing or broken EDS is a user mistake: one line
                raise DeviceError(self.node_id, f"cannot load EDS {eds}: {e}") from None
        if self.node_id in network.nodes:
            del network[self.node_id]
        self.node: canopen.RemoteNode = network.add_node(canopen.RemoteNode(self.node_id, od))
        self.node.sdo.RESPONSE_TIMEOUT = options.sdo_timeout
        rx = receiver_of(network)
        if rx is not None:      # SDO from the thread that drives the bus: it receives while it waits
            self.node.sdo.responses = PollingQueue(rx)
        self.identity: Identity | None = None
        self.report = DeviceReport(self.node_id)
        #: the sub-index of 0x1016 that holds the master's heartbeat, once the start-up wrote it (None: not written)
        self.consumer_sub: int | None = None
        #: objects the EDS lists that the device answered "does not exist" for (index, sub)
        self.absent: set[tuple[int, int]] = set()
        self._hb = threading.Condition()
        self._hb_seq = 0
        self._hb_state: int | None = None
        self._bootup_seq = 0
        self.node.nmt.add_heartbeat_callback(self._on_nmt_state)

    def __repr__(self) -> str:
        return f"<{type(self).__name__} node {self.node_id}>"

    @property
    def od(self) -> ObjectDictionary:
        return self.node.object_dictionary

    def fail(self, message: str, cls: type[DeviceError] = DeviceError) -> DeviceError:
        """A :class:`DeviceError` (or ``cls``) for this node: ``raise self.fail(...)``."""
        return cls(self.node_id, message)

    # ------------------------------------------------------------ SDO
    def has(self, index: int, sub: int | None = None) -> bool:
        """True when the EDS has object ``index`` (and ``sub`` if given)."""
        if index not in self.od:
            return False
        if sub is None:
            return True
        return self.od.get_variable(index, sub) is not None

    def label(self, index: int, sub: int = 0) -> str:
        """'max torque 0x6072:00' (the EDS's name when the harness has none)."""
        _, name = _standard(index, sub)
        if not name:
            var = self.od.get_variable(index, sub)
            name = var.name if var is not None else "object"
        return f"{name} 0x{index:04X}:{sub:02X}"

    def _type(self, index: int, sub: int) -> tuple[int, ODVariable | None]:
        var = self.od.get_variable(index, sub) if index in self.od else None
        if var is not None and var.data_type in _STRUCTS:
            return var.data_type, var
        t, _ = _standard(index, sub)
        if t is None:
            raise self.fail(f"{self.label(index, sub)}: not in the EDS and not a standard object the harness knows",
                            DeviceError)
        return t, var

    def read(self, index: int, sub: int = 0) -> int:
        """Upload an integer object over SDO."""
        t, _ = self._type(index, sub)
        try:
            data = self.node.sdo.upload(index, sub)
        except SdoAbortedError as e:
            err = SdoError(self.node_id, f"reading {self.label(index, sub)}: {sdo_abort_text(e)}")
            err.abort_code = e.code
            raise err from None
        except (SdoCommunicationError, CanopenSdoError) as e:
            raise self.fail(f"reading {self.label(index, sub)}: no valid SDO response within "
                            f"{self.options.sdo_timeout:g} s ({e})", SdoError) from None
        st = _STRUCTS[t]
        if len(data) < st.size:
            raise self.fail(f"reading {self.label(index, sub)}: {len(data)} bytes received, "
                            f"the object has {st.size}", SdoError)
        return st.unpack(bytes(data[:st.size]))[0]

    def write(self, index: int, sub: int, value: int) -> None:
        """Download an integer object over SDO."""
        t, _ = self._type(index, sub)
        try:
            data = _STRUCTS[t].pack(int(value))
        except struct.error:
            raise self.fail(f"writing {self.label(index, sub)}: value {value} does not fit the object's type",
                            DeviceError) from None
        try:
            self.node.sdo.download(index, sub, data)
        except SdoAbortedError as e:
            err = SdoError(self.node_id, f"writing {value} to {self.label(index, sub)}: {sdo_abort_text(e)}")
            err.abort_code = e.code
            raise err from None
        except (SdoCommunicationError, CanopenSdoError) as e:
            raise self.fail(f"writing {value} to {self.label(index, sub)}: no valid SDO response within "
                            f"{self.options.sdo_timeout:g} s ({e})", SdoError) from None

    def write_verified(self, index: int, sub: int, value: int, show: str = "{}") -> int:
        """Write, read back, compare: raises :class:`ReadbackError` naming object and both values."""
        self.write(index, sub, value)
        got = self.read(index, sub)
        if got != value:
            raise self.fail(f"{self.label(index, sub)}: wrote {show.format(value)}, reads back "
                            f"{show.format(got)}", ReadbackError)
        return got

    def write_optional(self, index: int, sub: int, value: int, why: str, show: str = "{}") -> bool:
        """:meth:`write_verified` if the device has the object, else a note in the report; True if written.

        Absent: not in the EDS, or listed there but the device answers that it does not exist (SDO abort
        0x06020000 / 0x06090011: firmware without the optional object): noted, recorded in :attr:`absent`."""
        if not self.has(index, sub):
            self.report.notes.append(f"{self.label(index, sub)} not in the EDS: {why} not configured")
            return False
        try:
            self.write_verified(index, sub, value, show)
        except SdoError as e:
            code = e.abort_code
            if code == READ_ONLY_ABORT:
                return self._read_only(index, sub, value, why, show)
            if code not in ABSENT_ABORTS:
                raise
            self.absent.add((index, sub))
            self.report.notes.append(f"{self.label(index, sub)} listed in the EDS but absent from the device (SDO "
                                     f"abort 0x{code:08X}): {why} not configured")
            return False
        if index == Obj.CONSUMER_HEARTBEAT:
            self.consumer_sub = sub
        return True

    def _read_only(self, index: int, sub: int, value: int, why: str, show: str) -> bool:
        """An optional object the device does not let the master write (SDO abort 0x06010002): fine when it
        already holds ``value``, else a note with what it holds."""
        held = self.read(index, sub)
        if held == value:
            return True
        self.report.notes.append(f"{self.label(index, sub)} is read-only on this device and holds "
                                 f"{show.format(held)} (the configuration's {show.format(value)}): {why} as the "
                                 "device has it")
        return False

    # ------------------------------------------------------------ NMT and boot-up
    def _on_nmt_state(self, state: int) -> None:
        with self._hb:
            self._hb_seq += 1
            self._hb_state = state
            if state == NmtState.BOOTUP:
                self._bootup_seq += 1
            self._hb.notify_all()

    def request_reset(self) -> int:
        """Send the NMT reset (node or communication, per options); returns the boot-up count before it."""
        with self._hb:
            before = self._bootup_seq
        code = Nmt.RESET_NODE if self.options.reset == "node" else Nmt.RESET_COMMUNICATION
        self.node.nmt.send_command(int(code))
        return before

    def wait_bootup(self, before: int, deadline: float) -> None:
        """Wait until a boot-up message arrived after :meth:`request_reset` (``deadline`` on time.monotonic)."""
        with self._hb:
            while self._bootup_seq == before:
                left = deadline - time.monotonic()
                if left <= 0:
                    what = "reset node" if self.options.reset == "node" else "reset communication"
                    raise self.fail(f"no boot-up message (0x{HEARTBEAT_BASE + self.node_id:03X}, data 00) within "
                                    f"{self.options.bootup_timeout:g} s of the NMT {what}; is the {self.kind_name} "
                                    "powered, connected, and at this node ID and bitrate?", BootupTimeout)
                self._hb.wait(left)

    def reset_and_wait(self) -> None:
        """NMT reset, then wait for the boot-up (``options.bootup_timeout``)."""
        before = self.request_reset()
        self.wait_bootup(before, time.monotonic() + self.options.bootup_timeout)

    def configure(self) -> DeviceReport:
        """SDO configuration with read-back (each device kind defines it)."""
        raise NotImplementedError

    def startup(self, start: bool = True) -> DeviceReport:
        """Reset, wait for boot-up, configure; with ``start``, NMT start and wait for OPERATIONAL.

        Subclasses provide ``configure()`` and a ``setup`` with ``heartbeat_ms``.
        """
        self.reset_and_wait()
        self.configure()
        if start:
            self.nmt_start(self.setup.heartbeat_ms / 1000.0)
        return self.report

    def nmt_start(self, heartbeat_period: float | None = None) -> None:
        """NMT start; with ``heartbeat_period`` (s), wait for a heartbeat showing OPERATIONAL."""
        with self._hb:
            seq = self._hb_seq
        self.node.nmt.send_command(int(Nmt.START))
        if heartbeat_period is None:
            return
        timeout = self.options.start_timeout + 2.0 * heartbeat_period
        deadline = time.monotonic() + timeout
        with self._hb:
            while not (self._hb_seq > seq and self._hb_state == NmtState.OPERATIONAL):
                left = deadline - time.monotonic()
                if left <= 0:
                    shown = "none" if self._hb_seq == seq else f"state 0x{self._hb_state:02X}"
                    raise self.fail(f"no heartbeat showing OPERATIONAL within {timeout:g} s of the NMT start "
                                    f"(heartbeat seen: {shown})", StateTimeout)
                self._hb.wait(left)

    def nmt_send(self, command: int) -> None:
        """Send any NMT command to this node (``objects.Nmt``)."""
        self.node.nmt.send_command(int(command))

    # ------------------------------------------------------------ identity
    def read_identity(self) -> Identity:
        """Read 0x1000 and 0x1018, check the profile and the expected vendor/product (if set)."""
        dt = self.read(Obj.DEVICE_TYPE)
        vendor = self.read(Obj.IDENTITY, 1)
        product = self.read(Obj.IDENTITY, 2)
        extra: list[int | None] = []
        for sub in (3, 4):
            if self.has(Obj.IDENTITY, sub):
                try:
                    extra.append(self.read(Obj.IDENTITY, sub))
                except SdoError:
                    extra.append(None)
            else:
                extra.append(None)
        ident = Identity(self.node_id, dt, vendor, product, extra[0], extra[1])
        self.identity = ident
        self.report.identity = ident
        if ident.profile != self.profile:
            raise self.fail(f"device type 0x1000 = 0x{dt:08X} is profile CiA {ident.profile}; a {self.kind_name} "
                            f"must be CiA {self.profile} (0x{self.profile:04X} in the low 16 bits)", IdentityError)
        if self.expected_vendor is not None and vendor != self.expected_vendor:
            raise self.fail(f"vendor ID 0x1018:01 = 0x{vendor:08X}, expected 0x{self.expected_vendor:08X}",
                            IdentityError)
        if self.expected_product is not None and product != self.expected_product:
            raise self.fail(f"product code 0x1018:02 = 0x{product:08X}, expected 0x{self.expected_product:08X}",
                            IdentityError)
        return ident

    # ------------------------------------------------------------ PDOs
    def pdo_numbers(self, kind: str) -> list[int]:
        """Numbers (1-based) of the PDOs of ``kind`` ('rpdo'/'tpdo') the EDS describes."""
        comm, mapping = _PDO_KINDS[kind]
        return [n + 1 for n in range(512) if comm + n in self.od and mapping + n in self.od]

    def _entry(self, word: int) -> MapEntry:
        index, sub = word >> 16, (word >> 8) & 0xFF
        e = entry_from_word(word, signed=False)
        if is_dummy(e):
            return e
        var = self.od.get_variable(index, sub) if index in self.od else None
        if var is not None and var.data_type == datatypes.REAL32:
            return MapEntry(index, sub, word & 0xFF, True, real=True)
        if var is not None and var.data_type is not None:
            return entry_from_word(word, signed=var.data_type in datatypes.SIGNED_TYPES)
        t, _ = _standard(index, sub)
        return entry_from_word(word, signed=t in datatypes.SIGNED_TYPES if t is not None else False)

    def read_pdo(self, kind: str, number: int) -> DevicePdo:
        """Read one PDO's COB-ID, transmission type and mapping from the device."""
        comm, mapping = _PDO_KINDS[kind]
        ci, mi = comm + number - 1, mapping + number - 1
        word = self.read(ci, 1)
        trans = self.read(ci, 2)
        inhibit = event = 0
        if kind == "tpdo" and trans > 240:    # the timing of an event-driven TPDO (0x18xx:03, :05)
            inhibit = self.read(ci, 3) if self.has(ci, 3) else 0
            event = self.read(ci, 5) if self.has(ci, 5) else 0
        count = self.read(mi, 0)
        if count > 64:
            raise self.fail(f"{self.label(mi, 0)} = {count}: more than 64 entries", MappingError)
        entries = tuple(self._entry(self.read(mi, s)) for s in range(1, count + 1))
        spec = PdoSpec(f"{kind}{number}", word & 0x1FFFFFFF, trans, entries, inhibit, event)
        return DevicePdo(kind, number, not word & COB_INVALID, bool(word & COB_NO_RTR), spec)

    def read_pdos(self, kind: str) -> list[DevicePdo]:
        return [self.read_pdo(kind, n) for n in self.pdo_numbers(kind)]

    def write_pdo(self, kind: str, number: int, spec: PdoSpec) -> DevicePdo:
        """Configure one PDO (CiA 301 procedure) and read it back; returns what the device holds."""
        comm, mapping = _PDO_KINDS[kind]
        ci, mi = comm + number - 1, mapping + number - 1
        self._check_pdo_objects(kind, number, ci, mi, spec)
        cur = self.read(ci, 1)
        rtr = cur & COB_NO_RTR
        try:
            if not cur & COB_INVALID:
                self.write(ci, 1, cur | COB_INVALID)
            if cur & 0x1FFFFFFF != spec.cob_id:
                self.write(ci, 1, spec.cob_id | rtr | COB_INVALID)
            self.write(ci, 2, spec.transmission_type)
            if kind == "tpdo" and not spec.synchronous:
                self._write_tpdo_timing(number, ci, spec)
            self.write(mi, 0, 0)
            for s, e in enumerate(spec.entries, start=1):
                self.write(mi, s, e.word)
            self.write(mi, 0, len(spec.entries))
            self.write(ci, 1, spec.cob_id | rtr)
        except SdoError as e:
            raise self.fail(f"{e.message}; if this device's PDO mapping is fixed, start with verify_only to use "
                            "it as it is", SdoError) from None
        got = self.read_pdo(kind, number)
        if not got.enabled or not _same_layout(got.spec, spec):
            state = "" if got.enabled else " (COB-ID still invalid)"
            raise self.fail(f"{got.label}: wrote {describe_layout(spec)}, reads back "
                            f"{describe_layout(got.spec)}{state}", ReadbackError)
        return got

    def _check_pdo_objects(self, kind: str, number: int, ci: int, mi: int, spec: PdoSpec) -> None:
        """Raise MappingError unless the EDS has PDO ``kind``/``number``'s communication object ``ci`` and mapping
        object ``mi`` with a mapping entry for each of ``spec``'s entries."""
        if not (self.has(ci) and self.has(mi)):
            raise self.fail(f"the EDS has no {kind}{number} (0x{ci:04X}/0x{mi:04X}) for {describe_layout(spec)}",
                            MappingError)
        for s in range(1, len(spec.entries) + 1):
            if not self.has(mi, s):
                raise self.fail(f"{kind}{number}: the EDS has no mapping entry 0x{mi:04X}:{s:02X} for "
                                f"{describe_layout(spec)}", MappingError)

    def _write_tpdo_timing(self, number: int, ci: int, spec: PdoSpec) -> None:
        """Write an event-driven TPDO's inhibit time (0x18xx:03, 100 us) and event timer (0x18xx:05, ms) where the
        EDS has them; MappingError when a non-zero one has no object to go to."""
        for sub, value, what in ((3, spec.inhibit_100us, "inhibit time"), (5, spec.event_timer_ms, "event timer")):
            if self.has(ci, sub):
                self.write(ci, sub, value)
            elif value:
                raise self.fail(f"tpdo{number}: the EDS has no {what} 0x{ci:04X}:{sub:02X} for "
                                f"{describe_layout(spec)}", MappingError)

    def disable_pdo(self, kind: str, number: int) -> DevicePdo:
        """Invalidate a PDO's COB-ID (bit 31) if it is valid; read back."""
        comm, _ = _PDO_KINDS[kind]
        ci = comm + number - 1
        cur = self.read(ci, 1)
        if not cur & COB_INVALID:
            self.write(ci, 1, cur | COB_INVALID)
        got = self.read_pdo(kind, number)
        if got.enabled:
            raise self.fail(f"{got.label}: COB-ID written invalid (bit 31) but reads back valid", ReadbackError)
        return got

    def apply_layout(self, kind: str, specs: Sequence[PdoSpec]) -> list[DevicePdo]:
        """Write ``specs`` (PDO number from the name, 'tpdo2' -> 2) and disable the device's other PDOs of ``kind``."""
        wanted = {_pdo_number(s, i + 1): s for i, s in enumerate(specs)}
        out = []
        for n in self.pdo_numbers(kind):
            if n in wanted:
                out.append(self.write_pdo(kind, n, wanted.pop(n)))
            else:
                out.append(self.disable_pdo(kind, n))
        if wanted:
            n, s = next(iter(wanted.items()))
            raise self.fail(f"the EDS has no {kind}{n} for {describe_layout(s)}", MappingError)
        return out

    def select_tpdos(self, pdos: Iterable[DevicePdo], needed: Mapping[tuple[int, int], str],
                     event_ok: Iterable[tuple[int, int]] = (),
                     optional: Iterable[tuple[int, int]] = ()) -> tuple[PdoSpec, ...]:
        """The enabled TPDOs carrying ``needed`` objects ({(index, sub): name}), checked for the codec.

        Each needed object must be in a TPDO sent on every SYNC, except those in
        ``event_ok``, which may instead be in an event-driven TPDO (type 254/255:
        sent on a change, with an event timer); those in ``optional`` may be absent.
        """
        pdos = list(pdos)
        event_ok, optional = set(event_ok), set(optional)
        chosen: dict[int, DevicePdo] = {}
        for key, name in needed.items():
            where = [p for p in pdos if p.enabled and any((e.index, e.subindex) == key for e in p.spec.entries)]
            sync = [p for p in where if p.spec.transmission_type == TRANS_SYNC_EVERY]
            if not sync and key in event_ok:
                sync = [p for p in where if p.spec.transmission_type in (254, 255)]
            obj = f"{name} 0x{key[0]:04X}:{key[1]:02X}"
            if not where and key in optional:
                continue
            if not where:
                raise self.fail(f"{obj} is not mapped in any enabled TPDO; the cyclic path needs it", MappingError)
            if not sync:
                raise self.fail(f"{obj} is mapped only in {where[0].label} with transmission type "
                                f"{where[0].spec.transmission_type}; the cyclic path needs it in a TPDO sent on "
                                f"every SYNC (type {TRANS_SYNC_EVERY})", MappingError)
            chosen.setdefault(sync[0].number, sync[0])
        specs = tuple(chosen[n].spec for n in sorted(chosen))
        for p in (chosen[n] for n in sorted(chosen)):
            self._check_codec(p)
        for p in pdos:
            if p.enabled and p.number not in chosen:
                self.report.notes.append(f"{p.label} ({describe_layout(p.spec)}) is enabled but carries nothing "
                                         "the harness reads; ignored")
        return specs

    def select_rpdos(self, pdos: Iterable[DevicePdo], needed: Mapping[tuple[int, int], str],
                     allowed: Mapping[tuple[int, int], str]) -> tuple[PdoSpec, ...]:
        """The enabled RPDOs carrying ``needed`` objects, each needed object exactly once; other entries must be
        dummies or in ``allowed`` (the master fills those with fixed values)."""
        pdos = [p for p in pdos if p.enabled]
        known = {**needed, **allowed}
        used = []
        for p in pdos:
            keys = [(e.index, e.subindex) for e in p.spec.entries if not is_dummy(e)]
            if not any(k in needed for k in keys):
                if keys:
                    self.report.notes.append(f"{p.label} ({describe_layout(p.spec)}) is enabled but the master never "
                                             "sends it")
                continue
            for k in keys:
                if k not in known:
                    raise self.fail(f"{p.label} maps 0x{k[0]:04X}:{k[1]:02X}, which the master does not drive "
                                    f"({describe_layout(p.spec)}); map only controlword/target torque, or let the "
                                    "harness write its layout", MappingError)
            self._check_codec(p)
            used.append(p)
        for key, name in needed.items():
            n = sum((e.index, e.subindex) == key for p in used for e in p.spec.entries)
            if n != 1:
                raise self.fail(f"{name} 0x{key[0]:04X}:{key[1]:02X} is mapped in {n} enabled RPDOs; it must be "
                                "in exactly one", MappingError)
        return tuple(p.spec for p in used)

    def _check_codec(self, p: DevicePdo) -> None:
        if p.spec.cob_id > 0x7FF:
            raise self.fail(f"{p.label} uses a 29-bit COB-ID 0x{p.spec.cob_id:08X}; the harness uses 11-bit "
                            "identifiers", MappingError)
        try:
            PdoCodec.compile(p.spec)
        except PdoLayoutError as e:
            raise self.fail(f"{p.label}: {e}", MappingError) from None
