"""The G-code interpreter: the dispatcher with this printer's commands, as Klipper puts gcode.py, gcode_move,
firmware_retraction and the toolhead's limit commands together.

  GCodeInterpreter(planner: MotionQueue, volume, platform, extruder, hooks: HostHooks | None = None,
                   source=None, arc_tolerance_m=None, on_box_violation=None, on_refusal=None, run_across=False)
  GCodeInterpreter.of(machine, planner, hooks, ...)   the same with a Machine's volume, platform and extruder
    .execute(line) / .run(lines, finish)     see `dispatch.GCodeDispatch`, with register, help_lines, error,
                                             number, planner and motion_failed; run(read_file(path)) reads
                                             the file's plain G0/G1 lines straight into `GCodeMove.plain_move`
    .state: GCodeState, .e_m (m), .retraction: Retraction, .park_tip (6,)   the modal state
    .save() / .restore(saved)                the modal state, E and the retraction: a refused line
                                             leaves them as they were (`dispatch.GCodeDispatch.execute`)

Where each command lives: `move` (G0-G4, G17-G21, G28, G90-G92, M82, M83, M114, M220, M221, M400),
`retraction` (G10, G11, M207, M208, SET_RETRACTION, GET_RETRACTION), `peripherals` (heaters, fan, display,
M112, T<n>), `limits` (M203-M205, SET_VELOCITY_LIMIT); here: HELP and M110. volume, platform, extruder come
from config.machine; source names the file in errors. Heaters, fans, motors and the display belong to the
host (`hooks.HostHooks`; `hooks.NullHooks` does nothing, `hooks.RecordingHooks` records the calls).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np

from cdpr_printer.errors import GCodeError
from cdpr_printer.gcode.dispatch import GCodeDispatch
from cdpr_printer.gcode.extrusion import ExtrusionRules, Refusal
from cdpr_printer.gcode.hooks import FollowedHeaters, HostHooks, MotionQueue, NullHooks, RecordingHooks
from cdpr_printer.gcode.limits import VelocityLimits
from cdpr_printer.gcode.move import GCodeMove, GCodeState
from cdpr_printer.gcode.parser import (
    MARKER_PREFIXES,
    PLAIN_LINE,
    PLAIN_MOVE,
    GCodeFile,
    GCodeLine,
    parse_line,
    parse_lines,
    plain_text,
)
from cdpr_printer.gcode.peripherals import Peripherals
from cdpr_printer.gcode.retraction import FirmwareRetraction, Retraction

RUN_LINES = 4096  # plain lines gathered across commuting lines at most (the memory of a run stays small)

# the hooks are part of what a caller needs to build an interpreter
__all__ = ["FollowedHeaters", "GCodeInterpreter", "GCodeState", "HostHooks", "NullHooks", "RecordingHooks", "Refusal",
           "Retraction"]


class GCodeInterpreter(GCodeDispatch):
    """Runs parsed G-code lines against a planner and the host hooks; see the module docstring."""

    @classmethod
    def of(cls, machine, planner: MotionQueue, hooks: HostHooks | None = None, **options) -> GCodeInterpreter:
        """The interpreter of a `Machine` (config/machine.py): its box, platform and extruder."""
        return cls(planner, machine.volume, machine.platform, machine.extruder, hooks, **options)

    def __init__(self, planner: MotionQueue, volume, platform, extruder, hooks: HostHooks | None = None,
                 source: str | None = None, arc_tolerance_m: float | None = None,
                 on_box_violation: Callable[[int, np.ndarray, str], None] | None = None,
                 on_refusal: Callable[[int, Refusal], None] | None = None, run_across: bool = False):
        """on_box_violation(line_no, tip_m (3,), message): called instead of raising for a target outside the
        printing box, which is then planned anyway (the pre-flight check reports every violation);
        on_refusal(line_no, refusal) the same for a line the extruder's rules refuse (gcode/extrusion.py).
        run_across: let a file's runs of plain lines go on across the lines that commute with their moves (see
        `_run_text`), for a caller that reads the layer and the feature only at the end (the pre-flight check):
        while a run is queued they still hold the values of before it, which a print's progress would show."""
        super().__init__(planner, hooks, source)
        self.run_across = run_across
        tolerance = arc_tolerance_m if arc_tolerance_m is not None else planner.motion.arc_tolerance_m
        self.move = GCodeMove(self, volume, platform, tolerance, on_box_violation, ExtrusionRules(extruder),
                              on_refusal)
        self.firmware_retraction = FirmwareRetraction(self, self.move, extruder)
        Peripherals(self)
        VelocityLimits(self)
        self.register("M110", self._m110, "Set the host line number (accepted, nothing to do)")
        self.register("HELP", self._help, "List the commands with their help text")

    def run(self, lines: Iterable[GCodeLine], finish: bool = True) -> None:
        """`GCodeDispatch.run`; a `GCodeFile` (parser.read_file) is read as text (`_run_text`)."""
        if isinstance(lines, GCodeFile):
            self._run_text(lines)
            lines = ()
        super().run(lines, finish)

    def _run_text(self, file: GCodeFile) -> None:
        """The lines of a file as `run(parse_lines(...))` runs them, but a line of the one shape slicers write
        for nearly every move, `G1 X1.5 Y-2 E.03 ; comment` (G0 or G1, words X Y Z E F each at most once,
        numbers float() reads, no marker in the comment), goes to `GCodeMove.plain_move` without a GCodeLine;
        every other line, errors included, is parse_line's and `execute`'s (tests/test_parser_fast_path.py
        runs random files both ways); the commonest of those lines, words in the order slicers write them
        (`parser.PLAIN_MOVE`), are read by one regular expression match. With a planner that takes runs of
        moves (`Planner.add_moves`), the plain lines are gathered and run at once by `GCodeMove.plain_moves` (in
        numpy, runs of `move.PlainRun` to the planner) before any other line runs; with run_across, but for the
        lines that change nothing the moves read (`GCodeMove.commutes`: the layer markers and G92 E0 between a
        sliced file's layers), which run after the moves as they would have in their place, and the run goes on
        (up to RUN_LINES lines)."""
        source = file.source
        raws = file.raw_lines()
        line_no = file.first_line - 1
        offset = file.first_offset
        execute = self.execute
        plain = self.move.plain_move
        fast = PLAIN_LINE.fullmatch
        move_line = PLAIN_MOVE.fullmatch
        words_of = plain_text
        markers = MARKER_PREFIXES
        batches = self.batches_moves
        rows: list[tuple] = []  # the plain lines waiting for `GCodeMove.plain_moves` (with a run only)
        between: list[tuple] = []  # the lines among them that commute with their moves: (row index, GCodeLine)
        batch = self.move.plain_rows
        commutes = self.move.commutes
        across = self.run_across
        for raw in raws:  # the first line: parse_lines skips a byte-order mark there
            line_no += 1
            here = offset
            offset += len(raw)
            for line in parse_lines((raw,), source, line_no, here):
                execute(line)
            break
        for raw in raws:
            line_no += 1
            here = offset
            offset += len(raw)
            row = None
            m = move_line(raw)  # most lines of a print: one match for what the steps below find
            if m is not None:
                c, z, x, y, z2, e, f = m.groups()
                if z2 is None or z is None:
                    row = (c, line_no, here, None if x is None else float(x), None if y is None else float(y),
                           None if z is None and z2 is None else float(z2 if z is None else z),
                           None if e is None else float(e), None if f is None else float(f))
            s = words_of(raw, markers) if row is None else None
            if s is not None:
                if not s:
                    continue
                if fast(s):
                    tokens = s.split()
                    c = tokens[0]
                    if c == "G1" or c == "G0":
                        X = Y = Z = E = F = None
                        words = True
                        try:
                            for t in tokens[1:]:
                                k = t[0]
                                if k == "X" and X is None:
                                    X = float(t[1:])
                                elif k == "Y" and Y is None:
                                    Y = float(t[1:])
                                elif k == "Z" and Z is None:
                                    Z = float(t[1:])
                                elif k == "E" and E is None:
                                    E = float(t[1:])
                                elif k == "F" and F is None:
                                    F = float(t[1:])
                                else:
                                    words = False
                                    break
                        except ValueError:
                            words = False
                        if words:
                            row = (c, line_no, here, X, Y, Z, E, F)
            if row is not None:  # a plain G0/G1, read either way
                if not batches:
                    self.lines = line_no
                    plain(*row)
                else:
                    rows.append(row)
                continue
            try:
                line = parse_line(raw, line_no, here, source)
            except GCodeError:
                if rows:
                    batch(rows, between)  # the moves before a line that cannot be read are queued first
                raise
            if line is None:
                continue
            if rows:
                if across and len(rows) < RUN_LINES and commutes(line):
                    between.append((len(rows), line))  # run after the run's moves (`GCodeMove.plain_rows`)
                    continue
                batch(rows, between)
                rows = []
                between = []
            execute(line)
        if rows:
            batch(rows, between)

    @property
    def state(self) -> GCodeState:
        return self.move.state

    @property
    def e_m(self) -> float:
        """The machine filament position (m): what the extruder has fed, retraction included."""
        return self.move.e_m

    @e_m.setter
    def e_m(self, value: float) -> None:
        self.move.e_m = value

    @property
    def retraction(self) -> Retraction:
        return self.firmware_retraction.settings

    @property
    def park_tip(self) -> np.ndarray:
        return self.move.park_tip

    def save(self) -> tuple:
        rt = self.firmware_retraction.settings
        return self.move.save(), (rt.length_m, rt.speed_m_s, rt.unretract_extra_m, rt.unretract_speed_m_s,
                                  rt.retracted)

    def restore(self, saved: tuple) -> None:
        move, retraction = saved
        self.move.restore(move)
        rt = self.firmware_retraction.settings
        rt.length_m, rt.speed_m_s, rt.unretract_extra_m, rt.unretract_speed_m_s, rt.retracted = retraction

    def _marker(self, line: GCodeLine) -> None:
        st = self.move.state
        if line.marker == "LAYER":
            st.layers += 1
            st.layer = line.marker_value or str(st.layers)
        else:
            st.feature = line.marker_value

    def _m110(self, line: GCodeLine) -> None:
        """The line number is the framing's (the serial front end's LineFramer); a file has none to set."""

    def _help(self, line: GCodeLine) -> None:
        for text in self.help_lines():
            self.hooks.respond(text)
