"""The master heartbeat where load cannot starve it, and consumer times checked against producer times."""
import threading
import time
import uuid

import can
import pytest

from drivers.heartbeat import HeartbeatProducer, heartbeat_times_problem
from drivers.network import BusReceiver, open_network
from fivebar_hil.cli import main


def test_consumer_time_must_exceed_the_producer_time_by_two_cycles():
    assert heartbeat_times_problem(100, 300, 0.002) is None
    assert heartbeat_times_problem(100, 104.5, 0.002) is None
    msg = heartbeat_times_problem(100, 104, 0.002)
    assert msg is not None and "104 ms" in msg and "100 ms" in msg and "4 ms" in msg
    assert heartbeat_times_problem(100, 90, 0.002) is not None


def test_run_refuses_heartbeat_times_in_one_line_before_the_bus(tmp_path, capsys):
    cfg = tmp_path / "hb.toml"
    cfg.write_text('base = "fivebar"\n[bus]\nheartbeat_ms = 100\nheartbeat_consumer_ms = 100\n')
    rc = main(["run", "--config", str(cfg), "--duration", "0.1", "--log-dir", str(tmp_path / "r")])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln]
    assert rc == 2 and len(err) == 1 and "heartbeat_consumer_ms = 100" in err[0], err
    assert not (tmp_path / "r").exists()


def test_master_heartbeat_is_sent_by_the_thread_that_reads_the_bus():
    """On a bus without a kernel broadcast manager the heartbeat is a timer of the receiver: while the loop's
    thread drives the receiver, the heartbeat goes out from that thread, on its period."""
    ch = f"hb-{uuid.uuid4().hex[:8]}"
    bus = can.Bus(interface="virtual", channel=ch)
    spy = can.Bus(interface="virtual", channel=ch)
    net = open_network(bus)
    try:
        rx = net.notifier
        assert isinstance(rx, BusReceiver)
        hb = HeartbeatProducer(bus, 127, 0.02)
        senders = []
        orig = hb._send
        hb._send = lambda now: (senders.append(threading.current_thread()), orig(now))
        hb.start(rx)
        assert hb.mode == "receiver"
        rx.drive()
        del senders[:]                             # the receiver thread may have sent one before
        while spy.recv(0.0) is not None:
            pass
        t0 = time.monotonic()
        rx.poll(t0 + 0.2)                          # the "loop" reads the bus for 0.2 s
        stamps = []
        while (m := spy.recv(0.0)) is not None:
            if m.arbitration_id == 0x77F:
                assert bytes(m.data) == b"\x05"
                stamps.append(m.timestamp)
        assert set(senders) == {threading.current_thread()}
        assert len(stamps) >= 2 and len(senders) == len(stamps)   # about 10 (0.2 s / 20 ms) on a quiet machine
        hb.stop()
        assert hb.mode == "" and not hb.running
    finally:
        net.disconnect()
        spy.shutdown()


def test_receiver_threaded_then_driven_serves_every_listener():
    """Frames reach the listeners in both modes; the deferred listener gets them in bus order at flush."""
    ch = f"rx-{uuid.uuid4().hex[:8]}"
    bus = can.Bus(interface="virtual", channel=ch)
    peer = can.Bus(interface="virtual", channel=ch)
    rx = BusReceiver(bus, timeout=0.02)
    seen, later, fast = [], [], []

    class L(can.Listener):
        def __init__(self, out):
            self.out = out

        def on_message_received(self, msg):
            self.out.append(msg.arbitration_id)

    rx.add_listener(L(seen))
    rx.add_listener(L(later), deferred=True)
    rx.set_fast(0x181, lambda msg, now: fast.append(msg.arbitration_id))
    rx.start_thread()
    try:
        for cob in (0x701, 0x181, 0x581):
            peer.send(can.Message(arbitration_id=cob, is_extended_id=False, data=b"\x00"))
        deadline = time.monotonic() + 5
        while len(later) < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        # the fast path's frame goes to its handler and to the listeners added with add_listener
        assert seen == [0x701, 0x181, 0x581] and fast == [0x181] and later == [0x701, 0x181, 0x581]
        rx.drive()
        for cob in (0x181, 0x702):
            peer.send(can.Message(arbitration_id=cob, is_extended_id=False, data=b"\x00"))
        assert rx.poll(time.monotonic() + 5, lambda: len(seen) == 5)
        assert seen[-1] == 0x702 and fast == [0x181, 0x181] and later == [0x701, 0x181, 0x581]
        rx.flush()
        assert later[3:] == [0x181, 0x702]
    finally:
        rx.stop()
        bus.shutdown()
        peer.shutdown()


def test_a_poll_without_timers_leaves_a_due_timer_to_the_caller():
    """The loop's wait for a cycle's feedback (``timers=False``) runs no timer, however overdue; the frames still
    go to their handlers; the timer runs when the caller calls run_timers (after the cycle's RPDOs)."""
    ch = f"rx-{uuid.uuid4().hex[:8]}"
    bus = can.Bus(interface="virtual", channel=ch)
    peer = can.Bus(interface="virtual", channel=ch)
    rx = BusReceiver(bus, timeout=0.02)
    ran, fast = [], []
    rx.add_timer(1e-4, ran.append)
    rx.set_fast(0x181, lambda msg, now: fast.append(msg.arbitration_id))
    rx.drive()
    try:
        time.sleep(0.01)                                 # the timer is 100 periods overdue
        for _ in range(3):
            peer.send(can.Message(arbitration_id=0x181, is_extended_id=False, data=b"\x00"))
        assert rx.poll(time.monotonic() + 5, lambda: len(fast) == 3, timers=False)
        assert ran == []
        rx.run_timers(time.monotonic())
        assert len(ran) == 1
        peer.send(can.Message(arbitration_id=0x181, is_extended_id=False, data=b"\x00"))
        time.sleep(0.01)
        assert rx.poll(time.monotonic() + 5, lambda: len(fast) == 4)     # the default: timers on the way
        assert len(ran) == 2
    finally:
        rx.stop()
        bus.shutdown()
        peer.shutdown()


@pytest.mark.parametrize("name", ["SocketcanBus"])
def test_kernel_broadcast_manager_on_socketcan(name):
    """On SocketCAN the heartbeat goes to the kernel's broadcast manager (send_periodic), not to a thread."""
    calls = []

    class FakeBus:
        def send_periodic(self, msg, period):
            calls.append((msg.arbitration_id, period))
            return type("T", (), {"stop": lambda self: None})()

    Fake = type(name, (FakeBus,), {})
    hb = HeartbeatProducer(Fake(), 127, 0.1)
    hb.start(receiver=object())
    assert hb.mode == "kernel" and calls == [(0x77F, 0.1)]
    hb.stop()
