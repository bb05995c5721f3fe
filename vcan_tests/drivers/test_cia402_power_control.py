"""PowerControl against the CiA 402 device transitions of the standard, with explicit times.

The drive side is ``cia402_reference`` (written from CiA 402-2 in the tests), not the product's
``cia402_states.next_state`` / ``statusword_for``: a wrong transition or coding shared by the master's
tables and the product's device model shows here as a wrong controlword sequence or final state.
"""
from __future__ import annotations

import cia402_reference as ref
import pytest

from drivers.cia402 import PowerControl
from drivers.cia402_states import State
from drivers.errors import StateTimeout


def run(pc: PowerControl, state: State, cycles: int, t0: float = 0.0, dt: float = 0.002):
    """Drive (the standard's state machine) and controller in lock-step; returns the controlwords sent and the
    final device state."""
    cws, prev, now = [], 0, state.value
    for k in range(cycles):
        cw = pc.update(ref.statusword(now, ref.SW_REMOTE), t0 + k * dt)
        cws.append(cw)
        now = ref.next_state(now, cw, prev)
        prev = cw
    return cws, State(now)


def standard_sw(state: State) -> int:
    """The statusword the standard gives ``state`` (no remote bit)."""
    return ref.statusword(state.value)


def test_enable_from_switch_on_disabled():
    pc = PowerControl(1)
    pc.request(State.OPERATION_ENABLED, now=0.0)
    cws, state = run(pc, State.SWITCH_ON_DISABLED, 5)
    assert cws == [0x06, 0x07, 0x0F, 0x0F, 0x0F] and state is State.OPERATION_ENABLED and pc.reached


def test_missing_statusword_holds_the_controlword_then_times_out():
    pc = PowerControl(2, transition_timeout=0.1)
    pc.request(State.OPERATION_ENABLED, now=0.0)
    assert pc.update(standard_sw(State.SWITCH_ON_DISABLED), 0.0) == 0x06
    assert pc.update(None, 0.05) == 0x06
    with pytest.raises(StateTimeout, match=r"node 2: CiA 402: no transition from SWITCH ON DISABLED towards "
                                           r"OPERATION ENABLED within 0.1 s \(controlword 0x0006, statusword 0x0040\)"):
        pc.update(None, 0.11)


def test_a_drive_that_does_not_follow_times_out():
    pc = PowerControl(3, transition_timeout=0.05)
    pc.request(State.OPERATION_ENABLED, now=0.0)
    word = standard_sw(State.READY_TO_SWITCH_ON)
    assert pc.update(word, 0.0) == 0x07
    assert pc.update(word, 0.04) == 0x07
    with pytest.raises(StateTimeout, match="from READY TO SWITCH ON"):
        pc.update(word, 0.06)


def test_fault_reset_once_per_request():
    pc = PowerControl(1)
    pc.update(standard_sw(State.FAULT), 0.0)
    assert pc.fault_latched and pc.update(standard_sw(State.FAULT), 0.001) == 0x0000   # no request: no reset
    pc.request(State.OPERATION_ENABLED, now=0.002)
    cws, state = run(pc, State.FAULT, 5, t0=0.002)
    assert cws == [0x80, 0x06, 0x07, 0x0F, 0x0F] and state is State.OPERATION_ENABLED
    # a fault while enabled is latched: 0x0000 from then on, no edge on bit 7
    assert pc.update(standard_sw(State.FAULT), 1.0) == 0x0000 and pc.fault_latched
    assert pc.update(standard_sw(State.FAULT), 2.0) == 0x0000            # latched: no timeout either


def test_quick_stop_and_shutdown_targets():
    pc = PowerControl(1)
    pc.request(State.OPERATION_ENABLED, now=0.0)
    _, state = run(pc, State.SWITCH_ON_DISABLED, 4)
    pc.request(State.QUICK_STOP_ACTIVE, now=1.0)
    cws, state = run(pc, state, 2, t0=1.0)
    assert cws[0] == 0x02 and state is State.SWITCH_ON_DISABLED and pc.reached
    pc.request(State.READY_TO_SWITCH_ON, now=2.0)
    cws, state = run(pc, state, 2, t0=2.0)
    assert cws == [0x06, 0x06] and state is State.READY_TO_SWITCH_ON
    with pytest.raises(ValueError):
        pc.request(State.SWITCHED_ON)


def test_fault_that_does_not_clear_gets_repeated_edges_then_times_out():
    pc = PowerControl(4, transition_timeout=0.01)
    pc.request(State.OPERATION_ENABLED, now=0.0)
    fault = standard_sw(State.FAULT)
    assert [pc.update(fault, k * 0.002) for k in range(5)] == [0x80, 0x00, 0x80, 0x00, 0x80]
    with pytest.raises(StateTimeout, match=r"node 4: CiA 402: no transition from FAULT towards OPERATION ENABLED "
                                           r"within 0.01 s \(controlword 0x0080, statusword 0x0008\)"):
        pc.update(fault, 0.011)
