"""Robot, drive, sensor and bus parameters, loaded from TOML and validated.

All quantities are SI (m, kg, s, rad, N, N*m) unless a field's docstring says
otherwise; device units (encoder increments, per-mille torque, ADC counts)
appear only as *conversion factors* here and are applied in ``drivers/``.

Frames
------
* The base frame has z vertical (up).  Joint 1 (``q1``) rotates the plane of
  the linkage about z.
* In the linkage plane, angles ``q2`` (link 1 and its parallel link 3) and
  ``q3`` (link 2 and its parallel link 4) are measured from the horizontal
  radial axis, positive upwards.  Link 1 points along ``u(q2) = (cos q2, sin q2)``,
  link 2 along ``u(q3)``; link 4 passes through the end A of link 1 and its
  elastic portion (length ``beam.length``) runs from A along ``-u(q3)``.
* The elastic deflection ``w`` of link 4 is horizontal, perpendicular to the
  linkage plane, positive in the direction of increasing ``q1``.

Errors in a file are reported as one line by :class:`ConfigError`, naming the
file, the key, the offending value and what is allowed.
"""
from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from enum import Enum, StrEnum
from importlib import resources
from pathlib import Path
from typing import Any

from drivers.objects import MappingMode, TpdoLayout

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on 3.10 only
    import tomli as tomllib


class ConfigError(ValueError):
    """A configuration problem, with a one-line message naming where it is."""


class RobotKind(StrEnum):
    """What robot a description is (``kind``)."""

    FIVEBAR = "fivebar"            #: three drives, links 1-4, the beam the elastic portion of link 4
    SINGLE_LINK = "single_link"    #: one drive on a hub, the beam clamped to it


