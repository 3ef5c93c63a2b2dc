"""The extruder's rules as the interpreter asks them when a line is queued (gcode/extrusion.py), a refused line
leaving the G-code state as it was, and the heater commands `check` follows (hooks.FollowedHeaters).

Expected values are worked by hand from the test extruder of tests/machines.py: filament 1.75 mm, so
π/4 · 1.75² = 2.40528 mm² of filament section; nozzle 0.4 mm; Klipper's defaults 4 · 0.4² = 0.64 mm² and 50 mm.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from machines import make_extruder, make_motion, make_platform, make_volume
from test_gcode_parser import RecordingPlanner

from cdpr_printer.errors import GCodeError, GCodeErrorKind
from cdpr_printer.gcode.hooks import FollowedHeaters, RecordingHooks
from cdpr_printer.gcode.interpreter import GCodeInterpreter
from cdpr_printer.gcode.parser import parse_lines

FILAMENT_AREA_MM2 = math.pi / 4 * 1.75**2  # 2.40528 mm²
# the test interpreter starts at its home pose: G-code X0 Y0 Z150 (home z 0.3 m, tool offset −0.05, origin 0.1)
START = "G90\nM83\nG1 X0 Y0 Z10 F6000\n"


class Hotend(RecordingHooks):
    """Hooks with a hotend at a fixed temperature."""

    def __init__(self, celsius: float):
        super().__init__()
        self.celsius = celsius

    def hotend_temperature_c(self) -> float:
        return self.celsius


def make(hooks=None, **extruder):
    planner = RecordingPlanner(make_motion())
    hooks = hooks if hooks is not None else Hotend(210.0)
    it = GCodeInterpreter(planner, make_volume(), make_platform(), make_extruder(**extruder), hooks)
    return it, planner, hooks


def run(it, text):
    it.run(parse_lines(text.splitlines(True)), finish=False)


def refused(it, text) -> GCodeError:
    with pytest.raises(GCodeError) as err:
        run(it, text)
    return err.value


def m114(it, hooks) -> str:
    run(it, "M114\n")
    return hooks.calls[-1][1]


# --- cross-section ----------------------------------------------------------------------------------------

def test_g1_x1_e999_is_refused_with_its_cross_section_from_the_filament_diameter():
    it, planner, _ = make()
    run(it, START)
    n = len(planner.moves)
    err = refused(it, "G1 X1 E999\n")
    # 999 mm of 1.75 mm filament over 1 mm of travel: a 2402.877 mm² bead against 0.64 mm²
    assert 999 * FILAMENT_AREA_MM2 == pytest.approx(2402.877, abs=1e-3)
    assert "cross-section of 2402.877 mm²" in err.reason and "max_extrude_cross_section 0.64 mm²" in err.reason
    assert err.line_no == 1 and err.command == "G1" and err.kind is GCodeErrorKind.REFUSED
    assert len(planner.moves) == n  # nothing queued


def test_the_cross_section_limit_is_where_the_bead_reaches_it_and_configurable():
    it, planner, _ = make()
    run(it, START)
    # 10 mm of travel at 0.64 mm²: 6.4 / 2.40528 = 2.66081 mm of filament; 2.6608 passes, 2.67 does not
    run(it, "G1 X10 E2.6608\n")
    assert planner.moves[-1][1] == pytest.approx(2.6608e-3)
    assert refused(it, "G1 X20 E2.67\n").reason.count("mm²") == 2
    wide, planner, _ = make(max_extrude_cross_section_m2=2e-6)  # 2 mm²: 20 / 2.40528 = 8.315 mm over 10 mm
    run(wide, START + "G1 X10 E8.3\n")
    assert planner.moves[-1][1] == pytest.approx(8.3e-3)
    assert "over max_extrude_cross_section 2 mm²" in refused(wide, "G1 X20 E8.4\n").reason


def test_a_tiny_extrusion_passes_whatever_its_travel_as_klipper_lets_it():
    it, planner, _ = make()
    run(it, START)
    # at most one nozzle diameter of the largest bead: 0.4 mm × 0.64 mm² = 0.256 mm³ = 0.10643 mm of filament
    tiny_mm = 0.4 * 0.64 / FILAMENT_AREA_MM2
    assert tiny_mm == pytest.approx(0.10643, abs=1e-5)
    run(it, "G1 X0.001 E0.106\n")  # 0.106 mm over 1 µm: 255 mm² of "bead", yet tiny
    assert planner.moves[-1][1] == pytest.approx(0.106e-3)
    assert "cross-section" in refused(it, "G1 X0.002 E0.107\n").reason


def test_an_arc_counts_its_whole_length_not_each_chord():
    it, planner, _ = make()
    run(it, START + "G1 X10 Y0\n")
    n = len(planner.moves)
    # a half circle of radius 10 mm is 31.416 mm long: 0.64 mm² × 31.416 / 2.40528 = 8.359 mm of filament
    run(it, "G2 X-10 Y0 I-10 J0 E8.3\n")
    assert len(planner.moves) - n > 10 and planner.moves[-1][1] == pytest.approx(8.3e-3)
    n = len(planner.moves)
    assert "cross-section" in refused(it, "G2 X10 Y0 I10 J0 E8.4\n").reason
    assert len(planner.moves) == n  # not one chord of the refused arc queued


def test_the_extrusion_factor_counts_in_the_filament_fed():
    it, _, _ = make()
    run(it, START + "G1 X10 E2.6\n")  # 2.6 mm over 10 mm: 0.625 mm²
    run(it, "M221 S110\n")
    assert "2.860 mm of filament" in refused(it, "G1 X20 E2.6\n").reason  # × 1.1 is 0.688 mm²


# --- extrude-only and retraction distance ----------------------------------------------------------------

def test_an_extrude_only_move_and_a_retraction_feed_at_most_max_extrude_only_distance():
    it, planner, _ = make()
    run(it, START + "G1 E50\nG1 E-50\nG1 X5 E-50\n")  # 50 mm each way is the limit, inclusive
    assert [m[1] for m in planner.moves[-3:]] == pytest.approx([0.05, 0.0, -0.05])
    assert "an extrude-only move of 50.100 mm" in refused(it, "G1 E50.1\n").reason
    assert "a retraction of 60.000 mm" in refused(it, "G1 X10 E-60\n").reason
    short, _, _ = make(max_extrude_only_distance_m=0.01)
    run(short, START)
    assert "exceeds max_extrude_only_distance 10 mm" in refused(short, "G1 E10.5\n").reason


def test_firmware_retraction_obeys_the_extrude_only_distance():
    it, _, _ = make()
    run(it, START + "SET_RETRACTION RETRACT_LENGTH=60\n")
    err = refused(it, "G10\n")
    assert err.command == "G10" and "a retraction of 60.000 mm" in err.reason
    assert not it.retraction.retracted  # the refused G10 retracted nothing


# --- cold extrusion ---------------------------------------------------------------------------------------

def test_a_cold_hotend_refuses_every_line_that_moves_the_filament_and_only_those():
    it, planner, _ = make(Hotend(25.0))
    run(it, START + "G1 X10\nG1 X20 F1200\n")  # travel is not refused
    n = len(planner.moves)
    for text in ("G1 X30 E1", "G1 E-0.5", "G10", "G2 X40 Y0 I5 J0 E0.5"):
        err = refused(it, text + "\n")
        assert ("cold extrusion prevented: the hotend is at 25.0 °C, below min_extrude_temp 170 °C"
                in err.reason), text
    assert len(planner.moves) == n


def test_a_refused_g1_e5_leaves_the_gcode_position_and_e_where_they_were():
    it, planner, hooks = make(Hotend(25.0))
    run(it, START)
    before = m114(it, hooks)
    assert "E:0.000" in before
    refused(it, "G1 X7 E5 F300\n")
    assert m114(it, hooks) == before and it.e_m == 0.0
    assert it.state.feed_mm_s == pytest.approx(100.0)  # the refused line's F300 did not stay either
    hooks.celsius = 210.0
    run(it, "G1 X10\n")  # the next move does not feed the refused 5 mm
    assert planner.moves[-1][1] == 0.0 and planner.moves[-1][2] == pytest.approx(0.1)


def test_a_refused_arc_leaves_the_position_at_its_start():
    it, planner, hooks = make()
    run(it, START + "G1 X140 Y0\n")
    before = m114(it, hooks)
    n = len(planner.moves)
    # a full circle of radius 10 about X150 crosses the box face at X150 at its first chord
    err = refused(it, "G3 X140 Y0 I10 J0 E1\n")
    assert err.kind is GCodeErrorKind.OUTSIDE_BOX
    assert m114(it, hooks) == before and len(planner.moves) == n


def test_a_refused_line_keeps_the_modal_state_and_the_retraction():
    it, _, hooks = make(Hotend(25.0))
    run(it, START + "G91\nM82\n")
    state = (it.state.absolute_coord, it.state.absolute_extrude, it.state.unit_mm)
    with pytest.raises(GCodeError):
        run(it, "G1 X1 E1\n")
    assert (it.state.absolute_coord, it.state.absolute_extrude, it.state.unit_mm) == state
    assert np.array_equal(it.state.offset_mm, np.zeros(4))


# --- the heater commands followed (what `check` answers) ------------------------------------------------

def test_followed_heaters_count_a_temperature_only_once_it_is_waited_for():
    hooks = FollowedHeaters({"extruder": 25.0, "heater_bed": 25.0})
    it, planner, _ = make(hooks)
    run(it, START + "M104 S200\n")
    assert "25.0 °C" in refused(it, "G1 X10 E1\n").reason  # set, not waited for
    run(it, "M109 S200\nG1 X10 E1\n")
    run(it, "M104 S0\nG1 X20 E-1\n")  # lowered without a wait: still hot when the retraction is queued
    run(it, "M109 S150\n")
    assert "150.0 °C" in refused(it, "G1 X30 E1\n").reason
    run(it, "TEMPERATURE_WAIT SENSOR=extruder MINIMUM=180\nG1 X30 E1\n")
    assert hooks.hotend_temperature_c() == 180.0
    run(it, "SET_HEATER_TEMPERATURE HEATER=extruder TARGET=0\nTEMPERATURE_WAIT SENSOR=extruder MAXIMUM=60\n")
    assert "60.0 °C" in refused(it, "G1 X40 E1\n").reason
    run(it, "M190 S70\n")
    assert hooks.temperature_c["heater_bed"] == 70.0 and hooks.hotend_temperature_c() == 60.0


# --- heater commands and names ------------------------------------------------------------------------------

def test_heater_commands_name_klippers_heaters_and_refuse_others():
    it, planner, hooks = make()
    run(it, "SET_HEATER_TEMPERATURE HEATER=extruder TARGET=205\nSET_HEATER_TEMPERATURE HEATER=heater_bed\n"
            "TEMPERATURE_WAIT SENSOR=heater_bed MINIMUM=55 MAXIMUM=65\nM104 T0 S190\n")
    assert hooks.calls == [("set_temperature", "extruder", 205.0, False),
                           ("set_temperature", "heater_bed", 0.0, False),
                           ("wait_temperature", "heater_bed", 55.0, 65.0),
                           ("set_temperature", "extruder", 190.0, False)]
    assert ("flush",) in planner.calls  # the wait comes after the queued moves
    hooks.calls.clear()
    cases = {"SET_HEATER_TEMPERATURE HEATER=chamber TARGET=40": "unknown heater HEATER='chamber'",
             "TEMPERATURE_WAIT SENSOR=bed MINIMUM=50": "unknown heater SENSOR='bed'",
             "TEMPERATURE_WAIT SENSOR=extruder": "needs MINIMUM= or MAXIMUM=",
             "TEMPERATURE_WAIT SENSOR=extruder MINIMUM=200 MAXIMUM=190": "MINIMUM=200 is above MAXIMUM=190",
             "SET_HEATER_TEMPERATURE TARGET=40": "needs HEATER=",
             "SET_HEATER_TEMPERATURE HEATER=extruder TARGET=-5": "TARGET=-5 must not be negative",
             "M104 T1 S200": "T1 does not exist", "M109 S-10": "-10 degC must not be negative"}
    for text, message in cases.items():
        err = refused(it, text + "\n")
        assert message in err.reason, text
    assert hooks.calls == []  # no refused line reached a heater
