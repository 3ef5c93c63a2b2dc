"""The CiA-402 drive state machine: states, controlword commands and statusword decoding.

Pure functions shared by the master (`bus/master.py`, `bus/supervision.py`), which decodes statuswords
and picks the next controlword on the way to OPERATION ENABLED, and the simulated drive (`sim/drives.py`),
which applies controlwords to its state and encodes its statusword. Names follow CiA 402-2 (Figure "state machine").

    state_from_statusword(sw: int) -> State | None   (None: a reserved coding)
    statusword_for(state: State, extra: int = 0) -> int
    command_from_controlword(cw: int, previous_cw: int) -> Command | None
    next_state(state: State, command: Command | None, quick_stop_option: int = 6) -> State
    controlword_towards_enabled(state: State, fault_reset: bool) -> int
"""

from __future__ import annotations

from enum import Enum, IntEnum


class State(Enum):
    NOT_READY_TO_SWITCH_ON = "NOT READY TO SWITCH ON"
    SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
    READY_TO_SWITCH_ON = "READY TO SWITCH ON"
    SWITCHED_ON = "SWITCHED ON"
    OPERATION_ENABLED = "OPERATION ENABLED"
    QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
    FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
    FAULT = "FAULT"


class Command(Enum):
    SHUTDOWN = "shutdown"
    SWITCH_ON = "switch on"
    DISABLE_VOLTAGE = "disable voltage"
    QUICK_STOP = "quick stop"
    DISABLE_OPERATION = "disable operation"
    ENABLE_OPERATION = "enable operation"
    FAULT_RESET = "fault reset"


class Controlword(IntEnum):
    """Controlword values for each command (bits 0..3 and 7 of 0x6040)."""

    SHUTDOWN = 0x0006
    SWITCH_ON = 0x0007
    DISABLE_VOLTAGE = 0x0000
    QUICK_STOP = 0x0002
    DISABLE_OPERATION = 0x0007  # the same word as SWITCH ON (CiA 402): from OPERATION ENABLED it disables
    ENABLE_OPERATION = 0x000F
    FAULT_RESET = 0x0080


# statusword bits (0x6041)
SW_READY_TO_SWITCH_ON = 1 << 0
SW_SWITCHED_ON = 1 << 1
SW_OPERATION_ENABLED = 1 << 2
SW_FAULT = 1 << 3
SW_VOLTAGE_ENABLED = 1 << 4
SW_QUICK_STOP = 1 << 5  # 0 = quick stop active
SW_SWITCH_ON_DISABLED = 1 << 6
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11
SW_CSP_FOLLOWING = 1 << 12  # CSP: drive follows the target position
SW_FOLLOWING_ERROR = 1 << 13  # CSP: following error

# (mask, value, state) in the order of CiA 402 Table "state coding"
_STATE_CODING = (
    (0x4F, 0x00, State.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, State.SWITCH_ON_DISABLED),
    (0x6F, 0x21, State.READY_TO_SWITCH_ON),
    (0x6F, 0x23, State.SWITCHED_ON),
    (0x6F, 0x27, State.OPERATION_ENABLED),
    (0x6F, 0x07, State.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, State.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, State.FAULT),
)

_STATE_BITS = {
    State.NOT_READY_TO_SWITCH_ON: 0x00,
    State.SWITCH_ON_DISABLED: 0x40,
    State.READY_TO_SWITCH_ON: 0x21,
    State.SWITCHED_ON: 0x23,
    State.OPERATION_ENABLED: 0x27,
    State.QUICK_STOP_ACTIVE: 0x07,
    State.FAULT_REACTION_ACTIVE: 0x0F,
    State.FAULT: 0x08,
}

def state_from_statusword(sw: int) -> State | None:
    """The CiA-402 state coded in statusword bits 0-3, 5 and 6; None for a reserved coding."""
    for mask, value, state in _STATE_CODING:
        if sw & mask == value:
            return state
    return None


def statusword_for(state: State, extra: int = 0) -> int:
    """The statusword of `state`: voltage-enabled (bit 4) in the powered states, `extra` bits or-ed in."""
    sw = _STATE_BITS[state]
    if state in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED,
                 State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE):
        sw |= SW_VOLTAGE_ENABLED
    return sw | extra


