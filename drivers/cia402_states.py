"""The CiA 402 power state machine: statusword decoding, controlword commands, device transitions.

Pure functions, used by the master (to decide the next controlword) and by the
simulated drives (to move between states as a real drive does).
"""
from __future__ import annotations

from enum import Enum


class State(Enum):
    """CiA 402 power states."""

    NOT_READY_TO_SWITCH_ON = "NOT READY TO SWITCH ON"
    SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
    READY_TO_SWITCH_ON = "READY TO SWITCH ON"
    SWITCHED_ON = "SWITCHED ON"
    OPERATION_ENABLED = "OPERATION ENABLED"
    QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
    FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
    FAULT = "FAULT"


# statusword (mask, value) per state, CiA 402 table
_SW_PATTERNS = (
    (0x4F, 0x00, State.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, State.SWITCH_ON_DISABLED),
    (0x6F, 0x21, State.READY_TO_SWITCH_ON),
    (0x6F, 0x23, State.SWITCHED_ON),
    (0x6F, 0x27, State.OPERATION_ENABLED),
    (0x6F, 0x07, State.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, State.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, State.FAULT),
)

# statusword bits 0-6 shown by each state (bit 5 quick stop is active low: 1 = no quick stop)
_SW_BITS = {
    State.NOT_READY_TO_SWITCH_ON: 0x00,
    State.SWITCH_ON_DISABLED: 0x40,
    State.READY_TO_SWITCH_ON: 0x21,
    State.SWITCHED_ON: 0x23,
    State.OPERATION_ENABLED: 0x27,
    State.QUICK_STOP_ACTIVE: 0x07,
    State.FAULT_REACTION_ACTIVE: 0x0F,
    State.FAULT: 0x08,
}

SW_VOLTAGE_ENABLED = 1 << 4
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11
SW_FOLLOWING_COMMAND = 1 << 12  # CST: drive follows the target torque

# controlword commands (CiA 402)
CW_SHUTDOWN = 0x0006
CW_SWITCH_ON = 0x0007
CW_DISABLE_VOLTAGE = 0x0000
CW_QUICK_STOP = 0x0002
CW_DISABLE_OPERATION = 0x0007
CW_ENABLE_OPERATION = 0x000F
CW_FAULT_RESET = 0x0080


def _match_statusword(statusword: int) -> State:
    for mask, value, state in _SW_PATTERNS:
        if statusword & mask == value:
            return state
    return State.NOT_READY_TO_SWITCH_ON


#: the state of each value of statusword bits 0-6 (the only bits the patterns look at): read every cycle
_SW_TABLE = tuple(_match_statusword(bits) for bits in range(0x80))


def decode_statusword(statusword: int) -> State:
    """The power state shown by a statusword (bits 0-3, 5 and 6; CiA 402 table 30)."""
    return _SW_TABLE[statusword & 0x7F]


def statusword_for(state: State, extra: int = 0) -> int:
    """A statusword showing ``state`` with ``extra`` bits (remote, warning, ...) set."""
    sw = _SW_BITS[state] | extra
    if state not in (State.NOT_READY_TO_SWITCH_ON, State.SWITCH_ON_DISABLED, State.FAULT):
        sw |= SW_VOLTAGE_ENABLED
    return sw


class Command(Enum):
    """Device-side meaning of a controlword."""

    SHUTDOWN = "shutdown"
    SWITCH_ON = "switch on"
    ENABLE_OPERATION = "enable operation"
    DISABLE_VOLTAGE = "disable voltage"
    QUICK_STOP = "quick stop"
    FAULT_RESET = "fault reset"
    NONE = "none"


def command_of(controlword: int, previous: int = 0) -> Command:
    """Decode a controlword (CiA 402 command coding); fault reset is a rising edge of bit 7."""
    if controlword & 0x80 and not previous & 0x80:
        return Command.FAULT_RESET
    if controlword & 0x80:
        return Command.NONE
    if not controlword & 0x02:
        return Command.DISABLE_VOLTAGE
    if not controlword & 0x04:
        return Command.QUICK_STOP
    if controlword & 0x0F == 0x06 or controlword & 0x07 == 0x06:
        return Command.SHUTDOWN
    if controlword & 0x0F == 0x07:
        return Command.SWITCH_ON
    if controlword & 0x0F == 0x0F:
        return Command.ENABLE_OPERATION
    return Command.NONE


_S, _C = State, Command

