"""Home calibration, the pose at start-up, and the preload check (§3.3.3, §4.1).

A CDPR has no end stops. With the platform on its fixture at the configured home pose, HOME_CALIBRATE
stores, per winch, the offset between the model's winding angle there and its absolute encoder:
θ_model = θ_encoder + offset. At start-up the absolute encoders plus these offsets give the winding
angles and the forward model gives the pose.

The preload check itself (tensions from the motor torques at rest, the equilibrium of Table 6) is
`model/preload.py`; `PreloadError` is what the host raises when it fails.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cdpr_printer.errors import CdprError
from cdpr_printer.host.state_files import read_checked, write_atomic
from cdpr_printer.model.robot import CableRobot
from cdpr_printer.units import MM

__all__ = ["HOME_KIND", "HOME_VERSION", "FIXTURE_TOL_M", "FIXTURE_TOL_RAD", "PreloadError", "home_offsets",
           "load_home", "off_fixture", "pose_from_encoders", "save_home"]

HOME_KIND = "cdpr-printer home calibration"
HOME_VERSION = 1
# HOME_CALIBRATE refuses when a trusted pose (stored calibration, preload check passed) is farther than this
# from the home pose: a fixture locates the platform to well under a millimetre and a degree
FIXTURE_TOL_M = 1e-3
FIXTURE_TOL_RAD = np.radians(1.0)


class PreloadError(CdprError):
    """The cables' preload at rest is outside the limits or does not balance the platform."""


def home_offsets(robot: CableRobot, encoder_rad: np.ndarray) -> np.ndarray:
    """Offsets (n,) rad so that these encoders read as the model's angles at the home pose (nothing stored)."""
    home = np.asarray(robot.machine.volume.home_pose, dtype=float)
    return robot.inverse(home).motor_angle_rad[0] - np.asarray(encoder_rad, dtype=float)[: robot.n]


def off_fixture(robot: CableRobot, pose: np.ndarray) -> str | None:
    """Why a platform at `pose` (6,) is not on its fixture at the home pose, or None when it is."""
    home = np.asarray(robot.machine.volume.home_pose, dtype=float)
    d = np.asarray(pose, dtype=float) - home
    lin_m, ang_rad = float(np.linalg.norm(d[:3])), float(np.abs(d[3:]).max())
    if lin_m <= FIXTURE_TOL_M and ang_rad <= FIXTURE_TOL_RAD:
        return None
    return (f"the platform is {lin_m / MM:.2f} mm and {np.degrees(ang_rad):.2f} deg from the home pose "
            f"(tolerance {FIXTURE_TOL_M / MM:g} mm, {np.degrees(FIXTURE_TOL_RAD):g} deg)")


def save_home(path: str | Path, robot: CableRobot, encoder_rad: np.ndarray) -> np.ndarray:
    """HOME_CALIBRATE: store and return the offsets (n,) rad of `home_offsets`."""
    home = np.asarray(robot.machine.volume.home_pose, dtype=float)
    offsets = home_offsets(robot, encoder_rad)
    write_atomic(path, HOME_KIND, HOME_VERSION, {
        "machine": robot.machine.source, "platform": robot.machine.platform.name,
        "home_pose": home.tolist(), "offsets_rad": offsets.tolist(),
        "cables": [c.name for c in robot.machine.cables]})
    return offsets


def load_home(path: str | Path, robot: CableRobot) -> np.ndarray:
    data = read_checked(path, HOME_KIND, HOME_VERSION)
    names = [c.name for c in robot.machine.cables]
    if data.get("cables") != names:
        raise CdprError(f"{path}: calibrated for cables {data.get('cables')}, machine.cfg has {names}: "
                        "run HOME_CALIBRATE again")
    if data.get("platform") != robot.machine.platform.name:
        raise CdprError(f"{path}: calibrated with platform {data.get('platform')!r}, machine.cfg mounts "
                        f"{robot.machine.platform.name!r}: run HOME_CALIBRATE again")
    return np.array(data["offsets_rad"], dtype=float)


def pose_from_encoders(robot: CableRobot, encoder_rad: np.ndarray, offsets: np.ndarray,
                       guess=None) -> tuple[np.ndarray, float]:
    """Platform pose from the absolute encoders and the stored offsets (forward model)."""
    angles = np.asarray(encoder_rad, dtype=float)[: robot.n] + offsets
    g = robot.machine.volume.home_pose if guess is None else guess
    pose, rms = robot.forward(angles, guess=g)
    if rms > 1e-4:
        raise CdprError(f"the encoders do not match any pose (cable residual {rms / MM:.2f} mm): check the "
                        "home calibration and the cables")
    return pose, rms
