"""One guarded command runner for the front ends (console, serial server) on top of a `Host`.

  Session(host, replies: Replies, name)
    .run_line(text, line_no, flush=False) -> bool    one line of G-code or a host command; True if it ran
    .flush() -> bool                                 run what the look-ahead holds
    .stop(reason)                                    ESTOP/M112 taken from the prompt or the wire

What happens to the machine after an error is decided here, once; what is said about it is the front end's
(`Replies`: the console prints `error: …`, the serial server speaks Marlin's `echo:` for a refusal and
`!!` / `Error:Printer halted` once for a halt):
- QUIT (`commands.QuitRequested`): `replies.quit()`;
- a stop request (StopRequested): the coordinated stop, the recovery text, `replies.stopped(reason)`;
- a drive or heater fault: the coordinated stop (again: it also covers flush and hold), `replies.fault(e)`;
- any other CdprError: `replies.refused(e)`; the line changed nothing on the machine;
- anything else is a bug: logged with its traceback, `replies.internal(e)`, and the session goes on.
After a refusal or a bug, when a call into the planner raised (`GCodeInterpreter.motion_failed`: its
look-ahead, or the stream it feeds), the queued motion is forgotten and the planner restarts at the pose
the platform was streamed to (`Host.reset_motion`). Errors raised before a line reached the planner leave
the moves queued by earlier lines alone.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

from cdpr_printer.errors import CdprError, DriveFault
from cdpr_printer.host import commands
from cdpr_printer.host.heaters import HeaterFault
from cdpr_printer.host.host import Host, StopRequested
from cdpr_printer.host.runlog import LOG


class Replies(Protocol):
    """What a front end says after a command that did not simply succeed."""

    def quit(self) -> None:
        """QUIT was given."""

    def stopped(self, reason: str) -> None:
        """The coordinated stop has been made (its recovery text went through `Host.respond`)."""

    def fault(self, error: CdprError) -> None:
        """A drive or heater fault stopped the machine."""

    def refused(self, error: CdprError) -> None:
        """The command was refused; the machine is as it was (or at its streamed pose, motion reset)."""

    def internal(self, error: Exception) -> None:
        """A bug: the traceback is in the run log."""


class Session:
    """The guarded runner of one front end; see the module docstring."""

    def __init__(self, host: Host, replies: Replies, name: str):
        self.host = host
        self.replies = replies
        self.name = name

    def run_line(self, text: str, line_no: int, flush: bool = False) -> bool:
        """Run one line; with flush, also its motion to the end (the console waits for every line)."""
        def action() -> None:
            self.host.run_line(text, line_no)
            if flush:
                self.host.flush()

        return self.guarded(action, text)

    def flush(self) -> bool:
        return self.guarded(self.host.flush, "flush")

    def stop(self, reason: str) -> None:
        """The coordinated stop for an ESTOP or M112, unless the stream has stopped on it already."""
        host = self.host
        if host.bus is not None and host.bus.stopped:
            return
        commands.emergency_stop(host, reason)
        self.replies.stopped(reason)

    def guarded(self, action: Callable[[], None], what: str) -> bool:
        """Run action; True if it ran to the end. See the module docstring for what an error does."""
        host = self.host
        try:
            action()
            return True
        except commands.QuitRequested:
            self.replies.quit()
        except StopRequested as e:
            reason = str(e) or "stop requested"
            commands.emergency_stop(host, reason)
            self.replies.stopped(reason)
        except (DriveFault, HeaterFault) as e:
            host.coordinated_stop(str(e))
            self.replies.fault(e)
        except CdprError as e:
            self.replies.refused(e)
            self._after_error()
        except Exception as e:  # a bug must not take the front end (and the machine's state) with it
            LOG.exception("%s: %s", self.name, what)
            self.replies.internal(e)
            self._after_error()
        return False

    def _after_error(self) -> None:
        """Forget the queued motion of a line the planner refused; stay where the platform is."""
        host = self.host
        if not host.gcode.motion_failed:
            return
        if host.bus is not None and not host.bus.stopped and host.pose is not None:
            try:
                host.reset_motion()
            except CdprError as e:
                self.replies.refused(e)
