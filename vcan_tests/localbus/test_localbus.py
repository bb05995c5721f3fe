"""The ``local`` bus (fivebar_hil/machine/localbus.py): frames between handles and processes of this machine."""
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fivebar_hil.cli import main
from fivebar_hil.machine.localbus import LocalBus, decode, encode

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture
def channel(tmp_path):
    d = tmp_path / "bus"
    yield str(d)


def _bus(channel, **kw):
    return can.Bus(interface="local", channel=channel, **kw)


def _all(bus, timeout=0.2):
    out = []
    while True:
        m = bus.recv(timeout)
        if m is None:
            return out
        out.append(m)


def test_python_can_opens_it_by_name(channel):
    b = _bus(channel)
    try:
        assert isinstance(b, LocalBus)
        assert os.path.isdir(channel) and oct(os.stat(channel).st_mode & 0o777) == "0o700"
    finally:
        b.shutdown()
    assert not [n for n in os.listdir(channel)], "the socket is removed at shutdown"


def test_frames_arrive_whole_and_in_order(channel):
    a, b = _bus(channel), _bus(channel)
    try:
        sent = [can.Message(arbitration_id=0x080, is_extended_id=False, data=b""),
                can.Message(arbitration_id=0x181, is_extended_id=False, data=bytes(range(8))),
                can.Message(arbitration_id=0x1ABCDE, is_extended_id=True, data=b"\x01\x02"),
                can.Message(arbitration_id=0x701, is_extended_id=False, is_remote_frame=True, dlc=1),
                can.Message(arbitration_id=0x123, is_extended_id=False, is_fd=True, bitrate_switch=True,
                            data=bytes(range(64)))]
        for m in sent:
            a.send(m)
        got = _all(b)
        assert len(got) == len(sent)
        for s, g in zip(sent, got):
            assert s.equals(g, timestamp_delta=None, check_channel=False, check_direction=False), (s, g)
            assert g.is_rx
        assert _all(a, 0.05) == [], "a handle does not get its own frames without receive_own_messages"
    finally:
        a.shutdown()
        b.shutdown()


def test_every_member_gets_every_other_members_frames(channel):
    buses = [_bus(channel) for _ in range(3)]
    try:
        for i, bus in enumerate(buses):
            bus.send(can.Message(arbitration_id=0x100 + i, is_extended_id=False, data=[i]))
        for i, bus in enumerate(buses):
            ids = sorted(m.arbitration_id for m in _all(bus))
            assert ids == [0x100 + j for j in range(3) if j != i]
    finally:
        for bus in buses:
            bus.shutdown()


def test_a_member_read_late_gets_every_senders_backlog_in_the_order_it_was_sent(channel):
    """A reader that was busy while two members sent (one of them several frames, as a drive answers a SYNC with
    several TPDOs, then the other: the next SYNC) gets them in the order they were sent, whichever connection
    they queued on: the next SYNC after the answers to the one before."""
    a, b, reader = _bus(channel), _bus(channel), _bus(channel)
    try:
        for bus in (a, b):                       # the reader accepts both members first
            bus.send(can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b""))
        assert sorted(m.arbitration_id for m in _all(reader)) == [0x7FF, 0x7FF]
        order = []
        for k in range(3):
            b.send(can.Message(arbitration_id=0x080, is_extended_id=False, data=b""))     # SYNC k
            order.append(0x080)
            for cob in (0x181, 0x281, 0x381, 0x481):                                    # its answers
                a.send(can.Message(arbitration_id=cob, is_extended_id=False, data=bytes([k])))
                order.append(cob)
        got = [m.arbitration_id for m in _all(reader)]
        assert got == order, got
    finally:
        for bus in (a, b, reader):
            bus.shutdown()


def test_a_new_member_gets_the_next_frame_at_once(channel):
    """No discovery delay: the frame sent right after a member joins reaches it."""
    a = _bus(channel)
    try:
        for n in range(5):
            b = _bus(channel)
            a.send(can.Message(arbitration_id=0x200 + n, is_extended_id=False, data=b"x"))
            m = b.recv(1.0)
            assert m is not None and m.arbitration_id == 0x200 + n
            b.shutdown()
    finally:
        a.shutdown()


def test_receive_own_messages(channel):
    a, b = _bus(channel, receive_own_messages=True), _bus(channel)
    try:
        a.send(can.Message(arbitration_id=0x10, is_extended_id=False, data=b"1"))
        b.send(can.Message(arbitration_id=0x20, is_extended_id=False, data=b"2"))
        got = {m.arbitration_id: m.is_rx for m in _all(a)}
        assert got == {0x10: False, 0x20: True}
    finally:
        a.shutdown()
        b.shutdown()


