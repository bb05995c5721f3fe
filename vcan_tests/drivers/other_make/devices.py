"""Drives and a measuring amplifier of another make, as their own process: canopen ``LocalNode`` SDO servers from
their EDS files (zeta_drive.eds: vendor 0x00C0FFEE, 131072 increments, 20:1, 400 mN*m, TPDO1 statusword + position,
TPDO2 velocity, RPDO1 controlword + torque; zeta_amplifier.eds: CiA 404, 0x7130:01 INTEGER32 in microstrain).

Written for the tests on their own: the CiA 402 power state machine and the PDO packing are here, not the
harness's.  Strict CiA 301 PDO rules: a PDO's COB-ID changes only while it is invalid (bit 31), its mapping only
while it is invalid and its count is 0, only mappable objects of at most 64 bits in all (SDO aborts otherwise).
Each drive supervises the master's heartbeat per 0x1016 (loss: EMCY 0x8130, quick stop) and, while OPERATION
ENABLED, the SYNC (a gap over ``--sync-loss-s``: EMCY 0x8250 "RPDO timeout", FAULT), both by the frames' bus
times; a master heartbeat still supervised at the end but silent for longer than the consumer time is a loss too.

    python devices.py -i local -c DIR --results FILE [--drives 1,2,3] [--gauge 4] [--positions 0,63xxx,...]
        [--boot-fault NODE:CODE] [--stuck-fault NODE:CODE] [--absent NODE:0x1007] [--sync-loss-s S]
        [--no-reset-emcy NODE] [--preop-only NODE]

Prints "ready" when every node has booted; on SIGTERM writes the results (per node: events, the longest SYNC
gap seen while OPERATION ENABLED) as JSON and exits.
"""
from __future__ import annotations

import argparse
import json
import signal
import struct
import sys
import threading
import time
from pathlib import Path

import can
import canopen
from canopen.objectdictionary import datatypes
from canopen.sdo import SdoAbortedError

HERE = Path(__file__).resolve().parent
DRIVE_EDS, AMP_EDS = HERE / "zeta_drive.eds", HERE / "zeta_amplifier.eds"

# CiA 402 power states and their statuswords (bit 9 remote set)
SOD, READY, ON, ENABLED, QSTOP, FAULT = "switch on disabled", "ready", "switched on", "enabled", "quick stop", "fault"
STATUSWORD = {SOD: 0x0240, READY: 0x0221, ON: 0x0223, ENABLED: 0x0237, QSTOP: 0x0217, FAULT: 0x0208}
_TYPES = {datatypes.INTEGER8: "b", datatypes.UNSIGNED8: "B", datatypes.INTEGER16: "h", datatypes.UNSIGNED16: "H",
          datatypes.INTEGER32: "i", datatypes.UNSIGNED32: "I", datatypes.REAL32: "f"}
_DUMMY = {2: "b", 3: "h", 4: "i", 5: "B", 6: "H", 7: "I"}


def next_state(state: str, cw: int, prev_cw: int) -> str:
    """The CiA 402 transition a controlword asks for (bits 0-3, 7)."""
    if state == FAULT:
        return SOD if cw & 0x80 and not prev_cw & 0x80 else FAULT
    if not cw & 0x02:
        return SOD                                     # disable voltage
    if not cw & 0x04:                                  # quick stop
        return QSTOP if state == ENABLED else (SOD if state in (READY, ON) else state)
    low = cw & 0x0F
    if low & 0x07 == 0x06:                             # shutdown
        return READY if state in (SOD, ON, ENABLED) else state
    if low == 0x07:                                    # switch on
        return ON if state in (READY, ENABLED) else state
    if low == 0x0F:                                    # enable operation
        return {READY: ON, ON: ENABLED, QSTOP: ENABLED}.get(state, state)
    return state


