"""The calibration survey on the twin: what a real machine gives the kinematic calibration, and no more.

    survey_poses(machine, n=SURVEY_POSES) -> (K, 6), references (K,) N   the pose set (fixed seed)
    run_survey(nominal, twin_machine, params=TwinParams(), *, tracker_noise_m=0, seed=0) -> Survey
        .data: KinematicData (tracker poses, encoder angles, 0x6077 torques)
    calibrate_on_twin(nominal, twin_machine, ...) -> (KinematicFit, Survey)
    parameter_errors(fit, truth) -> dict   each fitted parameter against the twin's truth (µm, %, …)

The procedure (docs/calibration.md, "Kinematic calibration"): the controller drives the platform, with its
nominal model (machine.cfg), to each pose of a fixed set spread over the workspace: positions on a
3 × 3 × 3 grid, orientations drawn within ±4°, and the tension distribution's reference alternating 20 /
40 N so that the stretch varies independently of the geometry (E·S is seen against the length offsets).
At each pose the drives hold the commanded angles; the platform comes to rest where the twin's true
parameters put it (its static equilibrium, solved on the twin's own wrench). Then the machine reports
the encoders (quantised to counts), the torques (0x6077, per mille of the rated torque) and the laser
tracker measures four reference holes of the platform (the nominal anchor points CB_1..CB_4), each the
mean of 100 samples (0.5 s at 200 Hz) with the tracker's noise; the pose comes from those points
(`fit_platform_pose`). The calibration never sees the twin's parameters.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from cdpr_printer.calibration.kinematic import KinematicData, KinematicFit, fit_kinematics
from cdpr_printer.calibration.platform_pose import fit_platform_pose
from cdpr_printer.config.machine import Machine
from cdpr_printer.errors import CalibrationError
from cdpr_printer.model.robot import CableRobot
from cdpr_printer.twin.body import Twin, TwinParams, _rotation_step

SURVEY_POSES = 27
_NOMINAL = TwinParams()
SURVEY_SEED = 20260  # the pose set's own seed: the same poses for every machine and mismatch
SAMPLES_PER_POINT = 100  # tracker samples averaged per reference point (0.5 s at 200 Hz)
TRACKER_POINTS = (0, 1, 2, 3)  # the reference holes: nominal anchors CB_1..CB_4


def survey_poses(machine: Machine, n: int = SURVEY_POSES) -> tuple[np.ndarray, np.ndarray]:
    """The pose set: up to n poses (6,) on a grid around the circle and the printing box, orientations within
    ±4° (fixed seed), each with its reference tension (20 or 40 N); only poses the nominal model holds
    with feasible tensions are kept."""
    rng = np.random.default_rng(SURVEY_SEED)
    grid = np.array([(x, y, z) for z in (-0.25, -0.15, -0.05) for y in (-0.1, 0.0, 0.1) for x in (-0.1, 0.0, 0.1)])
    robot = CableRobot(machine)
    poses, refs = [], []
    for j, p in enumerate(grid):
        pose = np.concatenate([p, rng.uniform(-1.0, 1.0, 3) * np.radians(4.0)])
        ref = 20.0 if j % 2 == 0 else 40.0
        robot.t_ref_n = ref
        if robot.inverse(pose[None, :]).feasible[0]:
            poses.append(pose)
            refs.append(ref)
        if len(poses) == n:
            break
    return np.array(poses), np.array(refs)


def settle(twin: Twin, theta_rad: np.ndarray, guess_pose) -> None:
    """Put the twin at its static equilibrium with the motors at θ (8,): the pose where its own cable
    wrench balances gravity (least squares on the CoG position and a rotation vector)."""
    fk, _ = twin.robot.forward(theta_rad, guess=np.asarray(guess_pose, dtype=float))  # the twin's own model
    twin.place(fk)
    twin.set_motors(theta_rad)
    c0, r0 = twin.c.copy(), twin.R.copy()

    def wrench(x):
        w = twin.wrench_at(c0 + x[:3], _rotation_step(x[3:]) @ r0)
        return np.concatenate([w[:3], w[3:] * 10.0])  # N, and N·m at 0.1 m

    sol = least_squares(wrench, np.zeros(6), xtol=1e-14, ftol=1e-14, gtol=1e-14, x_scale=1e-3)
    if np.abs(sol.fun).max() > 1e-6:
        raise CalibrationError(f"survey: the twin found no equilibrium (residual {np.abs(sol.fun).max():.2g} N)")
    twin.c, twin.R = c0 + sol.x[:3], _rotation_step(sol.x[3:]) @ r0
    twin.set_motors(theta_rad)


@dataclass
class Survey:
    data: KinematicData
    commanded_poses: np.ndarray  # (K, 6)
    true_poses: np.ndarray  # (K, 6) where the twin came to rest (for the report only)


def run_survey(nominal: Machine, twin_machine: Machine, params: TwinParams = _NOMINAL, *,
               tracker_noise_m: float = 0.0, seed: int = 0, n_poses: int = SURVEY_POSES) -> Survey:
    """The survey of the module docstring: `nominal` commands, `twin_machine` (its true parameters) answers."""
    poses, refs = survey_poses(nominal, n_poses)
    robot = CableRobot(nominal)
    twin = Twin(twin_machine, params)
    rng = np.random.default_rng(seed)
    counts = np.array([c.winch.encoder_counts_per_rev for c in nominal.cables]) / (2 * np.pi)
    rated = nominal.motor.torque_max_nm
    holes = nominal.platform.anchors_m[list(TRACKER_POINTS)]
    meas_poses, thetas, torques, true = [], [], [], []
    for pose, ref in zip(poses, refs, strict=True):
        robot.t_ref_n = ref
        theta = robot.inverse(pose[None, :]).motor_angle_rad[0]
        theta = np.rint(theta * counts) / counts  # the targets, in encoder counts
        settle(twin, theta, pose)
        true.append(twin.pose)
        thetas.append(theta)  # the drives hold their targets at rest (integral action)
        torques.append(np.rint(1000.0 * twin.load_torque_nm / rated) * rated / 1000.0)
        pts = np.array([twin.point(h) for h in holes])
        if tracker_noise_m > 0:
            pts = pts + rng.normal(0.0, tracker_noise_m, (len(holes), SAMPLES_PER_POINT, 3)).mean(axis=1)
        meas_poses.append(fit_platform_pose([f"CB{i + 1}" for i in TRACKER_POINTS], holes, pts).pose)
    data = KinematicData(poses=np.array(meas_poses), theta_rad=np.array(thetas), torque_nm=np.array(torques))
    return Survey(data=data, commanded_poses=poses, true_poses=np.array(true))


def calibrate_on_twin(nominal: Machine, twin_machine: Machine, params: TwinParams = _NOMINAL, *,
                      tracker_noise_m: float = 0.0, seed: int = 0) -> tuple[KinematicFit, Survey]:
    """Survey the twin and fit `nominal` to what it measured."""
    survey = run_survey(nominal, twin_machine, params, tracker_noise_m=tracker_noise_m, seed=seed)
    return fit_kinematics(nominal, survey.data), survey


def parameter_errors(fit: KinematicFit, truth: Machine) -> dict:
    """Each fitted parameter group against the twin's truth, before (machine.cfg) and after the fit."""
    def group(get, scale):
        t = np.array([get(truth, i) for i in range(truth.n_cables)])
        b = np.array([get(fit.nominal, i) for i in range(truth.n_cables)])
        a = np.array([get(fit.machine, i) for i in range(truth.n_cables)])
        err_b, err_a = (b - t) * scale, (a - t) * scale
        nb = np.linalg.norm(err_b, axis=-1) if err_b.ndim > 1 else np.abs(err_b)
        na = np.linalg.norm(err_a, axis=-1) if err_a.ndim > 1 else np.abs(err_a)
        return {"before_max": round(float(nb.max()), 3), "after_max": round(float(na.max()), 3),
                "after_rms": round(float(np.sqrt(np.mean(na**2))), 3),
                "after_each": [round(float(v), 3) for v in na]}

    es_t = truth.material.axial_stiffness_n
    return {
        "anchors_um": group(lambda m, i: m.platform.anchors_m[i], 1e6),
        "pulleys_um": group(lambda m, i: m.cables[i].pulley.position_m, 1e6),
        "cut_length_um": group(lambda m, i: m.cables[i].cut_length_m, 1e6),
        "disk_radius_um": group(lambda m, i: m.cables[i].winch.disk_radius_m, 1e6),
        "es_percent": {"before": round(100 * (fit.nominal.material.axial_stiffness_n / es_t - 1), 3),
                       "after": round(100 * (fit.machine.material.axial_stiffness_n / es_t - 1), 3)},
        "mass_percent": {"before": round(100 * (fit.nominal.platform.mass_kg / truth.platform.mass_kg - 1), 3),
                         "after": round(100 * (fit.machine.platform.mass_kg / truth.platform.mass_kg - 1), 3)},
    }