def _f(default: Any, unit: str, doc: str, *, gt: float | None = None, ge: float | None = None,
       le: float | None = None, lt: float | None = None, choices: tuple | None = None,
       items: str | None = None) -> Any:
    """A dataclass field carrying its unit, documentation and allowed range.

    ``items="int"``: a list of whole numbers of any length, each within the range.
    """
    meta = {"unit": unit, "doc": doc, "gt": gt, "ge": ge, "le": le, "lt": lt, "choices": choices, "items": items}
    if isinstance(default, (list, tuple)):
        frozen = tuple(default)
        return field(default_factory=lambda: frozen, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class BeamParams:
    """The flexible (elastic) strip: a uniform Euler-Bernoulli beam, clamped at its root.

    Bending is about the strip's vertical axis (deflection horizontal), so the
    second moment of area is ``width * thickness**3 / 12``.
    """

    length: float = _f(0.5, "m", "elastic length h4 (5-bar) or L (single link)", gt=0.0)
    youngs_modulus: float = _f(70e9, "Pa", "Young's modulus E", gt=0.0)
    density: float = _f(2700.0, "kg/m^3", "material density", gt=0.0)
    width: float = _f(0.050, "m", "cross-section height, vertical (not the bending direction)", gt=0.0)
    thickness: float = _f(0.002, "m", "cross-section thickness, in the bending direction", gt=0.0)
    n_modes: int = _f(3, "-", "number of clamped-free modes retained", ge=1, le=40)
    damping_ratio: float = _f(0.005, "-", "modal damping ratio (all modes)", ge=0.0, lt=1.0)
    payload_mass: float = _f(0.0, "kg", "point mass at the tip", ge=0.0)
    payload_inertia: float = _f(0.0, "kg*m^2", "rotary inertia of the tip body about the bending axis", ge=0.0)
    gauge_position: float = _f(0.01, "m", "distance of the strain gauge from the root", ge=0.0)

    @property
    def second_moment(self) -> float:
        """Second moment of area about the bending axis (m^4)."""
        return self.width * self.thickness ** 3 / 12.0

    @property
    def ei(self) -> float:
        """Flexural rigidity E*I (N*m^2)."""
        return self.youngs_modulus * self.second_moment

    @property
    def rho(self) -> float:
        """Mass per unit length (kg/m)."""
        return self.density * self.width * self.thickness

    @property
    def mass(self) -> float:
        """Mass of the strip, payload excluded (kg)."""
        return self.rho * self.length


@dataclass(frozen=True)
class LinkParams:
    """A rigid link of the parallelogram.

    ``inertia`` is ``(I11, I22, I33)`` about the link's centre of gravity:
    I11 about the normal to the linkage plane, I22 about the in-plane normal to
    the link, I33 about the link's own axis.
    """

    length: float = _f(0.3, "m", "joint-to-joint length", gt=0.0)
    mass: float = _f(0.3, "kg", "mass", gt=0.0)
    com: float = _f(0.15, "m", "distance of the centre of gravity from the link's driven joint")
    inertia: tuple = _f((2.25e-3, 2.25e-3, 1.0e-6), "kg*m^2", "(I11, I22, I33) about the CoG")


@dataclass(frozen=True)
class JointParams:
    """A motor joint, on the output (joint) side of its gearbox."""

    hub_inertia: float = _f(1.0e-3, "kg*m^2", "motor hub inertia reflected to the joint", ge=0.0)
    viscous: float = _f(0.01, "N*m*s/rad", "viscous friction", ge=0.0)
    coulomb: float = _f(0.02, "N*m", "Coulomb friction", ge=0.0)
    position_min: float = _f(-math.pi, "rad", "lower joint limit")
    position_max: float = _f(math.pi, "rad", "upper joint limit")
    velocity_max: float = _f(6.0, "rad/s", "joint speed limit", gt=0.0)
    initial_position: float = _f(0.0, "rad", "position at plant start")
    brake: bool = _f(True, "-", "holding brake (simulated plant): the joint is held while its drive is not "
                                "OPERATION ENABLED or QUICK STOP ACTIVE")


@dataclass(frozen=True)
class DriveParams:
    """A CiA 402 servo drive and its device-unit conversions (used by ``drivers/``)."""

    node_id: int = _f(1, "-", "CANopen node ID", ge=1, le=127)
    gear_ratio: float = _f(10.0, "-", "motor turns per joint turn", gt=0.0)
    encoder_increments: int = _f(16384, "increments/rev", "motor encoder increments per motor revolution", ge=1)
    rated_torque: float = _f(0.5, "N*m", "motor rated torque (object 0x6076, stored in mN*m)", gt=0.0)
    max_torque_permille: int = _f(2000, "per-mille", "torque limit (object 0x6072) in per-mille of rated",
                                   ge=1, le=65535)
    velocity_increments_per_s: int = _f(1, "-", "velocity actual 0x606C unit: increments/s divided by this", ge=1)
    eds: str = _f("", "-", "the drive's EDS file (relative to the TOML file; empty: the packaged fivebar_drive.eds)")
    vendor_id: int = _f(0, "-", "expected vendor ID 0x1018:01 (0: not checked)", ge=0, le=0xFFFFFFFF)
    product_code: int = _f(0, "-", "expected product code 0x1018:02 (0: not checked)", ge=0, le=0xFFFFFFFF)
    mapping: MappingMode = _f(MappingMode.WRITE, "-", "PDO mapping: 'write' (the harness writes its layout) or "
                                                      "'verify' (the drive's own mapping is read and used)",
                              choices=tuple(MappingMode))
    tpdo_numbers: tuple = _f((), "-", "TPDO numbers (1-512) for the layout's TPDOs, in order (empty: 1, 2, ...)",
                             ge=1, le=512, items="int")
    tpdo_cob_ids: tuple = _f((), "-", "COB-IDs (11-bit) of the layout's TPDOs, in order (empty: 0x180 + node, ...)",
                             ge=1, le=0x7FF, items="int")
    rpdo_numbers: tuple = _f((), "-", "RPDO numbers (1-512) for the layout's RPDOs, in order (empty: 1, 2, ...)",
                             ge=1, le=512, items="int")
    rpdo_cob_ids: tuple = _f((), "-", "COB-IDs (11-bit) of the layout's RPDOs, in order (empty: 0x200 + node, ...)",
                             ge=1, le=0x7FF, items="int")

    def __post_init__(self) -> None:
        object.__setattr__(self, "mapping", MappingMode(self.mapping))


@dataclass(frozen=True)
class GaugeParams:
    """A strain-gauge bridge node: gauge, Wheatstone bridge, amplifier and ADC."""

    node_id: int = _f(4, "-", "CANopen node ID", ge=1, le=127)
    gauge_factor: float = _f(2.0, "-", "gauge factor k", gt=0.0)
    bridge_arms: int = _f(2, "-", "active arms of the Wheatstone bridge (1, 2 or 4)", choices=(1, 2, 4))
    excitation: float = _f(5.0, "V", "bridge excitation voltage", gt=0.0)
    amplifier_gain: float = _f(500.0, "-", "instrumentation amplifier gain", gt=0.0)
    adc_bits: int = _f(16, "bits", "ADC resolution (signed, two's complement)", ge=8, le=32)
    adc_range: float = _f(5.0, "V", "ADC full scale (+/-)", gt=0.0)
    noise_std: float = _f(2.0e-7, "strain", "gauge noise standard deviation (referred to strain)", ge=0.0)
    eds: str = _f("", "-", "the node's EDS file (relative to the TOML file; empty: the packaged strain_gauge.eds)")
    vendor_id: int = _f(0, "-", "expected vendor ID 0x1018:01 (0: not checked)", ge=0, le=0xFFFFFFFF)
    product_code: int = _f(0, "-", "expected product code 0x1018:02 (0: not checked)", ge=0, le=0xFFFFFFFF)
    profile: int = _f(401, "-", "device profile 0x1000 must show: 401 (analogue I/O) or 404 (measuring device)",
                      choices=(401, 404))
    value_index: int = _f(0, "-", "object of the measured value the TPDO carries (0: the profile's, 0x6401 for CiA "
                                  "401, 0x7130 for CiA 404)", ge=0, le=0xFFFF)
    value_subindex: int = _f(1, "-", "sub-index of the measured value", ge=0, le=0xFF)
    value_type: str = _f("INTEGER16", "-", "data type of the measured value", choices=("INTEGER16", "INTEGER32",
                                                                                         "REAL32"))
    unit: str = _f("counts", "-", "what the value counts, times scale: 'counts' (ADC counts: the bridge chain "
                                  "above gives the strain), 'mV/V' (bridge output: strain = 4 v / (arms k) / 1000), "
                                  "'strain', 'microstrain'", choices=("counts", "mV/V", "strain", "microstrain"))
    scale: float = _f(1.0, "-", "factor on the value before its unit (a CiA 404 decimal scaling, 0.001 for a value "
                                "in 1/1000 of the unit)", gt=0.0)
    full_scale: float = _f(0.0, "-", "unit 'counts': unused (the ADC's range saturates); other units: the value "
                                     "(as sent) at which the node saturates, 0 = never", ge=0.0)
    mapping: MappingMode = _f(MappingMode.WRITE, "-", "PDO mapping: 'write' (TPDO1 = the value) or 'verify' (the "
                                                      "node's own mapping is read and used)",
                              choices=tuple(MappingMode))

    def __post_init__(self) -> None:
        object.__setattr__(self, "mapping", MappingMode(self.mapping))

    @property
    def value(self) -> tuple[int, int]:
        """(index, sub-index) of the measured value."""
        return (self.value_index or (0x7130 if self.profile == 404 else 0x6401), self.value_subindex)

    @property
    def strain_per_unit(self) -> float:
        """Strain represented by one unit of the value the node sends (strain/unit): ``scale`` times the unit's."""
        if self.unit == "counts":
            per = self.strain_per_count
        elif self.unit == "mV/V":
            per = 1e-3 * 4.0 / (self.bridge_arms * self.gauge_factor)
        else:
            per = 1e-6 if self.unit == "microstrain" else 1.0
        return self.scale * per

    @property
    def strain_per_count(self) -> float:
        """Strain represented by one ADC count (strain/count)."""
        volts_per_count = self.adc_range / (2 ** (self.adc_bits - 1))
        # bridge output = excitation * arms/4 * k * strain
        volts_per_strain = self.excitation * self.bridge_arms / 4.0 * self.gauge_factor * self.amplifier_gain
        return volts_per_count / volts_per_strain


@dataclass(frozen=True)
class BusParams:
    """The CAN bus and the CANopen cycle."""

    bitrate: int = _f(1_000_000, "bit/s", "CAN bitrate", gt=0)
    rate_hz: float = _f(500.0, "Hz", "control rate = SYNC rate (0x1006 = 1e6/rate us)", gt=0.0, le=10000.0)
    sync_window_us: int = _f(1800, "us", "sync window 0x1007: RPDOs must arrive within this after SYNC", ge=0)
    master_node_id: int = _f(127, "-", "node ID of the master's heartbeat", ge=1, le=127)
    heartbeat_ms: int = _f(100, "ms", "heartbeat producer time of drives and master", ge=1, le=65535)
    heartbeat_consumer_ms: int = _f(300, "ms", "consumer time for a peer's heartbeat", ge=1, le=65535)
    bus_load_budget: float = _f(0.7, "-", "worst-case bus load allowed", gt=0.0, le=1.0)
    shared_rpdo: bool = _f(True, "-", "one RPDO COB-ID shared by all drives (one torque slot each); controlwords "
                                      "in event-driven RPDO2s (false: controlword + torque in each drive's RPDO1)")
    tpdo_layout: TpdoLayout = _f(TpdoLayout.COMPACT, "-", "drive TPDOs: 'compact' = position + velocity every "
                                 "SYNC, statusword event-driven; 'classic' = statusword + position + torque actual, "
                                 "then velocity, both every SYNC", choices=tuple(TpdoLayout))
    statusword_inhibit_us: int = _f(5000, "us", "compact layout: inhibit time of the statusword TPDO (0x1800:03, a "
                                                "multiple of 100 us)", ge=0, le=6553500)
    statusword_event_ms: int = _f(100, "ms", "compact layout: event timer of the statusword TPDO (0x1800:05; "
                                             "0 = on changes only)", ge=0, le=65535)
    busy_wait_us: int = _f(300, "us", "real-time runs: for this long after each SYNC the loop polls the bus for the "
                                      "cycle's TPDOs without sleeping (0 = it sleeps until each frame; never with "
                                      "the embedded plant in the loop's process)", ge=0, le=1_000_000)
    transition_timeout_ms: int = _f(500, "ms", "the longest a drive may take for one CiA 402 power transition "
                                               "(enable, fault reset) before the start-up gives up naming it; at "
                                               "least 10 SYNC periods; the whole power sequence gets 6 of them, at "
                                               "least 3 s", ge=10, le=60_000)
    sync_producer: str = _f("auto", "-", "real-time runs: who sends the master's SYNC, heartbeat and held RPDOs: "
                                         "'process' (a process of its own at real-time priority), 'thread' (a thread "
                                         "with a bus handle of its own), 'loop' (the loop's thread), 'auto' "
                                         "(process; the loop on python-can's in-process virtual bus)",
                            choices=("auto", "process", "thread", "loop"))

    def __post_init__(self) -> None:
        object.__setattr__(self, "tpdo_layout", TpdoLayout(self.tpdo_layout))

    @property
    def period(self) -> float:
        """Communication cycle period (s)."""
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class ControllerChoice:
    """The ``[controller]`` table: which controller runs and its parameters.

    ``name``: a controller registered in the entry-point group ``fivebar_hil.controllers``
    (``"default"``, ``"pd-gravity"``, ...) or ``"module:Class"``; ``None`` = the default.
    ``params``: every other key of the table, passed to the controller's constructor as
    keyword arguments (plain TOML values; the controller checks them).
    """

    name: str | None = None
    params: Mapping[str, Any] = field(default_factory=dict, hash=False)


@dataclass(frozen=True)
class RobotConfig:
    """A whole robot description: kind, mechanics, drives, sensors and bus.

    ``kind`` is ``"fivebar"`` (three drives, links 1-4, beam = elastic portion
    of link 4) or ``"single_link"`` (one drive on a hub, beam clamped to it).
    For the single link only ``joints[0]``, ``drives[0]``, ``beam`` and
    ``gauge`` are used.
    """

    name: str = _f("fivebar-default", "-", "description name")
    kind: RobotKind = _f(RobotKind.FIVEBAR, "-", "robot kind", choices=tuple(RobotKind))
    gravity: float = _f(9.81, "m/s^2", "gravitational acceleration", ge=0.0)
    beam: BeamParams = field(default_factory=BeamParams)
    links: tuple = field(default_factory=tuple)
    joints: tuple = field(default_factory=tuple)
    drives: tuple = field(default_factory=tuple)
    gauge: GaugeParams = field(default_factory=GaugeParams)
    bus: BusParams = field(default_factory=BusParams)
    controller: ControllerChoice = field(default_factory=ControllerChoice)
    source: str = "<defaults>"

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", RobotKind(self.kind))

    @property
    def n_joints(self) -> int:
        """Number of motor joints (3 for the 5-bar, 1 for the single link)."""
        return 3 if self.kind is RobotKind.FIVEBAR else 1


# --------------------------------------------------------------------------- loading

_SECTIONS = {"beam": BeamParams, "gauge": GaugeParams, "bus": BusParams}
_LISTS = {"links": LinkParams, "joints": JointParams, "drives": DriveParams}


def _check_value(path: str, where: str, key: str, value: Any, f: dataclasses.Field) -> Any:
    """``value`` of ``[where] key`` checked against the field's type, range and choices (one-line ConfigError)."""
    meta = f.metadata
    want = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))

    def fail(why: str) -> ConfigError:
        return ConfigError(f"{path}: [{where}] {key} = {value!r}: {why}")

    choices = meta.get("choices")
    if choices and isinstance(choices[0], Enum):
        return _check_enum(value, type(choices[0]), fail)
    check = _CHECKS.get(want, _check_number)
    return check(value, meta, want, fail)