class Node:
    """One device: SDO server (LocalNode), NMT, PDOs, heartbeat, on the process's network (one bus handle: the
    devices of one box, as a multi-axis drive has them)."""

    def __init__(self, net: canopen.Network, node_id: int, eds: Path, events: list, absent: set[int],
                 preop_only: bool = False):
        self.id = node_id
        self.preop_only = preop_only         # 0x1016 written only in PRE-OPERATIONAL
        self.od = canopen.import_od(str(eds), node_id=node_id)
        self.net = net
        self.node = canopen.LocalNode(node_id, self.od)
        self.net.add_node(self.node)
        self.events, self.absent = events, absent
        self.lock = threading.RLock()
        self.nmt = 0x7F
        self.rpdos: list = []
        self.tpdos: list = []
        self.pending: dict = {}
        self.event_last: dict = {}
        self.hb_due = 0.0
        self.consumer: tuple[int, float] | None = None      # (node, s) of 0x1016:01 once its first heartbeat came
        self.master_last: float | None = None
        self.lost = False
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        self.net.subscribe(0x000, self._on_nmt)
        self.net.subscribe(0x080, self._on_sync_raw)
        self.net.subscribe(0x77F, self._on_master_heartbeat)
        self.reset()

    # -- object dictionary
    def get(self, index: int, sub: int = 0):
        var = self.od.get_variable(index, sub)
        try:
            return var.decode_raw(self.node.data_store[index][sub])
        except KeyError:
            return var.default if var.default is not None else 0

    def put(self, index: int, sub: int, value) -> None:
        var = self.od.get_variable(index, sub)
        self.node.data_store.setdefault(index, {})[sub] = var.encode_raw(value)

    def _on_read(self, index, subindex, od):
        if index in self.absent:
            raise SdoAbortedError(0x06020000)
        return None

    def _on_write(self, index, subindex, od, data):
        if index in self.absent:
            raise SdoAbortedError(0x06020000)
        value = od.decode_raw(data)
        if 0x1400 <= index < 0x1600 or 0x1800 <= index < 0x1A00:
            self._check_comm(index, subindex, value)
        elif 0x1600 <= index < 0x1800 or 0x1A00 <= index < 0x1C00:
            self._check_map(index, subindex, value)
        elif index == 0x1016 and subindex == 1:
            if self.preop_only and self.nmt == 0x05:
                raise SdoAbortedError(0x08000022)
            self.consumer, self.master_last, self.lost = None, None, False
        self.after_write(index, subindex, value)

    def after_write(self, index, subindex, value) -> None:
        pass

    def _check_comm(self, index: int, sub: int, value: int) -> None:
        if sub != 1:
            return
        cur = self.get(index, 1)
        if not cur >> 31 and not value >> 31 and (cur & 0x7FF) != (value & 0x7FF):
            raise SdoAbortedError(0x06090030)            # a valid PDO's COB-ID does not change

    def _check_map(self, index: int, sub: int, value: int) -> None:
        comm = index - 0x200
        if not self.get(comm, 1) >> 31:
            raise SdoAbortedError(0x08000022)            # the PDO is valid: its mapping cannot change
        if sub == 0:
            bits = sum(self.get(index, s) & 0xFF for s in range(1, value + 1))
            if bits > 64:
                raise SdoAbortedError(0x06040042)
            return
        if self.get(index, 0) != 0:
            raise SdoAbortedError(0x08000022)            # entries change only while the count is 0
        obj, osub = value >> 16, (value >> 8) & 0xFF
        if obj in _DUMMY:
            return
        var = self.od.get_variable(obj, osub) if obj in self.od else None
        if var is None or not var.pdo_mappable:
            raise SdoAbortedError(0x06040041)

    # -- NMT, heartbeat
    def reset(self) -> None:
        with self.lock:
            self.node.data_store.clear()
            self.nmt = 0x7F
            self.unsubscribe_rpdos()
            self.tpdos, self.pending, self.event_last = [], {}, {}
            self.consumer, self.master_last, self.lost = None, None, False
            self.on_reset()
        self.net.send_message(0x700 + self.id, bytes([0]))
        self.hb_due = time.monotonic()

    def on_reset(self) -> None:
        pass

    def _on_nmt(self, can_id, data, ts):
        if len(data) != 2 or data[1] not in (0, self.id):
            return
        cmd = data[0]
        if cmd in (0x81, 0x82):
            self.reset()
        elif cmd == 0x01:
            with self.lock:
                self.compile_pdos()
                self.nmt = 0x05
        elif cmd in (0x02, 0x80):
            with self.lock:
                self.nmt = 0x04 if cmd == 0x02 else 0x7F

    def tick(self, now: float) -> None:
        """Every few ms: the heartbeat (0x1017)."""
        ms = self.get(0x1017)
        if ms and now >= self.hb_due:
            self.hb_due = now + ms / 1000.0
            self.net.send_message(0x700 + self.id, bytes([self.nmt]))

    def lose(self, gap: float) -> None:
        self.lost = True
        self.events.append({"node": self.id, "event": "heartbeat-lost", "gap_s": gap, "t": time.time()})
        self.node.emcy.send(0x8130, 0x11)
        self.on_heartbeat_lost()

    def final_check(self, now: float) -> None:
        """At the end (the bus time ``now``): a master heartbeat still supervised but silent for longer than the
        consumer time is lost (the master stopped it without writing 0x1016 back)."""
        c = self.consumer
        if c is not None and not self.lost and self.master_last is not None and now - self.master_last > c[1]:
            self.lose(now - self.master_last)

    def on_heartbeat_lost(self) -> None:
        pass

    def _on_master_heartbeat(self, can_id, data, ts):
        """Supervision by the frames' bus times (sender or kernel stamps), so that this process's own delays in
        taking frames are not taken for a silent master."""
        if 0x1016 not in self.od:
            return
        v = self.get(0x1016, 1)
        c = self.consumer
        if c is not None and self.master_last is not None and not self.lost and ts - self.master_last > c[1]:
            self.lose(ts - self.master_last)
        if (v >> 16) & 0x7F == 0x7F and v & 0xFFFF:
            self.consumer = (0x7F, (v & 0xFFFF) / 1000.0)
            self.master_last = ts

    # -- PDOs
    def codec(self, mi: int):
        fmt, keys = "<", []
        for s in range(1, self.get(mi, 0) + 1):
            w = self.get(mi, s)
            obj, osub = w >> 16, (w >> 8) & 0xFF
            if obj in _DUMMY:
                fmt += _DUMMY[obj]
                keys.append(None)
            else:
                fmt += _TYPES[self.od.get_variable(obj, osub).data_type]
                keys.append((obj, osub))
        return struct.Struct(fmt), keys

    def compile_pdos(self) -> None:
        self.unsubscribe_rpdos()
        self.tpdos, self.rpdos = [], []
        for n in range(4):
            for comm, mi, out in ((0x1800 + n, 0x1A00 + n, self.tpdos), (0x1400 + n, 0x1600 + n, self.rpdos)):
                if comm not in self.od or self.get(comm, 1) >> 31:
                    continue
                st, keys = self.codec(mi)
                event = self.get(comm, 5) if comm >= 0x1800 and 5 in self.od[comm] else 0
                out.append((self.get(comm, 1) & 0x7FF, self.get(comm, 2), st, keys, event))
        for cob in {p[0] for p in self.rpdos}:
            self.net.subscribe(cob, self._on_rpdo)

    def unsubscribe_rpdos(self) -> None:
        for cob in {p[0] for p in self.rpdos}:
            try:
                self.net.unsubscribe(cob, self._on_rpdo)
            except (KeyError, ValueError):
                pass
        self.rpdos = []

    def _on_rpdo(self, can_id, data, ts):
        with self.lock:
            if self.nmt != 0x05:
                return
            for cob, trans, st, keys, _ in self.rpdos:
                if cob != can_id or len(data) != st.size:
                    continue
                vals = list(zip(keys, st.unpack(bytes(data)), strict=True))
                if trans <= 240:
                    self.pending[cob] = vals
                else:
                    self.store(vals)

    def store(self, vals) -> None:
        for key, v in vals:
            if key is not None:
                self.put(*key, v)

    def _on_sync_raw(self, can_id, data, ts):
        self.on_sync(ts)

    def on_sync(self, ts: float) -> None:
        with self.lock:
            if self.nmt != 0x05:
                return
            for vals in self.pending.values():
                self.store(vals)
            self.pending.clear()
            self.step(ts)
            out = []
            now = time.monotonic()
            for cob, trans, st, keys, event in self.tpdos:
                payload = st.pack(*[self.get(*k) for k in keys])
                if trans <= 240:
                    out.append((cob, payload))
                else:
                    last = self.event_last.get(cob)
                    if last is None or last[0] != payload or (event and now - last[1] >= event / 1000.0):
                        self.event_last[cob] = (payload, now)
                        out.insert(0, (cob, payload))
        for cob, payload in out:
            self.net.send_message(cob, payload)

    def step(self, ts: float) -> None:
        pass


