"""The read-only pre-flight of a bus (``fivebar-hil check``): every device of a robot description read over SDO
against what the description asks of it (see :mod:`fivebar_hil.commands.check` for what is read).

Only reads: SDO uploads, and the SDO abort a client sends after a timeout; no SDO download, no NMT command, no
PDO, no SYNC, no heartbeat.  Each problem is one line naming the node, the object, what was expected and what
was found.
"""
from __future__ import annotations

from typing import Any

import canopen.nmt

from drivers.cia402 import Cia402Drive, DriveSetup
from drivers.device import ABSENT_ABORTS, CanopenDevice, DevicePdo, StartupOptions, describe_layout
from drivers.errors import DeviceError, MappingError
from drivers.gauge import GaugeSetup, StrainGauge
from drivers.objects import PROFILE_DRIVE, SUPPORTED_MODES_CST_BIT, MappingMode, Obj, PdoSpec
from fivebar_hil.config import RobotConfig
from fivebar_hil.devices import master_setup

#: CiA 402 scaling objects a drive may have: position encoder resolution, gear ratio (sub 1 / sub 2)
ENCODER_RESOLUTION = 0x608F
GEAR_RATIO = 0x6091


def _hex(v: int | None, width: int = 8) -> str | None:
    return None if v is None else f"0x{v:0{width}X}"


