"""What a print reports: `RunStats`, accumulated by the host as the drives run, and its summary.

    RunStats(); .summary(file, wall_s, bus: DriveBus, log, resumed, resumed_at_line=None) -> dict   the
    `print --json` keys (SI converted as the key names say: _mm, _um, _ms); after a resume the figures are of
    the resumed run only
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass
class RunStats:
    """What the print summary reports."""

    samples: int = 0
    motion_time_s: float = 0.0  # streamed trajectory (moves and dwells)
    wait_time_s: float = 0.0  # drives holding while heaters come to temperature
    machine_time_s: float = 0.0  # from the start of the job to its end, on the machine's clock
    filament_m: float = 0.0
    tension_min_n: float = math.inf
    tension_max_n: float = -math.inf
    margin_min_n: float = math.inf
    following_error_max_m: float = 0.0
    torque_max_nm: float = 0.0
    warnings: list = field(default_factory=list)

    def summary(self, file: str, wall_s: float, bus, log, resumed: bool, resumed_at_line: int | None = None) -> dict:
        """The print summary; bus: the DriveBus that ran the job (cycle count and lateness)."""
        return {
            "file": str(file), "print_time_s": self.machine_time_s, "motion_time_s": self.motion_time_s,
            "heating_wait_s": self.wait_time_s, "wall_time_s": wall_s,
            "speed_vs_real_time": self.machine_time_s / wall_s if wall_s > 0 else None,
            # None (JSON null) when nothing streamed: the extremes of no samples, never Infinity
            "filament_mm": self.filament_m * 1e3, "tension_min_n": _sampled(self.tension_min_n),
            "tension_max_n": _sampled(self.tension_max_n), "tension_margin_min_n": _sampled(self.margin_min_n),
            "torque_max_nm": self.torque_max_nm, "following_error_max_um": self.following_error_max_m * 1e6,
            "warnings": self.warnings, "log": str(log), "resumed": resumed,
            "resumed_at_line": resumed_at_line,
            # how well this host kept the control period (no overruns, no lateness on the virtual clock)
            "bus_cycles": bus.cycle_count, "bus_overruns": bus.overruns,
            "bus_max_lateness_ms": bus.max_lateness_s * 1e3,
        }


def _sampled(extreme: float) -> float | None:
    """An accumulated extreme, or None while it is still the empty accumulator's ±inf."""
    return extreme if math.isfinite(extreme) else None
