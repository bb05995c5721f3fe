"""Faults injected into the plant simulator, and the drives' own reactions, seen on the wire.

Each bus test runs the plant (:class:`PlantSimulator`) on one bus handle and the
project's CANopen master (:class:`drivers.master.Master`: start-up with the robot's
configuration -- sync window 1.8 ms, master heartbeat supervised with 0x6007 = quick stop
-- and the power sequence) on another, plus a log of every frame the master's handle
receives, its own included (so the SYNCs are in it with their send times).  The frames
are decoded here from the CiA 301/402 default layouts, written out independently:
drive TPDO1 = statusword u16, position i32, torque i16 (COB-ID 0x180 + n); TPDO2 =
velocity i32 (0x280 + n); gauge TPDO1 = counts i16; EMCY (0x080 + n) = code u16,
error register u8, 5 bytes.
"""
from __future__ import annotations

import random
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import can
import canopen
import numpy as np
import pytest

from drivers.cia402_states import CW_ENABLE_OPERATION, CW_SHUTDOWN, CW_SWITCH_ON, State, decode_statusword
from drivers.device import StartupOptions
from drivers.master import Master
from drivers.network import open_network
from drivers.objects import drive_rpdos, drive_tpdos, gauge_tpdos
from fivebar_hil.cli import main
from fivebar_hil.config import load_config
from fivebar_hil.devices import gauge_scaling, joint_scaling, master_setup
from fivebar_hil.errors import UserError
from fivebar_hil.plant.faults import FaultSpec, parse_fault, parse_faults
from fivebar_hil.plant.physics import make_mechanics
from fivebar_hil.plant.simulator import PlantSimulator
from vcan_tests.emulation import SLOWDOWN, STALL_S, answer_timeout_s, timeout_s

# identifiers written out (CiA 301 predefined connection set)
SYNC, EMCY, TPDO1, TPDO2, RPDO1, SDO_TX, SDO_RX, HEARTBEAT = 0x080, 0x080, 0x180, 0x280, 0x200, 0x580, 0x600, 0x700
MASTER_ID = 127
FIVEBAR = load_config("fivebar")
P = FIVEBAR.bus.period                          # 2 ms
RATED = joint_scaling(FIVEBAR.drives[0])


def tpdo1(data: bytes) -> tuple[int, int, int]:
    return struct.unpack("<Hih", bytes(data))


def state(sw: int) -> State:
    return decode_statusword(sw)


def k_of(t: float) -> int:
    """Index (0-based) of the SYNC with run time ``t`` among the SYNCs since the plant started."""
    return int(round(t / P))


# --------------------------------------------------------------------------- the rig
#: 29-bit identifier of the rig's marker frames (CANopen uses 11-bit identifiers only: every node ignores it)
MARKER_ID = 0x1F00_5E77


class FrameLog(can.Listener):
    """Every frame the master's bus handle receives (its own too), in order."""

    def __init__(self) -> None:
        self.frames: list[can.Message] = []
        self.cond = threading.Condition()

    def on_message_received(self, msg: can.Message) -> None:
        with self.cond:
            self.frames.append(msg)
            self.cond.notify_all()

    def snapshot(self) -> list[can.Message]:
        with self.cond:
            return list(self.frames)

    def wait(self, pred: Callable[[list[can.Message]], bool], start: int = 0, timeout: float = 3.0) -> None:
        end = time.monotonic() + timeout
        with self.cond:
            while not pred(self.frames[start:]):
                left = end - time.monotonic()
                assert left > 0, f"condition not met within {timeout} s"
                self.cond.wait(left)

    def stop(self) -> None:
        pass


def data_frames(frames: list[can.Message], cob_id: int) -> list[can.Message]:
    return [m for m in frames if m.arbitration_id == cob_id and not m.is_error_frame and not m.is_extended_id]


def sync_positions(frames: list[can.Message]) -> list[int]:
    """Positions in ``frames`` of the SYNCs (the master's own frames)."""
    return [i for i, m in enumerate(frames)
            if m.arbitration_id == SYNC and not m.is_error_frame and not m.is_extended_id and len(m.data) == 0]


@dataclass
class Rig:
    cfg: object
    sim: PlantSimulator
    master: Master
    network: canopen.Network
    log: FrameLog
    plant_bus: can.BusABC
    interface: str
    marker_bus: can.BusABC
    closed: bool = False
    extra: list = field(default_factory=list)
    _marker: int = 0

    @property
    def n(self) -> int:
        return self.cfg.n_joints

    def cycle(self, torque_permille: int | list[int] = 0, cw: int | list[int] = CW_ENABLE_OPERATION,
              budget: float = 0.05, pace: float = 0.0, settle: bool = True):
        """SYNC, the feedback (waiting at most ``budget`` s), RPDOs; then ``pace`` s of sleep.

        ``settle`` (default): first wait until the plant has handled this SYNC and every frame it sent
        for it at once is in the log (a marker frame sent after the plant's handler ran), so that the
        frames of each SYNC lie between it and the next however slow the machine -- the budget then only
        bounds frames the plant holds back (``tpdo-delay``) or never sends (dropped, crashed)."""
        io = self.master.io
        n = self.n
        tq = [torque_permille] * n if isinstance(torque_permille, int) else torque_permille
        cws = [cw] * n if isinstance(cw, int) else cw
        syncs = self.sim.counters().syncs
        t = io.send_sync()
        if settle:
            self._settle(syncs + 1)
        fb = io.wait_feedback(t + budget)
        io.send_commands([joint_scaling(self.cfg.drives[j]).torque_to_si(tq[j]) for j in range(n)], cws)
        if pace:
            time.sleep(pace)
        return fb

    def _settle(self, syncs: int, timeout: float = 10.0) -> None:
        end = time.monotonic() + timeout
        while self.sim.counters().syncs < syncs:          # counters() waits for the plant's SYNC handler
            assert time.monotonic() < end, "the plant did not handle the SYNC"
            time.sleep(0.0005)
        self.sim.counters()                                # the handler of that SYNC has returned
        self._marker += 1
        data = self._marker.to_bytes(4, "little")
        start = len(self.log.snapshot())
        self.marker_bus.send(can.Message(arbitration_id=MARKER_ID, is_extended_id=True, data=data))
        self.log.wait(lambda fs: any(m.is_extended_id and m.arbitration_id == MARKER_ID and bytes(m.data) == data
                                     for m in fs), start, timeout=timeout)

    def cycles(self, k: int, **kw) -> None:
        for _ in range(k):
            self.cycle(**kw)

    def sdo(self, node: int, index: int, sub: int = 0) -> bytes:
        return bytes(self.network[node].sdo.upload(index, sub))

    def sdo_int(self, node: int, index: int, sub: int = 0, fmt: str = "<I") -> int:
        return struct.unpack(fmt, self.sdo(node, index, sub)[:struct.calcsize(fmt)])[0]

    def wait_injected(self, kind: str, count: int = 1, **cycle_kw) -> list[dict]:
        """Cycle until ``count`` records of ``kind`` are in ``injected()``; those records."""
        for _ in range(5000):
            got = [e for e in self.sim.injected() if e["kind"] == kind]
            if len(got) >= count:
                return got
            self.cycle(**cycle_kw)
        raise AssertionError(f"{kind} not injected: {self.sim.injected()}")

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self.master.close()
        self.network.disconnect()
        self.sim.stop()
        self.plant_bus.shutdown()
        self.marker_bus.shutdown()
        for b in self.extra:
            b.shutdown()


