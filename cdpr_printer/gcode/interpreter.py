"""The G-code command registry and state machine: what each command does to the planner and the host.

Every command is registered with a handler and a one-line help text (HELP lists them). The state is
Klipper's gcode_move: absolute/relative coordinates and extrusion, G92 offsets, units, feed rate, the
M220/M221 factors and firmware retraction. G-code millimetres, mm/min and degrees are converted to SI
here, once: robot tip = volume.origin_m + G-code XYZ; the printing box applies to the tip. Heaters,
fans, motors and the display belong to the host (`HostHooks`); `RecordingHooks` records the calls.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from cdpr_printer.errors import GCodeError
from cdpr_printer.gcode import arcs
from cdpr_printer.gcode.parser import GCodeLine
from cdpr_printer.motion.trajectory import platform_to_tip

MM = 1e-3
DEG = math.pi / 180.0
_BOX_EPS_M = 1e-9
MOVE_HELP = "Move in a straight line: X Y Z (mm), E (mm), F (mm/min), A B C (platform tilt, deg)"


class HostHooks:
    """What the G-code front end asks of the rest of the host; the default does nothing.

    Temperatures in °C, fan speed as a fraction 0..1, progress in percent.
    """

    def set_temperature(self, heater: str, celsius: float, wait: bool, tolerance_c: float | None = None):
        pass

    def temperatures(self) -> str:
        return "T:0.0 /0.0 B:0.0 /0.0"

    def set_fan(self, speed: float) -> None:
        pass

    def motors_off(self) -> None:
        pass

    def motion_done(self) -> None:
        """The planner has flushed (M400, M18/M84, end of input): everything queued with the moves is due."""

    def display(self, message: str) -> None:
        pass

    def respond(self, message: str) -> None:
        pass

    def progress(self, percent: float, remaining_s: float | None) -> None:
        pass

    def emergency_stop(self, reason: str) -> None:
        pass

    def tool(self, index: int) -> None:
        pass


class RecordingHooks(HostHooks):
    """HostHooks that records every call as (name, args...) in `calls`, for tests and dry runs."""

    def __init__(self):
        self.calls: list[tuple] = []

    def set_temperature(self, heater, celsius, wait, tolerance_c=None):
        self.calls.append(("set_temperature", heater, celsius, wait))

    def temperatures(self):
        self.calls.append(("temperatures",))
        return super().temperatures()

    def set_fan(self, speed):
        self.calls.append(("set_fan", speed))

    def motors_off(self):
        self.calls.append(("motors_off",))

    def display(self, message):
        self.calls.append(("display", message))

    def respond(self, message):
        self.calls.append(("respond", message))

    def progress(self, percent, remaining_s):
        self.calls.append(("progress", percent, remaining_s))

    def emergency_stop(self, reason):
        self.calls.append(("emergency_stop", reason))

    def tool(self, index):
        self.calls.append(("tool", index))

    def names(self) -> list[str]:
        return [c[0] for c in self.calls]


@dataclass(frozen=True)
class Command:
    name: str
    handler: Callable[[GCodeLine], None]
    help: str


@dataclass
class Retraction:
    """Firmware retraction settings (G10/G11, SET_RETRACTION), SI."""

    length_m: float
    speed_m_s: float
    unretract_extra_m: float
    unretract_speed_m_s: float
    retracted: bool = False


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


class GCodeInterpreter:
    """Runs parsed G-code lines against a planner and the host hooks.

    planner: the look-ahead planner (`planner.Planner` or anything with add_move, dwell, flush,
    set_limits, limits). volume, platform, extruder: from machine.py. source names the file in errors.
    """

    def __init__(self, planner, volume, platform, extruder, hooks: HostHooks | None = None,
                 source: str | None = None, arc_tolerance_m: float | None = None, on_box_violation=None):
        """on_box_violation(line_no, tip_m (3,), message): called instead of raising for a target outside the
        printing box, which is then planned anyway (the pre-flight check reports every violation)."""
        self.on_box_violation = on_box_violation
        self.planner = planner
        self.volume = volume
        self.platform = platform
        self.extruder = extruder
        self.hooks = hooks if hooks is not None else HostHooks()
        self.source = source
        self.arc_tolerance_m = arc_tolerance_m if arc_tolerance_m is not None else \
            planner.motion.arc_tolerance_m
        self.state = GCodeState()
        self.retraction = Retraction(extruder.retract_length_m, extruder.retract_speed_m_s,
                                     extruder.unretract_extra_m, extruder.unretract_speed_m_s)
        self.e_m = 0.0  # machine filament position: what the extruder has fed, retraction included
        self._box_mm = None  # printing box in G-code mm (lo x, y, z, hi x, y, z), computed on first use
        self.lines = 0
        self.commands: dict[str, Command] = {}
        self._register_all()
        home_tip = platform_to_tip(np.asarray(volume.home_pose, dtype=float)[None, :],
                                   platform.tool_offset_m)[0]
        self._home_tip = home_tip
        # G28 moves to the park pose (a cable robot has no end stops: see HOME_CALIBRATE)
        self.park_tip = platform_to_tip(np.asarray(volume.park_pose, dtype=float)[None, :], platform.tool_offset_m)[0]
        self.state.position_mm[:3] = (home_tip[:3] - volume.origin_m) / MM
        self.state.orientation_deg[:] = home_tip[3:] / DEG
        planner.set_position(home_tip, self.e_m)

    # --- registry -------------------------------------------------------------------------------------

    def register(self, name: str, handler: Callable[[GCodeLine], None], help: str) -> None:
        if name in self.commands:
            raise ValueError(f"command {name} registered twice")
        if not help or "\n" in help:
            raise ValueError(f"command {name} needs a one-line help text")
        self.commands[name] = Command(name, handler, help)

    def help_lines(self) -> list[str]:
        return [f"{c.name}: {c.help}" for c in self.commands.values()]

    # --- running --------------------------------------------------------------------------------------

    def run(self, lines: Iterable[GCodeLine], finish: bool = True) -> None:
        """Execute parsed lines in order; with finish, flush the planner at the end of input."""
        execute = self.execute
        for line in lines:
            execute(line)
        if finish:
            self.planner.flush()
            self.hooks.motion_done()

    def execute(self, line: GCodeLine) -> None:
        self.lines = line.line_no
        if line.marker:
            if line.marker == "LAYER":
                self.state.layers += 1
                self.state.layer = line.marker_value or str(self.state.layers)
            else:
                self.state.feature = line.marker_value
        if not line.command:
            return
        command = self.commands.get(line.command)
        if command is None:
            if line.command[0] == "T" and line.command[1:].isdigit():
                return self._tool(line)
            raise GCodeError(f"unknown command {line.command} (HELP lists the known ones)",
                             line.line_no, self.source)
        command.handler(line)

    def _error(self, line: GCodeLine, message: str) -> GCodeError:
        return GCodeError(f"{line.command}: {message}", line.line_no, self.source)

    def _number(self, line: GCodeLine, name: str, default=None) -> float | None:
        """A parameter as float: standard words are floats already, extended ones are parsed here."""
        value = line.params.get(name, default)
        if value is None or isinstance(value, float):
            return value
        try:
            result = float(value)
        except (TypeError, ValueError):
            raise self._error(line, f"{name}={value!r} is not a number") from None
        if not math.isfinite(result):
            raise self._error(line, f"{name}={value!r} is not a finite number")
        return result

    # --- the commands ---------------------------------------------------------------------------------

    def _register_all(self) -> None:
        r = self.register
        r("G0", self._g1, MOVE_HELP)
        r("G1", self._g1, MOVE_HELP)
        r("G2", self._arc, "Clockwise arc: X Y Z end, I J K centre offset or R radius (mm), E, F")
        r("G3", self._arc, "Counter-clockwise arc: X Y Z end, I J K centre offset or R radius (mm), E, F")
        r("G4", self._g4, "Dwell: P milliseconds or S seconds (waits for the moves before it)")
        r("G10", self._g10, "Retract the filament by the firmware retraction length (see SET_RETRACTION)")
        r("G11", self._g11, "Unretract: push back the retracted length plus the extra length")
        r("G17", self._plane, "Arcs in the XY plane")
        r("G18", self._plane, "Arcs in the ZX plane")
        r("G19", self._plane, "Arcs in the YZ plane")
        r("G20", self._g20, "Coordinates in inches")
        r("G21", self._g21, "Coordinates in millimetres")
        r("G28", self._g28, "Home: move to the park pose of machine.cfg (all axes move)")
        r("G90", self._g90, "Absolute coordinates (X Y Z A B C, and E unless M83)")
        r("G91", self._g91, "Relative coordinates (X Y Z A B C and E)")
        r("G92", self._g92, "Set the G-code position: X Y Z E (mm); no words sets all to 0")
        r("M82", self._m82, "Absolute extrusion")
        r("M83", self._m83, "Relative extrusion")
        r("M104", self._m104, "Set the hotend temperature: S (degC), no wait")
        r("M105", self._m105, "Report temperatures")
        r("M106", self._m106, "Set the part fan: S 0..255")
        r("M107", self._m107, "Turn the part fan off")
        r("M109", self._m109, "Set the hotend temperature and wait: S (degC), after the queued moves")
        r("M110", self._m110, "Set the host line number (accepted, nothing to do)")
        r("M112", self._m112, "Emergency stop: stop everything now")
        r("M114", self._m114, "Report the G-code position X Y Z E A B C")
        r("M117", self._m117, "Show a message on the display")
        r("M118", self._m118, "Send a message to the host console")
        r("M140", self._m140, "Set the bed temperature: S (degC), no wait")
        r("M190", self._m190, "Set the bed temperature and wait: S (degC), after the queued moves")
        r("M18", self._motors_off, "Turn the motors off after the queued moves")
        r("M84", self._motors_off, "Turn the motors off after the queued moves")
        r("M73", self._m73, "Report print progress: P (percent), R (minutes left)")
        r("M203", self._m203, "Set the maximum velocity: X Y Z (mm/s, the smallest applies), E (mm/s)")
        r("M204", self._m204, "Set the acceleration: S, or P and T (mm/s^2, the smaller applies)")
        r("M205", self._m205, "Set the square corner velocity: X or Y (mm/s)")
        r("M207", self._m207, "Set the retraction: S length (mm), F speed (mm/min)")
        r("M208", self._m208, "Set the unretraction: S extra length (mm), F speed (mm/min)")
        r("M220", self._m220, "Set the speed factor: S (percent)")
        r("M221", self._m221, "Set the extrusion factor: S (percent)")
        r("M400", self._m400, "Wait for the queued moves to finish")
        r("SET_VELOCITY_LIMIT", self._set_velocity_limit,
          "Set or report limits: VELOCITY (mm/s) ACCEL (mm/s^2) JERK (mm/s^3) SQUARE_CORNER_VELOCITY (mm/s)")
        r("SET_RETRACTION", self._set_retraction,
          "Set firmware retraction: RETRACT_LENGTH RETRACT_SPEED UNRETRACT_EXTRA_LENGTH UNRETRACT_SPEED")
        r("GET_RETRACTION", self._get_retraction, "Report the firmware retraction settings")
        r("HELP", self._help, "List the commands with their help text")

    # motion

    def _target(self, line: GCodeLine) -> tuple[np.ndarray, np.ndarray, float]:
        """New position (4,) mm, orientation (3,) deg and filament delta (mm of G-code E) of a move."""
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
        f = p.get("F")
        if f is not None:
            if not f > 0.0:
                raise self._error(line, f"feed rate F{f:g} must be positive")
            st.feed_mm_s = f * unit / 60.0
        return pos, orient, de

    def _tip(self, pos_mm: np.ndarray, orient_deg: np.ndarray) -> np.ndarray:
        tip = np.empty(6)
        tip[:3] = self.volume.origin_m + pos_mm[:3] * MM
        tip[3:] = orient_deg * DEG
        return tip

    def _check_box(self, line: GCodeLine, pos_mm: np.ndarray) -> None:
        # the common case in plain floats: this runs for every move of a print
        if self._box_mm is None:
            lo_mm = (self.volume.box_min_m - self.volume.origin_m) / MM - _BOX_EPS_M / MM
            hi_mm = (self.volume.box_max_m - self.volume.origin_m) / MM + _BOX_EPS_M / MM
            self._box_mm = tuple(float(v) for v in (*lo_mm, *hi_mm))
        lx, ly, lz, hx, hy, hz = self._box_mm
        x, y, z = float(pos_mm[0]), float(pos_mm[1]), float(pos_mm[2])
        if lx <= x <= hx and ly <= y <= hy and lz <= z <= hz:
            return
        tip = self.volume.origin_m + pos_mm[:3] * MM
        lo, hi = self.volume.box_min_m, self.volume.box_max_m
        g_lo = (lo - self.volume.origin_m) / MM
        g_hi = (hi - self.volume.origin_m) / MM
        axes = [a for i, a in enumerate("XYZ") if not (lo[i] - _BOX_EPS_M <= tip[i] <= hi[i] + _BOX_EPS_M)]
        box = ", ".join(f"{a} {g_lo[i]:.3f}..{g_hi[i]:.3f}" for i, a in enumerate("XYZ"))
        shown = " ".join(f"{a}{pos_mm[i] - self.state.offset_mm[i]:.3f}" for i, a in enumerate("XYZ"))
        message = f"target {shown} mm leaves the printing box on {''.join(axes)} (box in G-code mm: {box})"
        if self.on_box_violation is not None:
            self.on_box_violation(line.line_no, tip, f"{line.command}: {message}")
            return
        raise self._error(line, message)

    def _move_to(self, line: GCodeLine, pos: np.ndarray, orient: np.ndarray, de_mm: float,
                 check_box: bool = True) -> None:
        st = self.state
        if check_box:
            self._check_box(line, pos)
        if de_mm:
            self.e_m += de_mm * MM * st.extrude_factor
        self.planner.add_move(self._tip(pos, orient), self.e_m, st.feed_mm_s * MM * st.speed_factor,
                              line.line_no, line.offset)
        st.position_mm[:] = pos
        st.orientation_deg[:] = orient

    def _g1(self, line: GCodeLine) -> None:
        pos, orient, de = self._target(line)
        self._move_to(line, pos, orient, de)

    def _arc(self, line: GCodeLine) -> None:
        st = self.state
        p = line.params
        start = st.position_mm.copy()
        start_orient = st.orientation_deg.copy()
        end, orient, de = self._target(line)
        unit = st.unit_mm
        clockwise = line.command == "G2"
        first, second, _ = arcs.PLANES[st.plane]
        offset_words = {17: "IJ", 18: "KI", 19: "JK"}[st.plane]
        try:
            if "R" in p:
                centre = arcs.centre_from_radius(start[:3], end[:3], p["R"] * unit, clockwise, st.plane)
            else:
                if not any(w in p for w in offset_words):
                    raise self._error(line, f"an arc needs {offset_words[0]} {offset_words[1]} or R")
                centre = start[:3].copy()
                centre[first] += p.get(offset_words[0], 0.0) * unit
                centre[second] += p.get(offset_words[1], 0.0) * unit
            points = arcs.segment_arc(start[:3] * MM, end[:3] * MM, centre * MM, clockwise,
                                      self.arc_tolerance_m, st.plane) / MM
        except GCodeError as e:
            raise self._error(line, e.reason) from None
        # E and the orientation follow the arc length, chord by chord.
        chords = np.diff(np.vstack([start[:3], points]), axis=0)
        lengths = np.sqrt((chords * chords).sum(axis=1))
        total = lengths.sum()
        frac = np.cumsum(lengths) / total if total > 0 else np.linspace(1, 1, len(lengths))
        frac[-1] = 1.0
        e_done = 0.0
        for k in range(len(points)):
            pos = end.copy() if k == len(points) - 1 else np.append(points[k], start[3] + de * frac[k])
            o = orient if k == len(points) - 1 else start_orient + (orient - start_orient) * frac[k]
            step_de = (pos[3] - start[3]) - e_done
            e_done += step_de
            self._move_to(line, pos, o, step_de)

    def _g4(self, line: GCodeLine) -> None:
        if "S" in line.params:
            seconds = line.params["S"]
        else:
            seconds = line.params.get("P", 0.0) / 1000.0
        if seconds < 0:
            raise self._error(line, f"dwell time {seconds:g} s is negative")
        self.planner.dwell(seconds, line.line_no, line.offset)

    def _g10(self, line: GCodeLine) -> None:
        rt = self.retraction
        if rt.retracted or rt.length_m <= 0:
            return
        self.e_m -= rt.length_m
        self.planner.add_move(self._tip(self.state.position_mm, self.state.orientation_deg), self.e_m,
                              rt.speed_m_s, line.line_no, line.offset)
        rt.retracted = True

    def _g11(self, line: GCodeLine) -> None:
        rt = self.retraction
        if not rt.retracted:
            return
        self.e_m += rt.length_m + rt.unretract_extra_m
        self.planner.add_move(self._tip(self.state.position_mm, self.state.orientation_deg), self.e_m,
                              rt.unretract_speed_m_s, line.line_no, line.offset)
        rt.retracted = False

    def _plane(self, line: GCodeLine) -> None:
        self.state.plane = int(line.command[1:])

    def _g20(self, line: GCodeLine) -> None:
        self.state.unit_mm = 25.4

    def _g21(self, line: GCodeLine) -> None:
        self.state.unit_mm = 1.0

    def _g28(self, line: GCodeLine) -> None:
        st = self.state
        pos = st.position_mm.copy()
        pos[:3] = (self.park_tip[:3] - self.volume.origin_m) / MM
        orient = self.park_tip[3:] / DEG
        self.planner.add_move(self.park_tip.copy(), self.e_m, math.inf, line.line_no, line.offset)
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
            raise self._error(line, "G92 cannot offset the platform orientation A B C")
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

    # host objects

    def _temperature(self, line: GCodeLine, heater: str, wait: bool) -> None:
        s = self._number(line, "S", None)
        if s is None:
            s = self._number(line, "R", None)
        if s is None:
            raise self._error(line, "needs S (degC)")
        if wait:
            self.planner.flush()
        self.hooks.set_temperature(heater, s, wait)

    def _m104(self, line):
        self._temperature(line, "extruder", False)

    def _m109(self, line):
        self._temperature(line, "extruder", True)

    def _m140(self, line):
        self._temperature(line, "heater_bed", False)

    def _m190(self, line):
        self._temperature(line, "heater_bed", True)

    def _m105(self, line):
        self.hooks.respond(self.hooks.temperatures())

    def _m106(self, line):
        s = line.params.get("S", 255.0)
        self.hooks.set_fan(min(max(s / 255.0, 0.0), 1.0))

    def _m107(self, line):
        self.hooks.set_fan(0.0)

    def _m110(self, line):
        pass

    def _m112(self, line):
        self.hooks.emergency_stop(f"M112 at line {line.line_no}")
        raise self._error(line, "emergency stop")

    def _m114(self, line):
        st = self.state
        g = (st.position_mm - st.offset_mm) / st.unit_mm
        o = st.orientation_deg
        self.hooks.respond(f"X:{g[0]:.3f} Y:{g[1]:.3f} Z:{g[2]:.3f} E:{g[3]:.3f} "
                           f"A:{o[0]:.3f} B:{o[1]:.3f} C:{o[2]:.3f}")

    def _m117(self, line):
        self.hooks.display(line.text)

    def _m118(self, line):
        self.hooks.respond(line.text)

    def _motors_off(self, line):
        self.planner.flush()
        self.hooks.motion_done()
        self.hooks.motors_off()

    def _m73(self, line):
        p = line.params.get("P")
        r = line.params.get("R")
        if p is not None:
            self.hooks.progress(p, None if r is None else r * 60.0)

    def _tool(self, line):
        index = int(line.command[1:])
        if index != 0:
            raise self._error(line, f"this printer has one extruder, T{index} does not exist")
        self.hooks.tool(index)

    # limits

    def _m203(self, line):
        p = line.params
        xyz = [p[a] for a in "XYZ" if a in p]
        if xyz:
            self.planner.set_limits(velocity_m_s=min(xyz) * MM)
        if "E" in p:
            self.planner.set_limits(extruder_velocity_m_s=p["E"] * MM)

    def _m204(self, line):
        p = line.params
        if "S" in p:
            accel = p["S"]
        elif "P" in p and "T" in p:
            accel = min(p["P"], p["T"])
        elif "P" in p or "T" in p:
            accel = p.get("P", p.get("T"))
        else:
            raise self._error(line, "needs S, or P and T (mm/s^2)")
        if not accel > 0:
            raise self._error(line, f"acceleration {accel:g} must be positive")
        self.planner.set_limits(accel_m_s2=accel * MM)

    def _m205(self, line):
        p = line.params
        v = p.get("X", p.get("Y"))
        if v is not None:
            self.planner.set_limits(square_corner_velocity_m_s=v * MM)

    def _m207(self, line):
        rt = self.retraction
        if "S" in line.params:
            rt.length_m = line.params["S"] * MM
        if "F" in line.params:
            rt.speed_m_s = line.params["F"] * MM / 60.0

    def _m208(self, line):
        rt = self.retraction
        if "S" in line.params:
            rt.unretract_extra_m = line.params["S"] * MM
        if "F" in line.params:
            rt.unretract_speed_m_s = line.params["F"] * MM / 60.0

    def _m220(self, line):
        s = line.params.get("S", 100.0)
        if not s > 0:
            raise self._error(line, f"speed factor S{s:g} must be positive")
        self.state.speed_factor = s / 100.0

    def _m221(self, line):
        s = line.params.get("S", 100.0)
        if not s >= 0:
            raise self._error(line, f"extrusion factor S{s:g} must not be negative")
        self.state.extrude_factor = s / 100.0

    def _m400(self, line):
        self.planner.flush()
        self.hooks.motion_done()

    def _set_velocity_limit(self, line):
        names = {"VELOCITY": "velocity_m_s", "ACCEL": "accel_m_s2", "JERK": "jerk_m_s3",
                 "SQUARE_CORNER_VELOCITY": "square_corner_velocity_m_s"}
        unknown = set(line.params) - set(names) - {"ACCEL_TO_DECEL", "MINIMUM_CRUISE_RATIO"}
        if unknown:
            raise self._error(line, f"unknown parameter {sorted(unknown)[0]}; takes {', '.join(names)}")
        changes = {}
        for key, attr in names.items():
            v = self._number(line, key)
            if v is not None:
                if not v > 0 and key != "SQUARE_CORNER_VELOCITY":
                    raise self._error(line, f"{key}={v:g} must be positive")
                changes[attr] = v * MM
        if changes:
            self.planner.set_limits(**changes)
        else:
            lim = self.planner.limits()
            self.hooks.respond(f"max_velocity: {lim['velocity_m_s'] / MM:.3f} "
                               f"max_accel: {lim['accel_m_s2'] / MM:.3f} "
                               f"max_jerk: {lim['jerk_m_s3'] / MM:.3f} "
                               f"square_corner_velocity: {lim['square_corner_velocity_m_s'] / MM:.3f}")

    def _set_retraction(self, line):
        rt = self.retraction
        names = {"RETRACT_LENGTH": ("length_m", MM), "RETRACT_SPEED": ("speed_m_s", MM),
                 "UNRETRACT_EXTRA_LENGTH": ("unretract_extra_m", MM),
                 "UNRETRACT_SPEED": ("unretract_speed_m_s", MM)}
        unknown = set(line.params) - set(names)
        if unknown:
            raise self._error(line, f"unknown parameter {sorted(unknown)[0]}; takes {', '.join(names)}")
        for key, (attr, scale) in names.items():
            v = self._number(line, key)
            if v is not None:
                if v < 0:
                    raise self._error(line, f"{key}={v:g} must not be negative")
                setattr(rt, attr, v * scale)

    def _get_retraction(self, line):
        rt = self.retraction
        self.hooks.respond(f"RETRACT_LENGTH={rt.length_m / MM:.5f} RETRACT_SPEED={rt.speed_m_s / MM:.5f} "
                           f"UNRETRACT_EXTRA_LENGTH={rt.unretract_extra_m / MM:.5f} "
                           f"UNRETRACT_SPEED={rt.unretract_speed_m_s / MM:.5f}")

    def _help(self, line):
        for text in self.help_lines():
            self.hooks.respond(text)
