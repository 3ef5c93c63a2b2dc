"""`check` refuses what `print` refuses, at the same line: the same file through `check_file` and through a
`Host` printing on the simulated bus. Also what the console sees of a refused line, TEMPERATURE_WAIT on the
host, SET_PRELOAD refused before it streams, and a file without motion (with no NaN in the JSON)."""

from __future__ import annotations

import json
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from cdpr_printer.cli.main import main
from cdpr_printer.config.loader import load_machine
from cdpr_printer.errors import GCodeError
from cdpr_printer.host.preflight import check_file
from cdpr_printer.launch import make_host

ROOT = Path(__file__).resolve().parent.parent
CFG = ROOT / "machine.cfg"
MACHINE = load_machine(CFG)
EXTRUDER = 8  # the ninth axis of the bus feedback

# (G-code, the line both must refuse, the check's kind)
REFUSED = {
    "cold, M104 without a wait": ("G28\nM104 S200\nG1 X10 Y0 E2 F1200\n", 3, "cold_extrusion"),
    "cold, no heater command": ("G28\nG1 X5 F3000\nG10\n", 3, "cold_extrusion"),
    "cold after a lower wait": ("M109 S150\nG28\nM83\nG1 X5 E0.1 F1200\n", 4, "cold_extrusion"),
    "999 mm over 1 mm": ("M109 S200\nG28\nM83\nG1 X1 E999 F1200\n", 4, "cross_section"),
    "60 mm extrude-only": ("M109 S200\nG28\nM83\nG1 E60 F300\n", 4, "extrude_only"),
}


def write(tmp_path, text, name="part.gcode") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def same(message: str) -> str:
    return re.sub(r"is at [0-9.]+ °C", "is at … °C", message)


def new_host(state_dir, machine=MACHINE, **kw):
    host = make_host(machine, state_dir, **kw)
    host.start()
    return host


@pytest.mark.parametrize("case", sorted(REFUSED))
def test_check_and_print_refuse_the_same_line(tmp_path, case):
    text, line, kind = REFUSED[case]
    path = write(tmp_path, text)
    report = check_file(MACHINE, path)
    assert [(v.line_no, v.kind) for v in report.violations] == [(line, kind)]
    host = new_host(tmp_path / "state")
    try:
        e0 = host.bus.feedback.position_rad[EXTRUDER]
        with pytest.raises(GCodeError) as err:
            host.run_file(path)
        assert err.value.line_no == line and err.value.source == str(path)
        # the same sentence, from the same rule (the hotend's temperature: the heater's, the one waited for)
        assert same(report.violations[0].detail) in same(str(err.value))
        assert abs(host.bus.feedback.position_rad[EXTRUDER] - e0) < 1e-6  # the extruder did not move
    finally:
        host.close()


def test_a_file_both_accept_passes_the_check_and_prints(tmp_path):
    text = ("M104 S200\nM109 S200\nG28\nM83\nG1 X10 Y0 F3000\nG1 X20 Y0 E0.5 F1200\nG10\n"
            "SET_HEATER_TEMPERATURE HEATER=extruder TARGET=0\nG11\n")  # G11 after a target cut: still hot
    path = write(tmp_path, text)
    assert check_file(MACHINE, path).ok
    host = new_host(tmp_path / "state")
    try:
        stats = host.run_file(path)
        assert stats.filament_m == pytest.approx(0.5e-3, abs=1e-6)  # the retraction and its recovery cancel
    finally:
        host.close()


def test_a_refused_console_line_leaves_e_where_it_was(tmp_path):
    said = []
    host = new_host(tmp_path, respond=said.append)
    try:
        host.run_line("G28")
        host.flush()
        e0 = host.bus.feedback.position_rad[EXTRUDER]
        with pytest.raises(GCodeError, match="cold extrusion prevented"):
            host.run_line("G1 E5 F300", line_no=2)
        host.run_line("M114")
        assert " E:0.000 " in said[-1]
        host.run_line("G1 X10 F3000")  # with E still at 5 this would feed it, cold
        host.flush()
        assert abs(host.bus.feedback.position_rad[EXTRUDER] - e0) < 1e-6
        assert host.pose[0] == pytest.approx(0.010, abs=1e-4)  # and the travel ran
    finally:
        host.close()


def test_temperature_wait_holds_until_the_hotend_is_within_its_bounds(tmp_path):
    host = new_host(tmp_path)
    try:
        host.run_line("SET_HEATER_TEMPERATURE HEATER=extruder TARGET=200")
        host.run_line("TEMPERATURE_WAIT SENSOR=extruder MINIMUM=180")
        hot = host.heaters["extruder"]
        assert 180.0 <= hot.temperature_c < 200.0 + hot.cfg.tolerance_c  # it waited for the bound, not the target
        host.run_line("G28")
        host.run_line("G1 X10 E0.5 F1200")  # now hot enough
        host.flush()
    finally:
        host.close()


def test_set_preload_that_the_motors_cannot_hold_is_refused_before_anything_streams(tmp_path):
    # 3 N·m motors: the home pose at the default 30 N reference needs 2.11 N·m, at 60 N 3.86 N·m
    machine = replace(MACHINE, motor=replace(MACHINE.motor, torque_max_nm=3.0))
    host = new_host(tmp_path, machine=machine)
    try:
        level = host.robot.t_ref_n
        targets = host._last_targets.copy()
        before = host.bus.feedback.position_rad.copy()
        with pytest.raises(GCodeError, match=r"SET_PRELOAD: LEVEL=60 N is not feasible at the present pose .*"
                                             r"motor torque above 3\.0") as err:
            host.run_line("SET_PRELOAD LEVEL=60", line_no=4)
        assert err.value.line_no == 4
        assert host.robot.t_ref_n == level and np.array_equal(host._last_targets, targets)
        assert np.allclose(host.bus.feedback.position_rad, before, atol=1e-9)
        host.run_line("SET_PRELOAD LEVEL=35")  # 2.4 N·m: accepted and streamed
        assert host.robot.t_ref_n == 35.0 and not np.array_equal(host._last_targets, targets)
    finally:
        host.close()


# --- a file without motion ------------------------------------------------------------------------------

def _no_nan(text):
    raise AssertionError(f"not JSON: {text}")


@pytest.mark.parametrize("text", ["", "; a comment only\n\n", "M104 S200\nM106 S255\nG4 P100\n"])
def test_a_file_without_motion_is_refused_and_its_json_is_strict(tmp_path, capsys, text):
    path = write(tmp_path, text)
    assert main(["check", str(path), "--json", "--config", str(CFG)]) == 1
    report = json.loads(capsys.readouterr().out, parse_constant=_no_nan)  # NaN / Infinity would raise
    assert not report["ok"] and [v["kind"] for v in report["violations"]] == ["no_motion"]
    assert report["violations"][0]["line_no"] == 0
    sampled = "G4" in text  # a dwell holds the pose: samples, and their tensions, but no motion
    assert (report["tension_min_n"] is None) is not sampled
    assert main(["check", str(path), "--config", str(CFG)]) == 1
    out = capsys.readouterr().out
    assert "nan" not in out.lower() and f"{path}: no_motion: the file moves nothing" in out
    assert ("tension:             not sampled" in out) is not sampled


def test_plan_refuses_what_print_refuses_at_its_line(tmp_path, capsys):
    text, line, _kind = REFUSED["cold, M104 without a wait"]
    path = write(tmp_path, text)
    assert main(["plan", str(path), "--config", str(CFG)]) == 1
    assert f"{path}:{line}: G1: cold extrusion prevented" in capsys.readouterr().err