#: the drivers' start-up waits, each with the emulator's stall added in the VM (vcan_tests/emulation.py)
_STARTUP = StartupOptions(bootup_timeout=answer_timeout_s(StartupOptions.bootup_timeout),
                          sdo_timeout=answer_timeout_s(StartupOptions.sdo_timeout),
                          mode_timeout=answer_timeout_s(StartupOptions.mode_timeout),
                          start_timeout=answer_timeout_s(StartupOptions.start_timeout))


@pytest.fixture
def rig(can_interface: str, can_channel: str) -> Iterator[Callable[..., Rig]]:
    """``start(*specs, config="fivebar_classic", late_rpdo_limit=0, enable=True, seed=0, lockstep=False) -> Rig``:
    plant with those faults, master started up (drives OPERATION ENABLED unless ``enable=False``); ``lockstep``:
    plant and master on the SYNC clock (heartbeats produced and supervised on the SYNC count)."""
    rigs: list[Rig] = []

    def start(*specs: str, config: str = "fivebar_classic", late_rpdo_limit: int = 0, enable: bool = True,
              seed: int = 0, lockstep: bool = False) -> Rig:
        cfg = load_config(config)
        plant_bus = can.Bus(interface=can_interface, channel=can_channel)
        sim = PlantSimulator(plant_bus, cfg, seed=seed, faults=parse_faults(specs, cfg),
                             late_rpdo_limit=late_rpdo_limit, lockstep=lockstep)
        sim.start()
        network = open_network(can.Bus(interface=can_interface, channel=can_channel, receive_own_messages=True))
        log = FrameLog()
        network.notifier.add_listener(log)
        r = Rig(cfg, sim, Master(network, master_setup(cfg), _STARTUP, lockstep=lockstep), network, log, plant_bus,
                can_interface,
                can.Bus(interface=can_interface, channel=can_channel))
        rigs.append(r)
        r.master.startup()
        if enable:
            r.master.run_power_sequence(feedback_budget=0.05)
        return r
    yield start
    for r in rigs:
        r.close()


# --------------------------------------------------------------------------- the spec language
def test_parse_fields_defaults_and_numbers():
    f = parse_fault("emcy:node=1:code=0x2310:at=2")
    assert f == FaultSpec("emcy", node=1, at=2.0, code=0x2310, text="emcy:node=1:code=0x2310:at=2")
    assert parse_fault("tpdo-drop:node=0x3:rate=0.25:at=1.5:until=3") == FaultSpec(
        "tpdo-drop", node=3, at=1.5, until=3.0, rate=0.25, text="tpdo-drop:node=0x3:rate=0.25:at=1.5:until=3")
    assert parse_fault("tpdo-delay:node=3:us=800").us == 800.0
    assert parse_fault("tpdo-delay:node=3:us=800").at == 0.0                   # at defaults to 0 where it may
    assert parse_fault("fault-state:node=3:at=2").code == 0x1000                # generic error
    assert parse_fault("encoder-glitch:node=1:at=1").counts == 1 << 20
    assert parse_fault("encoder-glitch:node=1:at=1:counts=-0x100").counts == -256
    assert parse_fault("bus-error:at=1").frames == 16 and parse_fault("bus-error:at=1:frames=3").frames == 3
    assert parse_fault(" babble : rate = 500 : at = 0x2 ").rate == 500.0 and parse_fault("babble:rate=5:at=0x2").at == 2
    assert parse_fault("strain-saturate:at=1").node is None
    assert parse_fault("strain-saturate:at=1", FIVEBAR).node == 4               # bound to the gauge of the robot
    assert parse_fault("node-crash:node=2:at=1:until=4").continuous
    assert not parse_fault("emcy:node=4:code=1:at=1").continuous
    assert str(parse_fault("node-crash:node=2:at=1.5")) == "node-crash:node=2:at=1.5"
    assert parse_faults(None) == () and len(parse_faults(["babble:rate=1", "bus-error:at=0"], FIVEBAR)) == 2