def test_a_member_that_does_not_read_loses_frames_and_stops_nobody(channel):
    a, reader, sleeper = _bus(channel), _bus(channel), _bus(channel)
    try:
        n = 6000
        got = 0
        for i in range(n):
            a.send(can.Message(arbitration_id=0x181, is_extended_id=False, data=i.to_bytes(4, "little")))
            while reader.recv(0) is not None:
                got += 1
        got += len(_all(reader))
        assert got == n, "the member that reads gets every frame"
        assert a.overruns > 0, "the member that does not read overflowed"
        kept = len(_all(sleeper, 0.05))
        assert kept + a.overruns == n
        # with a timeout the send waits that long for the full member, then says so
        with pytest.raises(can.CanOperationError, match="does not read"):
            for _ in range(n):
                a.send(can.Message(arbitration_id=0x181, is_extended_id=False, data=b"x"), timeout=0.01)
    finally:
        for bus in (a, reader, sleeper):
            bus.shutdown()


def test_packets_that_are_not_frames_are_dropped(channel):
    b = _bus(channel)
    raw = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    try:
        raw.connect(b.path)
        for junk in (b"\x01", b"\x81\x01\x00\x00\x00\x08" + b"1234",      # length says 8, 4 bytes follow
                     b"\x00\x08\x00\x00\x00\x00",                          # id 0x800: not a standard id
                     b"\x80\x00\x00\x00\xc0\x00"):                         # unknown flag bits
            raw.send(junk)
        raw.send(encode(can.Message(arbitration_id=0x181, is_extended_id=False, data=b"ok")))
        m = b.recv(1.0)
        assert m is not None and m.arbitration_id == 0x181 and bytes(m.data) == b"ok"
        assert b.dropped == 4
    finally:
        raw.close()
        b.shutdown()


def test_the_socket_of_a_killed_process_is_removed(channel):
    code = (f"import can,time; b=can.Bus(interface='local', channel={channel!r}); print('up', flush=True); "
            "time.sleep(60)")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert p.stdout.readline().strip() == "up"
        p.send_signal(signal.SIGKILL)
        p.wait()
        assert len(os.listdir(channel)) == 1, "a killed process leaves its socket file"
        a = _bus(channel)
        try:
            assert os.listdir(channel) == [os.path.basename(a.path)]
            assert a.members == 0
        finally:
            a.shutdown()
    finally:
        if p.poll() is None:
            p.kill()


def test_frames_between_processes(channel):
    """A child echoes every frame with id + 1: all come back, in order."""
    code = textwrap.dedent(f"""
        import can
        b = can.Bus(interface='local', channel={channel!r})
        print('up', flush=True)
        while True:
            m = b.recv(5)
            if m is None or m.arbitration_id == 0x7FF:
                break
            b.send(can.Message(arbitration_id=m.arbitration_id + 1, is_extended_id=False, data=m.data))
    """)
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    a = None
    try:
        assert p.stdout.readline().strip() == "up"
        a = _bus(channel)
        for i in range(200):
            a.send(can.Message(arbitration_id=0x100 + (i % 16) * 2, is_extended_id=False, data=i.to_bytes(2, "big")))
        got = []
        end = time.monotonic() + 30
        while len(got) < 200 and time.monotonic() < end:
            m = a.recv(1.0)
            if m is not None:
                got.append(m)
        assert [int.from_bytes(m.data, "big") for m in got] == list(range(200))
        assert [m.arbitration_id for m in got] == [0x101 + (i % 16) * 2 for i in range(200)]
        a.send(can.Message(arbitration_id=0x7FF, is_extended_id=False))
        assert p.wait(10) == 0
    finally:
        if a is not None:
            a.shutdown()
        if p.poll() is None:
            p.kill()


def test_bad_channels_are_refused(tmp_path):
    with pytest.raises(can.CanInitializationError, match="the channel is a directory"):
        can.Bus(interface="local", channel=None)
    f = tmp_path / "file"
    f.write_text("")
    with pytest.raises(can.CanInitializationError, match="not a directory|cannot create"):
        can.Bus(interface="local", channel=str(f))
    with pytest.raises(can.CanInitializationError, match="too long a path"):
        can.Bus(interface="local", channel=str(tmp_path / ("d" * 120)))


def test_the_cli_reports_a_bad_local_channel_in_one_line(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("")
    rc = main(["plant", "-i", "local", "-c", str(f)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and "local bus" in err[0] and str(f) in err[0], err


@settings(max_examples=200, deadline=None)
@given(can_id=st.integers(0, 0x7FF), ext=st.booleans(), ext_id=st.integers(0, (1 << 29) - 1),
       data=st.binary(max_size=8), fd=st.booleans(), fd_data=st.binary(max_size=64))
def test_encode_decode_round_trip(can_id, ext, ext_id, data, fd, fd_data):
    payload = fd_data if fd else data
    m = can.Message(arbitration_id=ext_id if ext else can_id, is_extended_id=ext, data=payload, is_fd=fd)
    back = decode(encode(m), 1.0, "x")
    assert back is not None
    assert back.arbitration_id == m.arbitration_id and back.is_extended_id == ext and back.is_fd == fd
    assert bytes(back.data) == bytes(payload)
