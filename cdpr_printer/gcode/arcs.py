"""G2/G3 arcs cut into chords whose distance from the arc never exceeds a tolerance.

A chord spanning angle φ on radius r strays r·(1 − cos(φ/2)) from the arc, so the angle per chord is
φ = 2·acos(1 − tol/r): large arcs get more chords, small ones fewer, unlike a fixed segment length.
Units are whatever the caller uses (the G-code front end works in metres).
"""

from __future__ import annotations

import math

import numpy as np

from cdpr_printer.errors import GCodeError

# Plane → (first axis, second axis, helical axis) indices into (x, y, z); G17 XY, G18 ZX, G19 YZ.
PLANES = {17: (0, 1, 2), 18: (2, 0, 1), 19: (1, 2, 0)}


def centre_from_radius(start: np.ndarray, end: np.ndarray, radius: float, clockwise: bool,
                       plane: int = 17) -> np.ndarray:
    """Arc centre (3,) for the R form: R > 0 takes the shorter arc (≤ 180°), R < 0 the longer one."""
    p, q, _ = PLANES[plane]
    dx, dy = end[p] - start[p], end[q] - start[q]
    chord = math.hypot(dx, dy)
    if chord == 0.0:
        raise GCodeError("an R-form arc cannot be a full circle (end equals start); use I J K")
    r = abs(radius)
    if chord > 2.0 * r * (1.0 + 1e-9):
        raise GCodeError(f"arc radius {r:g} is smaller than half the chord {chord / 2:g}")
    h = math.sqrt(max(r * r - 0.25 * chord * chord, 0.0))
    # The centre lies on the chord's perpendicular bisector; which side follows the direction and R's sign.
    side = -1.0 if clockwise else 1.0
    if radius < 0:
        side = -side
    centre = np.array(start, dtype=float)
    centre[p] = start[p] + 0.5 * dx - side * h * dy / chord
    centre[q] = start[q] + 0.5 * dy + side * h * dx / chord
    return centre


def sweep_angle(start: np.ndarray, end: np.ndarray, centre: np.ndarray, clockwise: bool,
                plane: int = 17) -> float:
    """Signed angle (rad) from start to end about centre; a full circle when end equals start."""
    p, q, _ = PLANES[plane]
    a0 = math.atan2(start[q] - centre[q], start[p] - centre[p])
    a1 = math.atan2(end[q] - centre[q], end[p] - centre[p])
    sweep = a1 - a0
    if clockwise:
        if sweep >= -1e-12:
            sweep -= 2.0 * math.pi
    elif sweep <= 1e-12:
        sweep += 2.0 * math.pi
    return sweep


def segment_arc(start, end, centre, clockwise: bool, tolerance: float, plane: int = 17,
                min_segments: int = 1) -> np.ndarray:
    """Points (N, 3) along the arc after start, the last exactly end; chord error ≤ tolerance.

    centre is the arc centre (3,) (its helical coordinate is ignored). The radius blends linearly from
    the start radius to the end radius, so an end point slightly off the circle is still reached exactly;
    the helical axis moves linearly with the angle.
    """
    start = np.asarray(start, dtype=float)
    end = np.asarray(end, dtype=float)
    centre = np.asarray(centre, dtype=float)
    if tolerance <= 0:
        raise GCodeError(f"arc tolerance must be positive, got {tolerance}")
    p, q, h = PLANES[plane]
    r0 = math.hypot(start[p] - centre[p], start[q] - centre[q])
    r1 = math.hypot(end[p] - centre[p], end[q] - centre[q])
    if r0 == 0.0:
        raise GCodeError("arc centre equals its start point")
    sweep = sweep_angle(start, end, centre, clockwise, plane)
    r_max = max(r0, r1)
    if tolerance >= r_max:
        step = math.pi / 2
    else:
        step = 2.0 * math.acos(1.0 - tolerance / r_max)
    n = max(min_segments, math.ceil(abs(sweep) / step - 1e-9))
    frac = np.arange(1, n + 1) / n
    a0 = math.atan2(start[q] - centre[q], start[p] - centre[p])
    angle = a0 + sweep * frac
    radius = r0 + (r1 - r0) * frac
    points = np.empty((n, 3))
    points[:, p] = centre[p] + radius * np.cos(angle)
    points[:, q] = centre[q] + radius * np.sin(angle)
    points[:, h] = start[h] + (end[h] - start[h]) * frac
    points[-1] = end
    return points
