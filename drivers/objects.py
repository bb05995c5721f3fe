"""CANopen identifiers: COB-IDs, object indices and the default PDO layouts (CiA 301, 401, 402).

Both the master-side drivers and the plant simulator's devices take every
identifier from here, so a COB-ID or an object index is written once.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum, StrEnum

# ----------------------------------------------------------------- CiA 301 COB-ID bases
NMT_COB_ID = 0x000
SYNC_COB_ID = 0x080
EMCY_BASE = 0x080
TPDO_BASE = (0x180, 0x280, 0x380, 0x480)
RPDO_BASE = (0x200, 0x300, 0x400, 0x500)
SDO_TX_BASE = 0x580  # server -> client
SDO_RX_BASE = 0x600  # client -> server
HEARTBEAT_BASE = 0x700

#: COB-ID of the RPDO that all drives receive in the shared-RPDO layout (one torque slot each).
SHARED_RPDO_COB_ID = 0x210


def tpdo_cob_id(node_id: int, pdo: int) -> int:
    """Default COB-ID of TPDO ``pdo`` (1-4) of ``node_id`` (predefined connection set)."""
    return TPDO_BASE[pdo - 1] + node_id


def rpdo_cob_id(node_id: int, pdo: int) -> int:
    """Default COB-ID of RPDO ``pdo`` (1-4) of ``node_id`` (predefined connection set)."""
    return RPDO_BASE[pdo - 1] + node_id


class Nmt(IntEnum):
    """NMT command specifiers (CiA 301)."""

    START = 0x01
    STOP = 0x02
    PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(IntEnum):
    """NMT states as carried in the heartbeat (CiA 301)."""

    BOOTUP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


# ----------------------------------------------------------------- object indices
class Obj(IntEnum):
    """Object dictionary indices used by the harness."""

    DEVICE_TYPE = 0x1000
    ERROR_REGISTER = 0x1001
    COMM_CYCLE_PERIOD = 0x1006      # us
    SYNC_WINDOW = 0x1007            # us
    CONSUMER_HEARTBEAT = 0x1016     # sub i: (node << 16) | ms
    PRODUCER_HEARTBEAT = 0x1017     # ms
    IDENTITY = 0x1018               # 1 vendor, 2 product, 3 revision, 4 serial
    RPDO_COMM = 0x1400
    RPDO_MAP = 0x1600
    TPDO_COMM = 0x1800
    TPDO_MAP = 0x1A00
    # CiA 401 generic I/O: 16-bit analogue inputs (the strain gauge's ADC counts)
    ANALOG_INPUT_16 = 0x6401
    # CiA 402 drives
    ABORT_CONNECTION = 0x6007       # reaction to a lost master heartbeat
    ERROR_CODE = 0x603F
    CONTROLWORD = 0x6040
    STATUSWORD = 0x6041
    QUICK_STOP_OPTION = 0x605A
    MODES_OF_OPERATION = 0x6060
    MODES_DISPLAY = 0x6061
    POSITION_ACTUAL = 0x6064        # increments
    VELOCITY_ACTUAL = 0x606C        # increments/s
    TARGET_TORQUE = 0x6071          # per-mille of rated torque
    MAX_TORQUE = 0x6072             # per-mille of rated torque
    RATED_TORQUE = 0x6076           # mN*m
    TORQUE_ACTUAL = 0x6077          # per-mille of rated torque
    SUPPORTED_MODES = 0x6502        # bit 9 = cyclic synchronous torque


#: 0x1000 device types: low 16 bits = profile number.
PROFILE_DRIVE = 402
PROFILE_IO = 401
DEVICE_TYPE_DRIVE = 0x00020192      # 402, servo drive (type bits 0x0002)
DEVICE_TYPE_GAUGE = 0x00040191      # 401, analogue inputs (bit 18)

MODE_CST = 10                       # cyclic synchronous torque
SUPPORTED_MODES_CST_BIT = 9

#: CiA 301 dummy mapping objects (for slots a device does not use in a shared PDO).
DUMMY_INT16 = 0x0003
DUMMY_UINT16 = 0x0006
DUMMY_UINT32 = 0x0007

#: Transmission type "synchronous, every SYNC" (CiA 301): RPDO acts at the next SYNC, TPDO sent on each SYNC.
TRANS_SYNC_EVERY = 1
TRANS_EVENT = 255


# ----------------------------------------------------------------- PDO layouts
@dataclass(frozen=True)
class MapEntry:
    """One mapped object: index, subindex, size in bits, signedness; ``real``: a REAL32 (IEEE 754 single)."""

    index: int
    subindex: int
    bits: int
    signed: bool
    real: bool = False

    @property
    def word(self) -> int:
        """The 32-bit mapping word as written to 0x16xx / 0x1Axx."""
        return (self.index << 16) | (self.subindex << 8) | self.bits


@dataclass(frozen=True)
class PdoSpec:
    """A PDO: its communication parameters and its mapping.

    ``inhibit_100us``: inhibit time (0x18xx:03, multiples of 100 us), the shortest
    interval between two transmissions of an event-driven TPDO; ``event_timer_ms``
    (0x18xx:05, ms): an event-driven TPDO is sent at least this often even without a
    change (0 = only on changes).  Both are 0 for synchronous PDOs and RPDOs.
    """

    name: str
    cob_id: int
    transmission_type: int
    entries: tuple[MapEntry, ...]
    inhibit_100us: int = 0
    event_timer_ms: int = 0

    @property
    def synchronous(self) -> bool:
        """Sent on SYNC (CiA 301 transmission types 0-240)."""
        return self.transmission_type <= 240

    @property
    def dlc(self) -> int:
        """Data length in bytes."""
        return sum(e.bits for e in self.entries) // 8


CONTROLWORD = MapEntry(Obj.CONTROLWORD, 0, 16, False)
TARGET_TORQUE = MapEntry(Obj.TARGET_TORQUE, 0, 16, True)
STATUSWORD = MapEntry(Obj.STATUSWORD, 0, 16, False)
POSITION_ACTUAL = MapEntry(Obj.POSITION_ACTUAL, 0, 32, True)
VELOCITY_ACTUAL = MapEntry(Obj.VELOCITY_ACTUAL, 0, 32, True)
TORQUE_ACTUAL = MapEntry(Obj.TORQUE_ACTUAL, 0, 16, True)
STRAIN_COUNTS = MapEntry(Obj.ANALOG_INPUT_16, 1, 16, True)
DUMMY16 = MapEntry(DUMMY_INT16, 0, 16, True)


def drive_rpdos(node_id: int, shared: bool = False, slot: int | None = None, n_drives: int = 3) -> tuple[PdoSpec, ...]:
    """RPDOs of drive ``node_id``.

    Default: RPDO1 = controlword + target torque, synchronous.  Shared layout:
    RPDO1 = the shared frame (``SHARED_RPDO_COB_ID``) with ``n_drives`` 16-bit torque
    slots, this drive's own at ``slot`` (0-based) and dummies elsewhere; RPDO2 =
    controlword alone on the drive's own COB-ID, event-driven (sent on changes).
    """
    if not shared:
        return (PdoSpec("rpdo1", rpdo_cob_id(node_id, 1), TRANS_SYNC_EVERY, (CONTROLWORD, TARGET_TORQUE)),)
    if slot is None:
        slot = node_id - 1
    entries = tuple(TARGET_TORQUE if i == slot else DUMMY16 for i in range(n_drives))
    return (PdoSpec("rpdo1", SHARED_RPDO_COB_ID, TRANS_SYNC_EVERY, entries),
            PdoSpec("rpdo2", rpdo_cob_id(node_id, 2), TRANS_EVENT, (CONTROLWORD,)))


#: default inhibit time (us) and event timer (ms) of the compact layout's statusword TPDO
STATUSWORD_INHIBIT_US = 5000
STATUSWORD_EVENT_MS = 100


class MappingMode(StrEnum):
    """How a drive's PDO mapping is had."""

    WRITE = "write"                #: the master writes its layout
    VERIFY = "verify"              #: the drive's own mapping is read and used