class Drive(Node):
    """A CiA 402 drive in CST: its position stays where it is (``position`` increments), torque actual follows
    the target torque while OPERATION ENABLED."""

    def __init__(self, *a, position: int = 0, boot_fault: int = 0, stuck: bool = False, sync_loss_s: float = 0.02,
                 reset_emcy: bool = True, **kw):
        self.position, self.boot_fault, self.stuck, self.sync_loss_s = position, boot_fault, stuck, sync_loss_s
        self.reset_emcy = reset_emcy
        self.state, self.prev_cw, self.qs_cycles = SOD, 0, 0
        self.last_sync: float | None = None
        self.max_gap = 0.0
        super().__init__(*a, **kw)

    def on_reset(self) -> None:
        self.state, self.prev_cw, self.last_sync = SOD, 0, None
        self.publish()
        if self.boot_fault:
            self.state = FAULT
            self.put(0x603F, 0, self.boot_fault)
            self.put(0x1001, 0, 0x05)
            self.publish()
            threading.Timer(0.02, lambda: self.node.emcy.send(self.boot_fault, 0x05)).start()

    def after_write(self, index, subindex, value) -> None:
        if index == 0x6060:
            self.put(0x6061, 0, value)

    def publish(self) -> None:
        self.put(0x6041, 0, STATUSWORD[self.state])
        self.put(0x6064, 0, self.position)
        self.put(0x606C, 0, 0)
        self.put(0x6077, 0, self.get(0x6071) if self.state == ENABLED else 0)

    def step(self, ts: float) -> None:
        if self.state == ENABLED and self.last_sync is not None:
            gap = ts - self.last_sync
            self.max_gap = max(self.max_gap, gap)
            if gap > self.sync_loss_s:
                self.events.append({"node": self.id, "event": "sync-loss", "gap_s": gap, "t": time.time()})
                self.fault(0x8250)
        self.last_sync = ts
        cw = self.get(0x6040)
        before = self.state
        if self.state == FAULT and self.stuck:
            pass
        elif self.state == QSTOP:
            self.qs_cycles += 1
            self.state = SOD if self.qs_cycles >= 2 or not cw & 0x02 else QSTOP
        else:
            self.state = next_state(self.state, cw, self.prev_cw)
            self.qs_cycles = 0
        if before == FAULT and self.state != FAULT:
            self.put(0x603F, 0, 0)
            self.put(0x1001, 0, 0)
            if self.reset_emcy:
                self.node.emcy.send(0x0000, 0)            # error reset
        self.prev_cw = cw
        self.publish()

    def fault(self, code: int) -> None:
        self.state = FAULT
        self.put(0x603F, 0, code)
        self.publish()
        self.node.emcy.send(code, 0x11)

    def on_heartbeat_lost(self) -> None:
        with self.lock:
            if self.state == ENABLED:
                self.state = QSTOP
                self.publish()


