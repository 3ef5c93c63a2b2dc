"""The G-code layer's fast paths against the simple ones they stand for (issue 16): the parser's str.split and
float() reading of slicer lines against its full word-by-word reader, G0/G1's plain-float move against the numpy
one (bit for bit, on random modal states and lines), the extruder's one-call `allows` against its two rules,
and G0/G1 without a save/restore: a move the planner refuses leaves the state as it was.

The references are the simple paths with the fast ones switched off (the fast regex that matches nothing, no
word counted as plain), so every case runs both ways in one process.
"""

from __future__ import annotations

import dataclasses
import math
import re
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from machines import make_extruder, make_motion, make_platform
from test_gcode_parser import RecordingPlanner

from cdpr_printer.config.machine import PrintVolume
from cdpr_printer.errors import GCodeError
from cdpr_printer.gcode import interpreter as interpreter_module
from cdpr_printer.gcode import move as move_module
from cdpr_printer.gcode import parser as parser_module
from cdpr_printer.gcode.extrusion import ExtrusionRules
from cdpr_printer.gcode.hooks import RecordingHooks
from cdpr_printer.gcode.interpreter import GCodeInterpreter
from cdpr_printer.gcode.parser import parse_line, parse_lines, read_file

# The number G-code writes, as docs/gcode.md gives it and parser._WORD reads it: written here again, not imported.
NUMBER = re.compile(r"[-+]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)")
NEVER = re.compile(r"(?!)")


# --- float() on the fast path's characters ------------------------------------------------------------------

@settings(max_examples=2000, deadline=None)
@given(st.text(alphabet="0123456789.+-", max_size=8))
def test_float_reads_exactly_the_numbers_of_gcode_among_the_fast_paths_characters(text):
    try:
        value = float(text)
    except ValueError:
        value = None
    if NUMBER.fullmatch(text):
        digits = text.lstrip("+-")
        whole, _, frac = digits.partition(".")
        expected = int(whole or "0") + (int(frac) / 10 ** len(frac) if frac else 0.0)  # exact for short strings
        assert value is not None and value == pytest.approx(-expected if text.startswith("-") else expected,
                                                            rel=1e-15, abs=0.0)
    else:
        assert value is None, text


# --- the parser: fast path == full reader -----------------------------------------------------------------

words = st.text(alphabet="0123456789.+-", max_size=7)


@st.composite
def slicer_lines(draw):
    """Lines near what slicers write, valid or not: a command, words of a letter and number-like text, spaces or
    tabs, perhaps a comment that marks a layer or a feature or marks nothing, perhaps a CR."""
    command = draw(st.sampled_from(["G0", "G1", "G01", "G28", "G92", "M104", "M117", "M83", "G4", "M1000", "T0"]))
    letters = draw(st.lists(st.sampled_from("XYZEFABCSPe"), max_size=5))
    sep = draw(st.sampled_from([" ", "\t", "  ", " \t"]))
    text = command + "".join(f"{sep}{letter}{draw(words)}" for letter in letters)
    text = draw(st.sampled_from(["", " ", "\t"])) + text + draw(st.sampled_from(["", " ", "\t "]))
    comment = draw(st.sampled_from(["", ";", "; perimeter", " ; move to next layer (0)", ";LAYER:3", "; LAYER 2",
                                    ";TYPE:Skirt", "; feature infill", ";LAYER_CHANGE", ";HEIGHT:0.2"]))
    return text + comment + draw(st.sampled_from(["\n", "\r\n", ""]))


def outcome(read):
    """What a read gives: the lines' fields, or the error's line and kind (the wording of a repeated word
    differs between the two readers; each names the line and the text)."""
    try:
        return [(g.line_no, g.offset, g.command, g.params, g.text, g.marker, g.marker_value, g.host_line)
                for g in read()]
    except GCodeError as e:
        return ("error", e.line_no, e.kind)


@settings(max_examples=1500, deadline=None)
@given(st.lists(slicer_lines(), min_size=1, max_size=4))
def test_the_fast_reader_gives_what_the_full_reader_gives(lines):
    fast = outcome(lambda: list(parse_lines(lines, "part.gcode")))
    fast_one = outcome(lambda: [g for i, raw in enumerate(lines)
                                if (g := parse_line(raw, i + 1, 0, "part.gcode")) is not None])
    saved = parser_module._FAST_LINE
    parser_module._FAST_LINE = NEVER
    try:
        full = outcome(lambda: list(parse_lines(lines, "part.gcode")))
        full_one = outcome(lambda: [g for i, raw in enumerate(lines)
                                    if (g := parse_line(raw, i + 1, 0, "part.gcode")) is not None])
    finally:
        parser_module._FAST_LINE = saved
    assert fast == full
    assert fast_one == full_one


