"""An independent CANopen master for the plant's tests: nothing but ``canopen`` and ``python-can``.

It knows the devices only from their EDS files and CiA 301/402 (identifiers written
out here, not taken from the harness's ``drivers``), so the tests check the simulated
devices against the standards rather than against the harness's own tables.  Used by
the tests in this folder and by ``acceptance_master.py`` (run as a script).
"""
from __future__ import annotations

import re
import shutil
import struct
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from pathlib import Path

import can
import canopen

EDS_DIR = Path(__file__).resolve().parents[2] / "drivers" / "eds"
DRIVE_EDS = str(EDS_DIR / "fivebar_drive.eds")
GAUGE_EDS = str(EDS_DIR / "strain_gauge.eds")

# CiA 301 / 402 identifiers, written out independently of the harness
NMT, SYNC = 0x000, 0x080
EMCY_BASE, TPDO1, TPDO2, RPDO1, RPDO2 = 0x080, 0x180, 0x280, 0x200, 0x300
HEARTBEAT = 0x700
NMT_START, NMT_STOP, NMT_PREOP, NMT_RESET_NODE, NMT_RESET_COMM = 0x01, 0x02, 0x80, 0x81, 0x82

# statusword patterns (mask, value)
SW_STATES = {
    "SWITCH ON DISABLED": (0x4F, 0x40), "READY TO SWITCH ON": (0x6F, 0x21), "SWITCHED ON": (0x6F, 0x23),
    "OPERATION ENABLED": (0x6F, 0x27), "QUICK STOP ACTIVE": (0x6F, 0x07), "FAULT": (0x4F, 0x08),
    "NOT READY TO SWITCH ON": (0x4F, 0x00), "FAULT REACTION ACTIVE": (0x4F, 0x0F),
}


def plant_command() -> list[str]:
    """How to start ``fivebar-hil`` (the installed script, else the module with this interpreter)."""
    exe = shutil.which("fivebar-hil")
    return [exe] if exe else [sys.executable, "-m", "fivebar_hil.cli"]


def parse_summary(line: str) -> dict[str, float]:
    """Counters from the plant command's ``stopped:`` line."""
    out: dict[str, float] = {}
    for k, v in re.findall(r"(\w+)=([-0-9.]+)s?", line):
        out[k] = float(v)
    return out


def sw_state(sw: int) -> str:
    """The CiA 402 state name a statusword shows."""
    for name, (mask, value) in SW_STATES.items():
        if sw & mask == value:
            return name
    return "?"


def tpdo1(data: bytes) -> tuple[int, int, int]:
    """Default drive TPDO1: (statusword, position actual, torque actual)."""
    return struct.unpack("<Hih", data)


def tpdo2(data: bytes) -> int:
    """Default drive TPDO2: velocity actual."""
    return struct.unpack("<i", data)[0]


def rpdo1(controlword: int, torque: int = 0) -> bytes:
    """Default drive RPDO1: controlword, target torque (per-mille)."""
    return struct.pack("<Hh", controlword, torque)


def _key(msg: can.Message) -> tuple[int, bool, bytes]:
    return msg.arbitration_id, msg.is_extended_id, bytes(msg.data)


class FrameLog(can.Listener):
    """Every received frame, in order, with a condition to wait on; the others go on to canopen (``forward``).

    Where the interface can, the bus is opened with ``receive_own_messages``: the frames the master sends
    through its bus handle come back in bus order.  They are recognised against the list of frames sent and
    not yet seen back (``pending``: ``is_rx`` cannot tell, SocketCAN clears it for every frame of the host),
    neither logged nor passed on, but where each own SYNC fell among the received frames is kept (``syncs``):
    the frames a SYNC produced are those after it on the bus, not those that came after the master sent it
    (a device still sending the previous SYNC's TPDOs would otherwise answer for this one).
    """

    def __init__(self, forward: can.Listener) -> None:
        self.frames: list[can.Message] = []
        #: per own SYNC on the bus: the number of frames received before it
        self.syncs: list[int] = []
        #: own frames sent, not seen back yet (in send order)
        self.pending: deque[tuple[int, bool, bytes]] = deque()
        self.forward = forward
        self.cond = threading.Condition()

    def sending(self, msg: can.Message) -> None:
        with self.cond:
            self.pending.append(_key(msg))

    def not_sent(self, msg: can.Message) -> None:
        with self.cond:
            self.pending.remove(_key(msg))

    def on_message_received(self, msg: can.Message) -> None:
        with self.cond:
            key = _key(msg)
            if key in self.pending:         # own: in send order per thread (threads may interleave)
                self.pending.remove(key)
                if msg.arbitration_id == SYNC and not msg.is_extended_id:
                    self.syncs.append(len(self.frames))
                    self.cond.notify_all()
                return
            self.frames.append(msg)
            self.cond.notify_all()
        self.forward.on_message_received(msg)

    def sync_count(self) -> int:
        with self.cond:
            return len(self.syncs)

    def mark(self) -> int:
        with self.cond:
            return len(self.frames)

    def since(self, mark: int, cob_id: int | None = None) -> list[can.Message]:
        with self.cond:
            return [m for m in self.frames[mark:] if cob_id is None or m.arbitration_id == cob_id]

    def wait(self, pred: Callable[[list[can.Message]], bool], mark: int, timeout: float) -> list[can.Message]:
        """Wait until ``pred(frames since mark)``; returns those frames (raises TimeoutError)."""
        end = time.monotonic() + timeout
        with self.cond:
            while True:
                got = self.frames[mark:]
                if pred(got):
                    return list(got)
                left = end - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"condition not met within {timeout} s; {len(got)} frames seen")
                self.cond.wait(left)

    def stop(self) -> None:
        pass


