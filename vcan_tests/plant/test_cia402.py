"""The simulated drive's CiA 402 behaviour: power state machine, CST torque, quick stop, faults, heartbeat loss."""
from __future__ import annotations

import threading
import time

import can
import pytest
from canopen_master import HEARTBEAT, NMT_START, TPDO1, Master, sw_state

from vcan_tests.emulation import answer_timeout_s, consumer_ms, outlast_s, timeout_s

MASTER = 127
#: the witness of the heartbeat supervision: a drive with no reaction to a loss (0x6007 = 0) consuming the
#: heartbeat of a node that beats once (PHANTOM): its EMCY 0x8130 shows that the plant's supervision ran
WITNESS, PHANTOM = 2, 0x70
#: consumer times (ms) of the heartbeat tests: the protocol values on the host, one stall of the emulator in the VM
LOSS_MS, UNARMED_MS, STALLED_MS = (consumer_ms(ms) or ms for ms in (150, 50, 200))


@pytest.fixture
def rig(plant_factory, master_factory):
    """Single-link rig, drive 1 in mode 10, nodes OPERATIONAL."""
    p = plant_factory(config="single_link")
    m = master_factory()
    d = m.node(1)
    d.sdo[0x6060].raw = 10
    m.nmt(NMT_START)
    _ = d.sdo[0x1000].raw
    return p, m, d


@pytest.fixture
def hb_rig(plant_factory, master_factory):
    """Drive 1 as in ``rig``, with a second drive on the bus for :func:`_supervision_seen` (the five-bar plant)."""
    p = plant_factory(config="fivebar")
    m = master_factory()
    d = m.node(1)
    d.sdo[0x6060].raw = 10
    m.nmt(NMT_START)
    _ = d.sdo[0x1000].raw
    m.node(WITNESS).sdo[0x6007].raw = 0
    return p, m, d


def _supervision_seen(m, consumer: int, host_s: float) -> int:
    """A window in which the plant's heartbeat supervision is seen to run; returns the window's start (a mark).

    The witness drive consumes PHANTOM's heartbeat with ``consumer`` ms, and PHANTOM beats once at the window's
    start: the window lasts until the witness has reported the loss (EMCY 0x8130, no other reaction) and at least
    ``outlast_s(consumer, host_s)``.  A supervision thread or receive thread that did not run in the window (held
    up, stopped) fails here, where a check that nothing happened would pass for the wrong reason."""
    w = m.node(WITNESS)
    w.sdo[0x1016][1].raw = (PHANTOM << 16) | consumer
    _ = w.sdo[0x1000].raw
    mark = m.log.mark()
    t0 = time.monotonic()
    m.send(HEARTBEAT + PHANTOM, b"\x05")
    m.wait_emcy(WITNESS, 0x8130, mark, timeout=answer_timeout_s(consumer / 1000 + 1.0))
    time.sleep(max(0.0, outlast_s(consumer, host_s) - (time.monotonic() - t0)))
    assert [c for c, _, _ in m.emcys(WITNESS, mark)] == [0x8130]
    w.sdo[0x1016][1].raw = 0
    return mark


def states(m, seq, torque=0):
    return [sw_state(m.drive_cycle([1], cw, torque)[1][0]) for cw in seq]


def test_power_state_machine_over_rpdo(rig):
    _, m, _ = rig
    assert states(m, [0x00, 0x06, 0x07, 0x0F, 0x07, 0x06, 0x00]) == [
        "SWITCH ON DISABLED", "READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED", "SWITCHED ON",
        "READY TO SWITCH ON", "SWITCH ON DISABLED"]
    # 3 + 4 in one step; disable voltage from OPERATION ENABLED; enable from SWITCH ON DISABLED refused
    assert states(m, [0x06, 0x0F, 0x0D, 0x0F, 0x06, 0x0F]) == [
        "READY TO SWITCH ON", "OPERATION ENABLED", "SWITCH ON DISABLED", "SWITCH ON DISABLED",
        "READY TO SWITCH ON", "OPERATION ENABLED"]
    # quick stop from a state other than OPERATION ENABLED: straight to SWITCH ON DISABLED
    assert states(m, [0x06, 0x02]) == ["READY TO SWITCH ON", "SWITCH ON DISABLED"]


def test_controlword_by_sdo(rig):
    _, _, d = rig
    for cw, state in ((0x06, "READY TO SWITCH ON"), (0x07, "SWITCHED ON"), (0x0F, "OPERATION ENABLED"),
                      (0x00, "SWITCH ON DISABLED")):
        d.sdo[0x6040].raw = cw
        assert sw_state(d.sdo[0x6041].raw) == state


def test_no_torque_unless_enabled_in_cst(rig):
    _, m, d = rig
    for cw in (0x06, 0x07):
        _, _, torque, _ = m.drive_cycle([1], cw, 400)[1]
        assert torque == 0
    sw, _, torque, _ = m.drive_cycle([1], 0x0F, 400)[1]
    assert (sw_state(sw), torque) == ("OPERATION ENABLED", 400)
    d.sdo[0x6060].raw = 0                       # no mode: enabled, but no torque
    sw, _, torque, _ = m.drive_cycle([1], 0x0F, 400)[1]
    assert (sw_state(sw), torque, sw & 0x1000) == ("OPERATION ENABLED", 0, 0)
    d.sdo[0x6060].raw = 10
    assert m.drive_cycle([1], 0x0F, 400)[1][2] == 400