def test_the_fast_reader_reads_a_slicer_line_with_a_comment():
    (line,) = parse_lines(["G1 X-15.961 Y14.274 E.07084 ; skirt\n"])
    assert (line.command, line.params, line.marker) == ("G1", {"X": -15.961, "Y": 14.274, "E": 0.07084}, "")
    (line,) = parse_lines(["G1 Z.2 F7800 ;LAYER:1\n"])
    assert (line.params, line.marker, line.marker_value) == ({"Z": 0.2, "F": 7800.0}, "LAYER", "1")
    with pytest.raises(GCodeError, match="word Y has no number") as err:
        list(parse_lines(["G1 X1\n", "G1 X2 Y ; oops\n"], "part.gcode"))
    assert err.value.line_no == 2 and str(err.value).startswith("part.gcode:2:")
    assert next(iter(parse_lines(["G28 X Y\n"]))).params == {"X": 0.0, "Y": 0.0}


# --- G0/G1: plain floats == numpy, bit for bit --------------------------------------------------------------

def odd_volume():
    """A box whose origin is no round number in m, and a home pose that tilts, so that the sums round."""
    return PrintVolume(origin_m=np.array([0.01234567, -0.03710071, 0.10170003]),
                       box_min_m=np.array([-0.15, -0.15, 0.1]), box_max_m=np.array([0.15, 0.15, 0.4]),
                       home_pose=np.array([0.0013, -0.0021, 0.3, 0.011, -0.023, 0.037]),
                       park_pose=np.array([0.0, 0.0, 0.35, 0, 0, 0]))


def machine_run(text_lines, plain: bool):
    planner = RecordingPlanner(make_motion())
    boxes, refusals = [], []
    it = GCodeInterpreter(planner, odd_volume(), make_platform(), make_extruder(), Hot(),
                          on_box_violation=lambda n, tip, msg: boxes.append((n, tuple(tip), msg)),
                          on_refusal=lambda n, r: refusals.append((n, r)))
    saved = move_module._PLAIN_WORDS
    if not plain:
        move_module._PLAIN_WORDS = frozenset()  # every G0/G1 takes the numpy path
    try:
        try:
            it.run(parse_lines(text_lines), finish=False)
            error = None
        except GCodeError as e:
            error = str(e)
    finally:
        move_module._PLAIN_WORDS = saved
    st_ = it.state
    state = (st_.position_mm.tobytes(), st_.offset_mm.tobytes(), st_.orientation_deg.tobytes(), st_.feed_mm_s,
             it.e_m)
    moves = [(m[0].tobytes(), m[1], m[2], m[3]) for m in planner.moves]
    return moves, state, boxes, refusals, error


class Hot(RecordingHooks):
    def hotend_temperature_c(self) -> float:
        return 215.0


mm = st.floats(-160.0, 160.0, allow_nan=False).map(lambda v: round(v, 4))
modal = st.sampled_from(["G90", "G91", "M82", "M83", "G20", "G21", "G92 E0", "G92 X1.5 Y-2.25", "M221 S93.7",
                         "M220 S120", "G1 A0.5 B-1 C2 F600", "G2 X5 Y5 I2.5 J2.5 E0.3", "G10", "G11"])


@st.composite
def move_line(draw):
    letters = draw(st.lists(st.sampled_from("XYZEF"), unique=True, max_size=5))
    parts = ["G1" if draw(st.booleans()) else "G0"]
    for letter in letters:
        if letter == "F":
            v = draw(st.sampled_from([1800.0, 7800.0, 600.0, 1234.5, 0.0, -5.0]))
        elif letter == "E":
            v = draw(st.sampled_from([0.0, 0.05394, -0.8, 0.8, 2.48223, 40.0, 900.0]))
        else:
            v = draw(mm)
        parts.append(f"{letter}{v:g}")
    return " ".join(parts) + "\n"