def _check_enum(value: Any, kind: type[Enum], fail: Callable[[str], ConfigError]) -> Enum:
    if not isinstance(value, str) or value not in {m.value for m in kind}:
        raise fail("must be one of " + ", ".join(repr(m.value) for m in kind))
    return kind(value)


def _check_bool(value: Any, meta: Mapping, want: str, fail: Callable[[str], ConfigError]) -> bool:
    if not isinstance(value, bool):
        raise fail("must be true or false")
    return value


def _check_str(value: Any, meta: Mapping, want: str, fail: Callable[[str], ConfigError]) -> str:
    if not isinstance(value, str):
        raise fail("must be a string")
    if meta.get("choices") and value not in meta["choices"]:
        raise fail("must be one of " + ", ".join(repr(c) for c in meta["choices"]))
    return value


def _check_tuple(value: Any, meta: Mapping, want: str, fail: Callable[[str], ConfigError]) -> tuple:
    unit = meta.get("unit", "")
    if meta.get("items") == "int":
        if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            raise fail("must be a list of whole numbers")
        for v in value:
            if (meta.get("ge") is not None and v < meta["ge"]) or (meta.get("le") is not None and v > meta["le"]):
                raise fail(f"{v} is outside [{meta['ge']:g}, {meta['le']:g}]")
        if len(set(value)) != len(value):
            raise fail("must not repeat a value")
        return tuple(value)
    if (not isinstance(value, list) or len(value) != 3
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
        raise fail(f"must be a list of three numbers ({unit})")
    if not all(math.isfinite(v) and v >= 0 for v in value):
        raise fail(f"must be three finite non-negative numbers ({unit})")
    return tuple(float(v) for v in value)


#: the bounds of a number field: metadata key and its comparison
_BOUNDS = (("gt", ">", lambda v, b: v > b), ("ge", ">=", lambda v, b: v >= b),
           ("lt", "<", lambda v, b: v < b), ("le", "<=", lambda v, b: v <= b))


def _check_number(value: Any, meta: Mapping, want: str, fail: Callable[[str], ConfigError]) -> float | int:
    unit = meta.get("unit", "")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise fail(f"must be a number ({unit})")
    if want == "int":
        if isinstance(value, float):
            if not value.is_integer():
                raise fail(f"must be a whole number ({unit})")
            value = int(value)
    else:
        value = float(value)
    if not math.isfinite(value):
        raise fail(f"must be finite ({unit})")
    if any(meta.get(k) is not None and not ok(value, meta[k]) for k, _, ok in _BOUNDS):
        rng = [f"{op} {meta[k]:g}" for k, op, _ in _BOUNDS if meta.get(k) is not None]
        raise fail(f"must be {' and '.join(rng)} ({unit})")
    if meta.get("choices") and value not in meta["choices"]:
        raise fail("must be one of " + ", ".join(str(c) for c in meta["choices"]))
    return value


_CHECKS: dict[str, Callable[..., Any]] = {"bool": _check_bool, "str": _check_str, "tuple": _check_tuple}


def _build(cls: type, table: Any, path: str, where: str, base: Any = None) -> Any:
    if not isinstance(table, Mapping):
        raise ConfigError(f"{path}: [{where}] must be a table of key = value pairs")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.metadata}
    kwargs = {}
    for key, value in table.items():
        if key not in fields:
            raise ConfigError(f"{path}: [{where}] unknown key {key!r}; allowed: {', '.join(fields)}")
        kwargs[key] = _check_value(path, where, key, value, fields[key])
    obj = cls(**kwargs) if base is None else dataclasses.replace(base, **kwargs)
    return obj


