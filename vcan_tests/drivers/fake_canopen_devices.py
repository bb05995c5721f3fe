"""Minimal CANopen devices for the driver tests: canopen ``LocalNode`` (SDO server) from an EDS,
NMT with boot-up, and a SYNC responder sending the TPDOs their own object dictionary maps.

Each device has its own bus on the test's channel, as a separate box on the wire would.
Knobs make a device misbehave: no boot-up, fixed "hardware" values (device type, supported
modes, rated torque), values that read back different, SDO aborts on writes, a slow or
absent modes-of-operation display.

Nothing of the product's CANopen side is used here: the drives step the CiA 402 state machine of
``cia402_reference.py`` (written from the standard in the tests), and a PDO is packed and unpacked from
the device's own mapping objects as the raw bytes canopen's object dictionary encodes for each mapped
object, in mapping order (CiA 301), so a bug the master and a device would share cannot hide in a codec
or a transition table both use.
"""
from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

import can
import canopen
import cia402_reference as ref
from canopen.sdo import SdoAbortedError

from drivers.device import DRIVE_EDS, GAUGE_EDS
from drivers.objects import Obj
from vcan_tests.emulation import device_threads

NOTIFIER_CYCLE = 0.05
#: 29-bit identifier of the sniffer's marker frames (CANopen uses 11-bit identifiers only)
MARKER_ID = 0x1FFFFFF0
#: CiA 301: mapping entries with an index below 0x0020 (the data type definitions) are dummies: they take
#: their bytes in the frame and map no object
DUMMY_BELOW = 0x0020


