"""The host's heater and fan hooks: what M104/M109/M140/M190/M106/M105 ask, on the drives' clock.

    Heating      the Host's part that heats (a mixin on the Host's heaters, clock, gcode and _deferred)
        .set_temperature(heater, celsius, wait, tolerance_c=None)   wait: hold the drives until at target
        .temperatures() -> str (M105) ; .set_fan(speed 0..1)
        ._at_motion(action)      run action when the stream reaches the G-code line read now
        ._step_heaters(now_s)    PID and protection in steps of at most 0.25 s up to now

M104, M140 and M106 take effect where they stand in the file, not when the planner reads them ahead (as
Klipper's lookahead callbacks); a wait (M109, M190) flushes the motion first and holds every drive.
"""

from __future__ import annotations

from cdpr_printer.host.heaters import HeaterFault
from cdpr_printer.host.runlog import LOG

HEATER_STEP_S = 0.25  # the longest PID step: the thermal time constants are tens of seconds


class Heating:
    """See the module docstring."""

    def _at_motion(self, action) -> None:
        """Run action when the stream reaches the G-code line being executed now."""
        self._deferred.append((self.gcode.lines, action))

    def _run_deferred(self, up_to_line: float) -> None:
        while self._deferred and self._deferred[0][0] <= up_to_line:
            self._deferred.popleft()[1]()

    def set_temperature(self, heater: str, celsius: float, wait: bool, tolerance_c: float | None = None):
        name = "bed" if heater in ("bed", "heater_bed") else "extruder"
        h = self.heaters[name]
        if h.fault:
            raise HeaterFault(f"{name}: heater is in fault ({h.fault})")
        if not wait:
            self._at_motion(lambda: (h.set_target(celsius, self.clock.now()),
                                     LOG.info("%s target %.1f °C", name, celsius)))
            return
        self.flush()
        h.set_target(celsius, self.clock.now())
        LOG.info("%s target %.1f °C (wait)", name, celsius)
        if celsius > 0:
            timeout = h.cfg.wait_timeout_s
            if not self.hold(timeout, until=h.at_target):
                raise HeaterFault(f"{name}: did not reach {celsius:g} °C within {timeout:g} s "
                                  f"(at {h.temperature_c:.1f} °C)")

    def temperatures(self) -> str:
        return self.heaters.report()

    def set_fan(self, speed: float) -> None:
        self._at_motion(lambda: self.heaters.fan.set(speed))

    def _step_heaters(self, now: float) -> None:
        dt = now - self._t_last_heater
        while dt > 1e-12:
            step = min(dt, HEATER_STEP_S)
            self._t_last_heater += step
            self.heaters.step(step, self._t_last_heater)
            dt -= step