def _controller_table(table: Any, path: str, base: ControllerChoice | None) -> ControllerChoice:
    """``[controller]``: ``name`` (string) and the controller's own parameters (any other keys)."""
    if not isinstance(table, Mapping):
        raise ConfigError(f"{path}: [controller] must be a table of key = value pairs")
    params = dict(table)
    name = params.pop("name", None)
    if name is not None and (not isinstance(name, str) or not name.strip()):
        raise ConfigError(f"{path}: [controller] name = {name!r}: must be a registered controller name or "
                          "'module:Class'")
    if base is not None and (name is None or name == base.name):
        name = base.name if name is None else name
        params = {**base.params, **params}
    return ControllerChoice(name, params)


def _check_shape(cfg: RobotConfig, path: str) -> None:
    """As many [[joints]] and [[drives]] as the robot has joints; a 5-bar: four [[links]] forming a
    parallelogram (link 3 as long as link 1, link 4 as link 2, to 1e-9 m)."""
    n = cfg.n_joints
    if len(cfg.joints) != n:
        raise ConfigError(f"{path}: [[joints]] has {len(cfg.joints)} entries; a {cfg.kind} robot needs {n}")
    if len(cfg.drives) != n:
        raise ConfigError(f"{path}: [[drives]] has {len(cfg.drives)} entries; a {cfg.kind} robot needs {n}")
    if cfg.kind is not RobotKind.FIVEBAR:
        return
    if len(cfg.links) != 4:
        raise ConfigError(f"{path}: [[links]] has {len(cfg.links)} entries; a fivebar robot needs 4")
    l1, l2, l3, l4 = (lk.length for lk in cfg.links)
    if abs(l3 - l1) > 1e-9 or abs(l4 - l2) > 1e-9:
        raise ConfigError(f"{path}: [[links]] lengths {l1}, {l2}, {l3}, {l4}: a parallelogram needs "
                          "link 3 as long as link 1 and link 4 (A to D) as long as link 2")