class Master:
    """A canopen ``Network`` on its own bus, with a frame log."""

    def __init__(self, interface: str, channel: str, **bus_kw: object) -> None:
        self.network = canopen.Network()
        self.network.NOTIFIER_CYCLE = 0.05      # quick disconnect
        self.log = FrameLog(canopen.network.MessageListener(self.network))
        self.network.listeners = [self.log]
        try:
            self.network.connect(interface=interface, channel=channel, receive_own_messages=True, **bus_kw)
        except can.CanInterfaceNotImplementedError:            # udp_multicast: replies matched by time
            self.network.connect(interface=interface, channel=channel, **bus_kw)
            #: own frames do not come back: SYNC replies are the frames received after the SYNC was sent
            self.own_echo = False
        else:
            self.own_echo = True
            bus, raw_send = self.network.bus, self.network.bus.send

            def send(msg: can.Message, timeout: float | None = None) -> None:
                self.log.sending(msg)
                try:
                    raw_send(msg, timeout)
                except BaseException:
                    self.log.not_sent(msg)
                    raise
            bus.send = send                     # every frame sent through the handle (canopen's too)
        self.nodes: dict[int, canopen.RemoteNode] = {}

    def close(self) -> None:
        self.network.disconnect()

    def __enter__(self) -> Master:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- nodes
    def node(self, node_id: int, eds: str = DRIVE_EDS) -> canopen.RemoteNode:
        if node_id not in self.nodes:
            n = self.network.add_node(node_id, eds)
            n.sdo.RESPONSE_TIMEOUT = 2.0
            self.nodes[node_id] = n
        return self.nodes[node_id]

    # ---- raw traffic
    def send(self, cob_id: int, data: bytes = b"", **kw: object) -> None:
        self.network.bus.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False, **kw))

    def nmt(self, command: int, node_id: int = 0) -> None:
        self.send(NMT, bytes([command, node_id]))

    def reset_and_wait_bootups(self, node_ids: Iterable[int], command: int = NMT_RESET_NODE,
                               timeout: float = 5.0) -> list[can.Message]:
        """NMT reset (all nodes) and wait for the boot-up (0x700 + n, [0x00]) of each of ``node_ids``."""
        ids = set(node_ids)
        mark = self.log.mark()
        self.nmt(command)

        def booted(frames: list[can.Message]) -> bool:
            seen = {m.arbitration_id - HEARTBEAT for m in frames
                    if HEARTBEAT < m.arbitration_id < HEARTBEAT + 0x80 and bytes(m.data) == b"\x00"}
            return ids <= seen
        return self.log.wait(booted, mark, timeout)

    def sync(self, expect: Iterable[int] = (), timeout: float = 3.0) -> dict[int, bytes]:
        """Send one SYNC; wait for one frame of each COB-ID in ``expect`` after it on the bus; their data."""
        want = set(expect)
        k, mark = self.log.sync_count(), self.log.mark()
        self.send(SYNC)
        if not want:
            return {}
        end = time.monotonic() + timeout
        if self.own_echo:
            self.log.wait(lambda _: len(self.log.syncs) > k, 0, timeout)
            mark = self.log.syncs[k]
        frames = self.log.wait(lambda fs: want <= {m.arbitration_id for m in fs}, mark,
                               max(0.0, end - time.monotonic()))
        out: dict[int, bytes] = {}
        for m in frames:
            if m.arbitration_id in want and m.arbitration_id not in out:
                out[m.arbitration_id] = bytes(m.data)
        return out

    def emcys(self, node_id: int, mark: int = 0) -> list[tuple[int, int, bytes]]:
        """EMCYs of ``node_id`` since ``mark``: (error code, error register, data)."""
        out = []
        for m in self.log.since(mark, EMCY_BASE + node_id):
            code, reg = struct.unpack_from("<HB", bytes(m.data))
            out.append((code, reg, bytes(m.data[3:])))
        return out

    def wait_emcy(self, node_id: int, code: int, mark: int, timeout: float = 3.0) -> None:
        self.log.wait(lambda fs: any(m.arbitration_id == EMCY_BASE + node_id and len(m.data) == 8
                                     and struct.unpack_from("<H", bytes(m.data))[0] == code for m in fs),
                      mark, timeout)

    # ---- CiA 402 over the default PDOs
    def drive_cycle(self, node_ids: Iterable[int], controlword: int, torque: int = 0,
                    timeout: float = 3.0) -> dict[int, tuple[int, int, int, int]]:
        """RPDO1 (controlword, torque) to each drive, then SYNC; per drive (statusword, position, torque, velocity)."""
        ids = list(node_ids)
        for n in ids:
            self.send(RPDO1 + n, rpdo1(controlword, torque))
        got = self.sync([TPDO1 + n for n in ids] + [TPDO2 + n for n in ids], timeout)
        return {n: tpdo1(got[TPDO1 + n]) + (tpdo2(got[TPDO2 + n]),) for n in ids}

    def enable(self, node_ids: Iterable[int]) -> dict[int, tuple[int, int, int, int]]:
        """Shutdown, switch on, enable operation (one SYNC each); the last feedback."""
        ids = list(node_ids)
        fb = {}
        for cw in (0x06, 0x07, 0x0F):
            fb = self.drive_cycle(ids, cw)
        return fb
