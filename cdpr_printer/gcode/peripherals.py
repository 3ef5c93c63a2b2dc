"""The commands that go to the host rather than the planner: heaters, fan, display, messages, progress,
motors, emergency stop and tools (M104 M105 M106 M107 M108 M109 M112 M117 M118 M140 M190 M18 M84 M73 T<n>,
SET_HEATER_TEMPERATURE, TEMPERATURE_WAIT).

  Peripherals(gcode)   registers them; each calls the dispatcher's `HostHooks` (°C, fan 0..1, percent, s)

The waiting ones (M109, M190, TEMPERATURE_WAIT) and motors-off flush the planner first: they act after the
queued moves. Heaters are named as Klipper names them (`hooks.HEATERS`: extruder, heater_bed); any other
name, or an M104/M109 `T` other than 0, is refused.
"""

from __future__ import annotations

from cdpr_printer.errors import GCodeErrorKind
from cdpr_printer.gcode.dispatch import GCodeDispatch
from cdpr_printer.gcode.hooks import HEATERS
from cdpr_printer.gcode.parser import GCodeLine


class Peripherals:
    """The host-side commands on one dispatcher."""

    def __init__(self, gcode: GCodeDispatch):
        self.gcode = gcode
        r = gcode.register
        r("M104", lambda line: self._temperature(line, "extruder", False),
          "Set the hotend temperature: S (degC), no wait")
        r("M105", self._m105, "Report temperatures")
        r("M106", self._m106, "Set the part fan: S 0..255")
        r("M107", self._m107, "Turn the part fan off")
        r("M108", self._m108, "Break a running M109/M190 heat wait now; the target is kept")
        r("M109", lambda line: self._temperature(line, "extruder", True),
          "Set the hotend temperature and wait: S (degC), after the queued moves")
        r("M112", self._m112, "Emergency stop: stop everything now")
        r("M117", self._m117, "Show a message on the display")
        r("M118", self._m118, "Send a message to the host console")
        r("M140", lambda line: self._temperature(line, "heater_bed", False),
          "Set the bed temperature: S (degC), no wait")
        r("M190", lambda line: self._temperature(line, "heater_bed", True),
          "Set the bed temperature and wait: S (degC), after the queued moves")
        r("M18", self._motors_off, "Turn the motors off after the queued moves")
        r("M84", self._motors_off, "Turn the motors off after the queued moves")
        r("M73", self._m73, "Report print progress: P (percent), R (minutes left)")
        r("SET_HEATER_TEMPERATURE", self._set_heater_temperature,
          "Set a heater's target, no wait: HEATER=extruder or heater_bed, TARGET (degC, 0 = off)")
        r("TEMPERATURE_WAIT", self._temperature_wait,
          "Wait until a heater is within MINIMUM..MAXIMUM (degC): SENSOR=extruder or heater_bed, after the moves")
        gcode.register_numbered("T", self._tool)

    def _heater(self, line: GCodeLine, key: str) -> str:
        name = line.params.get(key)
        if name is None:
            raise self.gcode.error(line, f"needs {key}= ({' or '.join(HEATERS)})")
        if name.lower() not in HEATERS:
            raise self.gcode.error(line, f"unknown heater {key}={name[:40]!r}; this printer has {', '.join(HEATERS)}")
        return name.lower()

    def _set_heater_temperature(self, line: GCodeLine) -> None:
        heater = self._heater(line, "HEATER")
        target = self.gcode.number(line, "TARGET", 0.0)
        if target < 0:
            raise self.gcode.error(line, f"TARGET={target:g} must not be negative")
        self.gcode.hooks.set_temperature(heater, target, False)

    def _temperature_wait(self, line: GCodeLine) -> None:
        heater = self._heater(line, "SENSOR")
        lo = self.gcode.number(line, "MINIMUM")
        hi = self.gcode.number(line, "MAXIMUM")
        if lo is None and hi is None:
            raise self.gcode.error(line, "needs MINIMUM= or MAXIMUM= (degC)")
        if lo is not None and hi is not None and lo > hi:
            raise self.gcode.error(line, f"MINIMUM={lo:g} is above MAXIMUM={hi:g}")
        self.gcode.planner.flush()
        self.gcode.hooks.wait_temperature(heater, lo, hi)

    def _temperature(self, line: GCodeLine, heater: str, wait: bool) -> None:
        tool = line.params.get("T") if heater == "extruder" else None
        if tool is not None and tool != 0:
            raise self.gcode.error(line, f"this printer has one extruder, T{tool:g} does not exist",
                                   GCodeErrorKind.NO_SUCH_TOOL)
        s = self.gcode.number(line, "S", None)
        if s is None:
            s = self.gcode.number(line, "R", None)
        if s is None:
            raise self.gcode.error(line, "needs S (degC)")
        if s < 0:
            raise self.gcode.error(line, f"temperature {s:g} degC must not be negative")
        if wait:
            self.gcode.planner.flush()
        self.gcode.hooks.set_temperature(heater, s, wait)

    def _m105(self, line: GCodeLine) -> None:
        hooks = self.gcode.hooks
        hooks.respond(hooks.temperatures())

    def _m106(self, line: GCodeLine) -> None:
        s = line.params.get("S", 255.0)
        self.gcode.hooks.set_fan(min(max(s / 255.0, 0.0), 1.0))

    def _m107(self, line: GCodeLine) -> None:
        self.gcode.hooks.set_fan(0.0)

    def _m108(self, line: GCodeLine) -> None:
        # no flush: M108 acts on a wait running now (from the serial port's emergency parser); in a file or on
        # the console, where no wait can be running when it is read, it does nothing
        self.gcode.hooks.break_heat_wait()

    def _m112(self, line: GCodeLine) -> None:
        self.gcode.hooks.emergency_stop(f"M112 at line {line.line_no}")
        raise self.gcode.error(line, "emergency stop", GCodeErrorKind.EMERGENCY_STOP)

    def _m117(self, line: GCodeLine) -> None:
        self.gcode.hooks.display(line.text)

    def _m118(self, line: GCodeLine) -> None:
        self.gcode.hooks.respond(line.text)

    def _motors_off(self, line: GCodeLine) -> None:
        self.gcode.planner.flush()
        self.gcode.hooks.motion_done()
        self.gcode.hooks.motors_off()

    def _m73(self, line: GCodeLine) -> None:
        p = line.params.get("P")
        r = line.params.get("R")
        if p is not None:
            self.gcode.hooks.progress(p, None if r is None else r * 60.0)

    def _tool(self, line: GCodeLine) -> None:
        index = int(line.command[1:])
        if index != 0:
            raise self.gcode.error(line, f"this printer has one extruder, T{index} does not exist",
                                   GCodeErrorKind.NO_SUCH_TOOL)
        self.gcode.hooks.tool(index)
