"""``fivebar-hil check``: a read-only pre-flight of the bus before anything can apply torque.

For every device of the robot description (the drives of ``[[drives]]`` and the
gauge of ``[gauge]``) it reads over SDO, and only reads (SDO uploads, and the
SDO abort a client sends after a timeout: no SDO download, no NMT command, no
PDO, no SYNC, no heartbeat; the nodes stay in the NMT state they are in and no
drive is enabled):

* device type 0x1000 (CiA 402 for a drive, 401 for the gauge);
* identity 0x1018 (vendor ID, product code, revision, serial), against
  ``vendor_id`` / ``product_code`` where the description sets them;
* drives: supported drive modes 0x6502 (bit 9: cyclic synchronous torque),
  motor rated torque 0x6076 against ``rated_torque`` (the torque scaling
  depends on it), and where the EDS has them the position encoder resolution
  0x608F and the gear ratio 0x6091 against ``encoder_increments`` and
  ``gear_ratio``;
* the PDO mapping found, against the layout the description asks for: with
  ``mapping = "verify"`` the drive's own mapping must be that layout (PDO numbers,
  COB-IDs, transmission types, mapped objects); with ``"write"`` the start-up
  writes the layout, so the device must have those PDOs and enough mapping
  entries, and a different mapping found is only noted;
* producer heartbeat 0x1017 and sync window 0x1007 (written by the start-up:
  noted when they differ), and the NMT state of the node's next heartbeat
  (listened to: a node whose 0x1017 promises heartbeats but sends none is a
  problem);

and the worst-case bus load of the layout at the configured rate and bitrate
(``-b`` / python-can's configuration, else ``[bus] bitrate``).

Output: a table, or with ``--json`` one object ``{"ok", "nodes": [{"node",
"role", "ok", "problems": [...], ...}], "busload": {...}}``.  Each problem is
one line naming the node, the object, what was expected and what was found.
Exit status: 0 everything matches, 1 something does not, 2 bad input or no bus.
"""
from __future__ import annotations

import argparse
import json
import time
from typing import Any

import canopen.nmt

from drivers.cia402 import Cia402Drive, DriveSetup
from drivers.device import CanopenDevice, DevicePdo, StartupOptions, describe_layout
from drivers.errors import DeviceError
from drivers.gauge import GaugeSetup, StrainGauge
from drivers.network import open_bus, open_network
from drivers.objects import PROFILE_DRIVE, PROFILE_IO, SUPPORTED_MODES_CST_BIT, Obj, PdoSpec

from ..busload import check_rate
from ..config import RobotConfig, load_config
from ..devices import master_setup
from ..errors import UserError
from ..session import with_rate
from . import bus as cmdbus

