"""Home calibration, the pose at start-up, and the preload check (§3.3.3, §4.1).

A CDPR has no end stops. With the platform on its fixture at the configured home pose, HOME_CALIBRATE
stores, per winch, the offset between the model's winding angle there and its absolute encoder:
θ_model = θ_encoder + offset. At start-up the absolute encoders plus these offsets give the winding
angles and the forward model gives the pose.

The preload check itself (tensions from the motor torques at rest, the equilibrium of Table 6) is
`model/preload.py`; `PreloadError` is what the host raises when it fails.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cdpr_printer.errors import CdprError
from cdpr_printer.host.state_files import (
    MACHINE_KEY,
    Fields,
    StateMismatch,
    check_machine,
    machine_fingerprint,
    read_checked,
    write_atomic,
)
from cdpr_printer.model.robot import CableRobot
from cdpr_printer.units import MM

__all__ = ["FIXTURE_TOL_M", "FIXTURE_TOL_RAD", "HOME_KIND", "HOME_VERSION", "HomeCalibration", "PreloadError",
           "home_offsets", "load_home", "off_fixture", "pose_from_encoders", "read_home", "save_home"]

HOME_KIND = "cdpr-printer home calibration"
HOME_VERSION = 2  # 2: machine_id, the fingerprint of the machine it was taken on
# HOME_CALIBRATE refuses when a trusted pose (stored calibration, preload check passed) is farther than this
# from the home pose: a fixture locates the platform to well under a millimetre and a degree
FIXTURE_TOL_M = 1e-3
FIXTURE_TOL_RAD = np.radians(1.0)


class PreloadError(CdprError):
    """The cables' preload at rest is outside the limits or does not balance the platform."""


@dataclass(frozen=True)
class HomeCalibration:
    """The content of `home.json`: per winch the offset θ_model − θ_encoder at the home pose, and the machine
    it was taken on (its fingerprint, platform and cable names)."""

    machine_id: str
    platform: str
    cables: tuple[str, ...]
    home_pose: np.ndarray  # (6,) m, rad
    offsets_rad: np.ndarray  # (n_cables,)

    def to_json(self) -> dict:
        return {MACHINE_KEY: self.machine_id, "platform": self.platform, "cables": list(self.cables),
                "home_pose": self.home_pose.tolist(), "offsets_rad": self.offsets_rad.tolist()}

    @classmethod
    def from_json(cls, data: dict, path: str | Path) -> HomeCalibration:
        """ConfigError naming the file and the key if one is missing or of the wrong type or length."""
        f = Fields(path, data)
        cables = f.strings("cables")
        return cls(machine_id=f.string(MACHINE_KEY), platform=f.string("platform"), cables=tuple(cables),
                   home_pose=np.array(f.vector("home_pose", 6)),
                   offsets_rad=np.array(f.vector("offsets_rad", len(cables), "cable")))

    def check_for(self, robot: CableRobot, path: str | Path) -> None:
        """StateMismatch unless this calibration was taken on `robot`'s machine and platform."""
        m = robot.machine
        names = tuple(c.name for c in m.cables)
        if self.cables != names:
            raise StateMismatch(f"{path}: calibrated for cables {list(self.cables)}, {m.source} has "
                                f"{list(names)}: run HOME_CALIBRATE again")
        if self.platform != m.platform.name:
            raise StateMismatch(f"{path}: calibrated with platform {self.platform!r}, {m.source} mounts "
                                f"{m.platform.name!r}: run HOME_CALIBRATE again")
        check_machine(path, self.machine_id, m, "calibrated", "run HOME_CALIBRATE again with the platform on its "
                      "fixture")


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
    """HOME_CALIBRATE: offsets (8,) rad so that encoders read as the model's angles at the home pose."""
    home = np.asarray(robot.machine.volume.home_pose, dtype=float)
    offsets = home_offsets(robot, encoder_rad)
    m = robot.machine
    cal = HomeCalibration(machine_fingerprint(m), m.platform.name, tuple(c.name for c in m.cables), home.copy(),
                          offsets)
    write_atomic(path, HOME_KIND, HOME_VERSION, {"machine": m.source, **cal.to_json()})
    return offsets


def read_home(path: str | Path) -> HomeCalibration:
    """The home calibration in `path`, checked for keys, types and lengths (not yet against a machine)."""
    return HomeCalibration.from_json(read_checked(path, HOME_KIND, HOME_VERSION), path)


def load_home(path: str | Path, robot: CableRobot) -> np.ndarray:
    """The offsets (n_cables,) rad of `path`; ConfigError naming the file if it is unsound, StateMismatch
    if it was taken on another machine, platform or set of cables."""
    cal = read_home(path)
    cal.check_for(robot, path)
    return cal.offsets_rad.copy()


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