@pytest.mark.parametrize("spec,cfg,words", [
    ("", None, ["no fault kind", "heartbeat-stop", "babble"]),
    ("reboot:node=1", None, ["unknown kind 'reboot'", "heartbeat-stop", "node-crash", "tpdo-drop", "tpdo-delay",
                             "emcy", "fault-state", "encoder-glitch", "strain-saturate", "bus-error", "babble"]),
    ("heartbeat-stop:node=7", "fivebar", ["node=7", "not in the robot", "drives 1, 2, 3", "strain gauge 4"]),
    ("heartbeat-stop:node=2", "single_link", ["node=2", "not in the robot", "drive 1,", "strain gauge 4"]),
    ("heartbeat-stop:node=200", None, ["node=200", "1-127"]),
    ("fault-state:node=4", "fivebar", ["node=4", "needs a drive", "1, 2, 3", "strain gauge"]),
    ("encoder-glitch:node=4", "fivebar", ["node=4", "needs a drive"]),
    ("strain-saturate:node=2", "fivebar", ["node=2", "strain gauge, node 4"]),
    ("tpdo-drop:node=1:rate=1.5", None, ["rate=1.5", "[0, 1]"]),
    ("tpdo-drop:node=1:rate=-0.1", None, ["rate=-0.1", "[0, 1]"]),
    ("babble:rate=0", None, ["rate=0", "> 0", "frames/s"]),
    ("babble:rate=1e9", None, ["rate=1e9", "20000"]),
    ("emcy:node=1:code=0x2310:at=-1", None, ["at=-1", ">= 0"]),
    ("heartbeat-stop:node=2:at=2:until=1", None, ["until=1", "later than at=2"]),
    ("emcy:node=1:code=0x2310:until=3", None, ["until", "one-shot", "heartbeat-stop", "babble"]),
    ("heartbeat-stop:node=2:rate=1", None, ["unknown key 'rate'", "heartbeat-stop takes node, at, until"]),
    ("babble:rate=100:node=2", None, ["unknown key 'node'", "babble takes rate, at, until"]),
    ("heartbeat-stop:at=1", None, ["missing node=", "heartbeat-stop takes node"]),
    ("emcy:node=1", None, ["missing code=", "emcy takes node, code, at"]),
    ("tpdo-drop", None, ["missing node=, rate="]),
    ("emcy:node=1:code=0", None, ["code=0", "0x0001-0xFFFF"]),
    ("emcy:node=1:code=0x10000", None, ["code=0x10000", "0x0001-0xFFFF"]),
    ("emcy:node=1:code=12.5", None, ["code=12.5", "integer"]),
    ("tpdo-delay:node=3:us=abc", None, ["us=abc", "number"]),
    ("tpdo-delay:node=3:us=0", None, ["us=0", "> 0"]),
    ("tpdo-delay:node=3:us=nan", None, ["us=nan", "finite"]),
    ("encoder-glitch:node=1:counts=0", None, ["counts=0", "non-zero"]),
    ("bus-error:frames=0", None, ["frames=0", "1-1000"]),
    ("heartbeat-stop:node=2:node=3", None, ["node given twice"]),
    ("heartbeat-stop:node=2", "fivebar", ["missing at=", "heartbeat-stop:node=2:at=1.5"]),
    ("node-crash:node=2:until=4", None, ["missing at="]),
    ("emcy:node=1:code=0x2310", None, ["missing at="]),
    ("bus-error", None, ["missing at="]),
    ("heartbeat-stop:node2", None, ["'node2' is not key=value"]),
    ("heartbeat-stop:node=", None, ["'node=' is not key=value"]),
])
def test_parse_errors_name_the_spec_the_field_and_what_is_allowed(spec, cfg, words):
    with pytest.raises(UserError) as e:
        parse_fault(spec, load_config(cfg) if cfg else None)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"fault {spec!r}: ")
    for w in words:
        assert w in msg, (w, msg)


def test_simulator_checks_the_faults_against_its_robot():
    cfg = load_config("single_link")
    bus = can.Bus(interface="virtual", channel="faults-args")
    try:
        with pytest.raises(UserError, match=r"node=3: not in the robot .*drive 1, strain gauge 4"):
            PlantSimulator(bus, cfg, faults=(parse_fault("node-crash:node=3:at=1"),))
        with pytest.raises(TypeError, match="FaultSpec"):
            PlantSimulator(bus, cfg, faults=("node-crash:node=1",))
        with pytest.raises(ValueError, match="late_rpdo_limit"):
            PlantSimulator(bus, cfg, late_rpdo_limit=-1)
        sim = PlantSimulator(bus, cfg, faults=(parse_fault("strain-saturate:at=1"),))
        assert sim.faults[0].node == 4 and sim.injected() == [] and sim.late_rpdo_limit == 10
    finally:
        bus.shutdown()


