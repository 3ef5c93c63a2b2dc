"""Home calibration, the pose at start-up, and the preload check (§3.3.3, §4.1).

A CDPR has no end stops. With the platform on its fixture at the configured home pose, HOME_CALIBRATE
stores, per winch, the offset between the model's winding angle there and its absolute encoder:
θ_model = θ_encoder + offset. At start-up the absolute encoders plus these offsets give the winding
angles and the forward model gives the pose.

The preload check: cable tensions from the motor torques at rest, t_i = τ_i / r_e(θ_i), must lie within
[t_min, t_max] and their wrench must balance the platform's weight (Table 6); `preload_report` prints it
in Table 6's form.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cdpr_printer.errors import CdprError
from cdpr_printer.host.state_files import read_checked, write_atomic
from cdpr_printer.model.robot import CableRobot

HOME_KIND = "cdpr-printer home calibration"
HOME_VERSION = 1


class PreloadError(CdprError):
    """The cables' preload at rest is outside the limits or does not balance the platform."""


def save_home(path: str | Path, robot: CableRobot, encoder_rad: np.ndarray) -> np.ndarray:
    """HOME_CALIBRATE: offsets (8,) rad so that encoders read as the model's angles at the home pose."""
    home = np.asarray(robot.machine.volume.home_pose, dtype=float)
    model = robot.inverse(home).motor_angle_rad[0]
    offsets = model - np.asarray(encoder_rad, dtype=float)[: robot.n]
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
        raise CdprError(f"the encoders do not match any pose (cable residual {rms * 1e3:.2f} mm): check the "
                        "home calibration and the cables")
    return pose, rms


@dataclass
class PreloadCheck:
    tension_n: np.ndarray  # (8,) from torque / r_e
    measured: np.ndarray  # (6,) cable wrench [Fx Fy Fz Mx My Mz]
    theoretical: np.ndarray  # (6,) the wrench the cables must supply (minus the external wrench)
    problems: list

    @property
    def ok(self) -> bool:
        return not self.problems


def check_preload(robot: CableRobot, pose, torque_nm, winding_angle_rad, force_tol_n: float,
                  moment_tol_nm: float) -> PreloadCheck:
    """Tensions from torques at rest and the static equilibrium of eq. 26 (Table 6)."""
    pose = np.asarray(pose, dtype=float)
    radius = np.array([p.radius_at(a) for p, a in zip(robot.profiles, winding_angle_rad[: robot.n], strict=True)])
    t = np.asarray(torque_nm, dtype=float)[: robot.n] / radius
    w = robot.wrench_matrix(pose)[0]
    measured = w @ t
    theoretical = -robot.external_wrench(pose)[0]
    problems = []
    lo, hi = robot.t_min, robot.t_max
    for i, ti in enumerate(t):
        if not lo <= ti <= hi:
            problems.append(f"{robot.machine.cables[i].name}: tension {ti:.2f} N outside [{lo:g}, {hi:g}] N")
    df = np.abs(measured[:3] - theoretical[:3]).max()
    dm = np.abs(measured[3:] - theoretical[3:]).max()
    if df > force_tol_n:
        problems.append(f"force sum differs from the platform's weight by {df:.2f} N (tolerance {force_tol_n:g} N)")
    if dm > moment_tol_nm:
        problems.append(f"moment sum differs by {dm:.3f} N·m (tolerance {moment_tol_nm:g} N·m)")
    return PreloadCheck(t, measured, theoretical, problems)


def preload_report(chk: PreloadCheck, names: list[str]) -> str:
    """Tensions (Table 5 form) and the force and moment sums (Table 6 form)."""
    lines = ["cable tensions from motor torque / winding radius (N):",
             "  " + "  ".join(f"{n}: {t:.2f}" for n, t in zip(names, chk.tension_n, strict=True)),
             f"  mean {np.mean(chk.tension_n):.2f}",
             f"{'':14}{'F_x (N)':>9}{'F_y (N)':>9}{'F_z (N)':>9}{'M_x (N.m)':>11}{'M_y (N.m)':>11}{'M_z (N.m)':>11}"]
    for label, v in (("theoretical", chk.theoretical), ("measured", chk.measured),
                     ("difference", chk.measured - chk.theoretical)):
        lines.append(f"  {label:12}{v[0]:9.2f}{v[1]:9.2f}{v[2]:9.2f}{v[3]:11.3f}{v[4]:11.3f}{v[5]:11.3f}")
    lines.append("preload OK" if chk.ok else "preload NOT OK: " + "; ".join(chk.problems))
    return "\n".join(lines)