PROG = "fivebar-hil check"
#: CiA 402 scaling objects a drive may have: position encoder resolution, gear ratio (sub 1 / sub 2)
ENCODER_RESOLUTION = 0x608F
GEAR_RATIO = 0x6091


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("check", help="read-only pre-flight of the bus: identity, modes, scaling, PDO mapping, "
                                     "heartbeat, sync window, bus load",
                       description="A read-only pre-flight of the bus (SDO uploads only: no NMT command, no SDO "
                                   "download, no PDO): per node device type, identity, CST support, rated torque "
                                   "and scaling, PDO mapping against the configured layout, heartbeat, sync "
                                   "window; and the bus load. Exit status 0: everything matches; 1: something "
                                   "does not (one line per problem); 2: bad input or no bus.")
    cmdbus.add_arguments(p)
    p.add_argument("--config", default=None, help="robot description (TOML file, or 'fivebar' / 'single_link')")
    p.add_argument("--rate", type=float, default=None, help="loop = SYNC rate in Hz (default: the config's)")
    p.add_argument("--sdo-timeout", type=float, default=0.5, metavar="S",
                   help="how long to wait for each SDO answer (s, default 0.5)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    return p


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
        if not self.dev.has(index, sub):
            self.notes.append(f"{self.dev.label(index, sub)} not in the EDS: not checked")
            return None
        return self.read(index, sub)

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

    def mapping(self, mode: str, want_t: tuple[PdoSpec, ...], want_r: tuple[PdoSpec, ...]) -> None:
        out: dict[str, Any] = {"mode": mode, "expected": {}, "found": {}}
        self.out["mapping"] = out
        for kind, wanted in (("tpdo", want_t), ("rpdo", want_r)):
            out["expected"][kind] = [f"{s.name}: {describe_layout(s)}" for s in wanted]
            numbers = self.dev.pdo_numbers(kind)
            try:
                found = [self.dev.read_pdo(kind, n) for n in numbers]
            except DeviceError as e:
                self.problem(e.message if hasattr(e, "message") else str(e))
                continue
            out["found"][kind] = [f"{p.spec.name}: {describe_layout(p.spec)}" + ("" if p.enabled else " (disabled)")
                                  for p in found]
            by_number = {p.number: p for p in found}
            for k, spec in enumerate(wanted):
                n = _number(spec, k + 1)
                got = by_number.get(n)
                if got is None:
                    self.problem(f"{kind}{n}: expected {describe_layout(spec)}, found no {kind.upper()}{n} in the "
                                 f"EDS (it has {kind.upper()}s {', '.join(map(str, numbers)) or 'none'})")
                    continue
                if mode == "verify":
                    if not got.enabled or not _same(got.spec, spec):
                        self.problem(f"{got.label}: expected {describe_layout(spec)}, found "
                                     f"{describe_layout(got.spec)}" + ("" if got.enabled else " (disabled)"))
                else:
                    comm_map = _map_index(kind, n)
                    short = [s for s in range(1, len(spec.entries) + 1) if not self.dev.has(comm_map, s)]
                    if short:
                        self.problem(f"{got.label}: the layout maps {len(spec.entries)} objects "
                                     f"({describe_layout(spec)}), the EDS has mapping entries up to "
                                     f"0x{comm_map:04X}:{short[0] - 1:02X}")
                    elif not got.enabled or not _same(got.spec, spec):
                        self.notes.append(f"{got.label} is {describe_layout(got.spec)}"
                                          + ("" if got.enabled else " (disabled)")
                                          + f"; the start-up writes {describe_layout(spec)}")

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
        c.mapping(setup.mapping, want_t, want_r)
    return c.result()


def check_gauge(dev: StrainGauge, setup: GaugeSetup, role: str) -> dict[str, Any]:
    c = _NodeCheck(dev, role)
    if c.identity(PROFILE_IO, setup.expected_vendor, setup.expected_product):
        c.written("heartbeat_ms", Obj.PRODUCER_HEARTBEAT, 0, setup.heartbeat_ms, "ms")
        c.heartbeat()
        c.mapping("write", setup.layout(), ())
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


def run(args: argparse.Namespace) -> int:
    if not (args.sdo_timeout > 0 and args.sdo_timeout <= 10):
        raise UserError(f"--sdo-timeout {args.sdo_timeout:g}: must be in (0, 10] s")
    cfg = with_rate(load_config(args.config), args.rate)
    bus_choice = cmdbus.command_bus(args)
    report = check_rate(cfg, bitrate=bus_choice.bitrate)
    busload = report.as_dict()
    bus = open_bus(args.interface, args.channel, args.bitrate)
    network = open_network(bus)
    t0 = time.monotonic()
    try:
        nodes = run_check(network, cfg, args.sdo_timeout)
    finally:
        network.disconnect()
    ok = all(n["ok"] for n in nodes) and report.fits
    if args.json:
        print(json.dumps({"ok": ok, "nodes": nodes, "busload": busload, "files": {}}))   # it writes no file
    else:
        _print_table(cfg, bus_choice, nodes, report, time.monotonic() - t0)
    return 0 if ok else 1


def _print_table(cfg: RobotConfig, bus_choice: cmdbus.CommandBus, nodes: list[dict[str, Any]], report,
                 seconds: float) -> None:
    print(f"check of {cfg.name} ({cfg.source}) on {bus_choice.describe()}: read only, {seconds:.2f} s")
    print(f"{'node':>4}  {'role':<8} {'device type':<11} {'vendor':<10} {'product':<10} {'revision':<10} "
          f"{'serial':>10}  {'CST':<3} {'rated mN*m':>10}  {'mapping':<7} verdict")
    for n in nodes:
        ident = n.get("identity", {})
        rated = n.get("rated_torque_mnm", {}).get("found")
        cst = n.get("cst_supported")
        print(f"{n['node']:>4}  {n['role']:<8} {n.get('device_type') or '?':<11} {ident.get('vendor_id') or '?':<10} "
              f"{ident.get('product_code') or '?':<10} {ident.get('revision') or '-':<10} "
              f"{ident.get('serial') if ident.get('serial') is not None else '-':>10}  "
              f"{'-' if cst is None else 'yes' if cst else 'NO':<3} {'-' if rated is None else rated:>10}  "
              f"{n.get('mapping', {}).get('mode', '-'):<7} {'ok' if n['ok'] else 'PROBLEM'}")
    problems = [p for n in nodes for p in n["problems"]]
    notes = [f"node {n['node']} ({n['role']}): {x}" for n in nodes for x in n["notes"]]
    print(f"bus load: {report.load_worst * 100:.1f} % worst case at {report.rate_hz:g} Hz and "
          f"{report.bitrate} bit/s (budget {report.budget * 100:g} %): {'fits' if report.fits else 'OVER BUDGET'}")
    for x in notes:
        print(f"  note: {x}")
    for p in problems:
        print(f"problem: {p}")
    if not report.fits:
        print(f"problem: bus load {report.load_worst * 100:.1f} % over the {report.budget * 100:g} % budget")
    count = len(problems) + (not report.fits)
    print(f"verdict: {'everything matches' if not count else f'{count} problem(s)'}")


__all__ = ["run", "add_parser", "run_check", "check_drive", "check_gauge", "DevicePdo"]