def test_cli_checks_the_specs_before_opening_the_bus(capsys):
    # the interface does not exist: a spec checked after opening would report the bus instead
    rc = main(["plant", "-i", "no-such-interface", "-c", "x", "--fault", "heartbeat-stop:node=2:at=1",
               "--fault", "tpdo-drop:node=9:rate=0.2"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    assert err[0] == ("fivebar-hil plant: error: --fault 'tpdo-drop:node=9:rate=0.2': node=9: not in the robot "
                      "'fivebar-default' (nodes: drives 1, 2, 3, strain gauge 4)")
    assert main(["plant", "-i", "virtual", "-c", "x", "--late-rpdo-limit", "-1"]) == 2
    assert "--late-rpdo-limit -1" in capsys.readouterr().err


def test_cli_arms_the_faults(tmp_path):
    cmd = [sys.executable, "-m", "fivebar_hil.cli", "plant", "-i", "virtual", "-c", "faults-cli", "--config",
           "single_link", "--fault", "heartbeat-stop:node=1:at=1", "--fault", "babble:rate=100:at=2:until=3"]
    p = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         cwd=tmp_path)
    first = p.stderr.readline()
    p.terminate()
    out, rest = p.communicate(timeout=60)
    assert ": ready:" in first, first + rest
    assert first.rstrip().endswith("faults: heartbeat-stop:node=1:at=1, babble:rate=100:at=2:until=3")
    assert p.returncode == 0 and ": stopped:" in rest and ": fault:" not in rest    # no SYNC: nothing injected


# --------------------------------------------------------------------------- each fault on the wire
def test_heartbeat_stop_silences_only_the_heartbeat(rig):
    r = rig("heartbeat-stop:node=2:at=0.1:until=0.7")
    start = r.wait_injected("heartbeat-stop", pace=P)[0]
    r.cycles(int(0.4 / P), pace=P)                      # ~0.4 s of wall time: 4 heartbeat periods
    frames = r.log.snapshot()
    k = k_of(start["t"])
    assert start["node"] == 2 and start["t"] == pytest.approx(0.1, abs=P)
    sync_k = sync_positions(frames)[k]
    first_tpdo = next(i for i in range(sync_k, len(frames)) if frames[i].arbitration_id == TPDO1 + 1)
    before, after = frames[:sync_k], frames[first_tpdo:]
    assert data_frames(before, HEARTBEAT + 2)                       # it was beating
    assert data_frames(after, HEARTBEAT + 2) == []
    for n in (1, 3, 4):                                             # the others go on
        assert len(data_frames(after, HEARTBEAT + n)) >= 3
    assert len(data_frames(after, TPDO1 + 2)) >= int(0.3 / P)      # node 2 keeps working otherwise
    assert r.sdo_int(2, 0x1000) == 0x00020192
    assert state(tpdo1(data_frames(after, TPDO1 + 2)[-1].data)[0]) is State.OPERATION_ENABLED
    # a write of 0x1017 does not restart it
    mark = len(r.log.snapshot())
    r.network[2].sdo.download(0x1017, 0, struct.pack("<H", 20))
    r.cycles(50, pace=P)
    assert data_frames(r.log.snapshot()[mark:], HEARTBEAT + 2) == []
    # until: the producer resumes (with the period last written)
    end = r.wait_injected("heartbeat-stop", 2, pace=P)[1]
    assert end["detail"] == "heartbeat producer resumed" and end["t"] == pytest.approx(0.7, abs=P)
    mark = len(r.log.snapshot())
    r.log.wait(lambda fs: len(data_frames(fs, HEARTBEAT + 2)) >= 3, mark)
    assert {bytes(m.data) for m in data_frames(r.log.snapshot()[mark:], HEARTBEAT + 2)} == {b"\x05"}


def test_node_crash_goes_silent_and_deaf_then_reboots(rig):
    r = rig("node-crash:node=2:at=0.05:until=1.5")
    start = r.wait_injected("node-crash", torque_permille=100, budget=0.005)[0]
    k = k_of(start["t"])
    r.cycles(20, torque_permille=100, budget=0.005)
    frames = r.log.snapshot()
    crash_at = sync_positions(frames)[k]
    node2 = {TPDO1 + 2, TPDO2 + 2, HEARTBEAT + 2, EMCY + 2, SDO_TX + 2}
    assert any(m.arbitration_id in node2 for m in frames[:crash_at])
    # nothing at all from node 2 from the crash SYNC on: no TPDO of that SYNC, no heartbeat, no SDO answer
    mark = len(frames)
    r.network[2].sdo.RESPONSE_TIMEOUT = 0.3
    with pytest.raises(canopen.SdoCommunicationError):
        r.network[2].sdo.upload(0x1000, 0)
    r.network.send_message(0x000, bytes([0x81, 2]))                 # NMT reset node 2: ignored
    time.sleep(0.35)                                               # > 3 heartbeat periods of the others
    r.cycles(10, torque_permille=100, budget=0.005)
    frames = r.log.snapshot()
    # the crash takes effect when the plant handles the crash SYNC, before it answers it: from its first answer (a
    # TPDO of another node) on, nothing from node 2; between the SYNC on the bus and that answer only a heartbeat
    # that node 2's producer (a timer of its own; the kernel's on SocketCAN) sent before the plant got to the SYNC
    others = {TPDO1 + 1, TPDO2 + 1, TPDO1 + 3, TPDO2 + 3, TPDO1 + 4}
    answered = next(i for i in range(crash_at + 1, len(frames)) if frames[i].arbitration_id in others)
    assert {m.arbitration_id for m in frames[crash_at:answered] if m.arbitration_id in node2} <= {HEARTBEAT + 2}
    assert [m for m in frames[answered:] if m.arbitration_id in node2] == []
    assert len(data_frames(frames[mark:], HEARTBEAT + 1)) >= 2 and r.sdo_int(3, 0x1000) == 0x00020192
    truth = r.sim.truth()
    assert truth.torque[1] == 0.0 and truth.torque[0] == pytest.approx(RATED.torque_to_si(100))  # power stage off
    # until: a reboot, as after a watchdog reset (boot-up, PRE-OPERATIONAL, answering again)
    end = r.wait_injected("node-crash", 2, budget=0.003)[1]
    assert end["t"] == pytest.approx(1.5, abs=P)
    r.log.wait(lambda fs: any(m.arbitration_id == HEARTBEAT + 2 and bytes(m.data) == b"\x00" for m in fs),
               crash_at)
    assert r.sdo_int(2, 0x1000) == 0x00020192
    r.log.wait(lambda fs: any(m.arbitration_id == HEARTBEAT + 2 and bytes(m.data) == b"\x7f" for m in fs), crash_at)


def test_tpdo_drop_about_rate_of_the_frames_seeded(rig):
    r = rig("tpdo-drop:node=1:rate=0.5:at=0.2:until=0.6", enable=False)
    begin = r.wait_injected("tpdo-drop", budget=0.001, settle=True)[0]
    mark_k = k_of(begin["t"])
    end = r.wait_injected("tpdo-drop", 2, budget=0.001, settle=True)[1]
    frames = r.log.snapshot()
    syncs = sync_positions(frames)
    k_end = k_of(end["t"])
    n_syncs = k_end - mark_k
    assert n_syncs == 200
    window = frames[syncs[mark_k]:syncs[k_end]]
    kept = len(data_frames(window, TPDO1 + 1)) + len(data_frames(window, TPDO2 + 1))
    # 400 TPDOs, each kept with probability 0.5: mean 200, sd 10; 5 sd either side
    assert 150 <= kept <= 250
    dropped, seen = map(int, end["detail"].replace("ended: ", "").replace(" TPDOs dropped", "").split(" of "))
    assert seen == 2 * n_syncs and kept == seen - dropped
    for cob in (TPDO1 + 2, TPDO2 + 3, TPDO1 + 4):                 # the other nodes lose nothing
        assert len(data_frames(window, cob)) == n_syncs
    assert len(data_frames(frames[:syncs[mark_k]], TPDO1 + 1)) == mark_k        # none before at
    # the same seed drops the same frames
    pattern = [any(m.arbitration_id == TPDO1 + 1 for m in frames[a:b]) for a, b in zip(syncs[mark_k:k_end],
                                                                                       syncs[mark_k + 1:k_end + 1])]
    r.close()
    r2 = rig("tpdo-drop:node=1:rate=0.5:at=0.2:until=0.6", enable=False)
    r2.wait_injected("tpdo-drop", 2, budget=0.001, settle=True)
    f2 = r2.log.snapshot()
    s2 = sync_positions(f2)
    k2 = k_of(r2.sim.injected()[0]["t"])
    pattern2 = [any(m.arbitration_id == TPDO1 + 1 for m in f2[a:b]) for a, b in zip(s2[k2:k2 + n_syncs],
                                                                                   s2[k2 + 1:k2 + n_syncs + 1])]
    assert pattern2 == pattern and 50 < sum(pattern) < 150


def test_tpdo_delay_holds_that_nodes_frames(rig):
    r = rig("tpdo-delay:node=3:us=800:at=0.02")
    r.wait_injected("tpdo-delay")
    mark = len(r.log.snapshot())
    r.cycles(50, budget=5.0)                      # returns as soon as the held frames are in
    frames = r.log.snapshot()[mark:]
    syncs = sync_positions(frames)
    assert len(syncs) == 50
    for a, b in zip(syncs, syncs[1:] + [len(frames)]):
        t_sync = frames[a].timestamp
        own = [m for m in frames[a:b] if m.arbitration_id in (TPDO1 + 3, TPDO2 + 3)]
        assert len(own) == 2                                                  # held, not lost
        assert min(m.timestamp for m in own) - t_sync >= 800e-6 - 1e-6
    # the sender waits in its own thread: the SDO server keeps answering in the meantime
    assert r.sdo_int(3, 0x1018, 1) == r.sdo_int(1, 0x1018, 1)


def test_emcy_faults_the_drive_and_only_signals_on_the_gauge(rig):
    r = rig("emcy:node=1:code=0x2310:at=0.05", "emcy:node=4:code=0x4210:at=0.05")
    rec = r.wait_injected("emcy", 2, torque_permille=200)
    k = k_of(rec[0]["t"])
    r.cycles(3, torque_permille=200)
    frames = r.log.snapshot()
    sk = sync_positions(frames)[k]
    assert [bytes(m.data) for m in data_frames(frames, EMCY + 1)] == [b"\x10\x23\x01\x00\x00\x00\x00\x00"]
    assert [bytes(m.data) for m in data_frames(frames, EMCY + 4)] == [b"\x10\x42\x00\x00\x00\x00\x00\x00"]
    emcy_at = frames.index(data_frames(frames, EMCY + 1)[0])
    assert emcy_at > sk                                            # sent at that SYNC ...
    sw_before = [tpdo1(m.data) for m in data_frames(frames[:sk], TPDO1 + 1)]
    sw_after = [tpdo1(m.data) for m in data_frames(frames[sk:], TPDO1 + 1)]
    assert state(sw_before[-1][0]) is State.OPERATION_ENABLED and sw_before[-1][2] == 200
    assert all(state(sw) is State.FAULT and tq == 0 for sw, _, tq in sw_after)   # ... whose TPDO shows FAULT
    assert r.sdo_int(1, 0x603F, fmt="<H") == 0x2310 and r.sdo_int(1, 0x1001, fmt="<B") == 0x01
    assert r.sim.truth().torque[0] == 0.0 and r.sim.truth().torque[1] == pytest.approx(RATED.torque_to_si(200))
    assert len(data_frames(frames[sk:], TPDO1 + 4)) == len(data_frames(frames[sk:], TPDO1 + 2))   # gauge goes on
    assert r.sdo_int(4, 0x1001, fmt="<B") == 0
    assert "0x2310" in rec[0]["detail"] and "FAULT" in rec[0]["detail"] and rec[1]["node"] == 4


def test_fault_state_is_a_generic_error(rig):
    r = rig("fault-state:node=3:at=0.03")
    r.wait_injected("fault-state")
    r.cycles(2)
    frames = r.log.snapshot()
    assert [bytes(m.data) for m in data_frames(frames, EMCY + 3)] == [b"\x00\x10\x01\x00\x00\x00\x00\x00"]
    assert state(tpdo1(data_frames(frames, TPDO1 + 3)[-1].data)[0]) is State.FAULT
    assert state(tpdo1(data_frames(frames, TPDO1 + 2)[-1].data)[0]) is State.OPERATION_ENABLED
    assert r.sdo_int(3, 0x603F, fmt="<H") == 0x1000


def test_encoder_glitch_one_cycle_jump(rig):
    r = rig("encoder-glitch:node=1:at=0.1", enable=False)
    scale = joint_scaling(FIVEBAR.drives[0])
    expected, seen = [], []
    for _ in range(80):
        q = r.sim.truth().q[0]                          # the state the next SYNC samples
        fb_mark = len(r.log.snapshot())
        r.cycle(cw=CW_SHUTDOWN)
        r.log.wait(lambda fs: bool(data_frames(fs, TPDO1 + 1)), fb_mark)
        expected.append(scale.position_to_device(q))
        seen.append(tpdo1(data_frames(r.log.snapshot()[fb_mark:], TPDO1 + 1)[0].data)[1])
    off = np.array(seen) - np.array(expected)
    k = k_of(r.sim.injected()[0]["t"])
    start = len(sync_positions(r.log.snapshot())) - 80
    want = np.zeros(80, int)
    want[k - start] = 1 << 20
    assert off.tolist() == want.tolist()


def test_strain_saturate_full_scale_until(rig):
    r = rig("strain-saturate:at=0.1:until=0.2", enable=False)
    r.wait_injected("strain-saturate", 2, cw=CW_SHUTDOWN)
    r.cycles(20, cw=CW_SHUTDOWN)
    frames = r.log.snapshot()
    syncs = sync_positions(frames)
    counts = []
    for a, b in zip(syncs, syncs[1:] + [len(frames)]):
        g = data_frames(frames[a:b], TPDO1 + 4)
        counts.append(struct.unpack("<h", bytes(g[0].data))[0] if g else None)
    full = gauge_scaling(FIVEBAR.gauge).count_max
    on = [i for i, c in enumerate(counts) if c == full]
    assert on == list(range(k_of(0.1), k_of(0.2)))
    assert all(c is not None and abs(c) < full // 2 for i, c in enumerate(counts) if i not in on)


def test_bus_error_burst_and_every_node_still_answers(rig):
    r = rig("bus-error:at=0.02:frames=20")
    rec = r.wait_injected("bus-error")[0]
    r.cycles(5)
    errors = [m for m in r.log.snapshot() if m.is_error_frame]
    sent = int(rec["detail"].split(" of ")[0])
    assert len(errors) == sent
    if r.interface == "virtual":
        assert sent == 20
    for n in (1, 2, 3, 4):
        assert r.sdo_int(n, 0x1018, 1) != 0
    fb = r.cycle()
    assert fb.complete and all(state(int(sw)) is State.OPERATION_ENABLED for sw in fb.statusword)
    c = r.sim.counters()
    assert c.callback_errors == 0 and c.ignored_frames >= sent


def test_babble_does_not_stop_any_node(rig):
    r = rig("babble:rate=3000:at=0.02:until=0.3")
    # cycled without settling: each cycle waiting for the master to take every babbled frame off the bus would
    # stretch the babble's 0.28 s of run clock without bound where the master receives slower than 3000 frames/s
    # (an emulated machine): the babble is wall-clock, the longer a cycle the more frames it puts in the next
    r.wait_injected("babble", 2, pace=P, settle=False)
    r.cycle(cw=CW_ENABLE_OPERATION)                 # settled: the master has taken what was babbled
    for n in (1, 2, 3, 4):      # what is asked is an answer, not its speed (the master's 0.5 s failed in the VM)
        r.network[n].sdo.RESPONSE_TIMEOUT = answer_timeout_s(0.5)
    rec = r.sim.injected()[-1]
    n_sent = int(rec["detail"].split()[1])
    assert n_sent > 0
    for n in (1, 2, 3, 4):
        assert r.sdo_int(n, 0x1000) in (0x00020192, 0x00040191)
        assert r.sdo_int(n, 0x1018, 1) != 0
    c = r.sim.counters()
    assert c.callback_errors == 0 and c.frames >= n_sent
    mark = len(r.log.snapshot())
    r.cycles(3, cw=[CW_ENABLE_OPERATION] * 3)
    assert len(data_frames(r.log.snapshot()[mark:], TPDO1 + 4)) == 3     # the cycle goes on


@pytest.mark.timing
def test_babble_rate(rig):
    rate = 2000
    r = rig(f"babble:rate={rate}:at=0:until=1", enable=False)
    r.cycle(cw=CW_SHUTDOWN)                             # t = 0: the babbler starts
    heartbeat_ids = {HEARTBEAT + n for n in range(1, 128)}
    mark, t0 = len(r.log.snapshot()), time.monotonic()
    time.sleep(0.5)
    frames, t1 = r.log.snapshot()[mark:], time.monotonic()
    babbled = [m for m in frames if m.arbitration_id not in heartbeat_ids]
    measured = len(babbled) / (t1 - t0)
    print(f"babble: {measured:.0f} frames/s for {rate} asked")
    assert 0.8 * rate <= measured <= 1.2 * rate
    lengths = {len(m.data) for m in babbled}
    assert lengths == set(range(9)) and len({m.arbitration_id for m in babbled}) > 500


def test_babble_frames_at_most_at_the_asked_rate(rig):
    """What test_babble_rate asks, on any bus: the babbler's frames (random 11-bit IDs, every length), at the
    rate asked (the lower bound scaled by the emulator's slowdown, less a stall; a burst after a stall at most
    the babbler's 100 ms catch-up), and none once the fault has ended.  A count of frames, not a time, is waited
    for; the wait allows for the emulator (vcan_tests/emulation.py)."""
    rate, want = 2000, 600
    # lockstep: the run clock is the SYNC count, so the babble ends at the third SYNC however long the wait
    r = rig(f"babble:rate={rate}:at=0:until={2 * P:g}", enable=False, lockstep=True)
    # not the babbler's: heartbeats, the master's commands (a cycle's RPDOs may reach the log after it), markers
    others = {HEARTBEAT + n for n in range(1, 128)} | set(r.master.io.tx_cob_ids) | {MARKER_ID}

    def babbled(frames: list[can.Message]) -> list[can.Message]:
        return [m for m in frames if m.arbitration_id not in others]
    r.cycle(cw=CW_SHUTDOWN)                             # t = 0: the babbler starts
    start = len(r.log.snapshot())                       # the first SYNC's own frames before this
    r.log.wait(lambda fs: len(babbled(fs)) >= want, start, timeout=timeout_s(2.0) + STALL_S)
    frames = babbled(r.log.snapshot()[start:])
    r.cycle(cw=CW_SHUTDOWN)
    r.cycle(cw=CW_SHUTDOWN)                             # t = 2 P: the babble ends
    ended = [e for e in r.sim.injected() if e["kind"] == "babble" and e["detail"].startswith("ended")]
    assert len(ended) == 1, r.sim.injected()
    n_sent = int(ended[0]["detail"].split()[1])
    # the send times (the sender's stamp on the virtual bus, the kernel's on SocketCAN), not their arrival
    span = frames[-1].timestamp - frames[0].timestamp
    measured = (len(frames) - 1) / span
    print(f"babble: {len(frames)} frames in {span:.3f} s, {measured:.0f} frames/s for {rate} asked; "
          f"{n_sent} sent in all")
    assert len(frames) - 1 <= 1.2 * rate * span + max(1, int(rate * 0.1)), (len(frames), span)
    assert len(frames) - 1 >= 0.8 * rate / SLOWDOWN * (span - STALL_S), (len(frames), span)
    assert all(not m.is_extended_id and not m.is_error_frame and not m.is_remote_frame for m in frames)
    assert {len(m.data) for m in frames} == set(range(9)) and len({m.arbitration_id for m in frames}) > 400
    assert len(frames) <= n_sent                                   # the babbler counted what it sent
    # ended: the babbler is quiet (one frame may have been on its way as the fault ended); without SYNCs a
    # lockstep bus carries nothing else (heartbeats go by the SYNC count)
    quiet = len(r.log.snapshot())
    time.sleep(0.2)
    after = babbled(r.log.snapshot()[quiet:])
    assert len(after) <= 1, after
    assert r.sim.counters().callback_errors == 0


# --------------------------------------------------------------------------- the drives' own reactions
def test_master_heartbeat_loss_quick_stops_per_0x6007(rig):
    r = rig()
    assert r.sdo_int(1, 0x6007, fmt="<h") == 3                     # the master configured quick stop
    r.cycles(5, torque_permille=300, pace=P)
    assert r.sim.truth().torque[0] == pytest.approx(RATED.torque_to_si(300))
    mark = len(r.log.snapshot())
    r.master.heartbeat.stop()
    deadline = time.monotonic() + 3.0
    while not all(data_frames(r.log.snapshot()[mark:], EMCY + n) for n in (1, 2, 3)):
        assert time.monotonic() < deadline, "no EMCY 0x8130"
        r.cycle(torque_permille=300, pace=P)
    for n in (1, 2, 3):
        assert bytes(data_frames(r.log.snapshot()[mark:], EMCY + n)[0].data)[:2] == b"\x30\x81"
    states = []
    for _ in range(10):
        fb = r.cycle(torque_permille=300, pace=P)
        states.append(state(int(fb.statusword[0])))
    assert states[-1] is State.SWITCH_ON_DISABLED and r.sim.truth().torque.tolist() == [0.0, 0.0, 0.0]
    assert set(states) <= {State.QUICK_STOP_ACTIVE, State.SWITCH_ON_DISABLED}


def _late_cycle(r: Rig, late: float, cw: int = CW_ENABLE_OPERATION) -> State:
    """One cycle whose RPDO goes out ``late`` s after the SYNC (0: right after it, before the feedback is
    awaited); the state drive 1 showed at that SYNC."""
    io = r.master.io
    t = io.send_sync()
    if not late:
        io.send_commands(np.zeros(r.n), [cw] * r.n)
    fb = io.wait_feedback(t + 1.0)
    assert fb.complete
    if late:
        time.sleep(late)
        io.send_commands(np.zeros(r.n), [cw] * r.n)
    return state(int(fb.statusword[0]))


def _arrivals(r: Rig, start: int, n: int, timeout: float = 10.0) -> list[float]:
    """The drive's RPDO arrivals from ``start`` on, once it has taken ``n`` (the last RPDO goes out after its
    SYNC, so it can still wait in the plant's socket when the feedback is in), or what it has after
    ``timeout`` s."""
    end = time.monotonic() + timeout
    while len(got := r.sim.rpdo_arrivals_us()[start:]) < n and time.monotonic() < end:
        time.sleep(0.002)
    return got


def _states_by_the_rule(arrivals_us: list[float], window_us: float, limit: int, run: int = 0) -> list[State]:
    """What drive 1 must show at each cycle's SYNC given when its RPDOs arrived: FAULT from the SYNC after
    the ``limit``-th late one in a row on (an independent statement of the sync-window rule); ``run``: late
    ones in a row before the first."""
    out, faulted = [], False
    for a in arrivals_us:
        out.append(State.FAULT if faulted else State.OPERATION_ENABLED)
        run = run + 1 if a > window_us else 0
        faulted = faulted or run >= limit
    return out


def test_late_rpdos_in_a_row_fault_the_drive_with_0x8250(rig):
    r = rig(config="single_link", late_rpdo_limit=10)
    r.network[1].sdo.download(0x1007, 0, struct.pack("<I", 40_000))       # 40 ms
    mark = len(r.log.snapshot())
    n_before = len(r.sim.rpdo_arrivals_us())
    with r.sim.lock:            # the enable sequence's RPDOs may have been late too on a busy machine
        run_before = r.sim.node(1).counters.late_in_row
    # 9 late (80 ms after their SYNC), one in time (the count starts again), 10 late: the SYNC after the
    # 10th in a row shows FAULT
    seen = ([_late_cycle(r, 0.08) for _ in range(9)] + [_late_cycle(r, 0.0)]
            + [_late_cycle(r, 0.08) for _ in range(10)] + [_late_cycle(r, 0.0)])
    # judged against when the RPDOs really arrived (a busy machine can delay even the one sent right after
    # its SYNC past the window): the rule applied to the drive's own arrival times
    arrivals = _arrivals(r, n_before, len(seen))
    assert len(arrivals) == len(seen)
    assert sum(a > 80_000 for a in arrivals) >= 19               # the late ones are late whatever the load
    assert seen == _states_by_the_rule(arrivals, 40_000, 10, run_before), (run_before, arrivals)
    assert seen[-1] is State.FAULT
    assert [bytes(m.data) for m in data_frames(r.log.snapshot()[mark:], EMCY + 1)] == [
        b"\x50\x82\x11\x00\x00\x00\x00\x00"]                            # 0x8250, generic + communication
    assert r.sdo_int(1, 0x603F, fmt="<H") == 0x8250
    assert r.sim.counters().late_rpdos >= 19
    assert r.sim.truth().torque[0] == 0.0


def test_late_rpdos_never_fault_with_limit_0(rig):
    r = rig(config="single_link", late_rpdo_limit=0)
    r.network[1].sdo.download(0x1007, 0, struct.pack("<I", 5_000))
    seen = [_late_cycle(r, 0.012) for _ in range(15)] + [_late_cycle(r, 0.0)]
    assert seen == [State.OPERATION_ENABLED] * 16
    assert r.sim.counters().late_rpdos >= 15


def test_late_rpdos_fault_only_an_enabled_drive(rig):
    r = rig(config="single_link", late_rpdo_limit=3, enable=False)
    r.network[1].sdo.download(0x1007, 0, struct.pack("<I", 5_000))
    seen = [_late_cycle(r, 0.012, CW_SHUTDOWN) for _ in range(6)]
    seen += [_late_cycle(r, 0.012, CW_SWITCH_ON), _late_cycle(r, 0.012, CW_ENABLE_OPERATION)]
    # the count went on while the commands had no torque to give: the first late one in OPERATION ENABLED faults
    seen += [_late_cycle(r, 0.012, CW_ENABLE_OPERATION), _late_cycle(r, 0.0)]
    assert seen == ([State.SWITCH_ON_DISABLED] + [State.READY_TO_SWITCH_ON] * 6 + [State.SWITCHED_ON,
                    State.OPERATION_ENABLED, State.FAULT])


def test_wrong_length_rpdo_emcy_0x8210_and_ignored(rig):
    r = rig(config="single_link")
    r.cycles(3)
    mark = len(r.log.snapshot())
    forged = struct.pack("<Hh", CW_ENABLE_OPERATION, 500)
    for data in (forged + b"\x00", forged[:3], b""):
        r.network.send_message(RPDO1 + 1, data)
        r.cycle(cw=CW_ENABLE_OPERATION)                     # our own (zero torque) RPDO comes after the SYNC
    r.log.wait(lambda fs: len(data_frames(fs, EMCY + 1)) >= 3, mark)
    emcys = [bytes(m.data) for m in data_frames(r.log.snapshot()[mark:], EMCY + 1)]
    assert emcys == [b"\x10\x82\x00\x01\x00\x00\x00\x00"] * 3       # code 0x8210, data: the RPDO's number
    assert r.sim.peak_torque()[0] == 0.0 and r.sim.node(1).value(0x6071) == 0
    assert state(int(r.sim.node(1).statusword)) is State.OPERATION_ENABLED
    assert r.sim.counters().bad_frames >= 3


def test_no_torque_unless_operation_enabled(rig):
    r = rig(enable=False)
    ref = make_mechanics(r.cfg)
    ref.set_state(r.sim.mechanics.state)
    sequence = ([CW_SHUTDOWN] * 5 + [CW_SWITCH_ON] * 5 + [0x0000] * 5 + [CW_SHUTDOWN, CW_SWITCH_ON]
                + [CW_SWITCH_ON] * 5)
    for cw in sequence:
        fb = r.cycle(torque_permille=800, cw=cw)
        assert state(int(fb.statusword[0])) is not State.OPERATION_ENABLED
        assert np.all(fb.torque == 0.0)
    assert r.sim.peak_torque().tolist() == [0.0, 0.0, 0.0]
    # no torque and the holding brakes engaged: the arm has not moved at all
    r.cycle(torque_permille=800, cw=CW_SWITCH_ON)
    np.testing.assert_allclose(r.sim.mechanics.state, ref.state, rtol=0, atol=1e-12)
    # and enabled, the torque is there
    for _ in range(2):
        fb = r.cycle(torque_permille=800, cw=CW_ENABLE_OPERATION)
    assert fb.torque[0] == pytest.approx(RATED.torque_to_si(800))


# --------------------------------------------------------------------------- the storm
STORM_RATE = 5000          # frames/s
STORM_SECONDS = 10.0


def _storm_frames(rng: random.Random, cfg, n: int) -> Iterator[can.Message]:
    """Random frames: any 11-bit ID (the drives' RPDO COB-IDs often), random lengths and data, RTR,
    29-bit IDs, error frames -- but none of the frames a correct device must act on, which a babbler
    can forge (CAN has no sender authentication) and which the storm is not about:

    * an RPDO of the right length on a drive's RPDO COB-ID (the drive would latch it: a forged
      command); those COB-IDs get every other length;
    * a TPDO of the right length on the plant's TPDO COB-IDs (the master would take it for the
      plant's feedback and react to the forged statusword);
    * an NMT command (ID 0, 2 bytes) and an SDO download request to a plant node (forged
      reconfiguration).
    """
    nodes = [d.node_id for d in cfg.drives[:cfg.n_joints]] + [cfg.gauge.node_id]
    valid: dict[int, int] = {}
    for j in range(cfg.n_joints):
        nid = cfg.drives[j].node_id
        for spec in drive_rpdos(nid, cfg.bus.shared_rpdo, n_drives=cfg.n_joints) + drive_tpdos(nid):
            valid[spec.cob_id] = spec.dlc
    for spec in gauge_tpdos(cfg.gauge.node_id):
        valid[spec.cob_id] = spec.dlc
    rpdo_ids = [cob for cob in valid if RPDO1 <= cob < 0x580]
    sdo_rx = {SDO_RX + nid for nid in nodes}

    def forged(cob: int, data: bytes) -> bool:
        if valid.get(cob) == len(data):
            return True
        if cob == 0x000 and len(data) == 2:
            return True
        return cob in sdo_rx and len(data) == 8 and data[0] >> 5 in (1, 6)    # download initiate / block

    for _ in range(n):
        u = rng.random()
        if u < 0.03:
            yield can.Message(is_error_frame=True, arbitration_id=rng.choice([0x04, 0x08, 0x88]), dlc=8,
                              data=bytes(8))
            continue
        if u < 0.10:
            yield can.Message(arbitration_id=rng.randrange(1 << 29), is_extended_id=True,
                              data=bytes(rng.randrange(256) for _ in range(rng.randrange(9))))
            continue
        if u < 0.18:
            cob = rng.choice(rpdo_ids + [SYNC, rng.randrange(0x800)])
            yield can.Message(arbitration_id=cob, is_extended_id=False, is_remote_frame=True, dlc=rng.randrange(9))
            continue
        cob = rng.choice(rpdo_ids) if u < 0.40 else rng.randrange(0x800)
        while True:
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(9)))
            if not forged(cob, data):
                break
        yield can.Message(arbitration_id=cob, is_extended_id=False, data=data)