def _check_node_ids(cfg: RobotConfig, path: str) -> None:
    """The drives' and the gauge's node IDs distinct, the master's none of them."""
    ids = [d.node_id for d in cfg.drives] + [cfg.gauge.node_id]
    if len(set(ids)) != len(ids):
        raise ConfigError(f"{path}: node IDs {ids} of [[drives]] and [gauge] must be distinct")
    if cfg.bus.master_node_id in ids:
        raise ConfigError(f"{path}: [bus] master_node_id = {cfg.bus.master_node_id}: collides with a device node ID")


def _check_joint_ranges(cfg: RobotConfig, path: str) -> None:
    """Each joint's position_min < position_max (rad) and its initial_position within them."""
    for i, j in enumerate(cfg.joints):
        if not j.position_min < j.position_max:
            raise ConfigError(f"{path}: [[joints]] #{i + 1}: position_min must be < position_max")
        if not j.position_min <= j.initial_position <= j.position_max:
            raise ConfigError(f"{path}: [[joints]] #{i + 1} initial_position = {j.initial_position!r}: "
                              "must lie within [position_min, position_max]")


def _check_pdo_lists(cfg: RobotConfig, path: str) -> None:
    """A drive that lists both PDO numbers and COB-IDs (TPDOs, RPDOs) lists as many of each."""
    for i, d in enumerate(cfg.drives):
        for kind in ("tpdo", "rpdo"):
            nums, cobs = getattr(d, f"{kind}_numbers"), getattr(d, f"{kind}_cob_ids")
            if nums and cobs and len(nums) != len(cobs):
                raise ConfigError(f"{path}: [drives #{i + 1}] {kind}_numbers = {list(nums)} and {kind}_cob_ids = "
                                  f"{[hex(c) for c in cobs]}: need as many COB-IDs as PDO numbers")


