"""The one conversion from a G-code position to the robot-frame tip.

  tip_from_gcode(origin_m (3,), position_mm (≥3,), orientation_deg (3,)) -> (6,) m, rad

G-code XYZ are mm from volume.origin_m (G92 offsets already applied); A B C are the platform tilt in degrees.
"""

from __future__ import annotations

import numpy as np

from cdpr_printer.units import DEG, MM


def tip_from_gcode(origin_m, position_mm, orientation_deg) -> np.ndarray:
    """The nozzle tip (6,) m/rad of a G-code machine position (mm) and orientation (deg)."""
    tip = np.empty(6)
    tip[:3] = origin_m + np.asarray(position_mm)[:3] * MM
    tip[3:] = np.asarray(orientation_deg) * DEG
    return tip