@pytest.mark.parametrize("option", [1, 2, 3])
def test_quick_stop_ramps_the_torque_to_zero_then_disables(rig, option):
    _, m, d = rig
    d.sdo[0x605A].raw = option
    m.enable([1])
    assert m.drive_cycle([1], 0x0F, 700)[1][2] == 700
    seen = []
    for _ in range(12):
        sw, _, torque, _ = m.drive_cycle([1], 0x02, 700)[1]
        seen.append((sw_state(sw), torque))
        if seen[-1][0] == "SWITCH ON DISABLED":
            break
    names = [s for s, _ in seen]
    torques = [t for _, t in seen]
    assert names[-1] == "SWITCH ON DISABLED" and torques[-1] == 0
    qsa = [t for s, t in seen if s == "QUICK STOP ACTIVE"]
    assert len(qsa) >= 2 and qsa[-1] == 0 and all(a > b for a, b in zip(qsa, qsa[1:]))
    assert set(names[:-1]) == {"QUICK STOP ACTIVE"}
    # enable operation during the stop does not resume it
    m.enable([1])
    assert m.drive_cycle([1], 0x0F, 100)[1][2] == 100


def test_quick_stop_option_0_disables_at_once(rig):
    _, m, d = rig
    d.sdo[0x605A].raw = 0
    m.enable([1])
    m.drive_cycle([1], 0x0F, 500)
    sw, _, torque, _ = m.drive_cycle([1], 0x02, 500)[1]
    assert (sw_state(sw), torque) == ("SWITCH ON DISABLED", 0)


def _lose_heartbeat(m, d, option):
    d.sdo[0x6007].raw = option
    d.sdo[0x1016][1].raw = (MASTER << 16) | LOSS_MS
    beat = m.network.bus.send_periodic(
        can.Message(arbitration_id=HEARTBEAT + MASTER, data=b"\x05", is_extended_id=False), 0.02)
    m.enable([1])
    fb = m.drive_cycle([1], 0x0F, 300)[1]
    assert sw_state(fb[0]) == "OPERATION ENABLED"
    # heartbeats keep coming: nothing happens -- in a window in which the supervision reported the witness's
    # loss of the same consumer time (a supervision that did not run would report neither)
    _supervision_seen(m, LOSS_MS, 0.3)
    assert m.emcys(1) == []
    mark = m.log.mark()
    beat.stop()
    return mark


QSA, SOD = "QUICK STOP ACTIVE", "SWITCH ON DISABLED"


@pytest.mark.parametrize("option,expect", [(0, ["OPERATION ENABLED"] * 6), (1, ["FAULT"] * 6), (2, [SOD] * 6),
                                           (3, [QSA, QSA] + [SOD] * 4)])
def test_heartbeat_loss_reaction(hb_rig, option, expect):
    _, m, d = hb_rig
    mark = _lose_heartbeat(m, d, option)
    m.wait_emcy(1, 0x8130, mark, timeout=answer_timeout_s(3))
    codes = [c for c, _, _ in m.emcys(1, mark)]
    assert codes == [0x8130]
    # the master goes on commanding enable + 300 per-mille: the reaction holds
    fb = [m.drive_cycle([1], 0x0F, 300)[1] for _ in range(6)]
    assert [sw_state(f[0]) for f in fb] == expect
    assert [f[2] for f in fb] == ([300] * 6 if option == 0 else [100, 0, 0, 0, 0, 0] if option == 3 else [0] * 6)
    if option == 1:
        assert d.sdo[0x603F].raw == 0x8130
        assert d.sdo[0x1001].raw & 0x11 == 0x11           # generic + communication
        _, reg, _ = m.emcys(1, mark)[0]
        assert reg & 0x01
    assert d.sdo[0x1001].raw & 0x10


def test_fault_reset(hb_rig):
    _, m, d = hb_rig
    mark = _lose_heartbeat(m, d, 1)
    m.wait_emcy(1, 0x8130, mark, timeout=answer_timeout_s(3))
    assert sw_state(m.drive_cycle([1], 0x0F, 300)[1][0]) == "FAULT"
    assert m.drive_cycle([1], 0x0F, 300)[1][2] == 0
    reset_mark = m.log.mark()
    assert sw_state(m.drive_cycle([1], 0x80)[1][0]) == "SWITCH ON DISABLED"     # rising edge of bit 7
    m.wait_emcy(1, 0x0000, reset_mark, timeout=answer_timeout_s(3))
    assert d.sdo[0x603F].raw == 0 and d.sdo[0x1001].raw == 0
    assert [sw_state(m.drive_cycle([1], cw)[1][0]) for cw in (0x06, 0x07, 0x0F)][-1] == "OPERATION ENABLED"