class Pdo:
    """One PDO as the device's mapping objects describe it: COB-ID, transmission type and the mapped entries
    as ``(index, subindex, bytes)``; dummy entries keep their place and length."""

    def __init__(self, cob_id: int, transmission_type: int, entries: list[tuple[int, int, int]]):
        self.cob_id, self.transmission_type, self.entries = cob_id, transmission_type, tuple(entries)
        self.size = sum(n for _, _, n in self.entries)
        self.keys = tuple((i, s) for i, s, _ in self.entries if i >= DUMMY_BELOW)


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
        with device_threads():              # in the VM a drive's threads are not starved by a real-time run
            self.network.connect()
        self.hardware = dict(hardware or {})
        self.read_overrides: dict[tuple[int, int], Callable[[int], int]] = dict(read_overrides or {})
        self.write_aborts = dict(write_aborts or {})
        self.send_bootup = send_bootup
        self.nmt_commands: list[int] = []
        self.operational = False
        self.bad_rpdos = 0
        self.tpdos: list[Pdo] = []
        self.rpdos: list[Pdo] = []
        self._pending: dict[int, bytes] = {}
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
    def raw(self, index: int, sub: int) -> bytes:
        """The object's value as the bytes canopen's object dictionary encodes it (little-endian, its own size)."""
        return self.var(index, sub).encode_raw(self.get(index, sub))

    def _pdo(self, comm: int, mapping: int) -> Pdo | None:
        """The PDO of a communication and a mapping object (None: not valid, bit 31 of its COB-ID set)."""
        word = self.get(comm, 1)
        if word & (1 << 31):
            return None
        entries = []
        for s in range(1, self.get(mapping, 0) + 1):
            w = self.get(mapping, s)
            index, sub, bits = w >> 16, (w >> 8) & 0xFF, w & 0xFF
            assert bits % 8 == 0, f"0x{index:04X}:{sub:02X}: {bits} bits are not whole bytes"
            entries.append((index, sub, bits // 8))
        return Pdo(word & 0x7FF, self.get(comm, 2), entries)

    def payload(self, pdo: Pdo) -> bytes:
        """The frame of a TPDO: each mapped object's raw bytes in mapping order, dummies as zeros."""
        return b"".join(bytes(n) if i < DUMMY_BELOW else self.raw(i, s)[:n] for i, s, n in pdo.entries)

    def _compile_pdos(self) -> None:
        self._unsubscribe_rpdos()
        self.tpdos, self.rpdos = [], []
        for n in range(512):
            if 0x1800 + n in self.od and 0x1A00 + n in self.od:
                pdo = self._pdo(0x1800 + n, 0x1A00 + n)
                if pdo is not None:
                    self.tpdos.append(pdo)
            if 0x1400 + n in self.od and 0x1600 + n in self.od:
                pdo = self._pdo(0x1400 + n, 0x1600 + n)
                if pdo is not None:
                    self.rpdos.append(pdo)
        for cob in {p.cob_id for p in self.rpdos}:
            self.network.subscribe(cob, self._on_rpdo)

    def _unsubscribe_rpdos(self) -> None:
        for cob in {p.cob_id for p in self.rpdos}:
            try:
                self.network.unsubscribe(cob, self._on_rpdo)
            except (KeyError, ValueError):
                pass
        self.rpdos = []

    def _on_rpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            if not self.operational:
                return
            for k, pdo in enumerate(self.rpdos):
                if pdo.cob_id != can_id:
                    continue
                if len(data) != pdo.size:
                    self.bad_rpdos += 1
                    continue
                if pdo.transmission_type <= 240:
                    self._pending[k] = bytes(data)  # applied at the next SYNC
                else:
                    self._store(pdo, bytes(data))
                    self.on_event_rpdo()

    def _store(self, pdo: Pdo, data: bytes) -> None:
        """An RPDO's bytes into the mapped objects, each its own slice of the frame."""
        at = 0
        for i, s, n in pdo.entries:
            if i >= DUMMY_BELOW:
                self.node.data_store.setdefault(i, {})[s] = data[at:at + n]
            at += n

    def on_event_rpdo(self) -> None:
        """An event-driven RPDO was applied."""

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            if not self.operational:
                return
            for k, data in self._pending.items():
                self._store(self.rpdos[k], data)
            self._pending.clear()
            self.on_sync()
            out = [(p.cob_id, self.payload(p)) for p in self.tpdos if p.transmission_type == 1]
            # event-driven TPDOs (254/255): at SYNC, when their data changed (no inhibit time here)
            last = self.__dict__.setdefault("_event_last", {})
            for p in self.tpdos:
                if p.transmission_type in (254, 255):
                    payload = self.payload(p)
                    if last.get(p.cob_id) != payload:
                        last[p.cob_id] = payload
                        out.insert(0, (p.cob_id, payload))
        for cob, payload in out:
            self.network.send_message(cob, payload)

    def on_sync(self) -> None:
        """Application step at SYNC, before the TPDOs are sent."""

    # ------------------------------------------------------------ misc
    def emcy(self, code: int, register: int = 0, data: bytes = b"") -> None:
        self.node.emcy.send(code, register, data)

    def close(self) -> None:
        """Stop the device; a receive thread that died on an exception fails the test that used it (the device
        went deaf from then on), naming the exception."""
        self.node.nmt.stop_heartbeat()
        notifier = self.network.notifier
        died = getattr(notifier, "exception", None) if notifier is not None else None
        self.network.disconnect()
        if died is not None:
            raise RuntimeError(f"node {self.node_id}: the device's receive thread stopped on "
                               f"{type(died).__name__}: {died}")


class FakeDrive(FakeDevice):
    """A CiA 402 drive: power state machine (``cia402_reference``: states are the standard's names) stepped at
    SYNC from the controlword received; torque actual = target torque while OPERATION ENABLED;
    position/velocity set by the test."""

    def __init__(self, interface: str, channel: str, node_id: int, eds: str | Path = DRIVE_EDS,
                 mode_display_lag: int | None = 0, **kw):
        self.state = ref.SWITCH_ON_DISABLED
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
        self.state = ref.SWITCH_ON_DISABLED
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
        self.put(Obj.STATUSWORD, 0, ref.statusword(self.state, ref.SW_REMOTE))
        self.put(Obj.POSITION_ACTUAL, 0, self.position)
        self.put(Obj.VELOCITY_ACTUAL, 0, self.velocity)
        tq = self.get(Obj.TARGET_TORQUE) if self.state == ref.OPERATION_ENABLED else 0
        self.put(Obj.TORQUE_ACTUAL, 0, tq)

    def _step(self) -> None:
        cw = self.get(Obj.CONTROLWORD)
        self.controlwords.append(cw)
        if not (self.stuck_in_fault and self.state == ref.FAULT):
            self.state = ref.next_state(self.state, cw, self.prev_cw)
        self.prev_cw = cw

    def on_event_rpdo(self) -> None:
        pass  # the controlword is acted on at the next SYNC, like the synchronous layout

    def on_sync(self) -> None:
        self._step()
        self._publish()

    def fault(self, code: int = 0x2310) -> None:
        """Go to FAULT and send the EMCY."""
        with self._lock:
            self.state = ref.FAULT
            self._publish()
        self.emcy(code, 0x03)


class FakeGauge(FakeDevice):
    """A CiA 401 node whose 0x6401:01 holds ``counts``."""

    def __init__(self, interface: str, channel: str, node_id: int = 4, eds: str | Path = GAUGE_EDS, **kw):
        self.counts = 0
        super().__init__(interface, channel, node_id, eds, **kw)

    def on_sync(self) -> None:
        self.put(Obj.ANALOG_INPUT_16, 1, self.counts)