@pytest.mark.slow
@pytest.mark.timing                 # its premise is a frame rate the emulated VM cannot produce
def test_storm_of_random_frames(rig, can_interface, can_channel):
    # the storm slows the master: late commands are not what this is about; nor are heartbeats timed on the wall
    # clock, which a process that holds the master, the plant and the storm cannot promise on a busy machine: lockstep
    r = rig(late_rpdo_limit=0, lockstep=True)
    storm_bus = can.Bus(interface=can_interface, channel=can_channel)
    r.extra.append(storm_bus)
    n_frames = int(STORM_RATE * STORM_SECONDS)
    sent, cycles = _storm_while_cycling(r, storm_bus, n_frames, STORM_RATE, 0.02)
    assert sent["n"] + sent["refused"] == n_frames and sent["n"] >= 0.95 * n_frames
    # the premise, against the master's own pace in the same run (a loaded machine sends fewer frames a
    # second and cycles less often): a storm of many random frames in every cycle of the master
    assert cycles > 0 and sent["n"] / cycles >= 20, (sent, cycles)
    _survived_the_storm(r, sent)


def _storm_while_cycling(r: Rig, storm_bus: can.BusABC, n_frames: int, rate: float, pace: float
                         ) -> tuple[dict, int]:
    """``n_frames`` storm frames at ``rate`` a second from ``storm_bus`` while the master cycles (zero torque,
    ``pace`` s between cycles); what was sent (``n``, ``refused``, ``t``) and the master's cycles."""
    sent = {"n": 0, "refused": 0, "t": 0.0}
    done = threading.Event()

    def storm() -> None:
        rng = random.Random(20240611)
        t0 = time.perf_counter()
        for i, msg in enumerate(_storm_frames(rng, r.cfg, n_frames)):
            ahead = t0 + i / rate - time.perf_counter()
            if ahead > 0.001:
                time.sleep(ahead)
            try:
                storm_bus.send(msg)
                sent["n"] += 1
            except can.CanError:
                sent["refused"] += 1
        sent["t"] = time.perf_counter() - t0
        done.set()

    th = threading.Thread(target=storm, daemon=True)
    th.start()
    cycles = 0
    while not done.is_set():                            # the master cycles at a low rate, zero torque
        r.cycle(torque_permille=0, budget=0.02)
        cycles += 1
        time.sleep(pace)
    th.join()
    print(f"storm: {sent['n']} frames in {sent['t']:.1f} s ({sent['n'] / sent['t']:.0f} frames/s), "
          f"{sent['refused']} refused; master cycles {cycles}; plant {r.sim.counters().summary()}")
    return sent, cycles


