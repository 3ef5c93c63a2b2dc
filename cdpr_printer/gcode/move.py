"""The motion commands and the modal G-code state (Klipper's gcode_move): G0 G1 G2 G3 G4 G17-G19 G20 G21
G28 G90 G91 G92 M82 M83 M114 M220 M221 M400.

  GCodeState                      absolute/relative, units, feed, the M220/M221 factors, arc plane, position
  GCodeMove(gcode, volume, platform, arc_tolerance_m, on_box_violation, rules=None, on_refusal=None)
    .state, .e_m, .park_tip (6,)  the modal state, the machine filament position (m), the G28 pose's tip
    .tip(pos_mm, orient_deg)      the robot-frame tip (6,) m/rad of a G-code machine position
    .feed_filament(line, e_m, speed_m_s)   move E alone to e_m (firmware retraction)
    .plain_move(command, line_no, offset, X, Y, Z, E, F)   a G0/G1 of those words only, without a GCodeLine
    .plain_moves(commands, line_no, offset, words (5, N)) / .plain_rows(rows, between)   N consecutive
                                  plain_moves at once in numpy, the same bits, runs and reports (a file's plain
                                  lines), and the lines between them that `commutes` says may run after them
    .save() / .restore(saved)     the modal state and E, for a line that is refused (see dispatch.execute)

G-code millimetres, mm/min and degrees are converted to SI here, once: robot tip = volume.origin_m +
G-code XYZ; the printing box (`box.PrintingBox`) applies to the tip. Every line's targets are checked
before any of its moves is queued (an arc's chords all in the box, the extruder's `rules` of
gcode/extrusion.py over the whole line): a refused line queues nothing.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from cdpr_printer.errors import GCodeError, GCodeErrorKind
from cdpr_printer.gcode import arcs
from cdpr_printer.gcode.box import PrintingBox
from cdpr_printer.gcode.dispatch import GCodeDispatch
from cdpr_printer.gcode.extrusion import ExtrusionRules, Refusal
from cdpr_printer.gcode.parser import GCodeLine
from cdpr_printer.gcode.position import tip_from_gcode
from cdpr_printer.motion.trajectory import platform_to_tip
from cdpr_printer.units import DEG, MM

MOVE_HELP = "Move in a straight line: X Y Z (mm), E (mm), F (mm/min), A B C (platform tilt, deg)"
_PLAIN_WORDS = frozenset("XYZEF")  # a G1 with only these keeps its orientation: `_g1`'s plain-float path
_ROWS5 = np.arange(5)[:, None]  # the rows of `plain_moves`' table, for a gather by column
_OFFSET_WORDS = {17: "IJ", 18: "KI", 19: "JK"}  # arc centre offsets along the plane's (first, second) axes


@dataclass
class GCodeState:
    """Modal G-code state. Positions in G-code frame millimetres (G92 offsets included in `offset_mm`)."""

    absolute_coord: bool = True
    absolute_extrude: bool = True
    unit_mm: float = 1.0  # 25.4 after G20
    feed_mm_s: float = 25.0
    speed_factor: float = 1.0
    extrude_factor: float = 1.0
    plane: int = 17
    position_mm: np.ndarray = field(default_factory=lambda: np.zeros(4))  # x, y, z, e without G92
    offset_mm: np.ndarray = field(default_factory=lambda: np.zeros(4))  # G92: G-code = position - offset
    orientation_deg: np.ndarray = field(default_factory=lambda: np.zeros(3))  # a, b, c
    layer: str = ""
    layers: int = 0
    feature: str = ""


class PlainRun:
    """The moves of consecutive plain G0/G1 lines (`GCodeMove.plain_move` with run=), queued together by
    flush (`GCodeDispatch.queue_moves`: `Planner.add_moves`, the same rows as one add_move per line) when a
    line of another kind comes, a plain line is about to raise or report, or the file ends. A move the planner
    refuses raises as it would have from its own line: the modal state, E and the dispatcher's line number
    are put back to what they were before that line, and nothing after it is queued. Runs shorter than
    `SHORT` go move by move (the batch's numpy calls cost more there).

    rows: (target (6,) tuple, e_m, feed_m_s, line_no, offset, the state before the line: x, y, z, e mm,
    e_m, feed_mm_s)."""

    SHORT = 48
    VECTOR = 24  # `GCodeMove.plain_moves` takes runs of this many lines or more in numpy

    def __init__(self, move: GCodeMove):
        self.move = move
        self.rows: list[tuple] = []

    def flush(self) -> None:
        rows = self.rows
        if not rows:
            return
        self.rows = []
        gcode = self.move.gcode
        k = 0
        try:
            if len(rows) < self.SHORT:
                queue = gcode.queue_move
                for target, e_m, feed, line_no, offset, _ in rows:
                    queue(target, e_m, feed, line_no, offset)
                    k += 1  # the row that raised, below
            else:
                targets, e_m, feed, line_no, offset, _ = zip(*rows, strict=True)
                gcode.queue_moves(np.array(targets), np.array(e_m), np.array(feed), np.array(line_no),
                                  np.array(offset))
        except BaseException as err:
            k = getattr(err, "move_index", k)
            x0, y0, z0, e0, e_m_before, feed_before = rows[k][5]
            st = self.move.state
            st.position_mm[:] = (x0, y0, z0, e0)
            st.feed_mm_s = feed_before
            self.move.e_m = e_m_before
            gcode.lines = rows[k][3]
            raise


def _line_of(command: str, line_no: int, offset: int, *words: float | None) -> GCodeLine:
    """The GCodeLine of a `plain_move` for its messages (the words in X Y Z E F order)."""
    return GCodeLine(line_no, offset, command, {k: v for k, v in zip("XYZEF", words, strict=True) if v is not None})


class GCodeMove:
    """The motion commands on one dispatcher; see the module docstring."""

    def __init__(self, gcode: GCodeDispatch, volume, platform, arc_tolerance_m: float,
                 on_box_violation: Callable[[int, np.ndarray, str], None] | None = None,
                 rules: ExtrusionRules | None = None, on_refusal: Callable[[int, Refusal], None] | None = None):
        """on_box_violation(line_no, tip_m (3,), message): called instead of raising for a target outside the
        printing box, which is then planned anyway (the pre-flight check reports every violation).
        rules: the extruder's (None: none apply); on_refusal(line_no, refusal) likewise for a line they refuse."""
        self.gcode = gcode
        self.rules = rules
        self.on_refusal = on_refusal
        self.origin_m = np.asarray(volume.origin_m, dtype=float)
        self._origin = tuple(float(v) for v in self.origin_m)
        self.box = PrintingBox(volume)
        self._bounds_mm = self.box.bounds_mm
        self.box_limits_mm = np.reshape(self._bounds_mm, (3, 2))  # x y z rows: low, high
        self.arc_tolerance_m = arc_tolerance_m
        self.on_box_violation = on_box_violation
        self.state = GCodeState()
        self.plain_e_mm = None  # (N + 1,) of the last `plain_moves`
        self.e_m = 0.0  # machine filament position: what the extruder has fed, retraction included
        home_tip = platform_to_tip(np.asarray(volume.home_pose, dtype=float)[None, :], platform.tool_offset_m)[0]
        # G28 moves to the park pose (a cable robot has no end stops: see HOME_CALIBRATE)
        self.park_tip = platform_to_tip(np.asarray(volume.park_pose, dtype=float)[None, :], platform.tool_offset_m)[0]
        self.state.position_mm[:3] = (home_tip[:3] - self.origin_m) / MM
        self.state.orientation_deg[:] = home_tip[3:] / DEG
        gcode.planner.set_position(home_tip, self.e_m)
        r = gcode.register  # atomic: the handler changes nothing before it can no longer fail (dispatch.Command)
        r("G0", self._g1, MOVE_HELP, atomic=True)
        r("G1", self._g1, MOVE_HELP, atomic=True)
        r("G2", self._arc, "Clockwise arc: X Y Z end, I J K centre offset or R radius (mm), E, F")
        r("G3", self._arc, "Counter-clockwise arc: X Y Z end, I J K centre offset or R radius (mm), E, F")
        r("G4", self._g4, "Dwell: P milliseconds or S seconds (waits for the moves before it)", atomic=True)
        r("G17", self._plane, "Arcs in the XY plane", atomic=True)
        r("G18", self._plane, "Arcs in the ZX plane", atomic=True)
        r("G19", self._plane, "Arcs in the YZ plane", atomic=True)
        r("G20", self._g20, "Coordinates in inches", atomic=True)
        r("G21", self._g21, "Coordinates in millimetres", atomic=True)
        r("G28", self._g28, "Home: move to the park pose of machine.cfg (all axes move)", atomic=True)
        r("G90", self._g90, "Absolute coordinates (X Y Z A B C, and E unless M83)", atomic=True)
        r("G91", self._g91, "Relative coordinates (X Y Z A B C and E)", atomic=True)
        r("G92", self._g92, "Set the G-code position: X Y Z E (mm); no words sets all to 0", atomic=True)
        r("M82", self._m82, "Absolute extrusion", atomic=True)
        r("M83", self._m83, "Relative extrusion", atomic=True)
        r("M114", self._m114, "Report the G-code position X Y Z E A B C", atomic=True)
        r("M220", self._m220, "Set the speed factor: S (percent)", atomic=True)
        r("M221", self._m221, "Set the extrusion factor: S (percent)", atomic=True)
        r("M400", self._m400, "Wait for the queued moves to finish", atomic=True)

    def tip(self, pos_mm: np.ndarray, orient_deg: np.ndarray) -> np.ndarray:
        return tip_from_gcode(self.origin_m, pos_mm, orient_deg)

    def feed_filament(self, line: GCodeLine, e_m: float, speed_m_s: float) -> None:
        """Move the filament alone to the machine position e_m (m) at speed_m_s; the tip stays."""
        self._check_extrusion(line, 0.0, e_m - self.e_m)
        self.e_m = e_m
        self.gcode.planner.add_move(self.tip(self.state.position_mm, self.state.orientation_deg), self.e_m,
                                    speed_m_s, line.line_no, line.offset)

    # --- a refused line changes nothing ----------------------------------------------------------------

    def save(self) -> tuple:
        """The modal state and the filament position, as `restore` takes them back."""
        st = self.state
        # one copy of the three small arrays: this runs for every line
        arrays = np.concatenate((st.position_mm, st.offset_mm, st.orientation_deg))
        return (st.absolute_coord, st.absolute_extrude, st.unit_mm, st.feed_mm_s, st.speed_factor,
                st.extrude_factor, st.plane, arrays, self.e_m)

    def restore(self, saved: tuple) -> None:
        st = self.state
        (st.absolute_coord, st.absolute_extrude, st.unit_mm, st.feed_mm_s, st.speed_factor, st.extrude_factor,
         st.plane, arrays, self.e_m) = saved
        n, m = len(st.position_mm), len(st.offset_mm)
        st.position_mm[:] = arrays[:n]
        st.offset_mm[:] = arrays[n:n + m]
        st.orientation_deg[:] = arrays[n + m:]

    # --- targets and the box ------------------------------------------------------------------------------

    def _target(self, line: GCodeLine) -> tuple[np.ndarray, np.ndarray, float, float]:
        """New position (4,) mm, orientation (3,) deg, filament delta (mm of G-code E) and feed (mm/s) of a move;
        the state is not changed (`_queue` commits a move)."""
        st = self.state
        p = line.params
        pos = st.position_mm.copy()
        unit = st.unit_mm
        for i, axis in enumerate("XYZ"):
            v = p.get(axis)
            if v is not None:
                pos[i] = v * unit + st.offset_mm[i] if st.absolute_coord else pos[i] + v * unit
        orient = st.orientation_deg.copy()
        for i, axis in enumerate("ABC"):
            v = p.get(axis)
            if v is not None:
                orient[i] = v if st.absolute_coord else orient[i] + v
        de = 0.0
        v = p.get("E")
        if v is not None:
            if st.absolute_coord and st.absolute_extrude:
                new_e = v * unit + st.offset_mm[3]
            else:
                new_e = pos[3] + v * unit
            de = new_e - pos[3]
            pos[3] = new_e
        feed_mm_s = st.feed_mm_s
        f = p.get("F")
        if f is not None:
            if not f > 0.0:
                raise self.gcode.error(line, f"feed rate F{f:g} must be positive")
            feed_mm_s = f * unit / 60.0
        return pos, orient, de, feed_mm_s

    def _check_box(self, line: GCodeLine, pos_mm: np.ndarray) -> None:
        if self.box.contains_mm(float(pos_mm[0]), float(pos_mm[1]), float(pos_mm[2])):
            return
        tip = self.box.tip_m(pos_mm)
        shown = " ".join(f"{a}{pos_mm[i] - self.state.offset_mm[i]:.3f}" for i, a in enumerate("XYZ"))
        message = (f"target {shown} mm leaves the printing box on {self.box.outside_axes(tip)} "
                   f"(box in G-code mm: {self.box.describe_mm()})")
        if self.on_box_violation is not None:
            self.on_box_violation(line.line_no, tip, f"{line.command}: {message}")
            return
        raise self.gcode.error(line, message, GCodeErrorKind.OUTSIDE_BOX)

    def _check_extrusion(self, line: GCodeLine, travel_m: float, de_m: float) -> None:
        """The extruder's rules for a line feeding de_m (m) of filament over travel_m (m) of tip path."""
        if de_m == 0.0 or self.rules is None:
            return
        if self.rules.allows(self.gcode.hooks.hotend_temperature_c(), travel_m, de_m):
            return
        for refusal in (self.rules.cold(self.gcode.hooks.hotend_temperature_c()),
                        self.rules.limits(travel_m, de_m)):
            if refusal is None:
                continue
            if self.on_refusal is None:
                raise self.gcode.error(line, refusal.message, GCodeErrorKind.REFUSED)
            self.on_refusal(line.line_no, refusal)

    def _queue(self, line: GCodeLine, pos: np.ndarray, orient: np.ndarray, de_m: float, feed_mm_s: float) -> None:
        """Queue one checked move to pos (4,) mm, orient (3,) deg at feed_mm_s, feeding de_m (m) of machine
        filament; the state takes the move only once the planner has it."""
        st = self.state
        e_m = self.e_m + de_m
        self.gcode.planner.add_move(self.tip(pos, orient), e_m, feed_mm_s * MM * st.speed_factor,
                                    line.line_no, line.offset)
        self.e_m = e_m
        st.feed_mm_s = feed_mm_s
        st.position_mm[:] = pos
        st.orientation_deg[:] = orient

    # --- the commands -------------------------------------------------------------------------------------

    def _g1(self, line: GCodeLine) -> None:
        """G0/G1, registered atomic: nothing of the state changes before the planner has taken the move.

        A line of X Y Z E F words only (nearly every line of a print) runs here on plain floats, in the same
        operations, in the same order, as `_g1_general`'s numpy ones, so both give the same bits
        (tests/test_gcode_parser.py compares them on random lines and states)."""
        p = line.params
        if not p.keys() <= _PLAIN_WORDS:
            self._g1_general(line)
            return
        get = p.get
        self.plain_move(line.command, line.line_no, line.offset, get("X"), get("Y"), get("Z"), get("E"), get("F"),
                        line)

    def plain_move(self, command: str, line_no: int, offset: int, X: float | None, Y: float | None,
                   Z: float | None, E: float | None, F: float | None, line: GCodeLine | None = None,
                   run: PlainRun | None = None) -> None:
        """G0/G1 (command) of line line_no at byte offset with the words X Y Z E F as written (None: absent),
        atomic as `_g1`; line: its GCodeLine, if the reader made one (else one is made for a message).
        run: gather the move there (`PlainRun`) instead of queueing it; the run is queued before this line
        raises or reports anything."""
        st = self.state
        unit = st.unit_mm
        x0, y0, z0, e0 = st.position_mm.tolist()
        x, y, z, e = x0, y0, z0, e0
        if st.absolute_coord:
            ox, oy, oz, oe = st.offset_mm.tolist()
            if X is not None:
                x = X * unit + ox
            if Y is not None:
                y = Y * unit + oy
            if Z is not None:
                z = Z * unit + oz
            if E is not None:
                e = E * unit + oe if st.absolute_extrude else e0 + E * unit
        else:
            if X is not None:
                x = x0 + X * unit
            if Y is not None:
                y = y0 + Y * unit
            if Z is not None:
                z = z0 + Z * unit
            if E is not None:
                e = e0 + E * unit
        feed_mm_s = st.feed_mm_s
        if F is not None:
            if not F > 0.0:
                if run is not None:
                    run.flush()
                line = line or _line_of(command, line_no, offset, X, Y, Z, E, F)
                raise self.gcode.error(line, f"feed rate F{F:g} must be positive")
            feed_mm_s = F * unit / 60.0
        lx, hx, ly, hy, lz, hz = self._bounds_mm
        if not (lx <= x <= hx and ly <= y <= hy and lz <= z <= hz):
            if run is not None:
                run.flush()
            line = line or _line_of(command, line_no, offset, X, Y, Z, E, F)
            self._check_box(line, np.array((x, y, z, e)))
        de_m = (e - e0) * MM * st.extrude_factor
        rules = self.rules
        if de_m != 0.0 and rules is not None:
            travel_m = math.sqrt((x - x0) ** 2 + (y - y0) ** 2 + (z - z0) ** 2) * MM
            if not rules.allows(self.gcode.hooks.hotend_temperature_c(), travel_m, de_m):
                if run is not None:
                    run.flush()
                self._check_extrusion(line or _line_of(command, line_no, offset, X, Y, Z, E, F), travel_m, de_m)
        e_m = self.e_m + de_m
        tx, ty, tz = self._origin
        a, b, c = st.orientation_deg.tolist()
        if run is None:
            self.gcode.queue_move(np.array((tx + x * MM, ty + y * MM, tz + z * MM, a * DEG, b * DEG, c * DEG)),
                                  e_m, feed_mm_s * MM * st.speed_factor, line_no, offset)
        else:
            run.rows.append(((tx + x * MM, ty + y * MM, tz + z * MM, a * DEG, b * DEG, c * DEG), e_m,
                             feed_mm_s * MM * st.speed_factor, line_no, offset, (x0, y0, z0, e0, self.e_m,
                                                                                 st.feed_mm_s)))
        self.e_m = e_m
        st.feed_mm_s = feed_mm_s
        pm = st.position_mm
        pm[0] = x
        pm[1] = y
        pm[2] = z
        pm[3] = e

    def commutes(self, line: GCodeLine) -> bool:
        """Whether a line changes nothing that plain G0/G1 lines read, so that it may run after the moves of the
        plain lines that follow it (`plain_rows`): a layer or feature marker alone, or G92 E alone while E is
        relative (M83 or G91: only an absolute E word reads the E offset)."""
        if not line.command:
            return bool(line.marker)
        st = self.state
        return line.command == "G92" and not line.marker and len(line.params) == 1 and "E" in line.params and \
            not (st.absolute_coord and st.absolute_extrude)

    def plain_rows(self, rows: list[tuple], between: list[tuple] = ()) -> None:
        """`plain_moves` of rows (command, line_no, offset, X, Y, Z, E, F; None: absent), and the lines between
        them: each (k, GCodeLine) a line that came before rows[k] and `commutes`, run after the moves with the E
        position of its place (G92 E reads it), as if in its place; when a row raises, the lines before that
        row are run and the error raised."""
        gcode = self.gcode
        pm = self.state.position_mm
        e_at: list[float] = []  # the E position (mm) at each line of between reached
        try:
            if len(rows) < PlainRun.VECTOR:
                run = PlainRun(self)
                plain = self.plain_move
                at = 0
                for i, row in enumerate(rows):
                    while at < len(between) and between[at][0] == i:
                        e_at.append(float(pm[3]))
                        at += 1
                    gcode.lines = row[1]
                    plain(*row, None, run)
                e_at += [float(pm[3])] * (len(between) - at)
                run.flush()
            else:
                commands, line_no, offset, X, Y, Z, E, F = zip(*rows, strict=True)
                self.plain_e_mm = None
                try:
                    self.plain_moves(commands, line_no, offset, np.array((X, Y, Z, E, F), dtype=float))
                finally:
                    if self.plain_e_mm is not None:
                        e_at = self.plain_e_mm[[k for k, _ in between]].tolist()
                        self.plain_e_mm = None  # the run's array is not kept past it
        except BaseException:
            self._run_between(between, e_at, gcode.lines)
            raise
        self._run_between(between, e_at, None)

    def _run_between(self, between, e_at: list[float], failed_line: int | None) -> None:
        """Run the lines of `plain_rows`' between, each with its E position, all of them or (failed_line) those
        before the line that raised; the dispatcher's line number is then the last line run."""
        if not between:
            return
        gcode = self.gcode
        last = gcode.lines
        pm = self.state.position_mm
        now = pm[3]
        try:
            for (_k, line), e_mm in zip(between, e_at, strict=False):
                if failed_line is not None and line.line_no >= failed_line:
                    break
                pm[3] = e_mm
                gcode.execute(line)
                last = max(last, line.line_no)
        finally:
            pm[3] = now
            gcode.lines = last if failed_line is None else failed_line

    def plain_moves(self, commands, line_no, offset, words: np.ndarray) -> None:
        """`plain_move(command, line_no, offset, X, Y, Z, E, F, run=...)` for N consecutive plain lines
        (commands, line_no, offset: N each; words (5, N) X Y Z E F as written, nan: absent), in numpy: the same
        operations in the same order on columns (fill-forward of the modal words by index, sequential sums
        by np.add.accumulate), so the same bits; the same runs to the planner (split where a line reports or
        raises, `PlainRun`); a line that reports or raises goes through `plain_move` itself, with the state of
        before it. (`plain_rows` sends runs shorter than `PlainRun.VECTOR` through plain_move instead.)"""
        n = len(line_no)
        present = ~np.isnan(words)  # float() never reads a nan from a plain line's characters
        rows = None
        st = self.state
        unit = st.unit_mm
        scaled = words * unit
        # table: x y z e (mm) and feed (mm/s) before the first line (column 0), then each line's own value:
        # an absolute word's target, a relative word's step (-0.0 where absent: x + -0.0 is x, bit for bit),
        # summed along the line in order; an absent absolute word then takes the last line's value (by index)
        table = np.empty((5, n + 1))
        table[:4, 0] = st.position_mm
        table[4, 0] = st.feed_mm_s
        np.add(scaled[:4], st.offset_mm[:, None], out=table[:4, 1:])
        table[4, 1:] = scaled[4] / 60.0
        has = present.copy()
        relative = slice(0, 4) if not st.absolute_coord else slice(3, 4) if not st.absolute_extrude else None
        if relative is not None:
            steps = table[relative]  # a view
            np.copyto(steps[:, 1:], scaled[relative])
            np.copyto(steps[:, 1:], -0.0, where=~present[relative])
            np.add.accumulate(steps, axis=1, out=steps)
            has[relative] = True
        last = np.zeros((5, n + 1), dtype=np.intp)
        np.multiply(has, np.arange(1, n + 1), out=last[:, 1:])
        pos = table[_ROWS5, np.maximum.accumulate(last, axis=1)]  # x y z e feed, (5, N + 1)
        self.plain_e_mm = pos[3]  # the E position before each line and after the last (`plain_rows`)
        xyz = pos[:3, 1:]
        box = self.box_limits_mm
        bad = words[4] <= 0.0  # a feed word not > 0 (absent: nan)
        inside = (box[:, :1] <= pos[:3]) & (pos[:3] <= box[:, 1:])  # the position before the first line too
        all_inside = bool(inside.all())
        if not all_inside:
            bad |= ~inside[:, 1:].all(axis=0)
        de_m = (pos[3, 1:] - pos[3, :-1]) * MM * st.extrude_factor
        if self.rules is not None:
            bad |= ~self._surely_allowed(pos[:3, 1:] - pos[:3, :-1], de_m)
        e_m = np.empty(n + 1)
        e_m[0] = self.e_m
        e_m[1:] = de_m
        e_m = np.add.accumulate(e_m)
        targets = np.empty((n, 6))
        targets[:, :3] = (self.origin_m[:, None] + xyz * MM).T
        targets[:, 3:] = st.orientation_deg * DEG
        feed_m_s = pos[4, 1:] * MM * st.speed_factor
        line_nos = np.array(line_no)
        offsets = np.array(offset)
        gcode = self.gcode
        first = 0
        for k in np.flatnonzero(bad).tolist() if bad.any() else ():
            if rows is None:
                rows = np.where(present, words, None).T.tolist()
            if self._plain_reports(rows[k][4], pos[:4, k], pos[:4, k + 1], de_m[k]):
                self._queue_rows(targets, e_m, feed_m_s, line_nos, offsets, pos, first, k)
                first = k
                self._set_plain_state(pos[:, k], float(e_m[k]))
                gcode.lines = line_no[k]
                # reports (or raises) as before; the same values
                self.plain_move(commands[k], line_no[k], offset[k], *rows[k], None, PlainRun(self))
        self._queue_rows(targets, e_m, feed_m_s, line_nos, offsets, pos, first, n)
        self._set_plain_state(pos[:, n], float(e_m[n]))
        gcode.lines = line_no[-1]

    def _surely_allowed(self, travel_mm: np.ndarray, de_m: np.ndarray) -> np.ndarray:
        """Where `rules.allows` holds for the rows of travel_mm (3, N) and de_m (N,), with a margin of 1e-12 of
        each limit for the rounding of numpy's travel against plain_move's (no feed is allowed over no travel
        here): a row outside it is asked of `_plain_reports`, in plain_move's own floats."""
        rules = self.rules
        if not self.gcode.hooks.hotend_temperature_c() >= rules.min_temp_c:
            return de_m == 0.0
        tight = 1.0 - 1e-12
        # de_m * area / travel_m <= max_section, squared and multiplied out (de_m >= 0); de_m == 0 passes
        scale = (rules.max_section_m2 * (1.0 + 1e-9) * tight / rules.filament_area_m2 * MM) ** 2
        with np.errstate(over="ignore", invalid="ignore"):  # a target far outside the box may overflow
            section_ok = de_m * de_m <= np.add.reduce(travel_mm * travel_mm, axis=0) * scale
        section_ok |= de_m <= min(rules.tiny_m, rules.max_only_m)  # the tiny feed, allowed over no travel too
        # a retraction is extrude-only whatever the travel
        return np.where(de_m < 0.0, de_m >= -(rules.max_only_m * (1.0 + 1e-9) * tight), section_ok)

    def _plain_reports(self, F: float | None, before: np.ndarray, after: np.ndarray, de_m: float) -> bool:
        """Whether plain_move flushes its run for a line of feed word F (a bad feed, the box, the extruder's
        rules), from the positions (4,) mm before and after it, in plain_move's own floats."""
        if F is not None and not F > 0.0:
            return True
        x0, y0, z0, _ = before.tolist()
        x, y, z, _ = after.tolist()
        lx, hx, ly, hy, lz, hz = self._bounds_mm
        if not (lx <= x <= hx and ly <= y <= hy and lz <= z <= hz):
            return True
        de_m = float(de_m)
        if de_m == 0.0 or self.rules is None:
            return False
        travel_m = math.sqrt((x - x0) ** 2 + (y - y0) ** 2 + (z - z0) ** 2) * MM
        return not self.rules.allows(self.gcode.hooks.hotend_temperature_c(), travel_m, de_m)

    def _set_plain_state(self, pos: np.ndarray, e_m: float) -> None:
        """The state after a line of `plain_moves`: pos (5,) x y z e mm, feed mm/s; e_m the filament (m)."""
        self.state.position_mm[:] = pos[:4]
        self.state.feed_mm_s = float(pos[4])
        self.e_m = e_m

    def _queue_rows(self, targets, e_m, feed_m_s, line_no, offset, pos, first: int, end: int) -> None:
        """Queue rows first..end of `plain_moves` as `PlainRun.flush` queues a run; a move the planner refuses
        puts back the state of before its line."""
        if end <= first:
            return
        gcode = self.gcode
        k = first
        try:
            if end - first < PlainRun.SHORT:
                queue = gcode.queue_move
                for k in range(first, end):
                    queue(tuple(targets[k].tolist()), float(e_m[k + 1]), float(feed_m_s[k]), int(line_no[k]),
                          int(offset[k]))
            else:
                gcode.queue_moves(targets[first:end], e_m[first + 1:end + 1], feed_m_s[first:end],
                                  line_no[first:end], offset[first:end])
        except BaseException as err:
            k = first + getattr(err, "move_index", k - first)
            self._set_plain_state(pos[:, k], float(e_m[k]))
            gcode.lines = int(line_no[k])
            raise

    def _g1_general(self, line: GCodeLine) -> None:
        """Any G0/G1 (A B C tilt words, words a move ignores): numpy on the state's arrays."""
        pos, orient, de, feed_mm_s = self._target(line)
        self._check_box(line, pos)
        de_m = de * MM * self.state.extrude_factor
        if de_m != 0.0:
            here = self.state.position_mm
            travel_mm = math.sqrt((pos[0] - here[0]) ** 2 + (pos[1] - here[1]) ** 2 + (pos[2] - here[2]) ** 2)
            self._check_extrusion(line, float(travel_mm) * MM, de_m)
        self._queue(line, pos, orient, de_m, feed_mm_s)

    def _arc(self, line: GCodeLine) -> None:
        st = self.state
        p = line.params
        start = st.position_mm.copy()
        start_orient = st.orientation_deg.copy()
        end, orient, de, feed_mm_s = self._target(line)
        unit = st.unit_mm
        clockwise = line.command == "G2"
        first, second, _ = arcs.PLANES[st.plane]
        offset_words = _OFFSET_WORDS[st.plane]
        try:
            if "R" in p:
                centre = arcs.centre_from_radius(start[:3], end[:3], p["R"] * unit, clockwise, st.plane)
            else:
                if not any(w in p for w in offset_words):
                    raise self.gcode.error(line, f"an arc needs {offset_words[0]} {offset_words[1]} or R")
                centre = start[:3].copy()
                centre[first] += p.get(offset_words[0], 0.0) * unit
                centre[second] += p.get(offset_words[1], 0.0) * unit
            points = arcs.segment_arc(start[:3] * MM, end[:3] * MM, centre * MM, clockwise,
                                      self.arc_tolerance_m, st.plane) / MM
        except GCodeError as e:
            if e.command is not None:  # ours, already located
                raise
            raise self.gcode.error(line, e.reason) from None
        # E and the orientation follow the arc length, chord by chord.
        chords = np.diff(np.vstack([start[:3], points]), axis=0)
        lengths = np.sqrt((chords * chords).sum(axis=1))
        total = lengths.sum()
        frac = np.cumsum(lengths) / total if total > 0 else np.linspace(1, 1, len(lengths))
        frac[-1] = 1.0
        e_done = 0.0
        chords = []
        for k in range(len(points)):
            pos = end.copy() if k == len(points) - 1 else np.append(points[k], start[3] + de * frac[k])
            o = orient if k == len(points) - 1 else start_orient + (orient - start_orient) * frac[k]
            step_de = (pos[3] - start[3]) - e_done
            e_done += step_de
            self._check_box(line, pos)
            chords.append((pos, o, step_de))
        factor = self.state.extrude_factor
        self._check_extrusion(line, float(total) * MM, de * MM * factor)
        for pos, o, step_de in chords:
            self._queue(line, pos, o, step_de * MM * factor, feed_mm_s)

    def _g4(self, line: GCodeLine) -> None:
        if "S" in line.params:
            seconds = line.params["S"]
        else:
            seconds = line.params.get("P", 0.0) / 1000.0
        if seconds < 0:
            raise self.gcode.error(line, f"dwell time {seconds:g} s is negative")
        self.gcode.planner.dwell(seconds, line.line_no, line.offset)

    def _plane(self, line: GCodeLine) -> None:
        self.state.plane = int(line.command[1:])

    def _g20(self, line: GCodeLine) -> None:
        self.state.unit_mm = 25.4

    def _g21(self, line: GCodeLine) -> None:
        self.state.unit_mm = 1.0

    def _g28(self, line: GCodeLine) -> None:
        st = self.state
        pos = st.position_mm.copy()
        pos[:3] = (self.park_tip[:3] - self.origin_m) / MM
        orient = self.park_tip[3:] / DEG
        self.gcode.planner.add_move(self.park_tip.copy(), self.e_m, math.inf, line.line_no, line.offset)
        st.position_mm[:] = pos
        st.orientation_deg[:] = orient

    def _g90(self, line: GCodeLine) -> None:
        self.state.absolute_coord = True

    def _g91(self, line: GCodeLine) -> None:
        self.state.absolute_coord = False

    def _g92(self, line: GCodeLine) -> None:
        st = self.state
        p = line.params
        if any(a in p for a in "ABC"):
            raise self.gcode.error(line, "G92 cannot offset the platform orientation A B C")
        if not any(a in p for a in "XYZE"):
            st.offset_mm[:] = st.position_mm
            return
        for i, axis in enumerate("XYZE"):
            if axis in p:
                st.offset_mm[i] = st.position_mm[i] - p[axis] * st.unit_mm

    def _m82(self, line: GCodeLine) -> None:
        self.state.absolute_extrude = True

    def _m83(self, line: GCodeLine) -> None:
        self.state.absolute_extrude = False

    def _m114(self, line: GCodeLine) -> None:
        st = self.state
        g = (st.position_mm - st.offset_mm) / st.unit_mm
        o = st.orientation_deg
        self.gcode.hooks.respond(f"X:{g[0]:.3f} Y:{g[1]:.3f} Z:{g[2]:.3f} E:{g[3]:.3f} "
                                 f"A:{o[0]:.3f} B:{o[1]:.3f} C:{o[2]:.3f}")

    def _m220(self, line: GCodeLine) -> None:
        s = line.params.get("S", 100.0)
        if not s > 0:
            raise self.gcode.error(line, f"speed factor S{s:g} must be positive")
        self.state.speed_factor = s / 100.0

    def _m221(self, line: GCodeLine) -> None:
        s = line.params.get("S", 100.0)
        if not s >= 0:
            raise self.gcode.error(line, f"extrusion factor S{s:g} must not be negative")
        self.state.extrude_factor = s / 100.0

    def _m400(self, line: GCodeLine) -> None:
        self.gcode.planner.flush()
        self.gcode.hooks.motion_done()
