"""host.session: the one guarded runner of console and serve, against a stand-in host."""

from __future__ import annotations

import types

import pytest

from cdpr_printer.errors import DriveFault, GCodeError, GCodeErrorKind
from cdpr_printer.host.commands import QuitRequested
from cdpr_printer.host.host import StopRequested
from cdpr_printer.host.session import Session


class Replies:
    def __init__(self):
        self.said: list[tuple] = []

    def quit(self):
        self.said.append(("quit",))

    def stopped(self, reason):
        self.said.append(("stopped", reason))

    def fault(self, error):
        self.said.append(("fault", str(error)))

    def refused(self, error):
        self.said.append(("refused", str(error)))

    def internal(self, error):
        self.said.append(("internal", type(error).__name__))


class StandInHost:
    """Runs `raises` (an exception or None) for every line; counts what the session does to the machine."""

    def __init__(self, raises=None, planner_fails=False, bus_stopped=False):
        self.raises = raises
        self.planner_fails = planner_fails
        self.gcode = types.SimpleNamespace(motion_failed=False)
        self.bus = types.SimpleNamespace(stopped=bus_stopped)
        self.pose = [0.0] * 6
        self.calls: list[str] = []

    def run_line(self, text, line_no):
        self.calls.append(f"run {text}")
        if self.planner_fails:
            self.gcode.motion_failed = True
        if self.raises is not None:
            raise self.raises

    def flush(self):
        self.calls.append("flush")

    def reset_motion(self):
        self.calls.append("reset_motion")
        self.gcode.motion_failed = False

    def coordinated_stop(self, reason):
        self.calls.append(f"coordinated_stop {reason}")

    def respond(self, message):
        self.calls.append(f"respond {message.split(':')[0]}")


def run(host, flush=False):
    replies = Replies()
    ok = Session(host, replies, "test").run_line("G1 X1", 1, flush=flush)
    return ok, replies.said


def test_a_line_that_runs_is_flushed_when_asked_and_nothing_is_said():
    host = StandInHost()
    assert run(host, flush=True) == (True, [])
    assert host.calls == ["run G1 X1", "flush"]


def test_a_refusal_before_the_planner_keeps_the_queued_motion():
    host = StandInHost(GCodeError("unknown command M999", 1, kind=GCodeErrorKind.UNKNOWN_COMMAND))
    assert run(host) == (False, [("refused", "line 1: unknown command M999")])
    assert "reset_motion" not in host.calls


def test_a_refusal_by_the_planner_resets_the_motion_to_the_streamed_pose():
    host = StandInHost(GCodeError("pose not feasible", 1), planner_fails=True)
    ok, said = run(host)
    assert not ok and said == [("refused", "line 1: pose not feasible")]
    assert host.calls == ["run G1 X1", "reset_motion"]


def test_on_stopped_drives_the_motion_is_not_reset_until_enable():
    host = StandInHost(GCodeError("pose not feasible", 1), planner_fails=True, bus_stopped=True)
    run(host)
    assert "reset_motion" not in host.calls and host.gcode.motion_failed


@pytest.mark.parametrize("error, said, stop", [
    (DriveFault("node 3: following error"), ("fault", "node 3: following error"), "node 3: following error"),
    (StopRequested("ESTOP"), ("stopped", "ESTOP"), "ESTOP"),
])
def test_a_fault_or_a_stop_request_ends_in_the_coordinated_stop(error, said, stop):
    host = StandInHost(error)
    ok, replies = run(host)
    assert not ok and replies == [said]
    assert f"coordinated_stop {stop}" in host.calls


def test_quit_and_a_bug_are_said_and_the_session_goes_on():
    assert run(StandInHost(QuitRequested())) == (False, [("quit",)])
    host = StandInHost(ZeroDivisionError("bug"))
    assert run(host) == (False, [("internal", "ZeroDivisionError")])
    host.raises = None
    assert run(host) == (True, [])


def test_stop_acts_once_the_drives_have_not_stopped_already():
    host = StandInHost(bus_stopped=True)
    replies = Replies()
    Session(host, replies, "test").stop("M112")
    assert host.calls == [] and replies.said == []
    host.bus.stopped = False
    Session(host, replies, "test").stop("M112")
    assert replies.said == [("stopped", "M112")] and "coordinated_stop M112" in host.calls
