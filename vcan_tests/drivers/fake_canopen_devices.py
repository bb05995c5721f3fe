"""Minimal CANopen devices for the driver tests: canopen ``LocalNode`` (SDO server) from an EDS,
NMT with boot-up, and a SYNC responder sending the TPDOs their own object dictionary maps.

Each device has its own bus on the test's channel, as a separate box on the wire would.
Knobs make a device misbehave: no boot-up, fixed "hardware" values (device type, supported
modes, rated torque), values that read back different, SDO aborts on writes, a slow or
absent modes-of-operation display.
"""
from __future__ import annotations

import threading
from pathlib import Path
from typing import Callable

import can
import canopen
from canopen.objectdictionary import datatypes
from canopen.sdo import SdoAbortedError

from drivers.cia402_states import SW_REMOTE, State, command_of, next_state, statusword_for
from drivers.device import DRIVE_EDS, GAUGE_EDS
from drivers.objects import MapEntry, Obj, PdoSpec
from drivers.pdo_codec import PdoCodec, entry_from_word, is_dummy

NOTIFIER_CYCLE = 0.05
#: 29-bit identifier of the sniffer's marker frames (CANopen uses 11-bit identifiers only)
MARKER_ID = 0x1FFFFFF0


def make_bus(interface: str, channel: str) -> can.BusABC:
    return can.Bus(interface=interface, channel=channel, receive_own_messages=False)


class Sniffer(can.Listener):
    """Records every frame on the channel (a bus of its own)."""

    def __init__(self, interface: str, channel: str):
        self.bus = make_bus(interface, channel)
        self.msgs: list[can.Message] = []
        self._lock = threading.Lock()
        self.notifier = can.Notifier(self.bus, [self], timeout=NOTIFIER_CYCLE)
        self._marker_bus = make_bus(interface, channel)
        self._marker = 0

    def on_message_received(self, msg: can.Message) -> None:
        with self._lock:
            self.msgs.append(msg)

    def frames(self, cob_id: int | None = None) -> list[can.Message]:
        """Recorded 11-bit frames (all, or those of ``cob_id``), markers excluded."""
        with self._lock:
            return [m for m in self.msgs if not (m.is_extended_id and m.arbitration_id == MARKER_ID)
                    and (cob_id is None or (m.arbitration_id == cob_id and not m.is_extended_id))]

    def wait(self, cob_id: int, n: int = 1, timeout: float = 5.0) -> list[can.Message]:
        """The frames of ``cob_id`` once at least ``n`` arrived (frames of one sender arrive in send order)."""
        import time
        deadline = time.monotonic() + timeout
        while True:
            got = self.frames(cob_id)
            if len(got) >= n or time.monotonic() > deadline:
                return got
            time.sleep(0.002)

    def barrier(self, timeout: float = 5.0) -> None:
        """Return once every frame sent before the call has been recorded (a marker frame is sent after them)."""
        import time
        self._marker += 1
        marker = can.Message(arbitration_id=MARKER_ID, is_extended_id=True, data=self._marker.to_bytes(4, "little"))
        self._marker_bus.send(marker)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if any(m.arbitration_id == MARKER_ID and m.is_extended_id and bytes(m.data) == bytes(marker.data)
                       for m in self.msgs):
                    return
            time.sleep(0.002)
        raise TimeoutError("sniffer barrier: marker frame not received")

    def clear(self) -> None:
        """Forget everything sent so far."""
        self.barrier()
        with self._lock:
            self.msgs.clear()

    def close(self) -> None:
        self.notifier.stop(1.0)
        self.bus.shutdown()
        self._marker_bus.shutdown()