#: CiA 402 device transitions (the standard's numbers in the comments; 13, fault detected, is raised by the
#: device): the next state per (state, command); a command not listed for a state leaves the device in that
#: state.  QUICK STOP ACTIVE depends on whether the stop is done: _QUICK_STOP_ACTIVE.
_TRANSITIONS: dict[State, dict[Command, State]] = {
    _S.NOT_READY_TO_SWITCH_ON: dict.fromkeys(Command, _S.SWITCH_ON_DISABLED),  # 1: initialised
    _S.SWITCH_ON_DISABLED: {
        _C.SHUTDOWN: _S.READY_TO_SWITCH_ON,                                    # 2
    },
    _S.READY_TO_SWITCH_ON: {
        _C.SWITCH_ON: _S.SWITCHED_ON,                                          # 3
        _C.ENABLE_OPERATION: _S.OPERATION_ENABLED,                             # 3 + 4 in one step
        _C.DISABLE_VOLTAGE: _S.SWITCH_ON_DISABLED,                             # 7
        _C.QUICK_STOP: _S.SWITCH_ON_DISABLED,                                  # 7
    },
    _S.SWITCHED_ON: {
        _C.ENABLE_OPERATION: _S.OPERATION_ENABLED,                             # 4
        _C.SHUTDOWN: _S.READY_TO_SWITCH_ON,                                    # 6
        _C.DISABLE_VOLTAGE: _S.SWITCH_ON_DISABLED,                             # 10
        _C.QUICK_STOP: _S.SWITCH_ON_DISABLED,                                  # 10
    },
    _S.OPERATION_ENABLED: {
        _C.SWITCH_ON: _S.SWITCHED_ON,                                          # 5: disable operation
        _C.SHUTDOWN: _S.READY_TO_SWITCH_ON,                                    # 8
        _C.DISABLE_VOLTAGE: _S.SWITCH_ON_DISABLED,                             # 9
        _C.QUICK_STOP: _S.QUICK_STOP_ACTIVE,                                   # 11
    },
    _S.FAULT_REACTION_ACTIVE: dict.fromkeys(Command, _S.FAULT),                # 14: reaction done
    _S.FAULT: {
        _C.FAULT_RESET: _S.SWITCH_ON_DISABLED,                                 # 15
    },
}

#: QUICK STOP ACTIVE's transitions, by whether the drive has stopped (quick-stop option codes 1-3: it then
#: leaves for SWITCH ON DISABLED whatever the command); a command not listed leaves it in QUICK STOP ACTIVE
_QUICK_STOP_ACTIVE: dict[bool, dict[Command, State]] = {
    True: dict.fromkeys(Command, _S.SWITCH_ON_DISABLED),                       # 12: stopped
    False: {
        _C.DISABLE_VOLTAGE: _S.SWITCH_ON_DISABLED,                             # 12
        _C.ENABLE_OPERATION: _S.OPERATION_ENABLED,                             # 16
    },
}


def next_state(state: State, command: Command, quick_stop_done: bool = True) -> State:
    """The device's next power state for ``command`` (transitions 1-16 of CiA 402: _TRANSITIONS).

    ``quick_stop_done``: in QUICK STOP ACTIVE, the drive has stopped and (for the
    quick-stop option codes 1-3 the simulated drives use) leaves for SWITCH ON DISABLED.
    FAULT REACTION ACTIVE always ends in FAULT; faults themselves are raised by the device.
    """
    if state is State.QUICK_STOP_ACTIVE:
        return _QUICK_STOP_ACTIVE[bool(quick_stop_done)].get(command, state)
    return _TRANSITIONS[state].get(command, state)


def controlword_towards(state: State, target: State = State.OPERATION_ENABLED, previous: int = 0) -> int:
    """The controlword a master sends in ``state`` to move one step towards ``target``.

    ``target`` is OPERATION ENABLED (enable), READY TO SWITCH ON (shut down) or
    SWITCH ON DISABLED (disable voltage).  From FAULT the master sends a fault
    reset (a rising edge of bit 7: 0x80 after a controlword without it).
    """
    if state is State.FAULT:
        return CW_FAULT_RESET if not previous & 0x80 else 0x0000
    if state is State.FAULT_REACTION_ACTIVE:
        return 0x0000
    if target is State.SWITCH_ON_DISABLED:
        return CW_DISABLE_VOLTAGE
    if target is State.READY_TO_SWITCH_ON:
        return CW_SHUTDOWN
    if target is not State.OPERATION_ENABLED:
        raise ValueError(f"unsupported target state {target}")
    if state in (State.SWITCH_ON_DISABLED, State.NOT_READY_TO_SWITCH_ON, State.QUICK_STOP_ACTIVE):
        return CW_SHUTDOWN
    if state is State.READY_TO_SWITCH_ON:
        return CW_SWITCH_ON
    return CW_ENABLE_OPERATION
