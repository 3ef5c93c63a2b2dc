"""Klipper's extended commands that Mainsail and Fluidd send, on top of the `Host`: SAVE_GCODE_STATE,
RESTORE_GCODE_STATE, TURN_OFF_HEATERS, SET_FAN_SPEED, SET_GCODE_OFFSET
(SET_HEATER_TEMPERATURE and TEMPERATURE_WAIT are G-code commands of gcode/peripherals.py, which `check` follows).

    register(host)     adds them to the host's G-code registry (once per host), help texts in HELP

Heater names are Klipper's (`extruder`, `heater_bed`); the fan is the part fan (`fan`). SET_GCODE_OFFSET
shifts the G-code frame (the G92 offset the interpreter keeps) by the change of the offset, and with MOVE=1
moves the nozzle by it, so the G-code position stays where it was; `host.homing_origin_mm` (4,) is what
`gcode_move.homing_origin` reports. A G92 afterwards sets the frame anew (the offset is part of it).
"""

from __future__ import annotations

import copy

import numpy as np

from cdpr_printer.errors import GCodeError, GCodeErrorKind
from cdpr_printer.gcode.parser import GCodeLine

HELP = {
    "SAVE_GCODE_STATE": "Save the G-code state (modes, speed, factors, position): NAME= (default: default)",
    "RESTORE_GCODE_STATE": "Restore a saved G-code state: NAME=, MOVE=1 to go back to its position, MOVE_SPEED= (mm/s)",
    "TURN_OFF_HEATERS": "Turn every heater off",
    "SET_FAN_SPEED": "Set the part fan: FAN=fan SPEED= (0..1)",
    "SET_GCODE_OFFSET": "Offset the G-code frame: X= Y= Z= (mm) or X_ADJUST= Y_ADJUST= Z_ADJUST=, MOVE=1 to follow it",
}
HEATERS = {"extruder": "extruder", "heater_bed": "bed"}
FANS = ("fan",)
_STATE_FIELDS = ("absolute_coord", "absolute_extrude", "unit_mm", "feed_mm_s", "speed_factor", "extrude_factor")


def _error(line: GCodeLine, message: str) -> GCodeError:
    return GCodeError(f"{line.command}: {message}", command=line.command, kind=GCodeErrorKind.BAD_PARAMETER)


def register(host) -> None:
    saved: dict[str, object] = {}
    g = host.gcode

    def move_by(line: GCodeLine, delta_mm: np.ndarray, speed_mm_s: float | None) -> None:
        """A relative G1 by delta_mm (3,) at speed_mm_s (default: the current feed), the modes kept."""
        st = g.state
        params = {a: float(d) for a, d in zip("XYZ", delta_mm, strict=True) if abs(d) > 1e-9}
        if not params:
            return
        modes = tuple(getattr(st, f) for f in _STATE_FIELDS)
        st.absolute_coord, st.unit_mm = False, 1.0
        params["F"] = (speed_mm_s if speed_mm_s is not None else st.feed_mm_s) * 60.0
        try:
            host.execute(GCodeLine(line.line_no, line.offset, "G1", params))
        finally:
            for f, v in zip(_STATE_FIELDS, modes, strict=True):
                setattr(st, f, v)

    def save_state(line: GCodeLine) -> None:
        name = line.params.get("NAME", "default").lower()
        saved[name] = copy.deepcopy(g.state)

    def restore_state(line: GCodeLine) -> None:
        name = line.params.get("NAME", "default").lower()
        state = saved.get(name)
        if state is None:
            raise _error(line, f"unknown state {name!r} (SAVE_GCODE_STATE NAME={name} first)")
        st = g.state
        if str(line.params.get("MOVE", "0")) not in ("0", ""):
            speed = g.number(line, "MOVE_SPEED")
            if speed is not None and not speed > 0:
                raise _error(line, f"MOVE_SPEED={speed:g} must be positive (mm/s)")
            move_by(line, np.asarray(state.position_mm[:3]) - np.asarray(st.position_mm[:3]), speed)
        for f in _STATE_FIELDS:
            setattr(st, f, getattr(state, f))

    def turn_off_heaters(line: GCodeLine) -> None:
        for h in host.heaters.by_name.values():
            h.off()

    def set_fan(line: GCodeLine) -> None:
        fan = line.params.get("FAN", "")
        if fan not in FANS:
            raise _error(line, f"FAN={fan!r}: this printer has the part fan, FAN=fan")
        speed = g.number(line, "SPEED", 0.0)
        if not 0.0 <= speed <= 1.0:
            raise _error(line, f"SPEED={speed:g} must be within 0..1")
        host.set_fan(speed)

    def set_offset(line: GCodeLine) -> None:
        new = host.homing_origin_mm.copy()
        for i, axis in enumerate("XYZ"):
            value = g.number(line, axis)
            adjust = g.number(line, f"{axis}_ADJUST")
            if value is not None:
                new[i] = value
            if adjust is not None:
                new[i] += adjust
        delta = new - host.homing_origin_mm
        st = g.state
        # G-code = position − offset: a larger homing origin moves the same G-code position up
        st.offset_mm[:3] += delta[:3]
        host.homing_origin_mm = new
        if str(line.params.get("MOVE", "0")) not in ("0", "") and np.any(np.abs(delta[:3]) > 1e-9):
            move_by(line, delta[:3], g.number(line, "MOVE_SPEED"))

    r = g.register
    r("SAVE_GCODE_STATE", save_state, HELP["SAVE_GCODE_STATE"])
    r("RESTORE_GCODE_STATE", restore_state, HELP["RESTORE_GCODE_STATE"])
    r("TURN_OFF_HEATERS", turn_off_heaters, HELP["TURN_OFF_HEATERS"])
    r("SET_FAN_SPEED", set_fan, HELP["SET_FAN_SPEED"])
    r("SET_GCODE_OFFSET", set_offset, HELP["SET_GCODE_OFFSET"])