class FakeDevice:
    """A CANopen slave in the test.

    ``hardware``: {(index, sub): value} fixed values restored at every reset
    (0x1000, 0x6502, 0x6076, identity ...).  ``read_overrides``: {(index, sub):
    f(stored) -> value shown on SDO read}.  ``write_aborts``: {(index, sub):
    abort code} for SDO writes.  ``send_bootup=False``: silent after a reset.
    """

    def __init__(self, interface: str, channel: str, node_id: int, eds: str | Path, *,
                 hardware: dict | None = None, read_overrides: dict | None = None,
                 write_aborts: dict | None = None, send_bootup: bool = True):
        self.node_id = node_id
        self.od = canopen.import_od(str(eds), node_id=node_id)
        self.bus = make_bus(interface, channel)
        self.network = canopen.Network(self.bus)
        self.network.NOTIFIER_CYCLE = NOTIFIER_CYCLE
        self.node = canopen.LocalNode(node_id, self.od)
        self.network.add_node(self.node)
        self.network.connect()
        self.hardware = dict(hardware or {})
        self.read_overrides: dict[tuple[int, int], Callable[[int], int]] = dict(read_overrides or {})
        self.write_aborts = dict(write_aborts or {})
        self.send_bootup = send_bootup
        self.nmt_commands: list[int] = []
        self.operational = False
        self.bad_rpdos = 0
        self.tpdos: list[tuple[PdoSpec, PdoCodec]] = []
        self.rpdos: list[tuple[PdoSpec, PdoCodec]] = []
        self._pending: dict[int, tuple] = {}
        self._lock = threading.RLock()
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        self.network.subscribe(0x000, self._on_nmt)
        self.network.subscribe(0x080, self._on_sync)
        self._apply_hardware()

    # ------------------------------------------------------------ object dictionary
    def var(self, index: int, sub: int = 0):
        v = self.od.get_variable(index, sub)
        assert v is not None, f"0x{index:04X}:{sub:02X} not in the EDS"
        return v

    def get(self, index: int, sub: int = 0) -> int:
        """The value the device holds (not through the read callbacks)."""
        v = self.var(index, sub)
        try:
            data = self.node.data_store[index][sub]
        except KeyError:
            val = v.value if v.value is not None else v.default
            return int(val) if val is not None else 0
        return v.decode_raw(data)

    def put(self, index: int, sub: int, value: int) -> None:
        v = self.var(index, sub)
        self.node.data_store.setdefault(index, {})[sub] = v.encode_raw(int(value))

    def _apply_hardware(self) -> None:
        for (i, s), val in self.hardware.items():
            self.put(i, s, val)

    def _on_read(self, index: int, subindex: int, od) -> int | None:
        f = self.read_overrides.get((index, subindex))
        if f is not None:
            return f(self.get(index, subindex))
        return None

    def _on_write(self, index: int, subindex: int, od, data: bytes) -> None:
        code = self.write_aborts.get((index, subindex))
        if code is not None:
            raise SdoAbortedError(code)

    # ------------------------------------------------------------ NMT
    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) != 2 or data[1] not in (0, self.node_id):
            return
        cmd = data[0]
        self.nmt_commands.append(cmd)
        if cmd in (0x81, 0x82):
            with self._lock:
                self.operational = False
                self.node.nmt.stop_heartbeat()
                if cmd == 0x81:
                    self.node.data_store.clear()
                    self.on_reset_application()
                else:
                    for index in [i for i in self.node.data_store if 0x1000 <= i <= 0x1FFF]:
                        del self.node.data_store[index]
                self._apply_hardware()
                self._unsubscribe_rpdos()
            if self.send_bootup:
                self.network.send_message(0x700 + self.node_id, bytes([0]))
                self.node.nmt._state = 127
                hb = self.get(Obj.PRODUCER_HEARTBEAT)
                if hb:
                    self.node.nmt.start_heartbeat(hb)
        elif cmd == 0x01:
            with self._lock:
                self._compile_pdos()
                self.operational = True
        elif cmd in (0x02, 0x80):
            with self._lock:
                self.operational = False

    def on_reset_application(self) -> None:
        """Reset node: application state back to power-on."""

    # ------------------------------------------------------------ PDOs
    def _spec(self, comm: int, mapping: int, name: str) -> tuple[PdoSpec, bool]:
        word = self.get(comm, 1)
        trans = self.get(comm, 2)
        entries = []
        for s in range(1, self.get(mapping, 0) + 1):
            w = self.get(mapping, s)
            e = entry_from_word(w, signed=False)
            if not is_dummy(e):
                v = self.od.get_variable(e.index, e.subindex)
                e = MapEntry(e.index, e.subindex, e.bits, v.data_type in datatypes.SIGNED_TYPES)
            entries.append(e)
        return PdoSpec(name, word & 0x7FF, trans, tuple(entries)), not word & (1 << 31)

    def _compile_pdos(self) -> None:
        self._unsubscribe_rpdos()
        self.tpdos, self.rpdos = [], []
        for n in range(512):
            if 0x1800 + n in self.od and 0x1A00 + n in self.od:
                spec, ok = self._spec(0x1800 + n, 0x1A00 + n, f"tpdo{n + 1}")
                if ok:
                    self.tpdos.append((spec, PdoCodec.compile(spec)))
            if 0x1400 + n in self.od and 0x1600 + n in self.od:
                spec, ok = self._spec(0x1400 + n, 0x1600 + n, f"rpdo{n + 1}")
                if ok:
                    self.rpdos.append((spec, PdoCodec.compile(spec)))
        for cob in {s.cob_id for s, _ in self.rpdos}:
            self.network.subscribe(cob, self._on_rpdo)

    def _unsubscribe_rpdos(self) -> None:
        for cob in {s.cob_id for s, _ in self.rpdos}:
            try:
                self.network.unsubscribe(cob, self._on_rpdo)
            except (KeyError, ValueError):
                pass
        self.rpdos = []

    def _on_rpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            if not self.operational:
                return
            for k, (spec, codec) in enumerate(self.rpdos):
                if spec.cob_id != can_id:
                    continue
                if len(data) != codec.size:
                    self.bad_rpdos += 1
                    continue
                values = codec.decode(bytes(data))
                if spec.transmission_type <= 240:
                    self._pending[k] = values  # applied at the next SYNC
                else:
                    self._store(codec, values)
                    self.on_event_rpdo()

    def _store(self, codec: PdoCodec, values: tuple) -> None:
        for (i, s), v in zip(codec.keys, values):
            self.put(i, s, v)

    def on_event_rpdo(self) -> None:
        """An event-driven RPDO was applied."""

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            if not self.operational:
                return
            for k, values in self._pending.items():
                self._store(self.rpdos[k][1], values)
            self._pending.clear()
            self.on_sync()
            out = [(spec.cob_id, codec.encode(*[self.get(i, s) for i, s in codec.keys]))
                   for spec, codec in self.tpdos if spec.transmission_type == 1]
            # event-driven TPDOs (254/255): at SYNC, when their data changed (no inhibit time here)
            last = self.__dict__.setdefault("_event_last", {})
            for spec, codec in self.tpdos:
                if spec.transmission_type in (254, 255):
                    payload = codec.encode(*[self.get(i, s) for i, s in codec.keys])
                    if last.get(spec.cob_id) != payload:
                        last[spec.cob_id] = payload
                        out.insert(0, (spec.cob_id, payload))
        for cob, payload in out:
            self.network.send_message(cob, payload)

    def on_sync(self) -> None:
        """Application step at SYNC, before the TPDOs are sent."""

    # ------------------------------------------------------------ misc
    def emcy(self, code: int, register: int = 0, data: bytes = b"") -> None:
        self.node.emcy.send(code, register, data)

    def close(self) -> None:
        self.node.nmt.stop_heartbeat()
        self.network.disconnect()