class Amplifier(Node):
    """A CiA 404 measuring amplifier: 0x7130:01 holds ``value`` (microstrain)."""

    value = 0

    def step(self, ts: float) -> None:
        self.put(0x7130, 1, self.value)


def _pairs(items: list[str]) -> dict[int, int]:
    return {int(a, 0): int(b, 0) for a, b in (x.split(":") for x in items)}


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("-i", "--interface", required=True)
    p.add_argument("-c", "--channel", required=True)
    p.add_argument("--results", required=True)
    p.add_argument("--drives", default="1,2,3")
    p.add_argument("--gauge", type=int, default=4)
    p.add_argument("--positions", default="")
    p.add_argument("--boot-fault", action="append", default=[])
    p.add_argument("--stuck-fault", action="append", default=[])
    p.add_argument("--absent", action="append", default=[])
    p.add_argument("--sync-loss-s", type=float, default=0.02)
    p.add_argument("--no-reset-emcy", action="append", default=[], type=int,
                   help="a drive that leaves FAULT without an error-reset EMCY")
    p.add_argument("--preop-only", action="append", default=[], type=int,
                   help="a node that takes 0x1016 only in PRE-OPERATIONAL")
    a = p.parse_args()
    net = canopen.Network(can.Bus(interface=a.interface, channel=a.channel))
    net.NOTIFIER_CYCLE = 0.05
    net.connect()
    kw = net
    events: list = []
    boot, stuck, absent = _pairs(a.boot_fault), _pairs(a.stuck_fault), _pairs(a.absent)
    ids = [int(x) for x in a.drives.split(",")]
    pos = [int(x) for x in a.positions.split(",")] if a.positions else [0] * len(ids)
    nodes: list[Node] = []
    for n, q in zip(ids, pos, strict=True):
        code = boot.get(n) or stuck.get(n) or 0
        nodes.append(Drive(kw, n, DRIVE_EDS, events, {v for k, v in absent.items() if k == n}, n in a.preop_only,
                           position=q, boot_fault=code, stuck=n in stuck, sync_loss_s=a.sync_loss_s,
                           reset_emcy=n not in a.no_reset_emcy))
    if a.gauge:
        nodes.append(Amplifier(kw, a.gauge, AMP_EDS, events, set()))
    stop = threading.Event()
    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, lambda *_: stop.set())
    print("ready", flush=True)
    while not stop.wait(0.005):
        now = time.monotonic()
        for nd in nodes:
            nd.tick(now)
    for nd in nodes:
        nd.final_check(time.time())
    out = {"events": events, "max_sync_gap_s": {str(nd.id): getattr(nd, "max_gap", None) for nd in nodes}}
    Path(a.results).write_text(json.dumps(out))
    net.disconnect()
    return 0


if __name__ == "__main__":
    sys.exit(main())
