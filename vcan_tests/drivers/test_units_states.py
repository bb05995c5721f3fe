"""Unit scaling and the CiA 402 state machine tables, against hand-computed values and the standard's tables
(``cia402_reference.py``, written from CiA 402-2 / IEC 61800-7-201)."""
import math

import cia402_reference as ref
import pytest

from drivers.cia402_states import (
    CW_ENABLE_OPERATION,
    CW_FAULT_RESET,
    CW_SHUTDOWN,
    CW_SWITCH_ON,
    Command,
    State,
    command_of,
    controlword_towards,
    decode_statusword,
    next_state,
    statusword_for,
)
from drivers.units import JointScaling
from fivebar_hil.config import GaugeParams
from fivebar_hil.devices import gauge_scaling


def test_joint_scaling_hand_values():
    s = JointScaling(gear_ratio=10.0, encoder_increments=16384, rated_torque=0.5, max_torque_permille=2000)
    # one joint turn = 10 motor turns = 163840 increments
    assert s.position_to_device(2 * math.pi) == 163840
    assert s.position_to_si(163840) == pytest.approx(2 * math.pi, rel=1e-15)
    # 1 per-mille = 0.5 mN*m motor = 5 mN*m at the joint
    assert s.torque_to_device(1.0) == 200
    assert s.torque_to_si(200) == pytest.approx(1.0)
    assert s.torque_to_device(1e6) == 2000 and s.torque_to_device(-1e6) == -2000
    assert s.rated_torque_mnm == 500
    with pytest.raises(ValueError):
        s.torque_to_device(float("nan"))


def test_gauge_scaling_chain():
    p = GaugeParams()
    # half bridge: Vout = 5 V * 2/4 * 2.0 * strain * 500 = 2500 V per unit strain; 16-bit +-5 V: 152.6 uV/count
    assert p.strain_per_count == pytest.approx((5.0 / 32768) / 2500.0)
    g = gauge_scaling(p)
    assert g.strain_to_device(1e-4) == round(1e-4 / p.strain_per_count)
    assert g.strain_to_device(1.0) == 32767 and g.is_saturated(32767)
    assert g.strain_to_device(-1.0) == -32768


@pytest.mark.parametrize("state", list(State))
def test_statusword_roundtrip(state):
    assert decode_statusword(statusword_for(state, extra=1 << 9)) is state


def test_enable_sequence_and_shutdown():
    s, prev = State.SWITCH_ON_DISABLED, 0
    seen = []
    for _ in range(3):
        cw = controlword_towards(s, State.OPERATION_ENABLED, prev)
        seen.append(cw)
        s = next_state(s, command_of(cw, prev))
        prev = cw
    assert seen == [CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE_OPERATION]
    assert s is State.OPERATION_ENABLED
    assert next_state(s, command_of(CW_SHUTDOWN)) is State.READY_TO_SWITCH_ON
    assert next_state(s, command_of(0x02)) is State.QUICK_STOP_ACTIVE
    assert next_state(State.QUICK_STOP_ACTIVE, Command.NONE, quick_stop_done=True) is State.SWITCH_ON_DISABLED


def test_fault_reset_needs_rising_edge():
    assert command_of(CW_FAULT_RESET, previous=0) is Command.FAULT_RESET
    assert command_of(CW_FAULT_RESET, previous=CW_FAULT_RESET) is Command.NONE
    assert next_state(State.FAULT, Command.FAULT_RESET) is State.SWITCH_ON_DISABLED
    assert next_state(State.FAULT, Command.ENABLE_OPERATION) is State.FAULT
    assert controlword_towards(State.FAULT, previous=CW_FAULT_RESET) == 0


# CiA 402 (IEC 61800-7-201) table of the statusword's state coding, bits 15..0 ("x": any)
_CIA402_STATES = [
    ("xxxxxxxxx0xx0000", State.NOT_READY_TO_SWITCH_ON),
    ("xxxxxxxxx1xx0000", State.SWITCH_ON_DISABLED),
    ("xxxxxxxxx01x0001", State.READY_TO_SWITCH_ON),
    ("xxxxxxxxx01x0011", State.SWITCHED_ON),
    ("xxxxxxxxx01x0111", State.OPERATION_ENABLED),
    ("xxxxxxxxx00x0111", State.QUICK_STOP_ACTIVE),
    ("xxxxxxxxx0xx1111", State.FAULT_REACTION_ACTIVE),
    ("xxxxxxxxx0xx1000", State.FAULT),
]


def test_every_statusword_decodes_as_the_cia402_table_says():
    """All 65536 statuswords against the standard's patterns (a word that matches none: not ready)."""
    def matches(sw, pattern):
        return all(c == "x" or int(c) == (sw >> (15 - i)) & 1 for i, c in enumerate(pattern))

    for sw in range(1 << 16):
        want = [s for p, s in _CIA402_STATES if matches(sw, p)]
        assert len(want) <= 1
        assert decode_statusword(sw) is (want[0] if want else State.NOT_READY_TO_SWITCH_ON), hex(sw)


def _reference_table(state: str, **qs) -> dict[tuple[int, int], str]:
    """The reference's next state per (controlword bits 7, 3-0; previous bit 7): the standard codes commands in
    those bits only, the other nine are "x" (the product is held to that over all 65536 words below)."""
    return {(low, prev): ref.next_state(state, low, prev, **qs) for low in range(0x100) if not low & 0x70
            for prev in (0x00, 0x80)}