class _NodeCheck:
    """The checks of one device; ``problems`` lines name the node, the object, expected and found."""

    def __init__(self, dev: CanopenDevice, role: str):
        self.dev = dev
        self.node = dev.node_id
        self.role = role
        self.problems: list[str] = []
        self.notes: list[str] = []
        self.out: dict[str, Any] = {"node": self.node, "role": role}

    def problem(self, text: str) -> None:
        self.problems.append(f"node {self.node} ({self.role}): {text}")

    def read(self, index: int, sub: int = 0) -> int | None:
        """An SDO upload; ``None`` (and a problem line) when the device refuses or does not answer."""
        try:
            return self.dev.read(index, sub)
        except DeviceError as e:
            self.problem(e.message if hasattr(e, "message") else str(e))
            return None

    def read_optional(self, index: int, sub: int = 0) -> int | None:
        """An SDO upload of an object the EDS may leave out: ``None`` (a note) when it does."""
        label = self.dev.label(index, sub)
        if not self.dev.has(index, sub):
            self.notes.append(f"{label} not in the EDS: not checked")
            return None
        try:
            return self.dev.read(index, sub)
        except DeviceError as e:
            if getattr(e, "abort_code", None) in ABSENT_ABORTS:
                self.notes.append(f"{label} listed in the EDS but absent from the device (SDO abort "
                                  f"0x{e.abort_code:08X}): not checked; the start-up leaves it out")
            else:
                self.problem(e.message)
            return None

    def identity(self, profile: int, vendor: int | None, product: int | None) -> bool:
        dt = self.read(Obj.DEVICE_TYPE)
        if dt is None:
            return False
        self.out["device_type"] = _hex(dt)
        if dt & 0xFFFF != profile:
            self.problem(f"device type 0x1000:00: expected CiA {profile} (0x{profile:04X} in the low 16 bits), "
                         f"found 0x{dt:08X} (CiA {dt & 0xFFFF})")
        raw = {sub: self.read(Obj.IDENTITY, sub) if sub <= 2 else self.read_optional(Obj.IDENTITY, sub)
               for sub in (1, 2, 3, 4)}
        self.out["identity"] = {"vendor_id": _hex(raw[1]), "product_code": _hex(raw[2]), "revision": _hex(raw[3]),
                                "serial": raw[4]}
        found_v, found_p = raw[1], raw[2]
        if vendor is not None and found_v is not None and found_v != vendor:
            self.problem(f"vendor ID 0x1018:01: expected 0x{vendor:08X}, found 0x{found_v:08X}")
        if product is not None and found_p is not None and found_p != product:
            self.problem(f"product code 0x1018:02: expected 0x{product:08X}, found 0x{found_p:08X}")
        return True

    def written(self, key: str, index: int, sub: int, expected: int, unit: str) -> None:
        """An object the start-up writes: found vs expected, a note when they differ."""
        found = self.read_optional(index, sub)
        self.out[key] = {"found": found, "expected": expected}
        if found is not None and found != expected:
            self.notes.append(f"{self.dev.label(index, sub)} = {found} {unit}; the start-up writes {expected} {unit}")

    def heartbeat(self) -> None:
        """The NMT state from the node's next heartbeat (listened to, nothing sent), if 0x1017 says it sends one."""
        period = (self.out.get("heartbeat_ms") or {}).get("found")
        self.out["nmt_state"] = None
        if not period:
            self.notes.append("producer heartbeat 0x1017:00 is 0: no heartbeat to listen to until the start-up "
                              "sets it")
            return
        timeout = 2.0 * period / 1000.0 + 0.1
        try:
            self.out["nmt_state"] = self.dev.node.nmt.wait_for_heartbeat(timeout)
        except canopen.nmt.NmtError:
            self.problem(f"heartbeat 0x{0x700 + self.node:03X}: expected every {period} ms (0x1017:00), found none "
                         f"within {timeout:g} s")

    def mapping(self, mode: str, want_t: tuple[PdoSpec, ...], want_r: tuple[PdoSpec, ...], accept=None) -> None:
        """The PDOs found against the description: with ``mapping = "write"`` the device must have the PDOs and
        mapping entries the start-up writes (a different mapping found is a note); with ``"verify"`` the drive's
        own mapping is judged by ``accept(tpdos, rpdos)``, the start-up's own rule (a problem for each thing the
        start-up would refuse, OK for what it accepts)."""
        out: dict[str, Any] = {"mode": mode, "expected": {}, "found": {}}
        self.out["mapping"] = out
        found_all: dict[str, list[DevicePdo]] = {}
        for kind, wanted in (("tpdo", want_t), ("rpdo", want_r)):
            out["expected"][kind] = [f"{s.name}: {describe_layout(s)}" for s in wanted]
            found = self._read_pdos(kind)
            if found is None:
                return
            found_all[kind] = found
            out["found"][kind] = [f"{p.spec.name}: {describe_layout(p.spec)}" + ("" if p.enabled else " (disabled)")
                                  for p in found]
            if mode is not MappingMode.VERIFY:
                self._writable(kind, wanted, found)
        if mode is MappingMode.VERIFY and accept is not None:
            self._accepted(accept, found_all, out)

    def _read_pdos(self, kind: str) -> list[DevicePdo] | None:
        try:
            return [self.dev.read_pdo(kind, n) for n in self.dev.pdo_numbers(kind)]
        except DeviceError as e:
            self.problem(e.message if hasattr(e, "message") else str(e))
            return None

    def _writable(self, kind: str, wanted: tuple[PdoSpec, ...], found: list[DevicePdo]) -> None:
        """``mapping = "write"``: the device has each PDO of the layout with enough mapping entries."""
        by_number = {p.number: p for p in found}
        numbers = self.dev.pdo_numbers(kind)
        for k, spec in enumerate(wanted):
            n = _number(spec, k + 1)
            got = by_number.get(n)
            if got is None:
                self.problem(f"{kind}{n}: expected {describe_layout(spec)}, found no {kind.upper()}{n} in the "
                             f"EDS (it has {kind.upper()}s {', '.join(map(str, numbers)) or 'none'})")
                continue
            comm_map = _map_index(kind, n)
            short = [s for s in range(1, len(spec.entries) + 1) if not self.dev.has(comm_map, s)]
            if short:
                self.problem(f"{got.label}: the layout maps {len(spec.entries)} objects ({describe_layout(spec)}), "
                             f"the EDS has mapping entries up to 0x{comm_map:04X}:{short[0] - 1:02X}")
            elif not got.enabled or not _same(got.spec, spec):
                self.notes.append(f"{got.label} is {describe_layout(got.spec)}" + ("" if got.enabled else " (disabled)")
                                  + f"; the start-up writes {describe_layout(spec)}")

    def _accepted(self, accept, found: dict[str, list[DevicePdo]], out: dict[str, Any]) -> None:
        """``mapping = "verify"``: the start-up's rule on the device's own PDOs."""
        before = len(self.dev.report.notes)
        try:
            tp, rp = accept(found.get("tpdo", []), found.get("rpdo", []))
        except MappingError as e:
            self.problem(e.message)
            return
        out["used"] = {"tpdo": [f"{s.name}: {describe_layout(s)}" for s in tp],
                       "rpdo": [f"{s.name}: {describe_layout(s)}" for s in rp]}
        self.notes.extend(self.dev.report.notes[before:])

    def absent_objects(self, *objects: tuple[int, int]) -> None:
        """The optional objects the start-up writes where the device has them: listed in ``absent`` (a note each)
        when the EDS leaves them out or the device answers that they do not exist."""
        absent = []
        for index, sub in objects:
            label = self.dev.label(index, sub)
            if not self.dev.has(index, sub):
                absent.append(label)
                continue
            try:
                self.dev.read(index, sub)
            except DeviceError as e:
                if getattr(e, "abort_code", None) not in ABSENT_ABORTS:
                    continue                  # another refusal is the read's own business (noted where read)
                absent.append(label)
                if not any(n.startswith(label) for n in self.notes):
                    self.notes.append(f"{label} listed in the EDS but absent from the device (SDO abort "
                                      f"0x{e.abort_code:08X}): the start-up leaves it out")
        self.out["absent"] = absent

    def result(self) -> dict[str, Any]:
        self.out["ok"] = not self.problems
        self.out["problems"] = self.problems
        self.out["notes"] = self.notes
        return self.out


