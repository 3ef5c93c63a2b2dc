"""Error types a caller can catch; each message names what a person needs to act on it.

Control flow reads the typed fields (`GCodeError.kind`, `.command`, `.line_no`), never the message text.
"""

import enum


class CdprError(Exception):
    """Base of every error cdpr-printer raises on purpose."""


class ConfigError(CdprError):
    """machine.cfg (or another input file) is wrong: the message names file, line, key path and value."""


class GCodeErrorKind(enum.Enum):
    """Why a G-code line was refused."""

    SYNTAX = "syntax"  # the parser cannot read the line
    CHECKSUM = "checksum"  # the `N… *checksum` framing is wrong
    UNKNOWN_COMMAND = "unknown command"  # no such command (`command` names it)
    BAD_PARAMETER = "bad parameter"  # a parameter is missing, not a number or out of range
    OUTSIDE_BOX = "outside box"  # a target leaves the printing box
    NO_SUCH_TOOL = "no such tool"  # T<n> other than T0
    EMERGENCY_STOP = "emergency stop"  # M112
    REFUSED = "refused"  # anything else: the planner's look-ahead, the stream, a host command


class GCodeError(CdprError):
    """A G-code line cannot be run: the message names the source, the line number and the word.

    reason: the message without the location; command: the command word ("G1", "M999") or None when
    the line could not be read that far; kind: a `GCodeErrorKind`.
    """

    def __init__(self, message: str, line_no: int | None = None, source: str | None = None, *,
                 command: str | None = None, kind: GCodeErrorKind = GCodeErrorKind.REFUSED):
        where = ""
        if source is not None and line_no is not None:
            where = f"{source}:{line_no}: "
        elif line_no is not None:
            where = f"line {line_no}: "
        super().__init__(where + message)
        self.line_no = line_no
        self.source = source
        self.reason = message
        self.command = command
        self.kind = kind


class WorkspaceError(CdprError):
    """A pose is outside the feasible workspace: the message names the pose and the limiting cables."""

    def __init__(self, message: str, pose=None, cables: tuple[int, ...] = (), index: int | None = None):
        super().__init__(message)
        self.pose = pose
        self.cables = tuple(cables)
        self.index = index


class DriveFault(CdprError):
    """A drive or the bus failed: the message names the node, what happened and when."""

    def __init__(self, message: str, node: int | None = None, cycle: int | None = None,
                 time_s: float | None = None, code: int | None = None):
        super().__init__(message)
        self.node = node
        self.cycle = cycle
        self.time_s = time_s
        self.code = code


class CalibrationError(CdprError):
    """Measurements cannot give a trustworthy fit (too few, degenerate or not finite)."""