def _check_beam_and_bus(cfg: RobotConfig, path: str) -> None:
    """The gauge on the beam (gauge_position < length, m); the statusword TPDO's inhibit time a multiple of
    100 us and its event timer (ms) 0 or at least the inhibit time; the SYNC window (us) within the period."""
    if cfg.beam.gauge_position >= cfg.beam.length:
        raise ConfigError(f"{path}: [beam] gauge_position = {cfg.beam.gauge_position!r}: must be < length")
    if cfg.bus.statusword_inhibit_us % 100:
        raise ConfigError(f"{path}: [bus] statusword_inhibit_us = {cfg.bus.statusword_inhibit_us}: must be a "
                          "multiple of 100 us (0x1800:03 counts 100 us)")
    if cfg.bus.statusword_event_ms and cfg.bus.statusword_event_ms * 1000 < cfg.bus.statusword_inhibit_us:
        raise ConfigError(f"{path}: [bus] statusword_event_ms = {cfg.bus.statusword_event_ms}: must be 0 or at "
                          f"least the inhibit time ({cfg.bus.statusword_inhibit_us} us)")
    if cfg.bus.sync_window_us > 1e6 / cfg.bus.rate_hz:
        raise ConfigError(f"{path}: [bus] sync_window_us = {cfg.bus.sync_window_us}: must not exceed the "
                          f"cycle period {1e6 / cfg.bus.rate_hz:g} us")