def _survived_the_storm(r: Rig, sent: dict) -> None:
    """After a storm: every node still there (device type, identity), no torque beyond the master's zero,
    the plant's handlers without error and the bad frames seen as such, the drives still enabled."""
    cfg = r.cfg
    for n in (1, 2, 3, 4):
        assert r.sdo_int(n, 0x1000) == (0x00040191 if n == 4 else 0x00020192)
        assert r.sdo_int(n, 0x1018, 1) != 0
    # the drives were never driven beyond the master's command (zero) plus quantisation (half a per-mille)
    half_permille = np.array([0.5 * joint_scaling(d).nm_per_permille for d in cfg.drives[:3]])
    assert np.all(r.sim.peak_torque() <= half_permille)
    c = r.sim.counters()
    assert c.callback_errors == 0 and c.frames >= sent["n"] and c.bad_frames > 0 and c.ignored_frames > 0
    for _ in range(3):
        fb = r.cycle()
    assert fb.complete and all(state(int(sw)) is State.OPERATION_ENABLED for sw in fb.statusword)


def test_storm_of_random_frames_at_the_machines_pace(rig, can_interface, can_channel):
    """test_storm_of_random_frames on any bus: the storm's rate and the master's pace both scaled by the
    emulator's slowdown (vcan_tests/emulation.py), so that its premise -- many random frames in every cycle of
    the master -- holds where Python runs slower; the nodes' behaviour is asserted as there."""
    r = rig(late_rpdo_limit=0, lockstep=True)
    for n in (1, 2, 3, 4):      # what is asked after the storm is an answer, not its speed
        r.network[n].sdo.RESPONSE_TIMEOUT = answer_timeout_s(0.5)
    storm_bus = can.Bus(interface=can_interface, channel=can_channel)
    r.extra.append(storm_bus)
    rate = STORM_RATE / SLOWDOWN
    n_frames = int(rate * 2.0)                          # 2 s of storm at the scaled rate
    sent, cycles = _storm_while_cycling(r, storm_bus, n_frames, rate, 0.02 * SLOWDOWN)
    assert sent["n"] + sent["refused"] == n_frames and sent["n"] >= 0.95 * n_frames
    assert cycles > 0 and sent["n"] / cycles >= 20, (sent, cycles)
    _survived_the_storm(r, sent)