def _number(spec: PdoSpec, default: int) -> int:
    digits = "".join(c for c in spec.name if c.isdigit())
    return int(digits) if digits else default


def _map_index(kind: str, number: int) -> int:
    return (Obj.TPDO_MAP if kind == "tpdo" else Obj.RPDO_MAP) + number - 1


def _same(a: PdoSpec, b: PdoSpec) -> bool:
    return (a.cob_id == b.cob_id and a.transmission_type == b.transmission_type
            and [(e.index, e.subindex, e.bits) for e in a.entries]
            == [(e.index, e.subindex, e.bits) for e in b.entries])


def check_drive(dev: Cia402Drive, setup: DriveSetup, role: str) -> dict[str, Any]:
    c = _NodeCheck(dev, role)
    if c.identity(PROFILE_DRIVE, setup.expected_vendor, setup.expected_product):
        modes = c.read(Obj.SUPPORTED_MODES)
        if modes is not None:
            cst = bool(modes >> SUPPORTED_MODES_CST_BIT & 1)
            c.out["cst_supported"] = cst
            c.out["supported_modes"] = _hex(modes)
            if not cst:
                c.problem(f"supported drive modes 0x6502:00: expected bit {SUPPORTED_MODES_CST_BIT} (cyclic "
                          f"synchronous torque) set, found 0x{modes:08X}")
        sc = setup.scaling
        rated = c.read(Obj.RATED_TORQUE)
        c.out["rated_torque_mnm"] = {"found": rated, "expected": sc.rated_torque_mnm}
        if rated is not None and rated != sc.rated_torque_mnm:
            c.problem(f"motor rated torque 0x6076:00: expected {sc.rated_torque_mnm} mN*m (rated_torque = "
                      f"{sc.rated_torque:g}), found {rated} mN*m")
        scaling: dict[str, Any] = {"encoder_increments": sc.encoder_increments, "gear_ratio": sc.gear_ratio}
        for index, found, key, expected, what, unit in (
                (ENCODER_RESOLUTION, "encoder_found", "encoder_increments", sc.encoder_increments,
                 "position encoder resolution", "increments per motor turn"),
                (GEAR_RATIO, "gear_ratio_found", "gear_ratio", sc.gear_ratio, "gear ratio",
                 "motor turns per joint turn")):
            name = f"{what} 0x{index:04X}"
            if not (dev.has(index, 1) and dev.has(index, 2)):
                c.notes.append(f"{name} not in the EDS: {key} not checked")
                continue
            num, den = c.read(index, 1), c.read(index, 2)     # a ratio of two subindices
            if num is not None and den:
                scaling[found] = num / den
                if abs(num / den - expected) > 1e-9 * expected:
                    c.problem(f"{name}: expected {expected:.10g} {unit} ({key}), found {num}/{den}")
        c.out["scaling"] = scaling
        c.written("heartbeat_ms", Obj.PRODUCER_HEARTBEAT, 0, setup.heartbeat_ms, "ms")
        c.heartbeat()
        c.written("sync_window_us", Obj.SYNC_WINDOW, 0, setup.sync_window_us, "us")
        want_t, want_r = setup.layout()
        c.mapping(setup.mapping, want_t, want_r, dev.accept_mapping)
        c.absent_objects((Obj.COMM_CYCLE_PERIOD, 0), (Obj.SYNC_WINDOW, 0), (Obj.CONSUMER_HEARTBEAT, 1),
                         (Obj.ABORT_CONNECTION, 0))
    return c.result()


def check_gauge(dev: StrainGauge, setup: GaugeSetup, role: str) -> dict[str, Any]:
    c = _NodeCheck(dev, role)
    if c.identity(setup.profile, setup.expected_vendor, setup.expected_product):
        c.written("heartbeat_ms", Obj.PRODUCER_HEARTBEAT, 0, setup.heartbeat_ms, "ms")
        c.heartbeat()
        c.mapping(setup.mapping, setup.layout(), (), lambda tp, rp: (dev.accept_mapping(tp), ()))
        c.absent_objects((Obj.COMM_CYCLE_PERIOD, 0), (Obj.CONSUMER_HEARTBEAT, 1))
    return c.result()


def run_check(network, cfg: RobotConfig, sdo_timeout: float = 0.5) -> list[dict[str, Any]]:
    """The node results of every device of ``cfg`` on ``network`` (SDO uploads only)."""
    setup = master_setup(cfg)
    options = StartupOptions(sdo_timeout=sdo_timeout)
    nodes = []
    for j, ds in enumerate(setup.drives):
        nodes.append(check_drive(Cia402Drive(network, ds, options), ds, f"drive {j + 1}"))
    if setup.gauge is not None:
        nodes.append(check_gauge(StrainGauge(network, setup.gauge, options), setup.gauge, "gauge"))
    return nodes


__all__ = ["run_check", "check_drive", "check_gauge", "DevicePdo"]