class TpdoLayout(StrEnum):
    """How a drive's feedback is laid out in its TPDOs (see :func:`drive_tpdos`)."""

    COMPACT = "compact"    #: position + velocity every SYNC, the statusword event-driven
    CLASSIC = "classic"    #: statusword + position + torque actual, then velocity, both every SYNC


def drive_tpdos(node_id: int, layout: TpdoLayout | str = TpdoLayout.CLASSIC,
                statusword_inhibit_us: int = STATUSWORD_INHIBIT_US,
                statusword_event_ms: int = STATUSWORD_EVENT_MS) -> tuple[PdoSpec, ...]:
    """TPDOs of a drive.

    ``"classic"``: TPDO1 = statusword, position, torque actual (8 bytes); TPDO2 =
    velocity (4 bytes); both every SYNC.  ``"compact"``: TPDO1 = statusword (2 bytes),
    event-driven (type 255: sent when it changes, at most every ``statusword_inhibit_us``
    us, at least every ``statusword_event_ms`` ms); TPDO2 = position, velocity (8 bytes),
    every SYNC; no torque actual.
    """
    try:
        layout = TpdoLayout(layout)
    except ValueError:
        raise ValueError(f"TPDO layout {layout!r}: must be one of {', '.join(m.value for m in TpdoLayout)}") from None
    if layout is TpdoLayout.COMPACT:
        if statusword_inhibit_us % 100:
            raise ValueError(f"statusword inhibit time {statusword_inhibit_us} us: must be a multiple of 100 us")
        return (PdoSpec("tpdo1", tpdo_cob_id(node_id, 1), TRANS_EVENT, (STATUSWORD,),
                        statusword_inhibit_us // 100, statusword_event_ms),
                PdoSpec("tpdo2", tpdo_cob_id(node_id, 2), TRANS_SYNC_EVERY, (POSITION_ACTUAL, VELOCITY_ACTUAL)))
    return (PdoSpec("tpdo1", tpdo_cob_id(node_id, 1), TRANS_SYNC_EVERY, (STATUSWORD, POSITION_ACTUAL, TORQUE_ACTUAL)),
            PdoSpec("tpdo2", tpdo_cob_id(node_id, 2), TRANS_SYNC_EVERY, (VELOCITY_ACTUAL,)))


def gauge_tpdos(node_id: int, value: MapEntry = STRAIN_COUNTS) -> tuple[PdoSpec, ...]:
    """TPDO of the strain-gauge node: TPDO1 = its measured value (default the ADC counts of the bridge, 0x6401:01),
    every SYNC."""
    return (PdoSpec("tpdo1", tpdo_cob_id(node_id, 1), TRANS_SYNC_EVERY, (value,)),)


#: the data types a gauge's measured value may have: name -> (bits, signed, real)
VALUE_TYPES: dict[str, tuple[int, bool, bool]] = {"INTEGER16": (16, True, False), "INTEGER32": (32, True, False),
                                                  "REAL32": (32, True, True)}
#: CiA 404 measuring devices: process value of analogue input 1 (the profile's default for a gauge)
AI_PROCESS_VALUE = 0x7130
PROFILE_MEASURING = 404
#: the default measured value of a gauge per device profile: (index, sub-index)
GAUGE_VALUE_DEFAULTS = {PROFILE_IO: (Obj.ANALOG_INPUT_16, 1), PROFILE_MEASURING: (AI_PROCESS_VALUE, 1)}


def value_entry(index: int, sub: int, type_name: str) -> MapEntry:
    """The mapping entry of a measured value of data type ``type_name`` (:data:`VALUE_TYPES`)."""
    try:
        bits, signed, real = VALUE_TYPES[type_name]
    except KeyError:
        raise ValueError(f"value type {type_name!r}: must be one of {', '.join(VALUE_TYPES)}") from None
    return MapEntry(index, sub, bits, signed, real)


# ----------------------------------------------------------------- EMCY
#: Emergency error codes (CiA 301 / CiA 402) and their meanings.
EMCY_MEANINGS: dict[int, str] = {
    0x0000: "error reset or no error",
    0x1000: "generic error",
    0x2310: "continuous over-current (device output side)",
    0x2320: "short circuit / earth leakage (device output side)",
    0x3210: "DC link over-voltage",
    0x3220: "DC link under-voltage",
    0x4210: "excess temperature (device)",
    0x5530: "data storage (non-volatile memory) error",
    0x6100: "internal software error",
    0x7121: "motor blocked",
    0x7305: "incremental sensor 1 fault (encoder)",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    0x8130: "life guard error or heartbeat error",
    0x8140: "recovered from bus off",
    0x8210: "PDO not processed due to length error",
    0x8220: "PDO length exceeded",
    0x8240: "unexpected SYNC data length",
    0x8250: "RPDO timeout",
    0x8611: "following error",
    0xFF00: "device specific",
}


def emcy_meaning(code: int) -> str:
    """Meaning of an EMCY error code: exact match, else its class (high byte), else 'unknown'."""
    if code in EMCY_MEANINGS:
        return EMCY_MEANINGS[code]
    for mask in (0xFFF0, 0xFF00, 0xF000):
        if code & mask in EMCY_MEANINGS:
            return EMCY_MEANINGS[code & mask] + f" (class of 0x{code:04X})"
    return "unknown error code"