@settings(max_examples=400, deadline=None)
@given(st.lists(st.one_of(move_line(), modal.map(lambda t: t + "\n")), min_size=1, max_size=25))
def test_plain_float_moves_equal_the_numpy_moves_bit_for_bit(text_lines):
    text_lines = ["G1 Z20 F3000\n", "M83\n"] + text_lines  # start inside the box, above the bed
    assert machine_run(text_lines, plain=True) == machine_run(text_lines, plain=False)


# --- the extruder's rules in one call -----------------------------------------------------------------------

lengths = st.one_of(st.sampled_from([0.0, -0.0, 1e-12, 50e-3, 0.106e-3, 5e-4]),
                    st.floats(-0.1, 0.1, allow_nan=False))


@settings(max_examples=2000, deadline=None)
@given(st.sampled_from([25.0, 169.99, 170.0, 215.0, math.nan]), lengths, lengths)
def test_allows_is_exactly_no_refusal_from_either_rule(temperature_c, travel_m, de_m):
    rules = ExtrusionRules(make_extruder())
    assert rules.allows(temperature_c, abs(travel_m), de_m) == (
        rules.cold(temperature_c) is None and rules.limits(abs(travel_m), de_m) is None)


# --- G0/G1 is its own transaction ---------------------------------------------------------------------------

def test_a_move_the_planner_refuses_leaves_position_feed_and_filament_as_they_were():
    planner = RecordingPlanner(make_motion())
    it = GCodeInterpreter(planner, odd_volume(), make_platform(), make_extruder(), Hot(), source="part.gcode")
    it.run(parse_lines(["G1 X1 Y2 Z3 E0.5 F1200\n"]), finish=False)
    before = (it.state.position_mm.copy(), it.state.feed_mm_s, it.e_m)

    def refuse(*args):
        raise GCodeError("the look-ahead refuses")

    planner.add_move = refuse
    for text in ("G1 X4 Y5 Z6 E0.7 F3000\n", "G1 X4 A2 E0.1 F600\n"):  # plain words, then the numpy path
        with pytest.raises(GCodeError, match="look-ahead"):
            it.run(parse_lines([text]), finish=False)
        assert np.array_equal(it.state.position_mm, before[0])
        assert (it.state.feed_mm_s, it.e_m) == before[1:] and it.motion_failed
    assert it.state.feed_mm_s == pytest.approx(20.0)  # F1200 mm/min, not the refused F3000


def test_a_bad_feed_rate_names_file_line_and_value_and_moves_nothing():
    planner = RecordingPlanner(make_motion())
    it = GCodeInterpreter(planner, odd_volume(), make_platform(), make_extruder(), Hot(), source="part.gcode")
    with pytest.raises(GCodeError) as err:
        it.run(parse_lines(["G1 X1 F600\n", "G1 X2 F-5\n"]), finish=False)
    assert str(err.value) == "part.gcode:2: G1: feed rate F-5 must be positive"
    assert len(planner.moves) == 1 and it.state.feed_mm_s == pytest.approx(10.0)


# --- a file read as text == the same file read as GCodeLines ------------------------------------------------

def file_run(path, text: bool, first_line: int = 1, first_offset: int = 0):
    planner = OffsetPlanner(make_motion())
    boxes, refusals = [], []
    it = GCodeInterpreter(planner, odd_volume(), make_platform(), make_extruder(), Hot(), source=str(path),
                          on_box_violation=lambda n, tip, msg: boxes.append((n, tuple(tip), msg)),
                          on_refusal=lambda n, r: refusals.append((n, r)))
    lines = read_file(path, first_line, first_offset)
    try:
        it.run(lines if text else (line for line in lines), finish=False)
        error = None
    except GCodeError as e:
        error = (str(e), e.line_no, e.kind)
    st_ = it.state
    state = (st_.position_mm.tobytes(), st_.offset_mm.tobytes(), st_.feed_mm_s, it.e_m, st_.layer, st_.layers,
             st_.feature, it.lines)
    return [(m[0].tobytes(), m[1], m[2], m[3], m[4]) for m in planner.moves], state, boxes, refusals, error


