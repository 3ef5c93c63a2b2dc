"""Platform pose (§4.1): tracker points on the platform → its pose.

`fit_platform_pose(names, platform_points_m (N, 3), measured_m (N, 3)) -> PlatformPose` (pose (6,) m, rad);
`platform_points_from_anchors(machine, table)`: platform-frame positions of points named after anchors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cdpr_printer.calibration.fitting import RigidFit, fit_rigid
from cdpr_printer.calibration.report import mm_list, pose_json
from cdpr_printer.calibration.tables import Table
from cdpr_printer.config.machine import Machine
from cdpr_printer.errors import ConfigError
from cdpr_printer.pose import pose_from_matrix
from cdpr_printer.units import MM


@dataclass(frozen=True)
class PlatformPose:
    """§4.1: the platform pose (6,) m, rad from tracker points and their platform-frame positions."""

    names: list
    pose: np.ndarray
    fit: RigidFit

    def config_updates(self) -> dict:
        return {"print_volume.home_pose": pose_json(self.pose)}

    def to_json(self) -> dict:
        return {"kind": "platform_pose", "pose": pose_json(self.pose), "rms_mm": round(self.fit.rms_m / MM, 6),
                "max_mm": round(self.fit.max_m / MM, 6),
                "points": [{"point": n, "residual_mm": mm_list(r), "distance_mm": round(float(d) / MM, 6)}
                           for n, r, d in zip(self.names, self.fit.residuals_m, self.fit.distances_m,
                                              strict=True)]}


def fit_platform_pose(names: list, platform_points_m, measured_m) -> PlatformPose:
    """Rigid fit of measured robot-frame points onto their platform-frame positions (≥ 3, not collinear):
    3 points on the Optim platform, 6 (two planes) on Init X."""
    fit = fit_rigid(platform_points_m, measured_m, "platform points")
    tr = fit.transform
    return PlatformPose(list(names), pose_from_matrix(tr.translation_m, tr.rotation), fit)


def anchor_number(name: str) -> int | None:
    """'2', 'CB2', 'B2', 'anchor2' → 2 (the platform anchor a sight is on), else None."""
    s = name.strip().lower()
    for prefix in ("anchor", "cb", "b"):
        if s.startswith(prefix) and s[len(prefix):].isdigit():
            return int(s[len(prefix):])
    return int(s) if s.isdigit() else None


def platform_points_from_anchors(machine: Machine, measured: Table) -> tuple[list, np.ndarray]:
    """Platform-frame positions of measured points named after platform anchors (Table 1)."""
    anchors = machine.platform.anchors_m
    out = []
    for i, n in enumerate(measured.texts["point"]):
        k = anchor_number(n)
        if k is None or not 1 <= k <= len(anchors):
            raise ConfigError(f"{measured.where(i)}: point {n!r} is not an anchor 1..{len(anchors)} "
                              "(name it 2, CB2 or anchor2, or give --platform-points)")
        out.append(anchors[k - 1])
    return list(measured.texts["point"]), np.array(out)