#: the checks across fields of a robot description, in the order they are made (the first failing one is raised)
_ROBOT_CHECKS: tuple[Callable[[RobotConfig, str], None], ...] = (
    _check_shape, _check_node_ids, _check_joint_ranges, _check_pdo_lists, _check_beam_and_bus)


def _validate_robot(cfg: RobotConfig, path: str) -> None:
    """Raise ConfigError (one line, naming ``path`` and the table) at the first of :data:`_ROBOT_CHECKS` that fails."""
    for check in _ROBOT_CHECKS:
        check(cfg, path)


def config_from_dict(data: Mapping[str, Any], path: str = "<dict>",
                     base: RobotConfig | None = None) -> RobotConfig:
    """Build a validated :class:`RobotConfig` from parsed TOML.

    With ``base`` given, tables present in ``data`` override ``base`` key by key
    (array tables ``[[links]]``, ``[[joints]]``, ``[[drives]]`` override entry by entry).
    """
    top = {f.name: f for f in dataclasses.fields(RobotConfig) if f.metadata}
    allowed = list(top) + list(_SECTIONS) + list(_LISTS) + ["controller"]
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key == "controller":
            kwargs[key] = _controller_table(value, path, getattr(base, "controller", None))
        elif key in _SECTIONS:
            kwargs[key] = _build(_SECTIONS[key], value, path, key, getattr(base, key, None))
        elif key in _LISTS:
            if not isinstance(value, list):
                raise ConfigError(f"{path}: {key} must be an array of tables ([[{key}]])")
            old = getattr(base, key, ()) if base is not None else ()
            items = []
            for i, t in enumerate(value):
                b = old[i] if i < len(old) else None
                items.append(_build(_LISTS[key], t, path, f"{key} #{i + 1}", b))
            items.extend(old[len(items):])  # entries not given keep the base's values
            kwargs[key] = tuple(items)
        elif key in top:
            kwargs[key] = _check_value(path, "top level", key, value, top[key])
        else:
            raise ConfigError(f"{path}: unknown key or table {key!r}; allowed: {', '.join(allowed)}")
    cfg = RobotConfig(**kwargs) if base is None else dataclasses.replace(base, **kwargs)
    cfg = dataclasses.replace(cfg, source=path, drives=tuple(_resolve_eds(d, path, f"drives #{i + 1}")
                                                             for i, d in enumerate(cfg.drives)),
                              gauge=_resolve_eds(cfg.gauge, path, "gauge"))
    _validate_robot(cfg, path)
    return cfg