#: the product's QUICK STOP ACTIVE variants against the standard's: quick_stop_done=True is a drive of option
#: code 1-3 that has stopped (automatic 12); False one that stays there (option codes 5-8: 12 on disable voltage,
#: 16 on enable operation).  A drive of option code 1-3 still ramping refuses 16 (fivebar_hil/plant/drive.py,
#: on the bus in plant/test_cia402.py).
_VARIANTS = [(s, True, {}) for s in ref.STATES if s != ref.QUICK_STOP_ACTIVE] + [
    (ref.QUICK_STOP_ACTIVE, True, {"quick_stop_option": 2, "stopped": True}),
    (ref.QUICK_STOP_ACTIVE, False, {"quick_stop_option": 5, "stopped": True})]


@pytest.mark.parametrize("state, done, qs", _VARIANTS, ids=[f"{s}-{d}" for s, d, _ in _VARIANTS])
def test_next_state_follows_the_whole_cia402_table_for_every_controlword(state, done, qs):
    """Every controlword (all 16 bits) after a previous word with and without bit 7, in every state: the
    product's ``next_state(state, command_of(cw, previous))`` is the standard's next state.

    Catches any transition missing, added or pointing elsewhere (e.g. no transition 6, SWITCHED ON + shutdown),
    a command decoded from the wrong bits (bit 8 halt, bits 4-6 of the operation mode taken for the command),
    and a fault reset on a held bit 7."""
    want = _reference_table(state, **qs)
    product_state = State(state)
    wrong = []
    for prev in (0x00, 0x80):
        for cw in range(0x10000):
            got = next_state(product_state, command_of(cw, prev), quick_stop_done=done).value
            expect = want[(cw & 0x8F, prev)]
            if got != expect:
                wrong.append(f"cw 0x{cw:04X} after 0x{prev:02X}: {got}, the standard: {expect}")
                if len(wrong) > 10:
                    break
    assert not wrong, f"{state}: " + "; ".join(wrong)


def test_the_reference_table_covers_every_transition_of_the_standard():
    """The reference itself: each of transitions 2-12, 15 and 16 is made by the command the standard names (and
    the figure's automatic ones, 1 and 14), so that the test above checks them all."""
    made = {}
    for state in ref.STATES:
        for low in range(0x100):
            for prev in (0x00, 0x80):
                for opt in (2, 5):
                    new = ref.next_state(state, low, prev, quick_stop_option=opt)
                    if new != state:
                        made.setdefault((state, new), set()).add(ref.command(low, prev))
    assert made == {
        (ref.NOT_READY, ref.SWITCH_ON_DISABLED): {None, ref.SHUTDOWN, ref.SWITCH_ON, ref.ENABLE, ref.DISABLE_VOLTAGE,
                                                 ref.QUICK_STOP, ref.FAULT_RESET},                        # 1
        (ref.SWITCH_ON_DISABLED, ref.READY): {ref.SHUTDOWN},                                              # 2
        (ref.READY, ref.SWITCHED_ON): {ref.SWITCH_ON},                                                    # 3
        (ref.READY, ref.OPERATION_ENABLED): {ref.ENABLE},                                                 # 3 + 4
        (ref.SWITCHED_ON, ref.OPERATION_ENABLED): {ref.ENABLE},                                           # 4
        (ref.OPERATION_ENABLED, ref.SWITCHED_ON): {ref.SWITCH_ON},                                        # 5
        (ref.SWITCHED_ON, ref.READY): {ref.SHUTDOWN},                                                     # 6
        (ref.READY, ref.SWITCH_ON_DISABLED): {ref.DISABLE_VOLTAGE, ref.QUICK_STOP},                       # 7
        (ref.OPERATION_ENABLED, ref.READY): {ref.SHUTDOWN},                                               # 8
        (ref.OPERATION_ENABLED, ref.SWITCH_ON_DISABLED): {ref.DISABLE_VOLTAGE},                           # 9
        (ref.SWITCHED_ON, ref.SWITCH_ON_DISABLED): {ref.DISABLE_VOLTAGE, ref.QUICK_STOP},                 # 10
        (ref.OPERATION_ENABLED, ref.QUICK_STOP_ACTIVE): {ref.QUICK_STOP},                                 # 11
        (ref.QUICK_STOP_ACTIVE, ref.SWITCH_ON_DISABLED): {None, ref.SHUTDOWN, ref.SWITCH_ON, ref.ENABLE,
                                                          ref.DISABLE_VOLTAGE, ref.QUICK_STOP, ref.FAULT_RESET},  # 12
        (ref.QUICK_STOP_ACTIVE, ref.OPERATION_ENABLED): {ref.ENABLE},                                     # 16
        (ref.FAULT_REACTION_ACTIVE, ref.FAULT): {None, ref.SHUTDOWN, ref.SWITCH_ON, ref.ENABLE,
                                                 ref.DISABLE_VOLTAGE, ref.QUICK_STOP, ref.FAULT_RESET},   # 14
        (ref.FAULT, ref.SWITCH_ON_DISABLED): {ref.FAULT_RESET},                                           # 15
    }
    # a drive of option code 1-3 that is still stopping leaves only on disable voltage (12), never by 16
    assert {ref.next_state(ref.QUICK_STOP_ACTIVE, cw, 0, quick_stop_option=2, stopped=False)
            for cw in range(0x100)} == {ref.QUICK_STOP_ACTIVE, ref.SWITCH_ON_DISABLED}
    assert ref.next_state(ref.QUICK_STOP_ACTIVE, 0x0F, 0, quick_stop_option=2, stopped=False) == ref.QUICK_STOP_ACTIVE


@pytest.mark.parametrize("state", ref.STATES)
def test_statusword_for_is_the_standards_coding(state):
    """The statusword a product drive shows is the standard's coding of its state, bit 4 with the voltage on."""
    for extra in (0, ref.SW_REMOTE, ref.SW_REMOTE | 1 << 12):
        assert statusword_for(State(state), extra) == ref.statusword(state, extra)
        assert ref.state_shown(statusword_for(State(state), extra)) == state
