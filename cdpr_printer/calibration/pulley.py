"""Pulley (Figure 17) and winch axis (Figure 18) from the points a tracker ball draws as they turn.

`calibrate_pulley(cable, points_m (N, 3), axis_hint, x_direction_hint, axis_offset_m) -> PulleyCalibration`:
P_i (circle centre), the swivel axis and a pulley-frame x direction; `calibrate_winch_axis(cable, points_m,
axis_hint) -> WinchAxisCalibration`: the disk centre, axis and the encoder's 0° direction. Both m, unit vectors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cdpr_printer.calibration.fitting import CircleFit, as_points, fit_circle
from cdpr_printer.calibration.report import mm_list, rounded
from cdpr_printer.units import MM


@dataclass(frozen=True)
class PulleyCalibration:
    """P_i (3,) m, the swivel axis e_z (3,) unit, a pulley-frame x direction (3,) and the circle fit."""

    cable: int
    position_m: np.ndarray
    axis: np.ndarray
    x_direction: np.ndarray
    circle: CircleFit
    axis_sign_from: str  # what decided the axis sign: "hint" or "fit (unresolved)"

    def config_updates(self) -> dict:
        k = f"cables[{self.cable}].pulley"
        return {f"{k}.position": np.round(self.position_m / MM, 4).tolist(), f"{k}.axis": rounded(self.axis, 6)}

    def to_json(self) -> dict:
        return {"kind": "pulley", "cable": self.cable + 1, "position_mm": mm_list(self.position_m),
                "axis": rounded(self.axis, 9), "x_direction": rounded(self.x_direction, 9),
                "axis_sign_from": self.axis_sign_from, **_circle_json(self.circle)}


def _circle_json(c: CircleFit) -> dict:
    return {"points": len(c.residuals_m), "circle_radius_mm": round(c.radius_m / MM, 6),
            "arc_deg": round(c.arc_deg, 3), "rms_mm": round(c.rms_m / MM, 6), "max_mm": round(c.max_m / MM, 6),
            "residuals_mm": mm_list(c.residuals_m), "out_of_plane_rms_mm": round(
                float(np.sqrt(np.mean(c.out_of_plane_m**2))) / MM, 6),
            "centre_sigma_mm": mm_list(c.centre_sigma_m), "axis_sigma_deg": round(math.degrees(c.normal_sigma_rad), 6)}


def calibrate_pulley(cable: int, points_m, axis_hint=None, x_direction_hint=None,
                     axis_offset_m: float = 0.0) -> PulleyCalibration:
    """Figure 17: the points the tracker ball draws as the pulley turns about its swivel axis.

    P_i = circle centre (+ axis_offset_m along the axis, for an adapter whose ball sits off P_i's plane);
    the axis is the circle normal, signed to agree with axis_hint (the current machine.cfg axis, which
    points away from the winch side). x_direction: x_direction_hint projected on the pulley plane, or
    towards the first point.
    """
    c = fit_circle(points_m, f"cable {cable + 1} pulley points", min_points=4, orient=axis_hint)
    n = c.normal
    d = None
    if x_direction_hint is not None:
        d = np.asarray(x_direction_hint, dtype=float)
        d = d - np.dot(d, n) * n
        if np.linalg.norm(d) < 1e-3:
            d = None
    if d is None:
        d = as_points(points_m)[0] - c.centre_m
        d = d - np.dot(d, n) * n
    return PulleyCalibration(cable, c.centre_m + axis_offset_m * n, n, d / np.linalg.norm(d), c,
                             "hint" if axis_hint is not None else "fit (unresolved)")


@dataclass(frozen=True)
class WinchAxisCalibration:
    """Figure 18: disk centre (3,) m, disk axis (3,) and the direction of the encoder's 0° (first point)."""

    cable: int
    centre_m: np.ndarray
    axis: np.ndarray
    zero_direction: np.ndarray
    circle: CircleFit

    def to_json(self) -> dict:
        return {"kind": "winch_axis", "cable": self.cable + 1, "centre_mm": mm_list(self.centre_m),
                "axis": rounded(self.axis, 9), "zero_direction": rounded(self.zero_direction, 9),
                **_circle_json(self.circle)}


def calibrate_winch_axis(cable: int, points_m, axis_hint=None) -> WinchAxisCalibration:
    """Disk axis from ≥ 4 points on the disk; the first point is taken at the encoder's 0° (§3.3.1)."""
    c = fit_circle(points_m, f"cable {cable + 1} winch points", min_points=4, orient=axis_hint)
    d = as_points(points_m)[0] - c.centre_m
    d = d - np.dot(d, c.normal) * c.normal
    return WinchAxisCalibration(cable, c.centre_m, c.normal, d / np.linalg.norm(d), c)
