"""Round trips through kernel SocketCAN on the selected channel (e.g. vcan0).

These run only with ``--can-interface socketcan`` (``vcan_tests/vm/run`` passes it):
they prove that bus traffic really goes through the kernel's CAN core, with
filters installed in the kernel and the kernel's own-message semantics.

Ordering is made deterministic without timing: the kernel delivers one frame to
every matching socket in a single pass, so once a sending bus that receives its
own messages has its echo back, every other socket on the channel has either
queued that frame or filtered it out.  What is left queued can then be read with
a zero timeout.
"""
from __future__ import annotations

import select
import socket
import struct
from collections.abc import Callable, Iterator

import can
import pytest

#: Upper bound on waiting for a frame that must arrive (the emulated VM is slow);
#: nothing is asserted about how long it takes.
ARRIVAL_TIMEOUT_S = 10.0
#: struct can_frame (classic CAN): can_id, len, padding, 8 data bytes.
CAN_FRAME = struct.Struct("=IB3x8s")

BusFactory = Callable[..., can.BusABC]


@pytest.fixture
def socketcan_channel(can_interface: str, can_channel: str) -> str:
    if can_interface != "socketcan":
        pytest.skip("needs --can-interface socketcan")
    return can_channel


@pytest.fixture
def open_bus(socketcan_channel: str) -> Iterator[BusFactory]:
    """Opens python-can socketcan buses on the channel; shuts them all down afterwards."""
    buses: list[can.BusABC] = []

    def factory(**kwargs: object) -> can.BusABC:
        bus = can.Bus(interface="socketcan", channel=socketcan_channel, **kwargs)
        buses.append(bus)
        return bus

    yield factory
    for bus in buses:
        bus.shutdown()


def _fields(msg: can.Message) -> tuple:
    data = b"" if msg.is_remote_frame else bytes(msg.data)
    return (msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame,
            msg.is_fd, msg.dlc, data)


def _receive(bus: can.BusABC) -> can.Message:
    msg = bus.recv(timeout=ARRIVAL_TIMEOUT_S)
    assert msg is not None, f"no frame arrived on {bus.channel_info}"
    return msg


def _send_confirmed(tx: can.BusABC, msg: can.Message) -> None:
    """Send on ``tx`` (opened with receive_own_messages=True) and wait for its echo."""
    tx.send(msg)
    assert _fields(_receive(tx)) == _fields(msg)


def _queued(bus: can.BusABC) -> list[can.Message]:
    """Frames already queued for ``bus`` (no waiting)."""
    frames = []
    while (msg := bus.recv(timeout=0)) is not None:
        frames.append(msg)
    return frames


def _raw_id(msg: can.Message) -> int:
    can_id = msg.arbitration_id
    if msg.is_extended_id:
        can_id |= socket.CAN_EFF_FLAG
    if msg.is_remote_frame:
        can_id |= socket.CAN_RTR_FLAG
    return can_id


FRAMES = [
    can.Message(arbitration_id=0x123, is_extended_id=False, data=[0x11, 0x22, 0x33, 0x44,
                                                                    0x55, 0x66, 0x77, 0x88]),
    can.Message(arbitration_id=0x000, is_extended_id=False, data=[]),
    can.Message(arbitration_id=0x7FF, is_extended_id=False, data=[0xFF]),
    can.Message(arbitration_id=0x1ABCDE0F, is_extended_id=True, data=[0xDE, 0xAD, 0xBE]),
    can.Message(arbitration_id=0x1FFFFFFF, is_extended_id=True, data=[0] * 8),
    can.Message(arbitration_id=0x701, is_extended_id=False, is_remote_frame=True, dlc=1),
    can.Message(arbitration_id=0x18FF0004, is_extended_id=True, is_remote_frame=True, dlc=8),
]


def test_standard_extended_and_remote_frames_arrive_intact(open_bus: BusFactory) -> None:
    tx = open_bus()
    rx = open_bus()
    for frame in FRAMES:
        tx.send(frame)
        got = _receive(rx)
        assert _fields(got) == _fields(frame)
        assert got.channel == rx.channel
    assert _queued(rx) == []


def test_filters_are_applied_in_the_kernel(open_bus: BusFactory) -> None:
    filters = [
        {"can_id": 0x123, "can_mask": 0x7FF, "extended": False},            # standard 0x123 only
        {"can_id": 0x18FF0000, "can_mask": 0x1FFF0000, "extended": True},   # extended 0x18FFxxxx
    ]
    tx = open_bus(receive_own_messages=True)
    rx = open_bus(can_filters=filters)

    # The kernel holds the filter table, with the frame-format flag in the masks.
    eff = socket.CAN_EFF_FLAG
    table = rx.socket.getsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FILTER, 64)
    assert struct.unpack(f"={len(table) // 4}I", table) == (
        0x123, 0x7FF | eff, 0x18FF0000 | eff, 0x1FFF0000 | eff)

    def std(i: int, **kw: object) -> can.Message:
        return can.Message(arbitration_id=i, is_extended_id=False, **kw)

    def ext(i: int, **kw: object) -> can.Message:
        return can.Message(arbitration_id=i, is_extended_id=True, **kw)

    sent = [
        (std(0x123, data=[1, 2, 3]), True),
        (std(0x124, data=[1, 2, 3]), False),
        (ext(0x123, data=[1, 2, 3]), False),           # same id, other frame format
        (ext(0x18FF1234, data=[4, 5]), True),
        (ext(0x18FE1234, data=[4, 5]), False),
        (std(0x0FF, data=[0x18]), False),
        (std(0x123, is_remote_frame=True, dlc=2), True),  # RTR flag is not in the mask
        (ext(0x18FFFFFF, data=[9] * 8), True),
    ]
    for frame, _ in sent:
        _send_confirmed(tx, frame)

    # Read the socket itself, below python-can's own software filtering: only the
    # frames that passed the kernel filters were queued, in order.
    raw = []
    while True:
        try:
            raw.append(rx.socket.recv(CAN_FRAME.size, socket.MSG_DONTWAIT))
        except BlockingIOError:
            break
    expected = [frame for frame, passes in sent if passes]
    assert len(raw) == len(expected)
    for data, frame in zip(raw, expected):
        can_id, length, payload = CAN_FRAME.unpack(data)
        assert can_id == _raw_id(frame)
        assert length == frame.dlc
        if not frame.is_remote_frame:
            assert payload[:length] == bytes(frame.data)


def test_receive_own_messages(open_bus: BusFactory) -> None:
    own = open_bus(receive_own_messages=True)
    plain = open_bus()  # receive_own_messages defaults to False

    from_plain = can.Message(arbitration_id=0x0A1, is_extended_id=False, data=[0xA1])
    plain.send(from_plain)
    assert _fields(_receive(own)) == _fields(from_plain)  # other senders' frames arrive

    from_own = can.Message(arbitration_id=0x1000B2, is_extended_id=True, data=[0xB2, 0x00])
    own.send(from_own)
    # The kernel marks the sender's own copy with MSG_CONFIRM.
    readable, _, _ = select.select([own.socket], [], [], ARRIVAL_TIMEOUT_S)
    assert readable, "the sender's own frame did not come back"
    data, _, flags, _ = own.socket.recvmsg(CAN_FRAME.size)
    assert CAN_FRAME.unpack(data)[0] == _raw_id(from_own)
    assert flags & socket.MSG_CONFIRM

    # ``plain`` never got its own frame back: its queue holds only ``from_own``.
    assert [_fields(m) for m in _queued(plain)] == [_fields(from_own)]
    assert _queued(own) == []
