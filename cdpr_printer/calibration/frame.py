"""Frame registration (§3.3): the fixed frame points, tracker vs nominal → the rigid transform tracker → robot.

`register_frame(names, measured_m (N, 3), nominal_m (N, 3)) -> FrameRegistration` (`.transform`, `.to_json()`).
"""

from __future__ import annotations

from dataclasses import dataclass

from cdpr_printer.calibration.fitting import RigidFit, RigidTransform, fit_rigid
from cdpr_printer.calibration.report import mm_list, pose_json, rounded
from cdpr_printer.pose import pose_from_matrix
from cdpr_printer.units import MM

TRACKER_ACCURACY_M = 21e-6  # laser tracker, at 1 m (§3.3)


@dataclass(frozen=True)
class FrameRegistration:
    """tracker → robot transform from the fixed frame points; names and fit per point."""

    names: list
    fit: RigidFit

    @property
    def transform(self) -> RigidTransform:
        return self.fit.transform

    def to_json(self) -> dict:
        tr = self.transform
        return {
            "kind": "frame_registration",
            "rotation": rounded(tr.rotation, 9),
            "translation_mm": mm_list(tr.translation_m),
            "pose": pose_json(pose_from_matrix(tr.translation_m, tr.rotation)),
            "rms_mm": round(self.fit.rms_m / MM, 6),
            "max_mm": round(self.fit.max_m / MM, 6),
            "tracker_accuracy_mm": round(TRACKER_ACCURACY_M / MM, 6),
            "points": [{"point": n, "residual_mm": mm_list(r), "distance_mm": round(float(d) / MM, 6)}
                       for n, r, d in zip(self.names, self.fit.residuals_m, self.fit.distances_m, strict=True)],
        }


def register_frame(names: list, measured_m, nominal_m) -> FrameRegistration:
    """Rigid transform taking tracker coordinates (N, 3) onto the nominal robot-frame ones (N, 3)."""
    return FrameRegistration(list(names), fit_rigid(measured_m, nominal_m, "frame points"))
