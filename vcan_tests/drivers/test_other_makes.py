"""Drives and a measuring amplifier of another make (other_make/devices.py: canopen LocalNode devices from their own
EDS, not the plant module), as their own process, described by other_make/zeta.toml alone, through `check` and
`run`; the master's SYNC and heartbeat measured from can.log, with a CPU-bound process beside the run.

The bus crosses processes: the harness's ``local`` bus on the host (the default virtual interface does not), kernel
SocketCAN with ``--can-interface socketcan --can-channel vcan0`` (the VM stage).
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import canopen
import pytest

from drivers.cia402 import Cia402Drive
from drivers.device import DevicePdo
from drivers.errors import MappingError
from drivers.objects import MapEntry, PdoSpec
from fivebar_hil.analysis.preflight import _NodeCheck
from fivebar_hil.config import load_config
from fivebar_hil.devices import master_setup
from vcan_tests.emulation import (
    EMULATED,
    STALL_S,
    consumer_ms,
    missing_cycles,
    timeout_s,
    transition_ms,
)

HERE = Path(__file__).resolve().parent / "other_make"
ROOT = HERE.parents[2]
TOML = HERE / "zeta.toml"
#: the joints' initial positions of the fivebar description (0, pi/4, 3 pi/4 rad) in the drives' increments
#: (131072 per motor turn, 20:1)
POSITIONS = "0,327680,983040"
#: the rate and length of a run: slower under the emulator (Python ~20x slower there); the loop may miss a whole
#: second of SYNCs before it stops, in the VM one stall of its virtual CPU more (the machine may be shared: what
#: is tested is what the master keeps on the bus)
RATE, SECONDS = (20, 3) if EMULATED else (100, 2)
MISSING = missing_cycles(RATE, RATE)
PERIOD = 1.0 / RATE
#: a SYNC gap a drive takes as a sync loss (and faults): 3 periods, plus the emulator's stalls
SYNC_LOSS_S = 3 * PERIOD + STALL_S
ENV = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}


@pytest.fixture
def bus(can_interface, can_channel, tmp_path):
    """(interface, channel) of a bus that reaches other processes."""
    if can_interface == "virtual":
        return "local", str(tmp_path / "bus")
    return can_interface, can_channel


class Devices:
    """devices.py as its own process on ``bus``; :meth:`stop` returns its results."""

    def __init__(self, bus, tmp: Path, *args: str):
        self.results = tmp / f"devices-{time.monotonic_ns()}.json"
        self.proc = subprocess.Popen([sys.executable, str(HERE / "devices.py"), "-i", bus[0], "-c", bus[1],
                                      "--results", str(self.results), "--positions", POSITIONS,
                                      "--sync-loss-s", repr(SYNC_LOSS_S), *args],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
        line = self.proc.stdout.readline()
        assert line.strip() == "ready", (line, self.proc.stderr.read() if self.proc.poll() is not None else "")

    def stop(self) -> dict:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout_s(20))
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        return json.loads(self.results.read_text()) if self.results.exists() else {"events": ["no results"]}


@pytest.fixture
def devices(bus, tmp_path):
    started: list[Devices] = []

    def start(*args: str) -> Devices:
        d = Devices(bus, tmp_path, *args)
        started.append(d)
        return d
    yield start
    for d in started:
        d.stop()


def config(tmp_path: Path, **drive2) -> Path:
    """zeta.toml with the bus of the test (heartbeat consumer time and power-transition timeout: the emulator's
    stall in the VM), and drive 2's keys changed."""
    text = TOML.read_text().replace('eds = "zeta_', f'eds = "{HERE}/zeta_')
    if drive2:
        head, sep, rest = text.partition("node_id = 2\n")
        for k, v in drive2.items():
            rest = rest.replace(next(line for line in rest.splitlines() if line.startswith(f"{k} =")), f"{k} = {v}", 1)
        text = head + sep + rest
    bus = {"heartbeat_consumer_ms": consumer_ms(), "transition_timeout_ms": transition_ms()}
    if any(v is not None for v in bus.values()):
        text += "\n[bus]\n" + "".join(f"{k} = {v}\n" for k, v in bus.items() if v is not None)
    p = tmp_path / f"zeta-{len(list(tmp_path.glob('zeta-*.toml')))}.toml"
    p.write_text(text)
    return p


def cli(bus, *args: str, timeout: float = 300.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fivebar_hil.cli", *args[:1], "-i", bus[0], "-c", bus[1], *args[1:]],
                          capture_output=True, text=True, timeout=timeout_s(timeout), env=ENV, cwd=ROOT)