class OffsetPlanner(RecordingPlanner):
    def add_move(self, target, e_m, feed_m_s, line_no, offset):
        self.moves.append((np.array(target), e_m, feed_m_s, line_no, offset))


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(move_line(), move_line().map(lambda t: t[:-1] + " ; perimeter\n"),
                          modal.map(lambda t: t + "\n"), slicer_lines(),
                          st.sampled_from(["\n", ";LAYER:7\n", "G1 X1 Y2 ;TYPE:Skirt\n", "G1 X1 (why) Y2\n",
                                           "G01 X3\n", "G1 X1 X2\n", "G1 X4 S1\n", "N5 G1 X1*3\n", "G1 F-5\n",
                                           "G1 X400 E1\n", "G1 X2 E900\n",
                                           # parser.PLAIN_MOVE's shape, and lines one step past it
                                           "G1 Z1.002 X-2.8 Y8.5 E.026 ; perimeter\n", "G1 Z1 X2 Z3\n",
                                           "G1 X1 Y2 Z.4 E+.5 F1200 \t;c\n", "G0 Z.2\n", "G1\n", "G0;\n",
                                           "G1 X1. Y-0\n", "G1 X.\n", "G1 X1.2.3\n", "G1 Y1 X2\n",
                                           "G1 X1 Y2 ; LAYER 3\n", "G1 E.3 ;TYPE:Skirt\n", "G1 X1 Y2\r\n",
                                           "G1  X1\n", "G1 X1\tY2\n", "G1 E-.8 F2400 ;  ; unretract\n"])),
                max_size=30),
       st.sampled_from(["", "\ufeff".encode().decode("latin-1")]), st.integers(0, 6))
def test_a_file_read_as_text_runs_as_its_parsed_lines_run(body, bom, skip):
    text = bom + "G1 Z20 F3000\nM83\n" + "".join(body)
    raw = text.encode("latin-1").decode("latin-1").splitlines(True)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "part.gcode"
        path.write_bytes(text.encode("latin-1"))
        assert file_run(path, text=True) == file_run(path, text=False)
        if skip < len(raw):  # a read resumed at a line's byte offset, as print's resume reads
            first_offset = sum(len(r) for r in raw[:skip])
            assert (file_run(path, True, skip + 1, first_offset) == file_run(path, False, skip + 1, first_offset))


# --- atomic commands: without save/restore, a refused line still changes nothing ----------------------------

class FlakyPlanner(OffsetPlanner):
    """Refuses every third move, dwell and flush: a planner error in the middle of a line."""

    def __init__(self, motion):
        super().__init__(motion)
        self.n = 0

    def _maybe(self):
        self.n += 1
        if self.n % 3 == 0:
            raise GCodeError("the look-ahead refuses")

    def add_move(self, *args):
        self._maybe()
        super().add_move(*args)

    def dwell(self, seconds, line_no, offset):
        self._maybe()

    def flush(self):
        self._maybe()


def line_by_line(text_lines, atomic: bool):
    planner = FlakyPlanner(make_motion())
    it = GCodeInterpreter(planner, odd_volume(), make_platform(), make_extruder(), Hot(), source="part.gcode")
    if not atomic:  # every command under execute's save/restore, as before issue 16
        it.commands = {k: dataclasses.replace(c, atomic=False) for k, c in it.commands.items()}
        it._atomic = {}
    seen = []
    for text in text_lines:
        try:
            it.run(parse_lines([text]), finish=False)
            error = None
        except GCodeError as e:
            error = str(e)
        st_ = it.state
        rt = it.retraction
        seen.append((error, st_.position_mm.tobytes(), st_.offset_mm.tobytes(), st_.orientation_deg.tobytes(),
                     st_.feed_mm_s, st_.absolute_coord, st_.absolute_extrude, st_.unit_mm, st_.speed_factor,
                     st_.extrude_factor, st_.plane, it.e_m, rt.retracted, rt.length_m))
    return seen, [(m[0].tobytes(), m[1], m[2], m[3]) for m in planner.moves]


refusing = st.sampled_from(["G92 A1\n", "G92 X3 E-2\n", "M220 S0\n", "M220 S150\n", "M221 S-1\n", "M221 S95\n",
                            "G4 S-1\n", "G4 P20\n", "G1 F0\n", "G1 X500\n", "G28\n", "M400\n", "G18\n", "G17\n",
                            "G1 X3 A1 F900\n", "G2 X8 Y0 I2 J0\n", "G10\n", "G11\n", "M114\n"])


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(move_line(), modal.map(lambda t: t + "\n"), refusing), min_size=1, max_size=25))
def test_atomic_commands_leave_what_save_and_restore_would_leave(text_lines):
    text_lines = ["G1 Z20 F3000\n"] + text_lines
    assert line_by_line(text_lines, atomic=True) == line_by_line(text_lines, atomic=False)


