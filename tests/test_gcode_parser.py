"""G-code parser and command state machine: words, comments, markers, checksums, extended commands,
streaming with offsets, modal state and dispatch to the host hooks."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cdpr_printer.errors import GCodeError
from cdpr_printer.gcode.interpreter import GCodeInterpreter, RecordingHooks
from cdpr_printer.gcode.parser import checksum, parse_line, parse_lines, read_file

DOCS = Path(__file__).resolve().parent.parent / "docs" / "gcode.md"

LETTERS = "XYZEFABCIJKPRST"
numbers = st.decimals(min_value=-10000, max_value=10000, places=4, allow_nan=False, allow_infinity=False)


@st.composite
def valid_lines(draw):
    command = draw(st.sampled_from(["G0", "G1", "G2", "G92", "M104", "M106", "M204", "G4"]))
    letters = draw(st.lists(st.sampled_from(LETTERS), unique=True, max_size=6))
    values = [draw(numbers) for _ in letters]
    spaced = draw(st.booleans())
    lower = draw(st.booleans())
    sep = " " if spaced else ""
    text = command + "".join(f"{sep}{letter}{value}" for letter, value in zip(letters, values, strict=True))
    if lower:
        text = text.lower()
    if draw(st.booleans()):
        text += " ; a comment (with parens)"
    return text, command, {letter: float(value) for letter, value in zip(letters, values, strict=True)}


@settings(max_examples=300, deadline=None)
@given(valid_lines())
def test_random_valid_lines_parse_to_the_same_words(case):
    text, command, words = case
    line = parse_line(text + "\n", 7, 123)
    assert line.command == command
    assert line.params == words
    assert (line.line_no, line.offset) == (7, 123)


@settings(max_examples=500, deadline=None)
@given(st.text(alphabet=st.characters(codec="latin-1"), max_size=40), st.integers(1, 10**6))
def test_random_garbage_parses_or_raises_a_gcode_error_with_its_line_number(text, line_no):
    text = text.replace("\n", " ").replace("\r", " ")
    try:
        line = parse_line(text, line_no)
    except GCodeError as e:
        assert e.line_no == line_no
        assert str(e).startswith(f"line {line_no}:")
        return
    if line is not None:
        assert line.line_no == line_no
        assert all(isinstance(v, float) and math.isfinite(v) for v in line.params.values()) or line.extended


def test_words_without_spaces_lower_case_and_leading_zeros():
    assert parse_line("g01x10.5Y-2e.25f1200").params == {"X": 10.5, "Y": -2.0, "E": 0.25, "F": 1200.0}
    assert parse_line("G1 X 10 Y 20").params == {"X": 10.0, "Y": 20.0}
    assert parse_line("G01 X1").command == "G1"


def test_comments_are_removed_and_markers_kept():
    assert parse_line("G1 X1 (move) Y2 ; go").params == {"X": 1.0, "Y": 2.0}
    assert parse_line("; just a comment") is None
    assert parse_line("   ") is None
    for text, marker, value in [(";LAYER:12", "LAYER", "12"), (";LAYER_CHANGE", "LAYER", ""),
                                (";TYPE:External perimeter", "TYPE", "External perimeter"),
                                (";TYPE:WALL-OUTER", "TYPE", "WALL-OUTER"),
                                ("; layer 3, Z = 0.600", "LAYER", "3"),
                                ("; feature outer perimeter", "TYPE", "outer perimeter"),
                                ("; FEATURE: Outer wall", "TYPE", "Outer wall")]:
        line = parse_line(text)
        assert (line.command, line.marker, line.marker_value) == ("", marker, value), text


def test_checksums_are_verified():
    body = "N42 G1 X10 Y20"
    good = f"{body}*{checksum(body)}"
    line = parse_line(good, 3)
    assert line.host_line == 42 and line.params == {"X": 10.0, "Y": 20.0}
    bad = f"{body}*{(checksum(body) + 1) % 256}"
    with pytest.raises(GCodeError, match="checksum mismatch") as err:
        parse_line(bad, 3)
    assert err.value.line_no == 3
    assert checksum("N1 G28") == (ord("N") ^ ord("1") ^ ord(" ") ^ ord("G") ^ ord("2") ^ ord("8"))


def test_extended_commands_take_name_value_parameters():
    line = parse_line("SET_VELOCITY_LIMIT VELOCITY=120 accel=3000 SQUARE_CORNER_VELOCITY=5")
    assert line.command == "SET_VELOCITY_LIMIT" and line.extended
    assert line.params == {"VELOCITY": "120", "ACCEL": "3000", "SQUARE_CORNER_VELOCITY": "5"}
    assert parse_line('M117 Hello World 3D').text == "Hello World 3D"
    with pytest.raises(GCodeError):
        parse_line("SET_VELOCITY_LIMIT 120")


def test_bad_words_are_errors_naming_the_line():
    for text in ["G1 X1.2.3", "G1 X", "G1 X1 X2", "@!", "G1 (open", "1234"]:
        with pytest.raises(GCodeError) as err:
            parse_line(text, 9)
        assert err.value.line_no == 9, text


def test_streaming_reports_line_numbers_and_byte_offsets(tmp_path):
    text = "G28\r\n; comment\r\nG1 X1 Y2\r\n\r\n;TYPE:Skirt\r\nM104 S200\r\n"
    path = tmp_path / "f.gcode"
    path.write_bytes(text.encode())
    lines = list(read_file(path))
    assert [(x.line_no, x.command) for x in lines] == [(1, "G28"), (3, "G1"), (5, ""), (6, "M104")]
    raw = text.encode()
    for line in lines:
        assert raw[line.offset:].decode().startswith(text.splitlines(True)[line.line_no - 1])
    resumed = list(read_file(path, first_line=3, first_offset=lines[1].offset))
    assert [x.line_no for x in resumed] == [3, 5, 6]


def test_reader_is_lazy():
    def endless():
        while True:
            yield "G1 X1\n"

    it = parse_lines(endless())
    assert next(it).command == "G1" and next(it).line_no == 2


# --- the command state machine --------------------------------------------------------------------------

class RecordingPlanner:
    """Records what the interpreter asks of the planner."""

    def __init__(self, motion):
        self.motion = motion
        self.moves = []
        self.calls = []
        self._limits = {"velocity_m_s": 0.2, "accel_m_s2": 3.0, "jerk_m_s3": 100.0,
                        "square_corner_velocity_m_s": 0.005, "extruder_velocity_m_s": 0.05}

    def set_position(self, tip, e):
        self.calls.append(("set_position", tuple(tip), e))

    def add_move(self, target, e_m, feed_m_s, line_no, offset):
        self.moves.append((np.array(target), e_m, feed_m_s, line_no))

    def dwell(self, seconds, line_no, offset):
        self.calls.append(("dwell", seconds))

    def flush(self):
        self.calls.append(("flush",))

    def set_limits(self, **kw):
        self.calls.append(("set_limits", kw))
        self._limits.update(kw)

    def limits(self):
        return dict(self._limits)


@pytest.fixture
def interp():
    from machines import make_extruder, make_motion, make_platform, make_volume

    planner = RecordingPlanner(make_motion())
    hooks = RecordingHooks()
    it = GCodeInterpreter(planner, make_volume(), make_platform(), make_extruder(), hooks)
    return it, planner, hooks


def run(it, text):
    it.run(parse_lines(text.splitlines(True)), finish=False)


def gcode_xyz(move):
    return (move[0][:3] - np.array([0.0, 0.0, 0.1])) * 1e3


def test_absolute_relative_and_g92_offsets(interp):
    it, planner, _ = interp
    run(it, "G90\nG1 X10 Y5 Z1 F600\nG91\nG1 X1 Y1\nG90\nG92 X0 Y0\nG1 X2\nG92 E0\nG1 E5\nM83\nG1 E1\n")
    xyz = [gcode_xyz(m) for m in planner.moves]
    assert np.allclose(xyz[0], [10, 5, 1]) and np.allclose(xyz[1], [11, 6, 1])
    assert np.allclose(xyz[2], [13, 6, 1])  # G92 X0 at X11, then X2 is machine X13
    assert planner.moves[3][1] == pytest.approx(5e-3) and planner.moves[4][1] == pytest.approx(6e-3)
    assert planner.moves[0][2] == pytest.approx(0.01)  # F600 mm/min


def test_units_speed_and_extrusion_factors(interp):
    it, planner, _ = interp
    run(it, "G20\nG1 X1 Z1 F60\nG21\nM220 S50\nM221 S200\nG1 X30 E1 F6000\n")
    assert np.allclose(gcode_xyz(planner.moves[0]), [25.4, 0, 25.4])
    assert planner.moves[0][2] == pytest.approx(25.4e-3)
    assert planner.moves[1][2] == pytest.approx(0.05) and planner.moves[1][1] == pytest.approx(2e-3)


def test_orientation_words_are_degrees(interp):
    it, planner, _ = interp
    run(it, "G1 Z1 A10 B-5 C90 F600\n")
    assert np.allclose(planner.moves[0][0][3:], np.radians([10, -5, 90]))


def test_firmware_retraction_uses_its_settings_and_keeps_the_gcode_e(interp):
    it, planner, hooks = interp
    run(it, "G1 Z1 E2 F600\nSET_RETRACTION RETRACT_LENGTH=1.5 RETRACT_SPEED=30 UNRETRACT_EXTRA_LENGTH=0.1\n"
            "G10\nG10\nG11\nM114\n")
    e = [m[1] for m in planner.moves]
    assert e == pytest.approx([2e-3, 0.5e-3, 2.1e-3])
    assert planner.moves[1][2] == pytest.approx(0.03)
    assert "E:2.000" in hooks.calls[-1][1]


def test_arcs_go_through_the_planner_in_chords(interp):
    it, planner, _ = interp
    run(it, "G1 X10 Y0 Z1 F600\nG2 X0 Y-10 I-10 J0 E3\n")
    arc = planner.moves[1:]
    assert len(arc) > 10
    xyz = np.array([gcode_xyz(m) for m in arc])
    assert np.allclose(np.hypot(xyz[:, 0], xyz[:, 1]), 10.0)
    assert np.allclose(xyz[-1], [0, -10, 1]) and arc[-1][1] == pytest.approx(3e-3)
    assert np.all(np.diff([m[1] for m in arc]) > 0)


def test_home_moves_to_the_park_pose(interp):
    it, planner, _ = interp
    run(it, "G1 X10 Z5 F600\nG28 X Y\n")
    park_tip = np.array([0.0, 0.0, 0.30, 0, 0, 0])  # park pose z 0.35 plus the tool offset −0.05
    assert np.allclose(planner.moves[-1][0], park_tip) and planner.moves[-1][2] == math.inf


def test_host_commands_reach_the_hooks(interp):
    it, planner, hooks = interp
    run(it, "M104 S210\nM109 S215\nM140 S60\nM190 S65\nM106 S127.5\nM107\nM105\nM117 Hi there\nM118 Msg\n"
            "M73 P40 R3\nM18\nM84\nT0\n")
    assert hooks.calls[:4] == [("set_temperature", "extruder", 210.0, False),
                               ("set_temperature", "extruder", 215.0, True),
                               ("set_temperature", "heater_bed", 60.0, False),
                               ("set_temperature", "heater_bed", 65.0, True)]
    assert ("set_fan", 0.5) in hooks.calls and ("set_fan", 0.0) in hooks.calls
    assert ("display", "Hi there") in hooks.calls and ("respond", "Msg") in hooks.calls
    assert ("progress", 40.0, 180.0) in hooks.calls and hooks.names().count("motors_off") == 2
    assert planner.calls.count(("flush",)) >= 4  # waits and motors-off come after the queued moves


def test_limits_commands_set_the_planner(interp):
    it, planner, hooks = interp
    run(it, "M203 X300 Y200 Z500 E40\nM204 P1000 T2000\nM205 X8\nSET_VELOCITY_LIMIT VELOCITY=150 JERK=50000\n"
            "SET_VELOCITY_LIMIT\nM400\nG4 P250\nG4 S1.5\n")
    lim = planner.limits()
    assert lim["velocity_m_s"] == pytest.approx(0.15) and lim["accel_m_s2"] == pytest.approx(1.0)
    assert lim["square_corner_velocity_m_s"] == pytest.approx(0.008) and lim["jerk_m_s3"] == pytest.approx(50)
    assert lim["extruder_velocity_m_s"] == pytest.approx(0.04)
    assert "max_velocity: 150.000" in hooks.calls[-1][1]
    assert ("dwell", 0.25) in planner.calls and ("dwell", 1.5) in planner.calls


def test_unknown_command_is_an_error_naming_the_line_and_nothing_moves(interp):
    it, planner, _ = interp
    with pytest.raises(GCodeError, match="unknown command M999") as err:
        run(it, "G1 Z1 F600\nM999\nG1 X5\n")
    assert err.value.line_no == 2 and len(planner.moves) == 1
    with pytest.raises(GCodeError):
        run(it, "SET_VELOCITY_LIMIT SPEED=3\n")
    with pytest.raises(GCodeError, match="emergency stop"):
        run(it, "M112\n")


def test_every_command_has_one_line_help_documented_in_docs(interp):
    it, _, hooks = interp
    run(it, "HELP\n")
    assert len([c for c in hooks.calls if c[0] == "respond"]) == len(it.commands)
    docs = DOCS.read_text()
    for name, command in it.commands.items():
        assert re.search(rf"`{name}`", docs), name
        assert command.help in docs, name