class FakeDrive(FakeDevice):
    """A CiA 402 drive: power state machine stepped at SYNC from the controlword received;
    torque actual = target torque while OPERATION ENABLED; position/velocity set by the test."""

    def __init__(self, interface: str, channel: str, node_id: int, eds: str | Path = DRIVE_EDS,
                 mode_display_lag: int | None = 0, **kw):
        self.state = State.SWITCH_ON_DISABLED
        self.prev_cw = 0
        self.position = 0
        self.velocity = 0
        self.mode_display_lag = mode_display_lag
        self._mode_lag_left = 0
        self._mode_pending: int | None = None
        self.controlwords: list[int] = []
        #: a fault reset does not clear the fault
        self.stuck_in_fault = False
        super().__init__(interface, channel, node_id, eds, **kw)
        self._publish()

    def on_reset_application(self) -> None:
        self.state = State.SWITCH_ON_DISABLED
        self.prev_cw = 0
        self._publish()

    def _on_write(self, index: int, subindex: int, od, data: bytes) -> None:
        super()._on_write(index, subindex, od, data)
        if index == Obj.MODES_OF_OPERATION:
            self._mode_pending = int.from_bytes(data, "little", signed=True)
            self._mode_lag_left = self.mode_display_lag if self.mode_display_lag is not None else -1

    def _on_read(self, index: int, subindex: int, od) -> int | None:
        if index == Obj.MODES_DISPLAY and self._mode_pending is not None:
            if self._mode_lag_left == 0:
                self.put(Obj.MODES_DISPLAY, 0, self._mode_pending)
                self._mode_pending = None
            elif self._mode_lag_left > 0:
                self._mode_lag_left -= 1
        return super()._on_read(index, subindex, od)

    def _publish(self) -> None:
        self.put(Obj.STATUSWORD, 0, statusword_for(self.state, SW_REMOTE))
        self.put(Obj.POSITION_ACTUAL, 0, self.position)
        self.put(Obj.VELOCITY_ACTUAL, 0, self.velocity)
        tq = self.get(Obj.TARGET_TORQUE) if self.state is State.OPERATION_ENABLED else 0
        self.put(Obj.TORQUE_ACTUAL, 0, tq)

    def _step(self) -> None:
        cw = self.get(Obj.CONTROLWORD)
        self.controlwords.append(cw)
        if not (self.stuck_in_fault and self.state is State.FAULT):
            self.state = next_state(self.state, command_of(cw, self.prev_cw))
        self.prev_cw = cw

    def on_event_rpdo(self) -> None:
        pass  # the controlword is acted on at the next SYNC, like the synchronous layout

    def on_sync(self) -> None:
        self._step()
        self._publish()

    def fault(self, code: int = 0x2310) -> None:
        """Go to FAULT and send the EMCY."""
        with self._lock:
            self.state = State.FAULT
            self._publish()
        self.emcy(code, 0x03)


class FakeGauge(FakeDevice):
    """A CiA 401 node whose 0x6401:01 holds ``counts``."""

    def __init__(self, interface: str, channel: str, node_id: int = 4, eds: str | Path = GAUGE_EDS, **kw):
        self.counts = 0
        super().__init__(interface, channel, node_id, eds, **kw)

    def on_sync(self) -> None:
        self.put(Obj.ANALOG_INPUT_16, 1, self.counts)