def run(bus, cfg: Path, log_dir: Path, *extra: str) -> subprocess.CompletedProcess:
    return cli(bus, "run", "--config", str(cfg), "--rate", str(RATE), "--duration", str(SECONDS), "--trajectory",
               "hold", "--max-missing-cycles", str(MISSING), "--log-dir", str(log_dir), "--no-plots", "--json",
               "--no-extra-files",
               *extra)


def frames(log_dir: Path) -> list[can.Message]:
    return list(can.LogReader(str(log_dir / "can.log")))


def gaps(times: list[float]) -> float:
    return max((b - a for a, b in zip(times, times[1:])), default=0.0)


def cyclic_window(msgs: list[can.Message]) -> tuple[float, float]:
    """From the first controlword that enables a drive (0x0F in an RPDO) to the last disable voltage (0x00): the
    stretch in which SYNC and the torques must keep going."""
    cws = [(m.timestamp, m.data[0] | m.data[1] << 8) for m in msgs if 0x201 <= m.arbitration_id <= 0x203
           and len(m.data) == 4]
    first = min(t for t, cw in cws if cw == 0x000F)
    last = max(t for t, cw in cws if cw == 0x0000)
    return first, last


def assert_master_kept_going(log_dir: Path) -> dict:
    """No SYNC gap over 2 periods between the first enable and the end of the safe stop, no heartbeat gap over
    the heartbeat period plus 2 periods at any time (plus the emulator's stall in the VM)."""
    msgs = frames(log_dir)
    t0, t1 = cyclic_window(msgs)
    syncs = [m.timestamp for m in msgs if m.arbitration_id == 0x080 and not m.is_extended_id]
    inside = [t for t in syncs if t0 - 2 * PERIOD <= t <= t1 + PERIOD]
    beats = [m.timestamp for m in msgs if m.arbitration_id == 0x77F]
    sync_gap, beat_gap = gaps(inside), gaps(beats)
    out = {"sync_gap_periods": sync_gap / PERIOD, "heartbeat_gap_ms": beat_gap * 1e3, "syncs": len(inside)}
    assert inside and inside[0] <= t0 and inside[-1] >= t1 - PERIOD, out
    assert sync_gap <= 2 * PERIOD + STALL_S, out
    assert beat_gap <= 0.1 + 2 * PERIOD + STALL_S, out
    return out


# ------------------------------------------------------------------ check
def test_check_says_ok_for_the_drives_own_mapping_and_lists_absent_objects(bus, devices, tmp_path):
    devices("--absent", "1:0x1007")
    r = cli(bus, "check", "--config", str(config(tmp_path)), "--json", timeout=120)
    out = json.loads(r.stdout)
    assert r.returncode == 0, (r.stdout[-3000:], r.stderr[-2000:])
    nodes = {n["node"]: n for n in out["nodes"]}
    assert all(n["ok"] for n in nodes.values())
    assert nodes[4]["device_type"] == "0x00000194"
    assert "sync window 0x1007:00" in nodes[1]["absent"] and "sync window 0x1007:00" not in nodes[2]["absent"]
    assert nodes[1]["mapping"]["used"]["rpdo"] == ["rpdo1: COB-ID 0x201, type 1, [6040:00/16 6071:00/16]"]


def test_check_names_a_wrong_product_code_and_what_run_would_refuse(bus, devices, tmp_path):
    devices()
    r = cli(bus, "check", "--config", str(config(tmp_path, product_code="0x00000D41")), "--json", timeout=120)
    assert r.returncode == 1, r.stderr[-2000:]
    nodes = {n["node"]: n for n in json.loads(r.stdout)["nodes"]}
    assert nodes[2]["problems"] == ["node 2 (drive 2): product code 0x1018:02: expected 0x00000D41, found 0x00000D40"]
    assert all(nodes[n]["ok"] for n in (1, 3, 4))


def test_check_refuses_what_run_refuses(bus, devices, tmp_path):
    """A drive whose own TPDO2 (velocity) is event-driven: `run` refuses it, and `check` names the same thing."""
    cfg = config(tmp_path)
    devices()
    net = canopen.Network(can.Bus(interface=bus[0], channel=bus[1]))
    net.connect()
    try:
        ds = master_setup(load_config(cfg)).drives[1]
        d = Cia402Drive(net, ds)
        tp = [DevicePdo("tpdo", 1, True, False, PdoSpec("tpdo1", 0x182, 1, (MapEntry(0x6041, 0, 16, False),
                                                                            MapEntry(0x6064, 0, 32, True)))),
              DevicePdo("tpdo", 2, True, False, PdoSpec("tpdo2", 0x282, 255, (MapEntry(0x606C, 0, 32, True),)))]
        with pytest.raises(MappingError) as run_says:
            d.accept_mapping(tp, [])
        c = _NodeCheck(d, "drive 2")
        c._accepted(d.accept_mapping, {"tpdo": tp, "rpdo": []}, {})
        assert c.problems == [f"node 2 (drive 2): {run_says.value.message}"]
    finally:
        net.disconnect()