def _resolve_eds(d: Any, path: str, where: str) -> Any:
    """A device's ``eds`` as an absolute path (relative ones from the TOML file's folder), checked to exist."""
    if not d.eds:
        return d
    p = Path(d.eds).expanduser()
    if not p.is_absolute():
        folder = Path(path).parent if not path.startswith("<") else Path.cwd()
        p = folder / p
    if not p.is_file():
        raise ConfigError(f"{path}: [{where}] eds = {d.eds!r}: file not found ({p})")
    return dataclasses.replace(d, eds=str(p.resolve()))


def load_config(path: str | Path | None = None) -> RobotConfig:
    """Load a robot description.

    ``None`` gives the packaged default 5-bar; the names ``"fivebar"``,
    ``"fivebar_classic"`` (the 5-bar with the classic PDO layout: statusword,
    position, torque and velocity every SYNC, one RPDO per drive) and
    ``"single_link"`` give the packaged descriptions; anything else is a TOML
    file path.  A file may set ``base = "single_link"`` (or ``"fivebar"``) at
    top level to override a packaged description key by key.
    """
    if path is None or str(path) in BUILTIN:
        name = "fivebar" if path is None else str(path)
        text = resources.files("fivebar_hil").joinpath("configs", f"{name}.toml").read_text()
        data = tomllib.loads(text)
        parent = load_config(data.pop("base")) if "base" in data else None
        return config_from_dict(data, f"<builtin {name}>", parent)
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: config file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{p}: cannot read config file: {e}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML: {e}") from None
    base = None
    if "base" in data:
        b = data.pop("base")
        if b not in BUILTIN:
            raise ConfigError(f"{p}: [top level] base = {b!r}: must be one of {', '.join(map(repr, BUILTIN))}")
        base = load_config(b)
    return config_from_dict(data, str(p), base)


BUILTIN = ("fivebar", "fivebar_classic", "single_link")
