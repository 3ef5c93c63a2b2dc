"""The host's heater and fan hooks: what M104/M109/M140/M190/M106/M105/M108 ask, with the heaters' own loop.

    Heating      the Host's part that heats (a mixin on the Host's heaters, clock, realtime, bus, gcode,
                 planner, _abort, _deferred, hold, flush, respond and request_stop)
        ._init_heating()         the heater loop (host/heater_loop.py) and the wait's events; Host.__init__
        .heat_loop               the loop: started by Host.start, closed by Host.close
        .set_temperature(heater, celsius, wait, tolerance_c=None)   wait: hold the drives until at target
        .break_heat_wait() -> bool   M108 (thread-safe): end a running M109/M190 now, the target kept
        .heat_waiting            threading.Event, set while an M109/M190 wait runs
        .temperatures() -> str (M105) ; .set_fan(speed 0..1)
        ._at_motion(action)      run action when the stream reaches the G-code line read now
        ._heater_sync()          where the host's clock moves: the loop catches up (virtual) or raises a fault
        ._heaters_off_for_stop() every heater and the fan off now (a stop request, a stop of the drives),
                                 keeping what they were set to for the job state; ._targets_at_stop() ->
                                 ({name: °C}, fan 0..1) takes it

The heaters are under control at every moment from start-up to close, whatever the motion does: on wall
time the loop is a thread, on the virtual clock it steps exactly with virtual time at every `_heater_sync`
(after each streamed or held chunk, before a heater is read or set), so idle time where the host waits
(M109, M190, G4, a hold) heats as well. M104, M140 and M106 take effect where they stand in the file, not
when the planner reads them ahead (as Klipper's lookahead callbacks); a wait (M109, M190) flushes the motion
first and holds every drive.
"""

from __future__ import annotations

import threading

from cdpr_printer.errors import CdprError
from cdpr_printer.host.heater_loop import HeaterLoop, heater_loop
from cdpr_printer.host.heaters import HeaterFault
from cdpr_printer.host.runlog import LOG


class Heating:
    """See the module docstring."""

    heat_loop: HeaterLoop

    def _init_heating(self) -> None:
        self.heat_loop = heater_loop(self.heaters, self.clock, self.realtime, on_fault=self.request_stop,
                                     stopped=lambda: self.bus is not None and self.bus.stopped,
                                     on_stop=self._heaters_off_for_stop)
        self._stop_targets_c: tuple[dict, float] | None = None  # heater targets and fan when a stop came
        self.heat_waiting = threading.Event()
        self._heat_break = threading.Event()

    def _heater_sync(self) -> None:
        self.heat_loop.sync()

    def _heaters_off_for_stop(self) -> None:
        with self.heaters.lock:
            if self._stop_targets_c is None:
                self._stop_targets_c = self._set_now()
            self.heaters.all_off()

    def _set_now(self) -> tuple[dict, float]:
        return {n: h.target_c for n, h in self.heaters.by_name.items()}, self.heaters.fan.speed

    def _targets_at_stop(self) -> tuple[dict, float]:
        """The heater targets and the fan before the stop switched them off (for the job state to resume
        with)."""
        with self.heaters.lock:
            temps = self._stop_targets_c or self._set_now()
            self._stop_targets_c = None
            return temps

    def _at_motion(self, action) -> None:
        """Run action when the stream reaches the G-code line being executed now: at once when no move is
        queued ahead of it (as Klipper's look-ahead callbacks), else when the stream reaches its line."""
        if not self._deferred and self.planner.queued_moves == 0:
            action()
            return
        self._deferred.append((self.gcode.lines, action))

    def _run_deferred(self, up_to_line: float) -> None:
        while self._deferred and self._deferred[0][0] <= up_to_line:
            self._deferred.popleft()[1]()

    def _set_target(self, name: str, celsius: float) -> None:
        """The target now, on the loop's time; after a stop request only 0 (the stop switched them off, and
        heating waits for ENABLE)."""
        if celsius > 0 and self._abort.is_set():
            self.respond(f"{name} target {celsius:g} °C not set: the machine is stopped ({self._abort_reason}); "
                         "ENABLE first")
            return
        with self.heaters.lock:
            self._heater_sync()
            self.heaters[name].set_target(celsius, self.heat_loop.now())
        LOG.info("%s target %.1f °C", name, celsius)

    def heater_named(self, heater: str) -> str:
        """The heater a G-code name means ("extruder"; "heater_bed" or "bed"); CdprError for any other."""
        name = {"extruder": "extruder", "heater_bed": "bed", "bed": "bed"}.get(heater)
        if name is None:
            raise CdprError(f"unknown heater {heater[:40]!r}: this printer has extruder and heater_bed")
        return name

    def set_temperature(self, heater: str, celsius: float, wait: bool, tolerance_c: float | None = None):
        name = self.heater_named(heater)
        h = self.heaters[name]
        if h.fault and celsius != 0:
            raise HeaterFault(f"{name}: heater is in fault ({h.fault})")
        if not wait:
            self._at_motion(lambda: self._set_target(name, celsius))
            return
        self.flush()
        self._set_target(name, celsius)
        if celsius > 0:
            timeout = h.cfg.wait_timeout_s
            self._heat_break.clear()
            self.heat_waiting.set()
            try:
                reached = self.hold(timeout, until=lambda: h.at_target() or self._heat_break.is_set())
            finally:
                self.heat_waiting.clear()
            if self._heat_break.is_set():
                self._heat_break.clear()
                self.respond(f"M108: the wait for the {name} ended at {h.temperature_c:.1f} °C; its target "
                             f"{h.target_c:g} °C is kept")
                return
            if not reached:
                raise HeaterFault(f"{name}: did not reach {celsius:g} °C within {timeout:g} s "
                                  f"(at {h.temperature_c:.1f} °C)")

    def break_heat_wait(self) -> bool:
        """M108: end a running M109/M190 wait at its next held chunk, keeping the target (thread-safe: the
        serial port's emergency parser calls it while the wait runs). False when no wait is running."""
        if not self.heat_waiting.is_set():
            return False
        self._heat_break.set()
        return True

    def temperatures(self) -> str:
        self._heater_sync()
        return self.heaters.report()

    def set_fan(self, speed: float) -> None:
        self._at_motion(lambda: self.heaters.fan.set(speed))