# ------------------------------------------------------------------ run
def test_run_with_their_own_mapping_keeps_sync_and_heartbeat_and_leaves_cleanly(bus, devices, tmp_path):
    dev = devices("--absent", "1:0x1007", "--absent", "3:0x1016", "--preop-only", "2")
    r = run(bus, config(tmp_path), tmp_path / "run")
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads(r.stdout.splitlines()[-1])
    assert s["stopped_by"] == "completed" and s["cycles"] == RATE * SECONDS
    # the objects the drives' firmware lacks: one line each, and the start-up went on
    assert [x for x in r.stderr.splitlines() if "absent from the device" in x] == [
        "note: node 1: sync window 0x1007:00 listed in the EDS but absent from the device (SDO abort 0x06020000): "
        "the sync window not configured",
        "note: node 3: consumer heartbeat time 0x1016:01 listed in the EDS but absent from the device (SDO abort "
        "0x06020000): supervision of the master's heartbeat not configured"], r.stderr[-2000:]
    assert s["sync_producer"]["kind"] == "process" and s["sync_producer"]["syncs"] >= s["cycles"]
    kept = assert_master_kept_going(tmp_path / "run")
    time.sleep(max(0.5, consumer_ms() or 0) / 1000 + 0.5 + STALL_S)   # longer than the drives' consumer time
    res = dev.stop()
    assert res["events"] == [], (res, kept)      # no heartbeat loss after the clean stop, no sync loss
    msgs = frames(tmp_path / "run")
    assert not [m for m in msgs if 0x81 <= m.arbitration_id <= 0x84 and bytes(m.data[:2]) == b"\x30\x81"]
    # the master wrote 0x1016:01 back to 0 (SDO download to node 1, 2: 23 16 10 01 00 00 00 00)
    for node in (1, 2):
        assert any(bytes(m.data) == bytes.fromhex("2316100100000000") for m in msgs
                   if m.arbitration_id == 0x600 + node), node


def test_drive_in_fault_at_boot_that_resets_runs(bus, devices, tmp_path):
    """Drive 2 sends its error-reset EMCY when the fault reset takes; drive 1 sends none (its error register
    0x1001 reads 0 then): both run."""
    devices("--boot-fault", "2:0x3220", "--boot-fault", "1:0x4210", "--no-reset-emcy", "1")
    r = run(bus, config(tmp_path), tmp_path / "run")
    assert r.returncode == 0, r.stderr[-3000:]
    msgs = frames(tmp_path / "run")
    emcy2 = [bytes(m.data[:2]) for m in msgs if m.arbitration_id == 0x82]
    assert emcy2[:2] == [b"\x20\x32", b"\x00\x00"], emcy2          # the boot-up fault, then its reset
    assert [bytes(m.data[:2]) for m in msgs if m.arbitration_id == 0x81] == [b"\x10\x42"]
    assert json.loads(r.stdout.splitlines()[-1])["stopped_by"] == "completed"


def test_drive_stuck_in_fault_is_refused_naming_its_error_code(bus, devices, tmp_path):
    devices("--stuck-fault", "3:0x3220")
    r = run(bus, config(tmp_path), tmp_path / "run")
    assert r.returncode == 2, r.stderr[-3000:]
    line = [x for x in r.stderr.splitlines() if x.startswith("fivebar-hil run: error:")]
    assert len(line) == 1 and "node 3" in line[0] and "0x603F = 0x3220" in line[0], r.stderr[-2000:]


def test_sync_and_heartbeat_under_a_cpu_hog(bus, devices, tmp_path):
    """A CPU-bound process beside the run: the master's SYNC and heartbeat keep their schedule (can.log), the
    drives see no sync loss and no heartbeat loss, the run completes."""
    dev = devices()
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        r = run(bus, config(tmp_path), tmp_path / "run")
    finally:
        hog.kill()
        hog.wait()
    kept = assert_master_kept_going(tmp_path / "run")
    res = dev.stop()
    print(json.dumps(kept))
    assert r.returncode == 0, (r.stderr[-3000:], kept)
    assert res["events"] == [], res