# --- runs of plain lines queued at once (Planner.add_moves) == one add_move per line ------------------------

class RefusingPlanner(OffsetPlanner):
    """Refuses the moves numbered in `refuse` (counting every move offered), one by one or in runs."""

    def __init__(self, motion, refuse):
        super().__init__(motion)
        self.refuse = refuse
        self.offered = 0

    def add_move(self, target, e_m, feed_m_s, line_no, offset):
        self.offered += 1
        if self.offered in self.refuse:
            raise GCodeError("the look-ahead refuses", line_no)
        super().add_move(target, e_m, feed_m_s, line_no, offset)


class RunPlanner(RefusingPlanner):
    """The same, with `add_moves` (the planner's batch entry): the interpreter gathers runs for it."""

    def add_moves(self, targets, e_m, feed_m_s, line_no, offset):
        assert targets.shape == (len(e_m), 6)
        for k in range(len(e_m)):
            try:
                self.add_move(targets[k], float(e_m[k]), float(feed_m_s[k]), int(line_no[k]), int(offset[k]))
            except GCodeError as err:
                err.move_index = k
                raise


class Cold(RecordingHooks):
    def hotend_temperature_c(self) -> float:
        return 25.0


def run_file_with(planner, path, hooks=None, run_across=True):
    boxes, refusals = [], []
    it = GCodeInterpreter(planner, odd_volume(), make_platform(), make_extruder(), hooks or Hot(), source=str(path),
                          on_box_violation=lambda n, tip, msg: boxes.append((n, tuple(tip), msg)),
                          on_refusal=lambda n, r: refusals.append((n, r)), run_across=run_across)
    try:
        it.run(read_file(path), finish=False)
        error = None
    except GCodeError as e:
        error = (str(e), e.line_no, e.kind)
    st_ = it.state
    state = (st_.position_mm.tobytes(), st_.offset_mm.tobytes(), st_.feed_mm_s, it.e_m, st_.layer, st_.layers,
             st_.feature, it.lines, it.motion_failed)
    return [(m[0].tobytes(), m[1], m[2], m[3], m[4]) for m in planner.moves], state, boxes, refusals, error


@settings(max_examples=300, deadline=None)
@given(st.lists(st.one_of(move_line(), move_line(), move_line().map(lambda t: t[:-1] + " ; perimeter\n"),
                          modal.map(lambda t: t + "\n"), st.sampled_from([";LAYER_CHANGE\nG92 E0\n", "G92 E1.5\n"]),
                          st.sampled_from(["\n", ";LAYER:7\n", "G1 X1 (why) Y2\n", "G1 F-5\n", "G1 X400 E1\n",
                                           "G1 X2 E900\n", "M400\n", "G1 X3 Y-4 E0.2 F4800\n", "G0 F900\n",
                                           "G1 E-90\n", "G1 X5 E-90\n", "G1 X1 X2\n", "G1 X4 S1\n", "G01 X3\n",
                                           "G1 X1 G1\n", "G1\tX2  Y-1.5\t\n", "G1 Y.\n", "G1 X1.2.3\n",
                                           # lines a run goes on across (GCodeMove.commutes) and ones it does not
                                           ";LAYER_CHANGE\n", ";TYPE:Skirt\n", "G92 E0\n", "G92 E2.5\n",
                                           "G92 X1 E0\n", "G92 E0 ;LAYER:2\n", "(note)\n", "M114\n", "G1 Y\n"])),
                max_size=60),
       st.sets(st.integers(1, 70), max_size=2), st.sampled_from([1, 3, 48]), st.sampled_from([1, 2, 5, 16]),
       st.sampled_from([Hot, Cold]), st.sampled_from([2, 4096]), st.booleans())
