"""The CiA-402 state machine shared by master and simulated drive."""

import pytest

from cdpr_printer.bus import cia402
from cdpr_printer.bus.cia402 import Command, Controlword, State


@pytest.mark.parametrize("state", list(State))
def test_statusword_of_each_state_decodes_back_to_it(state):
    assert cia402.state_from_statusword(cia402.statusword_for(state)) is state
    # manufacturer and mode bits above bit 6 do not change the state
    assert cia402.state_from_statusword(cia402.statusword_for(state, 0xFF80)) is state


def test_standard_statusword_values():
    assert cia402.state_from_statusword(0x0237) is State.OPERATION_ENABLED
    assert cia402.state_from_statusword(0x0250) is State.SWITCH_ON_DISABLED
    assert cia402.state_from_statusword(0x0231) is State.READY_TO_SWITCH_ON
    assert cia402.state_from_statusword(0x0233) is State.SWITCHED_ON
    assert cia402.state_from_statusword(0x0217) is State.QUICK_STOP_ACTIVE
    assert cia402.state_from_statusword(0x0218) is State.FAULT
    assert cia402.state_from_statusword(0x021F) is State.FAULT_REACTION_ACTIVE
    assert cia402.state_from_statusword(0x0000) is State.NOT_READY_TO_SWITCH_ON


def test_controlword_commands_decode():
    assert cia402.command_from_controlword(0x06) is Command.SHUTDOWN
    assert cia402.command_from_controlword(0x07) is Command.SWITCH_ON
    assert cia402.command_from_controlword(0x0F) is Command.ENABLE_OPERATION
    assert cia402.command_from_controlword(0x02) is Command.QUICK_STOP
    assert cia402.command_from_controlword(0x00) is Command.DISABLE_VOLTAGE
    assert cia402.command_from_controlword(0x80, previous_cw=0x00) is Command.FAULT_RESET
    # bit 7 held high is no new fault reset
    assert cia402.command_from_controlword(0x80, previous_cw=0x80) is None


def test_master_walks_a_drive_to_operation_enabled_in_three_commands():
    state, steps = State.SWITCH_ON_DISABLED, 0
    while state is not State.OPERATION_ENABLED:
        cw = cia402.controlword_towards_enabled(state, fault_reset=False)
        state = cia402.next_state(state, cia402.command_from_controlword(cw))
        steps += 1
        assert steps < 10
    assert steps == 3


def test_fault_needs_a_rising_fault_reset_then_the_normal_path():
    state = cia402.next_state(State.FAULT_REACTION_ACTIVE, None)
    assert state is State.FAULT
    assert cia402.next_state(state, Command.ENABLE_OPERATION) is State.FAULT
    assert cia402.controlword_towards_enabled(state, fault_reset=False) == Controlword.DISABLE_VOLTAGE
    assert cia402.controlword_towards_enabled(state, fault_reset=True) == Controlword.FAULT_RESET
    assert cia402.next_state(state, Command.FAULT_RESET) is State.SWITCH_ON_DISABLED


def test_quick_stop_holds_and_may_be_left_only_with_option_5_to_8():
    qs = cia402.next_state(State.OPERATION_ENABLED, Command.QUICK_STOP)
    assert qs is State.QUICK_STOP_ACTIVE
    assert cia402.next_state(qs, Command.ENABLE_OPERATION, quick_stop_option=6) is State.OPERATION_ENABLED
    assert cia402.next_state(qs, Command.ENABLE_OPERATION, quick_stop_option=2) is State.QUICK_STOP_ACTIVE
    assert cia402.next_state(qs, Command.DISABLE_VOLTAGE) is State.SWITCH_ON_DISABLED


def test_disable_operation_and_shutdown_from_operation_enabled():
    assert cia402.next_state(State.OPERATION_ENABLED, Command.SWITCH_ON) is State.SWITCHED_ON
    assert cia402.next_state(State.OPERATION_ENABLED, Command.SHUTDOWN) is State.READY_TO_SWITCH_ON
    assert cia402.next_state(State.SWITCH_ON_DISABLED, Command.ENABLE_OPERATION) is State.SWITCH_ON_DISABLED


# -- against python-canopen's own CiA-402 tables (an independent reading of the standard) -------------------
def test_every_transition_of_canopens_state402_table_matches_next_state():
    from canopen.profiles.p402 import State402

    checked = 0
    for (before, after), cw in State402.TRANSITIONTABLE.items():
        if before == "START":
            continue  # power-on, not a state of ours
        command = cia402.command_from_controlword(cw, previous_cw=0)
        assert cia402.next_state(State(before), command) is State(after), (before, after, hex(cw))
        checked += 1
    assert checked == 15


def test_statusword_decoding_agrees_with_canopens_sw_mask_for_every_coding():
    from canopen.profiles.p402 import State402

    assert set(State402.SW_MASK) == {s.value for s in State}
    for sw in range(0x80):  # bits 0-6 carry the state; the others are checked above not to matter
        theirs = [name for name, (mask, value) in State402.SW_MASK.items() if sw & mask == value]
        ours = cia402.state_from_statusword(sw)
        assert ([ours.value] if ours else []) == theirs, hex(sw)
    for state in State:
        mask, value = State402.SW_MASK[state.value]
        assert cia402.statusword_for(state) & mask == value
