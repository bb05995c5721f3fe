"""The CiA 402 power drive system state machine, written out for the tests from the standard (CiA 402-2 /
IEC 61800-7-201: the state coding of the statusword, the command coding of the controlword, transitions 0-16).

Nothing here comes from the product (``drivers.cia402_states``): the fake drives of the driver tests step this
state machine, and ``test_units_states.py`` holds the product's ``next_state`` / ``command_of`` against it for
every state and every controlword.

States are the standard's names (plain strings: ``drivers.cia402_states.State(name)`` is the product's).
"""
from __future__ import annotations

NOT_READY = "NOT READY TO SWITCH ON"
SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
READY = "READY TO SWITCH ON"
SWITCHED_ON = "SWITCHED ON"
OPERATION_ENABLED = "OPERATION ENABLED"
QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
FAULT = "FAULT"
STATES = (NOT_READY, SWITCH_ON_DISABLED, READY, SWITCHED_ON, OPERATION_ENABLED, QUICK_STOP_ACTIVE,
          FAULT_REACTION_ACTIVE, FAULT)

#: statusword state coding, bits 15..0 ("x": not part of the coding); CiA 402-2 table "state coding"
SW_CODING = {
    NOT_READY: "xxxxxxxxx0xx0000",
    SWITCH_ON_DISABLED: "xxxxxxxxx1xx0000",
    READY: "xxxxxxxxx01x0001",
    SWITCHED_ON: "xxxxxxxxx01x0011",
    OPERATION_ENABLED: "xxxxxxxxx01x0111",
    QUICK_STOP_ACTIVE: "xxxxxxxxx00x0111",
    FAULT_REACTION_ACTIVE: "xxxxxxxxx0xx1111",
    FAULT: "xxxxxxxxx0xx1000",
}
#: statusword bit 4 "voltage enabled" (high voltage applied to the drive) and bit 9 "remote"
SW_VOLTAGE_ENABLED = 1 << 4
SW_REMOTE = 1 << 9
#: the states in which the power stage has its voltage (bit 4 set)
VOLTAGE_ON = (READY, SWITCHED_ON, OPERATION_ENABLED, QUICK_STOP_ACTIVE, FAULT_REACTION_ACTIVE)


def pattern_matches(word: int, pattern: str) -> bool:
    """``word`` (16 bits) against a coding pattern of 16 characters, bit 15 first."""
    return all(c == "x" or int(c) == (word >> (15 - i)) & 1 for i, c in enumerate(pattern))


def statusword(state: str, extra: int = 0) -> int:
    """A statusword showing ``state``: its coding's 1 bits, bit 4 when the voltage is on, and ``extra``."""
    pattern = SW_CODING[state]
    word = sum(1 << (15 - i) for i, c in enumerate(pattern) if c == "1")
    if state in VOLTAGE_ON:
        word |= SW_VOLTAGE_ENABLED
    return word | extra


def state_shown(word: int) -> str | None:
    """The state a statusword shows (None: it matches no coding)."""
    found = [s for s, p in SW_CODING.items() if pattern_matches(word, p)]
    assert len(found) <= 1, hex(word)
    return found[0] if found else None


# controlword command coding, CiA 402-2 table "command coding": bits 7 (fault reset), 3 (enable operation),
# 2 (quick stop, active low), 1 (enable voltage), 0 (switch on); "x": not part of the coding.  Two codes serve
# two commands each: 0 0111 is "switch on" (READY TO SWITCH ON) and "disable operation" (OPERATION ENABLED);
# 0 1111 is "switch on + enable operation" (READY TO SWITCH ON: transitions 3 + 4, the second automatic) and
# "enable operation".  Fault reset is the rising edge of bit 7, whatever the other bits.
SHUTDOWN = "shutdown"
SWITCH_ON = "switch on / disable operation"
ENABLE = "switch on + enable operation / enable operation"
DISABLE_VOLTAGE = "disable voltage"
QUICK_STOP = "quick stop"
FAULT_RESET = "fault reset"
CW_CODING = {                       # bits 7 3 2 1 0
    SHUTDOWN: "0x110",
    SWITCH_ON: "00111",
    ENABLE: "01111",
    DISABLE_VOLTAGE: "0xx0x",
    QUICK_STOP: "0x01x",
}
_CW_BITS = (7, 3, 2, 1, 0)