def command_from_controlword(cw: int, previous_cw: int = 0) -> Command | None:
    """Decode a controlword (CiA 402 Table "device control commands"); fault reset needs a rising bit 7."""
    if cw & 0x80 and not previous_cw & 0x80:
        return Command.FAULT_RESET
    if cw & 0x80:
        return None  # bit 7 held high: no new command until it falls
    if not cw & 0x02:
        return Command.DISABLE_VOLTAGE
    if cw & 0x06 == 0x02:
        return Command.QUICK_STOP
    if cw & 0x07 == 0x06:
        return Command.SHUTDOWN
    if cw & 0x0F == 0x07:
        return Command.SWITCH_ON  # also "disable operation" from OPERATION ENABLED
    if cw & 0x0F == 0x0F:
        return Command.ENABLE_OPERATION
    return None


def next_state(state: State, command: Command | None, quick_stop_option: int = 6) -> State:
    """The state after `command` (transitions 1-16 of the CiA-402 state machine).

    quick_stop_option: 0x605A; 1-3 leave QUICK STOP ACTIVE for SWITCH ON DISABLED once stopped (handled by
    the drive when motion ends), 5-8 stay there until enabled again (transition 16). A fault is not a
    command: the drive enters FAULT REACTION ACTIVE itself (transition 13).
    """
    s = State
    c = Command
    if state is s.NOT_READY_TO_SWITCH_ON:
        return s.SWITCH_ON_DISABLED  # 1: automatic after self-test
    if state is s.FAULT_REACTION_ACTIVE:
        return s.FAULT  # 14: automatic when the reaction is done
    if command is None:
        return state
    if state is s.FAULT:
        return s.SWITCH_ON_DISABLED if command is c.FAULT_RESET else state  # 15
    if state is s.SWITCH_ON_DISABLED:
        return s.READY_TO_SWITCH_ON if command is c.SHUTDOWN else state  # 2
    if state is s.READY_TO_SWITCH_ON:
        if command in (c.SWITCH_ON, c.ENABLE_OPERATION):
            return s.SWITCHED_ON  # 3
        if command in (c.DISABLE_VOLTAGE, c.QUICK_STOP):
            return s.SWITCH_ON_DISABLED  # 7
        return state
    if state is s.SWITCHED_ON:
        if command is c.ENABLE_OPERATION:
            return s.OPERATION_ENABLED  # 4
        if command is c.SHUTDOWN:
            return s.READY_TO_SWITCH_ON  # 6
        if command in (c.DISABLE_VOLTAGE, c.QUICK_STOP):
            return s.SWITCH_ON_DISABLED  # 10
        return state
    if state is s.OPERATION_ENABLED:
        if command is c.SWITCH_ON:
            return s.SWITCHED_ON  # 5 (disable operation)
        if command is c.SHUTDOWN:
            return s.READY_TO_SWITCH_ON  # 8
        if command is c.DISABLE_VOLTAGE:
            return s.SWITCH_ON_DISABLED  # 9
        if command is c.QUICK_STOP:
            return s.QUICK_STOP_ACTIVE  # 11
        return state
    if state is s.QUICK_STOP_ACTIVE:
        if command is c.DISABLE_VOLTAGE:
            return s.SWITCH_ON_DISABLED  # 12
        if command is c.ENABLE_OPERATION and 5 <= quick_stop_option <= 8:
            return s.OPERATION_ENABLED  # 16
        return state
    return state


def controlword_towards_enabled(state: State | None, fault_reset: bool) -> int:
    """The controlword that moves a drive one step towards OPERATION ENABLED (master side).

    From FAULT this is FAULT_RESET when `fault_reset` is allowed (the caller must have sent a controlword
    without bit 7 first, for the rising edge), else DISABLE_VOLTAGE, which leaves the fault standing.
    """
    s = State
    if state is s.FAULT or state is s.FAULT_REACTION_ACTIVE:
        return Controlword.FAULT_RESET if fault_reset and state is s.FAULT else Controlword.DISABLE_VOLTAGE
    if state in (s.NOT_READY_TO_SWITCH_ON, s.SWITCH_ON_DISABLED, None):
        return Controlword.SHUTDOWN
    if state is s.READY_TO_SWITCH_ON:
        return Controlword.SWITCH_ON
    if state is s.QUICK_STOP_ACTIVE:
        return Controlword.ENABLE_OPERATION
    return Controlword.ENABLE_OPERATION  # SWITCHED_ON and OPERATION_ENABLED
