"""Unit scaling and the CiA 402 state machine tables, against hand-computed values."""
import math

import pytest

from drivers.cia402_states import (CW_ENABLE_OPERATION, CW_FAULT_RESET, CW_SHUTDOWN, CW_SWITCH_ON, Command, State,
                                   command_of, controlword_towards, decode_statusword, next_state, statusword_for)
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