def test_heartbeat_supervision_starts_with_the_first_heartbeat(hb_rig):
    _, m, d = hb_rig
    d.sdo[0x1016][1].raw = (MASTER << 16) | UNARMED_MS
    d.sdo[0x6007].raw = 1
    m.enable([1])
    # never heard the master: no supervision yet -- in a window in which the supervision did report a loss
    # of a heartbeat that came once (the witness's), so the drive's silence is not a supervision that never ran
    _supervision_seen(m, UNARMED_MS, 0.3)
    assert sw_state(m.drive_cycle([1], 0x0F)[1][0]) == "OPERATION ENABLED"
    assert m.emcys(1) == []
    d.sdo[0x1016][1].raw = 0                     # 0: off
    m.send(HEARTBEAT + MASTER, b"\x05")
    # off: the master's heartbeat arms nothing -- the witness's, sent after it, is still supervised and lost
    _supervision_seen(m, UNARMED_MS, 0.3)
    assert sw_state(m.drive_cycle([1], 0x0F)[1][0]) == "OPERATION ENABLED"
    assert m.emcys(1) == []
    assert m.log.since(0, TPDO1 + 1)


#: how the plant's receive thread is held up for HOLD_S: in a device's handler (the plant's lock free: released
#: and taken back), in a listener after the devices' (the thread neither reading the bus nor in a handler),
#: or inside the bus's recv() before it takes the frames waiting (a thread woken but not run yet)
STALLS = ("handler", "listener", "recv")


@pytest.mark.parametrize("stall", STALLS)
def test_a_heartbeat_waiting_behind_a_stalled_receive_thread_is_not_lost(stall):
    """Heartbeats are timed by their arrival on the bus: a receive thread that is behind loses none.

    The receive thread is held for HOLD_S, five consumer times (1 s on the host: what a slow step of the
    physics, a stalled virtual CPU or a garbage collection does on an emulated machine), with the plant's lock
    free for the supervision all the while, as the master keeps beating every 20 ms against a consumer time of
    STALLED_MS (200 ms on the host): no EMCY 0x8130, no loss.
    Then the heartbeat stops for real and the bus goes silent: the loss is still seen.  (The plant is built
    here on the in-process bus: the test reaches into its receive path.)
    """
    from fivebar_hil.config import load_config
    from fivebar_hil.plant.simulator import PlantSimulator

    channel = f"slow-{stall}-{time.monotonic_ns()}"
    plant_bus = can.Bus(interface="virtual", channel=channel)
    sim = PlantSimulator(plant_bus, load_config("single_link"), late_rpdo_limit=0)
    held = threading.Event()
    if stall == "recv":
        recv = plant_bus.recv

        def slow_recv(timeout=None):
            if held.is_set():
                held.clear()
                time.sleep(HOLD_S)
            return recv(timeout)
        plant_bus.recv = slow_recv                                # type: ignore[method-assign]
    sim.start()
    m = Master("virtual", channel)
    try:
        d = m.node(1)
        d.sdo[0x6007].raw = 1                                     # heartbeat loss: fault
        d.sdo[0x1016][1].raw = (MASTER << 16) | STALLED_MS
        beat = m.network.bus.send_periodic(
            can.Message(arbitration_id=HEARTBEAT + MASTER, data=b"\x05", is_extended_id=False), 0.02)
        time.sleep(timeout_s(0.3))                                # supervision armed by the first heartbeat
        mark = m.log.mark()
        if stall == "handler":
            sim.network.subscribe(SLOW_COB_ID, _slow_handler(sim.lock))
        elif stall == "listener":
            sim.network.notifier.add_listener(_SlowListener())
        else:
            sim.network.subscribe(SLOW_COB_ID, lambda *_: held.set())
        m.send(SLOW_COB_ID, b"")
        time.sleep(HOLD_S + 3 * STALLED_MS / 1000)               # the hold, then the backlog drains
        assert m.emcys(1, mark) == [] and sim.counters().heartbeat_losses == 0
        beat.stop()
        m.wait_emcy(1, 0x8130, mark, timeout=answer_timeout_s(3))
        assert sim.counters().heartbeat_losses == 1
    finally:
        m.close()
        sim.stop()
        plant_bus.shutdown()


#: how long the receive thread is held (s): five consumer times of STALLED_MS (1 s on the host)
HOLD_S = 5 * STALLED_MS / 1000

#: a COB-ID no device of the plant uses (the slow handler's)
SLOW_COB_ID = 0x6F0


def _slow_handler(lock):
    """A handler that takes 1 s without holding the plant's lock (it runs under it: released, then taken back)."""
    def handle(*_):
        lock.release()
        try:
            time.sleep(HOLD_S)
        finally:
            lock.acquire()
    return handle


class _SlowListener(can.Listener):
    """A listener of the plant's notifier that takes 1 s over the slow COB-ID's frame."""

    def on_message_received(self, msg: can.Message) -> None:
        if msg.arbitration_id == SLOW_COB_ID:
            time.sleep(HOLD_S)