def test_runs_of_plain_lines_queue_what_line_by_line_queues(body, refuse, short, vector, hooks, run_lines, across):
    """The same moves (bit for bit), state, box and extruder reports and errors whether the plain lines' moves go
    to the planner one by one or gathered in runs (`move.PlainRun`, runs of every length: SHORT 1 batches even
    a run of one; VECTOR 1 takes even one line through numpy, `GCodeMove.plain_moves`; a hot and a cold
    hotend); a move the planner refuses in the middle of a run leaves the state as before its line. A run goes
    on across markers and G92 E (relative E), which then run after its moves with the E of their place (the
    layer count, the feature and the E offset compared), up to RUN_LINES lines, with run_across (the check's)."""
    text = "G1 Z20 F3000\nM83\n" + "".join(body)
    with tempfile.TemporaryDirectory() as tmp, pytest.MonkeyPatch.context() as mp:
        mp.setattr(move_module.PlainRun, "SHORT", short)
        mp.setattr(move_module.PlainRun, "VECTOR", vector)
        mp.setattr(interpreter_module, "RUN_LINES", run_lines)
        path = Path(tmp) / "part.gcode"
        path.write_bytes(text.encode("latin-1"))
        assert (run_file_with(RunPlanner(make_motion(), refuse), path, hooks(), across) ==
                run_file_with(RefusingPlanner(make_motion(), refuse), path, hooks(), across))


@pytest.mark.parametrize("refuse", [set(), {2}, {5}, {40}])
@pytest.mark.parametrize("vector", [1, 24])
def test_a_run_goes_on_across_a_sliced_layer_change(refuse, vector):
    """A sliced file's layer change (marker, travel, G92 E0, feed) inside a run of extruding lines: the G92 sets the
    E offset from the E of its place, not of the run's end, and a refusal before or after it leaves the layer
    count and the offset as line by line leaves them."""
    layer = "".join(f"G1 X{k % 7}.5 Y{k % 5}.25 E.03{k} ; perimeter\n" for k in range(30))
    text = "G1 Z20 F3000\nM83\n" + layer + ";LAYER_CHANGE\n;Z:0.4\nG1 Z20.2 F7800\nG92 E0\nG1 F1200\n" + layer
    with tempfile.TemporaryDirectory() as tmp, pytest.MonkeyPatch.context() as mp:
        mp.setattr(move_module.PlainRun, "VECTOR", vector)
        path = Path(tmp) / "part.gcode"
        path.write_bytes(text.encode("latin-1"))
        batched = run_file_with(RunPlanner(make_motion(), refuse), path)
        assert batched == run_file_with(RefusingPlanner(make_motion(), refuse), path)
        assert batched[1][5] == (1 if refuse in (set(), {40}) else 0)  # the layer count (moves 2, 5 before it)


def _plain_row_by_steps(raw):
    """(command, X, Y, Z, E, F) of a raw line as GCodeInterpreter's reader took it before PLAIN_MOVE: plain_text,
    PLAIN_LINE on the words, str.split, each of X Y Z E F at most once through float(); None if not plain."""
    s = parser_module.plain_text(raw)
    if not s or not parser_module.PLAIN_LINE.fullmatch(s):
        return None
    tokens = s.split()
    if tokens[0] not in ("G0", "G1"):
        return None
    got = dict.fromkeys("XYZEF")
    try:
        for t in tokens[1:]:
            if t[0] not in got or got[t[0]] is not None:
                return None
            got[t[0]] = float(t[1:])
    except ValueError:
        return None
    return (tokens[0], *got.values())


@settings(max_examples=1500, deadline=None)
@given(st.one_of(slicer_lines(), move_line(), move_line().map(lambda t: t[:-1] + " ; perimeter\n"),
                 st.tuples(st.sampled_from(["G1", "G0"]), st.lists(st.sampled_from("ZXYZEF"), max_size=6),
                           st.sampled_from(["", " ", " ;", " ; perimeter", ";LAYER:2", " ; LAYER 2", "\t;c"]),
                           st.sampled_from(["\n", "", "\r\n"]))
                 .map(lambda t: t[0] + "".join(f" {c}{k % 3 - 0.5:g}" for k, c in enumerate(t[1])) + t[2] + t[3])))
def test_plain_move_takes_only_lines_the_steps_take_with_the_same_words(raw):
    """PLAIN_MOVE's one match stands for the steps it replaced: a line it matches is plain by them too, with the
    same command and numbers (its groups through float()); lines it leaves go through the steps as before."""
    m = parser_module.PLAIN_MOVE.fullmatch(raw)
    if m is None:
        return
    c, z, x, y, z2, e, f = m.groups()
    expected = _plain_row_by_steps(raw)
    if z is not None and z2 is not None:  # Z twice: the reader leaves it to the steps, which refuse it
        assert expected is None
        return
    words = [None if v is None else float(v) for v in (x, y, z if z is not None else z2, e, f)]
    assert expected == (c, *words)
