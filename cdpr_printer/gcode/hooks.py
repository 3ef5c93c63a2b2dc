"""What the G-code interpreter asks of the rest of the host: two Protocols and their stand-ins.

  MotionQueue   the interpreter's view of the look-ahead planner (`motion.planner.Planner` implements it):
                add_move(tip (6,) m/rad, e_m, feed_m_s, line_no, offset), dwell(s, line_no, offset), flush(),
                set_limits(**SI limits), limits() -> dict, set_position(tip (6,), e_m), motion.arc_tolerance_m
  HostHooks     heaters, fan, motors, display, messages, progress, emergency stop, tool change
  NullHooks     HostHooks that does nothing (dry runs); no heater, so no extrusion is cold
  RecordingHooks  NullHooks that records every call as (name, args...) for tests
  FollowedHeaters  NullHooks whose heaters follow the heater commands and their waits (the pre-flight check)
  HEATERS       the heater names G-code may use (Klipper's): "extruder", "heater_bed"

Temperatures in °C, fan speed as a fraction 0..1, progress in percent, times in s.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

HEATERS = ("extruder", "heater_bed")


class MotionLimits(Protocol):
    """The part of `config.machine.Motion` the interpreter reads."""

    arc_tolerance_m: float


class MotionQueue(Protocol):
    """The look-ahead planner as the G-code commands drive it. Tips are robot-frame nozzle poses (6,):
    x, y, z in m, a, b, c in rad; E is the machine filament position in m."""

    motion: MotionLimits

    def add_move(self, target: np.ndarray, e_m: float, feed_m_s: float, line_no: int, offset: int) -> None: ...

    def dwell(self, seconds: float, line_no: int, offset: int) -> None: ...

    def flush(self) -> None: ...

    def set_limits(self, **limits: float) -> None:
        """Keyword SI limits: velocity_m_s, accel_m_s2, jerk_m_s3, square_corner_velocity_m_s,
        extruder_velocity_m_s."""

    def limits(self) -> dict: ...

    def set_position(self, tip_pose: np.ndarray, e_m: float) -> None: ...


class HostHooks(Protocol):
    """What the G-code front end asks of the host (`host.host.Host` implements it)."""

    def set_temperature(self, heater: str, celsius: float, wait: bool, tolerance_c: float | None = None) -> None:
        """heater: "extruder" or "heater_bed"; with wait, after the queued moves, until it is reached."""

    def wait_temperature(self, heater: str, minimum_c: float | None, maximum_c: float | None) -> None:
        """TEMPERATURE_WAIT: after the queued moves, until heater (one of HEATERS) is within [minimum, maximum]
        (None: unbounded on that side); the target is not changed."""

    def hotend_temperature_c(self) -> float:
        """The hotend temperature (°C) as a move is queued: the cold-extrusion rule (gcode/extrusion.py)."""
        ...

    def temperatures(self) -> str:
        """The M105 report, `T:<now> /<target> B:<now> /<target>`."""
        ...

    def break_heat_wait(self) -> bool:
        """M108: end a running M109/M190 wait now, keeping the target; False when none runs (thread-safe)."""
        ...

    def set_fan(self, speed: float) -> None: ...

    def motors_off(self) -> None: ...

    def motion_done(self) -> None:
        """The planner has flushed (M400, M18/M84, end of input): everything queued with the moves is due."""

    def display(self, message: str) -> None: ...

    def respond(self, message: str) -> None: ...

    def progress(self, percent: float, remaining_s: float | None) -> None: ...

    def emergency_stop(self, reason: str) -> None: ...

    def tool(self, index: int) -> None: ...


class NullHooks:
    """HostHooks that does nothing: no heaters (every temperature is 0), no display, no messages."""

    def set_temperature(self, heater: str, celsius: float, wait: bool, tolerance_c: float | None = None) -> None:
        pass

    def wait_temperature(self, heater: str, minimum_c: float | None, maximum_c: float | None) -> None:
        pass

    def hotend_temperature_c(self) -> float:
        return math.inf  # no heater to protect: no extrusion is cold

    def temperatures(self) -> str:
        return "T:0.0 /0.0 B:0.0 /0.0"

    def break_heat_wait(self) -> bool:
        return False

    def set_fan(self, speed: float) -> None:
        pass

    def motors_off(self) -> None:
        pass

    def motion_done(self) -> None:
        pass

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


class RecordingHooks(NullHooks):
    """NullHooks that records every call as (name, args...) in `calls`, for tests and dry runs."""

    def __init__(self):
        self.calls: list[tuple] = []

    def set_temperature(self, heater, celsius, wait, tolerance_c=None):
        self.calls.append(("set_temperature", heater, celsius, wait))

    def wait_temperature(self, heater, minimum_c, maximum_c):
        self.calls.append(("wait_temperature", heater, minimum_c, maximum_c))

    def temperatures(self):
        self.calls.append(("temperatures",))
        return super().temperatures()

    def break_heat_wait(self):
        self.calls.append(("break_heat_wait",))
        return False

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


class FollowedHeaters(NullHooks):
    """NullHooks whose heaters follow the G-code: what `check` answers where `print` reads its heaters.

    A heater's temperature is the last one waited for: M109/M190 S<t> (t > 0) make it t, TEMPERATURE_WAIT
    brings it into [MINIMUM, MAXIMUM]; a target set without a wait (M104, M140, SET_HEATER_TEMPERATURE) does
    not count until it is waited for, as on `print`, where the heater has had no time to get there when the
    next move is queued. Before any wait a heater is at ambient_c (its machine.cfg `ambient`).
    """

    def __init__(self, ambient_c: dict[str, float]):
        self.temperature_c = {h: float(ambient_c.get(h, 0.0)) for h in HEATERS}
        self.target_c = dict.fromkeys(HEATERS, 0.0)

    @classmethod
    def of(cls, machine) -> FollowedHeaters:
        """At the ambient temperature of a `Machine`'s heater configurations."""
        return cls({"extruder": machine.heaters["extruder"].ambient_c,
                    "heater_bed": machine.heaters["bed"].ambient_c})

    def set_temperature(self, heater, celsius, wait, tolerance_c=None):
        self.target_c[heater] = float(celsius)
        if wait and celsius > 0:
            self.temperature_c[heater] = float(celsius)

    def wait_temperature(self, heater, minimum_c, maximum_c):
        t = self.temperature_c[heater]
        if minimum_c is not None:
            t = max(t, minimum_c)
        if maximum_c is not None:
            t = min(t, maximum_c)
        self.temperature_c[heater] = t

    def hotend_temperature_c(self) -> float:
        return self.temperature_c["extruder"]

    def temperatures(self) -> str:
        t, b = self.temperature_c, self.target_c
        return (f"T:{t['extruder']:.1f} /{b['extruder']:.1f} "
                f"B:{t['heater_bed']:.1f} /{b['heater_bed']:.1f}")