def command(cw: int, previous: int) -> str | None:
    """The command a controlword gives after ``previous`` (None: no command of the table, e.g. bit 7 held)."""
    if cw & 0x80 and not previous & 0x80:
        return FAULT_RESET
    found = [name for name, code in CW_CODING.items()
             if all(c == "x" or int(c) == (cw >> b) & 1 for c, b in zip(code, _CW_BITS))]
    assert len(found) <= 1, hex(cw)
    return found[0] if found else None


#: the transitions a command makes (CiA 402-2 figure "state machine" and its table; numbers in the comments);
#: a command not listed for a state leaves the drive where it is
TRANSITIONS: dict[str, dict[str, str]] = {
    SWITCH_ON_DISABLED: {SHUTDOWN: READY},                                   # 2
    READY: {SWITCH_ON: SWITCHED_ON,                                          # 3
            ENABLE: OPERATION_ENABLED,                                       # 3, then 4 at once
            DISABLE_VOLTAGE: SWITCH_ON_DISABLED,                             # 7
            QUICK_STOP: SWITCH_ON_DISABLED},                                 # 7
    SWITCHED_ON: {ENABLE: OPERATION_ENABLED,                                 # 4
                  SHUTDOWN: READY,                                           # 6
                  DISABLE_VOLTAGE: SWITCH_ON_DISABLED,                       # 10
                  QUICK_STOP: SWITCH_ON_DISABLED},                           # 10
    OPERATION_ENABLED: {SWITCH_ON: SWITCHED_ON,                              # 5 (disable operation)
                        SHUTDOWN: READY,                                     # 8
                        DISABLE_VOLTAGE: SWITCH_ON_DISABLED,                 # 9
                        QUICK_STOP: QUICK_STOP_ACTIVE},                      # 11
    FAULT: {FAULT_RESET: SWITCH_ON_DISABLED},                                # 15
}

#: quick stop option codes (0x605A) after which QUICK STOP ACTIVE ends by itself in SWITCH ON DISABLED once the
#: drive has stopped (transition 12; 0 "disable drive function": at once); with 5-8 it stays there, and
#: "enable operation" may resume (16)
QS_LEAVES = (0, 1, 2, 3)
QS_STAYS = (5, 6, 7, 8)


def next_state(state: str, cw: int, previous: int, *, quick_stop_option: int = 2, stopped: bool = True) -> str:
    """The drive's state after it took controlword ``cw`` (the one before: ``previous``).

    Automatic transitions: 1 (NOT READY TO SWITCH ON: initialised), 14 (FAULT REACTION ACTIVE: the reaction
    done), 12 for quick stop option codes 1-3 once the drive has ``stopped``.  In QUICK STOP ACTIVE "disable
    voltage" is 12 for every option code and "enable operation" is 16 for the codes 5-8 only.
    """
    if state == NOT_READY:
        return SWITCH_ON_DISABLED                                            # 1
    if state == FAULT_REACTION_ACTIVE:
        return FAULT                                                         # 14
    cmd = command(cw, previous)
    if state == QUICK_STOP_ACTIVE:
        if cmd == DISABLE_VOLTAGE:
            return SWITCH_ON_DISABLED                                        # 12
        if quick_stop_option in QS_LEAVES:
            return SWITCH_ON_DISABLED if stopped else QUICK_STOP_ACTIVE      # 12 when stopped; never 16
        if quick_stop_option in QS_STAYS and cmd == ENABLE:
            return OPERATION_ENABLED                                         # 16
        return QUICK_STOP_ACTIVE
    return TRANSITIONS.get(state, {}).get(cmd, state) if cmd is not None else state
