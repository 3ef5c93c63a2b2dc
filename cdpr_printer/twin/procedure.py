"""The paper's §3.3 procedure on the twin: each step from its own virtual measurement, chained.

    VirtualMachine(truth, frame_points_m (6, 3), params=TwinParams(), *, tracker_noise_m=0, seed=0)
        what a real machine offers (frame_points_m: the frame points, which define the robot frame):
        .frame_points() (6, 3)            the six fixed frame points, tracker frame
        .pulley_points(i) (N, 3)          the adapter's ball as pulley i swivels (Figure 17), tracker frame
        .winch_points(i) (4, 3)           the ball on disk i at the encoder's 0°, 90°, 180°, 270° (Figure 18)
        .draw_wire(i) -> (θ (N,), reading (N,), phase (N,))   §3.3.2: draw-wire sensor against motor angle
        .hold(θ (8,), guess) -> (encoder θ (8,), torque (8,))  drives hold θ; the platform settles
        .platform_points(points_b (N, 3)) (N, 3)               tracker on platform points, where it rests
        .survey(machine) -> KinematicData                      the kinematic survey (twin/survey.py)
    MEASUREMENTS                          those method names: all the chain may call
    run_procedure(nominal, vm) -> Procedure   the chain: each fit (calibration/*) on its measurement, the
        machine assembled from them (.machine), each fit's result kept for the report
    procedure_errors(proc, vm) -> dict    each step's fitted values against the twin's truth (the report only)
    calibrate_chained(nominal, truth, params, *, tracker_noise_m, seed) -> (KinematicFit, steps report, Procedure)
        the chain, then the kinematic calibration starting from its machine; the report adds what the
        kinematic fit did to the steps' pulley points and disk radii
    calibrated_controller(nominal, true_machine, spec) -> (Machine, report)   what circle-test and simulate
        --calibrate print with: these steps (skipped when spec.kinematic_only), then the survey and the
        kinematic fit from their machine, and the report's `calibration` block
    config_updates(proc, fit) -> {key path: value}   machine.cfg's updates: the steps' pulley axes and
        adopted layer angles, then the kinematic fit's values

The steps, in the paper's order (§3.3, §3.3.1–3):
1. Frame registration: the tracker stands somewhere (a seeded station, ±30° about z, 1–2 m away); it
   measures the six fixed frame points, whose robot-frame positions define the robot frame (taken at the
   corners of the pulleys' bounding box); `calibration.frame.register_frame` gives tracker → robot, which
   every later tracker point goes through.
2. Pulley circles: an adapter puts the ball on the pulley wheel's axle, ADAPTER_OFFSET_M along it from the
   wheel's plane; as the pulley swivels (PULLEY_STOPS over 330°) the ball draws a circle about the swivel
   axis through P_i. `calibrate_pulley` gives P_i and the axis (machine.cfg's axis as the sign hint).
3. Winch axes: a ball seated on the disk's winding surface (BALL_RADIUS_M) at four encoder angles; the
   circle's radius less the ball's is the disk radius (layer 0 winds at it plus the cable radius).
   The disk's centre and axis in the robot frame are fitted and reported, but the model has no use for
   them: its winch lives in the plane of its own intermediate pulley (`config.machine.Winch`).
4. Winding pattern: the draw-wire sensor (0.2 mm resolution) against the motor angle, 0°–1500° every 5° in
   three phases of 500° (the sensor re-hooked: an unknown offset each); `fit_winding` gives θ_start and
   θ_end of Table 4 on the disk radius of step 3. The sensor's 0.2 mm steps leave θ_start uncertain by
   ≈ 0.7° (the fit's σ, and by hand: a layer's 0.54 mm step over ≈ 300 samples), and the fit scatters
   about twice that (up to ≈ 3°: its search stalls on a cost with a kink wherever a sample enters or
   leaves a transition); so machine.cfg's (the CAD model's, as the paper's Table 4) is kept unless the
   fit differs by more than LAYER_SIGNIFICANCE σ. A θ_start moves the winding's clamp with it (one turn
   before): r_e · δ of cable, which the kinematic fit's length offsets take up.
5. Platform pose: at rest at the home pose, the tracker measures the reference holes CB_1..CB_4
   (`fit_platform_pose`).
6. Preload: the drives hold the angles the model so far gives at the home pose for three preload levels
   (PRELOAD_LEVELS_N, about Table 5's means), corrected as the paper set them ("using motor torque
   feedback", and the tracker re-measuring the pose): each time the encoder angles less the model's angles
   at the measured pose (step 5) and the measured tensions t = τ / r_e is what the model's cable lengths are
   off by, and the next command adds it, until every cable is within PRELOAD_TOLERANCE_N of its tension
   and the platform within PRELOAD_POSE_TOLERANCE_M of the home pose. The platform is first pulled up at
   PRELOAD_START_N (a model still off by millimetres leaves cables slack at a low level), then let down to
   each level. The torques and encoder angles with the pose give the tensions and Table 6's equilibrium
   (`measure_preload`); the cables' Σ F_z over g is the mass, and the last correction times r_e goes to
   each cable's cut length (the encoders' zero against the winding: a θ_start off by δ puts the clamp
   r_e · δ off).
Then the kinematic calibration (`calibration/kinematic.py`, `twin/survey.py`) starts from this machine,
with the steps' pulley points and disk radii held by a prior as tight as they were measured
(`step_prior_sigma`); it then identifies anchors, length offsets, E·S and the mass.
Each tracker point is the mean of SAMPLES_PER_POINT samples with the tracker's noise, as in the survey
(whose poses, unlike the steps' points, are still taken in the robot frame: a perfect registration).
The chain reads only what the methods in MEASUREMENTS return and the nominal machine.cfg; the twin's
truth stays in the VirtualMachine, where only `procedure_errors` (the report) reads it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from cdpr_printer.calibration.fitting import RigidTransform
from cdpr_printer.calibration.frame import FrameRegistration, register_frame
from cdpr_printer.calibration.kinematic import KinematicData, KinematicFit, fit_kinematics, model_angles
from cdpr_printer.calibration.platform_pose import PlatformPose, fit_platform_pose
from cdpr_printer.calibration.preload import measure_preload
from cdpr_printer.calibration.pulley import (
    PulleyCalibration,
    WinchAxisCalibration,
    calibrate_pulley,
    calibrate_winch_axis,
)
from cdpr_printer.calibration.winding import DRAW_WIRE_RESOLUTION_M, WindingFit, fit_winding
from cdpr_printer.config.machine import GRAVITY_M_S2, Machine
from cdpr_printer.model.preload import PreloadEquilibrium
from cdpr_printer.model.robot import CableRobot
from cdpr_printer.model.winch import radius_profile
from cdpr_printer.twin.body import Twin, TwinParams
from cdpr_printer.twin.laser_tracker import TRACKER_ACCURACY_M
from cdpr_printer.twin.survey import (
    SAMPLES_PER_POINT,
    TRACKER_POINTS,
    calibrate_on_twin,
    parameter_errors,
    run_survey,
    settle,
)
from cdpr_printer.units import DEG, MM

_NOMINAL = TwinParams()
ADAPTER_OFFSET_M = 0.04  # the pulley adapter's ball: along the wheel's axle from the wheel's plane
PULLEY_STOPS = 12  # ball positions per pulley, over PULLEY_ARC_DEG of swivel
PULLEY_ARC_DEG = 330.0
BALL_RADIUS_M = 0.5 * 12.7e-3  # a 0.5-inch spherically mounted reflector
WINCH_ANGLES_DEG = (0.0, 90.0, 180.0, 270.0)  # Figure 18: four points, the first at the encoder's 0°
WINDING_PHASES_DEG = ((0.0, 500.0), (500.0, 1000.0), (1000.0, 1500.0))  # §3.3.2: the sensor's 750 mm stroke
WINDING_STEP_DEG = 5.0
LAYER_SIGNIFICANCE = 6.0  # a fitted θ_start replaces machine.cfg's only if it differs by more σ than this
PRELOAD_LEVELS_N = (12.0, 15.0, 18.0)  # reference tensions of the three preload levels (Table 5's means)
PRELOAD_START_N = 40.0  # the platform is first pulled up at this reference: every cable taut despite the model
PRELOAD_ITERATIONS = 8  # torque-feedback corrections of the angles per preload level, at most
PRELOAD_TOLERANCE_N = 0.5  # … until every cable is this near its level's tension
PRELOAD_POSE_TOLERANCE_M = 0.1e-3  # … and the platform this near the home pose
MEASUREMENTS = ("frame_points", "pulley_points", "winch_points", "draw_wire", "hold", "platform_points",
                "survey")


def _frozen(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def frame_points_nominal(machine: Machine) -> np.ndarray:
    """(6, 3) the fixed frame points' robot-frame positions: four top and two bottom corners of the box
    machine.cfg's pulley points span. They define the robot frame, so the twin's are these too (the
    VirtualMachine is given them)."""
    p = np.array([c.pulley.position_m for c in machine.cables])
    lo, hi = p.min(axis=0), p.max(axis=0)
    return np.array([[lo[0], lo[1], hi[2]], [hi[0], lo[1], hi[2]], [hi[0], hi[1], hi[2]], [lo[0], hi[1], hi[2]],
                     [lo[0], lo[1], lo[2]], [hi[0], hi[1], lo[2]]])


def _station(rng: np.random.Generator) -> RigidTransform:
    """Robot → tracker: where the tracker stands (about z by ±30°, 1–2 m off, tilted by < 1 mrad)."""
    a = rng.uniform(-30.0, 30.0) * DEG
    tilt = rng.normal(0.0, 0.5e-3, 2)
    rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    rxy = np.array([[1.0, 0.0, tilt[1]], [0.0, 1.0, -tilt[0]], [-tilt[1], tilt[0], 1.0]])
    u, _s, vt = np.linalg.svd(rxy @ rz)
    d = rng.uniform(1.0, 2.0) * np.array([np.cos(a + 2.0), np.sin(a + 2.0), 0.0]) + np.array([0.0, 0.0, -0.5])
    return RigidTransform(u @ vt, d)


def _disk_frame(truth: Machine, i: int):
    """Where the twin's disk i is (the model does not say): centre (3,) and two in-plane unit vectors, the
    disk turning about u × v. Below its frame pulley by the constant span, its axis the pulley's x."""
    rot = truth.cables[i].pulley.rotation
    centre = truth.cables[i].pulley.position_m - truth.cables[i].const_length_m * rot[2]
    return centre, rot[1], rot[2]


class VirtualMachine:
    """The mismatched twin as a real machine offers it to the calibration: only measurements (see the
    module docstring). The truth, the tracker's station and the noise stay inside."""

    def __init__(self, truth: Machine, frame_points_m, params: TwinParams = _NOMINAL, *,
                 tracker_noise_m: float = 0.0, seed: int = 0):
        self._truth = truth
        self._frame_points = np.array(frame_points_m, dtype=float)
        self._params = params
        self._noise = float(tracker_noise_m)
        self._seed = seed
        self._rng = np.random.default_rng(seed)
        self._station = _station(np.random.default_rng(seed + 7919))
        self._twin = Twin(truth, params)
        self._counts = np.array([c.winch.encoder_counts_per_rev for c in truth.cables]) / (2 * np.pi)

    def _track(self, robot_points) -> np.ndarray:
        """Tracker readings (tracker frame) of robot-frame points: each the mean of SAMPLES_PER_POINT."""
        p = self._station.apply(np.atleast_2d(robot_points))
        if self._noise > 0:
            p = p + self._rng.normal(0.0, self._noise, (len(p), SAMPLES_PER_POINT, 3)).mean(axis=1)
        return p

    def frame_points(self) -> np.ndarray:
        return self._track(self._frame_points)

    def pulley_points(self, i: int) -> np.ndarray:
        pul = self._truth.cables[i].pulley
        ex, ey, ez = pul.rotation
        alpha = np.radians(np.linspace(0.0, PULLEY_ARC_DEG, PULLEY_STOPS))
        x2 = np.cos(alpha)[:, None] * ex + np.sin(alpha)[:, None] * ey  # eq. 4: towards the wheel centre M
        y2 = np.cross(ez, x2)  # the wheel's axle
        return self._track(pul.position_m + pul.radius_m * x2 + ADAPTER_OFFSET_M * y2)

    def winch_points(self, i: int) -> np.ndarray:
        centre, u, v = _disk_frame(self._truth, i)
        r = self._truth.cables[i].winch.disk_radius_m + BALL_RADIUS_M
        a = np.radians(np.array(WINCH_ANGLES_DEG))
        return self._track(centre + r * (np.cos(a)[:, None] * u + np.sin(a)[:, None] * v))

    def draw_wire(self, i: int):
        """(motor angle rad (N,), reading m (N,), phase (N,)): the draw-wire sensor's output, which shrinks as
        cable winds on, each phase with its own hook offset, to its resolution."""
        w = self._truth.cables[i].winch
        prof = radius_profile(w)
        th, y, ph = [], [], []
        for k, (a, b) in enumerate(WINDING_PHASES_DEG):
            t = np.radians(np.arange(a, b + 0.5 * WINDING_STEP_DEG, WINDING_STEP_DEG))
            t = np.rint(t * self._counts[i]) / self._counts[i]  # the motor stops at encoder counts
            hook = self._rng.uniform(0.7, 0.75)
            wound = prof.wound_length(t)
            reading = hook - (wound - wound[0])
            th.append(t)
            y.append(np.rint(reading / DRAW_WIRE_RESOLUTION_M) * DRAW_WIRE_RESOLUTION_M)
            ph.append(np.full(len(t), k + 1))
        return np.concatenate(th), np.concatenate(y), np.concatenate(ph)

    def hold(self, theta_rad, guess_pose):
        """The drives hold θ (8,) (in counts); the platform settles. (encoder θ (8,), 0x6077 torques (8,))."""
        theta = np.rint(np.asarray(theta_rad, dtype=float) * self._counts) / self._counts
        settle(self._twin, theta, guess_pose)
        rated = self._truth.motor.torque_max_nm
        return theta, np.rint(1000.0 * self._twin.load_torque_nm / rated) * rated / 1000.0

    def platform_points(self, points_b) -> np.ndarray:
        return self._track(np.array([self._twin.point(p) for p in np.atleast_2d(points_b)]))

    def survey(self, machine: Machine) -> KinematicData:
        """The kinematic survey commanded by `machine` (twin/survey.py)."""
        return run_survey(machine, self._truth, self._params, tracker_noise_m=self._noise,
                          seed=self._seed + 1000).data


@dataclass
class Procedure:
    """The chain's result: the machine assembled from every step and each step's fit."""

    nominal: Machine
    machine: Machine
    frame: FrameRegistration
    pulleys: list[PulleyCalibration]
    winches: list[WinchAxisCalibration]
    winding: list[WindingFit]
    pose: PlatformPose
    preload: list[PreloadEquilibrium]
    mass_kg: float
    cut_offset_m: np.ndarray  # (8,) what step 6 added to the cut lengths


def _with_platform(machine: Machine, **changes) -> Machine:
    plat = replace(machine.platform, **changes)
    platforms = dict(machine.platforms)
    platforms[plat.name] = plat
    return replace(machine, platform=plat, platforms=platforms)


def run_procedure(nominal: Machine, vm) -> Procedure:
    """§3.3 step by step on `vm` (only its MEASUREMENTS are called), each fit starting from what the steps
    before it found; see the module docstring."""
    n = nominal.n_cables
    # 1. frame registration: tracker → robot
    frame = register_frame([f"F{k + 1}" for k in range(6)], vm.frame_points(), frame_points_nominal(nominal))
    to_robot = frame.transform.apply
    # 2. pulley circles
    pulleys, cables = [], []
    for i, c in enumerate(nominal.cables):
        rot = c.pulley.rotation
        p = calibrate_pulley(i, to_robot(vm.pulley_points(i)), axis_hint=rot[2], x_direction_hint=rot[0])
        pulleys.append(p)
        ez = p.axis
        ex = p.x_direction
        cables.append(replace(c, pulley=replace(c.pulley, position_m=_frozen(p.position_m),
                                                rotation=_frozen(np.array([ex, np.cross(ez, ex), ez])))))
    # 3. winch axes: the disk radius
    winches = []
    for i in range(n):
        w = calibrate_winch_axis(i, to_robot(vm.winch_points(i)))
        winches.append(w)
        cables[i] = replace(cables[i], winch=replace(cables[i].winch,
                                                     disk_radius_m=w.circle.radius_m - BALL_RADIUS_M))
    # 4. winding pattern: θ_start, θ_end on that radius
    winding = []
    for i in range(n):
        th, y, ph = vm.draw_wire(i)
        f = fit_winding(i, cables[i].winch, th, y, phase=ph)
        winding.append(f)
        shift = f.winch.theta_start_rad - cables[i].winch.theta_start_rad
        if abs(shift) > LAYER_SIGNIFICANCE * f.sigma.get("theta_start_deg", np.inf) * DEG:
            cables[i] = replace(cables[i], winch=replace(cables[i].winch, theta_start_rad=f.winch.theta_start_rad,
                                                         theta_end_rad=f.winch.theta_end_rad))
    machine = replace(nominal, cables=tuple(cables))
    # 5. platform pose at rest, and 6. the preload at three levels: tensions, Table 6, the mass
    robot = CableRobot(machine)
    home = machine.volume.home_pose
    holes = nominal.platform.anchors_m[list(TRACKER_POINTS)]
    names = [f"CB{k + 1}" for k in TRACKER_POINTS]
    eqs, pose = [], None
    offset = np.zeros(n)  # encoder − model at the measured pose and tensions: the model's length error
    for level in (PRELOAD_START_N, *sorted(PRELOAD_LEVELS_N, reverse=True)):
        robot.t_ref_n = level
        inv = robot.inverse(home[None, :])
        target = inv.tension_n[0]
        for _ in range(PRELOAD_ITERATIONS):  # §3.3.3: the angles set from the torques and the tracker
            theta, torque = vm.hold(inv.motor_angle_rad[0] + offset, home)
            pose = fit_platform_pose(names, holes, to_robot(vm.platform_points(holes)))
            model, _r = model_angles(machine, pose.pose[None, :], torque[None, :], theta[None, :])
            offset = theta - model[0]
            if (np.abs(torque / inv.radius_m[0] - target).max() < PRELOAD_TOLERANCE_N
                    and np.linalg.norm(pose.pose[:3] - home[:3]) < PRELOAD_POSE_TOLERANCE_M):
                break
        if level != PRELOAD_START_N:
            eqs.append(measure_preload(machine, theta, torque, pose.pose))
    mass = float(np.mean([e.wrench_n[2] for e in eqs]) / GRAVITY_M_S2)
    # the encoders' angles beyond the model's are cable the model winds too little of: W(θ + Δθ) ≈ W(θ) +
    # r_e Δθ, so each cut length grows by r_e Δθ (the encoders' zero against the winding)
    cut = offset * inv.radius_m[0]
    machine = replace(machine, cables=tuple(replace(c, cut_length_m=c.cut_length_m + d)
                                            for c, d in zip(machine.cables, cut, strict=True)))
    machine = _with_platform(machine, mass_kg=mass)
    return Procedure(nominal, machine, frame, pulleys, winches, winding, pose, eqs, mass, cut)


def _um(a) -> float:
    return round(float(a) * 1e6, 3)


def procedure_errors(proc: Procedure, vm: VirtualMachine) -> dict:
    """Each step's result against the twin's truth, and its residuals (µm, µrad, degrees, %): what the
    report (`calibration.steps`) shows. Reads the truth: the report only, never the chain."""
    truth, nom = vm._truth, proc.nominal
    st = vm._station.inverse()  # the true tracker → robot
    fr = proc.frame.transform
    pts = frame_points_nominal(nom)
    out = {"frame": {"points": len(pts), "rms_um": _um(proc.frame.fit.rms_m), "max_um": _um(proc.frame.fit.max_m),
                     "transform_error_um": _um(np.abs(fr.apply(vm._station.apply(pts)) - pts).max()),
                     "rotation_error_urad": round(float(np.linalg.norm(
                         (fr.rotation @ st.rotation.T - np.eye(3))[[2, 0, 1], [1, 2, 0]])) * 1e6, 3)}}

    def cable_errors(before, after):
        b, a = np.asarray(before), np.asarray(after)
        nb = np.linalg.norm(b, axis=-1) if b.ndim > 1 else np.abs(b)
        na = np.linalg.norm(a, axis=-1) if a.ndim > 1 else np.abs(a)
        return {"before_max": round(float(nb.max()), 3), "after_max": round(float(na.max()), 3),
                "after_rms": round(float(np.sqrt(np.mean(na**2))), 3)}

    tp = np.array([c.pulley.position_m for c in truth.cables])
    taxis = np.array([c.pulley.rotation[2] for c in truth.cables])
    out["pulleys"] = {
        "points_each": PULLEY_STOPS,
        "position_um": cable_errors((np.array([c.pulley.position_m for c in nom.cables]) - tp) * 1e6,
                                    (np.array([p.position_m for p in proc.pulleys]) - tp) * 1e6),
        "axis_urad": cable_errors(
            np.arccos(np.clip(np.sum(np.array([c.pulley.rotation[2] for c in nom.cables]) * taxis, 1), -1, 1)) * 1e6,
            np.arccos(np.clip(np.sum(np.array([p.axis for p in proc.pulleys]) * taxis, 1), -1, 1)) * 1e6),
        "circle_rms_um": round(float(np.sqrt(np.mean([p.circle.rms_m**2 for p in proc.pulleys]))) * 1e6, 3)}
    tr = np.array([c.winch.disk_radius_m for c in truth.cables])
    out["winch_axes"] = {
        "points_each": len(WINCH_ANGLES_DEG),
        "disk_radius_um": cable_errors((np.array([c.winch.disk_radius_m for c in nom.cables]) - tr) * 1e6,
                                       (np.array([c.winch.disk_radius_m for c in proc.machine.cables]) - tr) * 1e6),
        "circle_rms_um": round(float(np.sqrt(np.mean([w.circle.rms_m**2 for w in proc.winches]))) * 1e6, 3)}
    ts = np.array([c.winch.theta_start_rad for c in truth.cables])
    out["winding"] = {
        "samples_each": len(proc.winding[0].angle_rad),
        "theta_start_deg": cable_errors(np.degrees(np.array([c.winch.theta_start_rad for c in nom.cables]) - ts),
                                        np.degrees(np.array([c.winch.theta_start_rad for c in proc.machine.cables])
                                                   - ts)),
        "fit_error_deg": [round(float(v), 3) for v in
                          np.degrees(np.array([f.winch.theta_start_rad for f in proc.winding]) - ts)],
        "fit_sigma_deg": [round(f.sigma.get("theta_start_deg", float("nan")), 3) for f in proc.winding],
        "adopted": [bool(c.winch.theta_start_rad != c0.winch.theta_start_rad)
                    for c, c0 in zip(proc.machine.cables, nom.cables, strict=True)],
        "residual_rms_um": round(float(np.sqrt(np.mean([np.mean(f.layer_residual_m**2) for f in proc.winding])))
                                 * 1e6, 3)}
    true_pose = vm._twin.pose
    out["platform_pose"] = {"points": len(TRACKER_POINTS), "rms_um": _um(proc.pose.fit.rms_m),
                            "position_error_um": _um(np.linalg.norm(proc.pose.pose[:3] - true_pose[:3])),
                            "orientation_error_urad": round(float(np.linalg.norm(
                                proc.pose.pose[3:] - true_pose[3:])) * 1e6, 3)}
    out["preload"] = {"levels_n": list(PRELOAD_LEVELS_N),
                      "mean_tension_n": [round(float(np.mean(e.tension_n)), 3) for e in proc.preload],
                      "cut_length_correction_um": [_um(v) for v in proc.cut_offset_m],
                      "force_discrepancy_n": [round(float(np.linalg.norm(e.discrepancy_n[:3])), 4)
                                              for e in proc.preload],
                      "mass_percent": {"before": round(100 * (nom.platform.mass_kg / truth.platform.mass_kg - 1), 3),
                                       "after": round(100 * (proc.mass_kg / truth.platform.mass_kg - 1), 3)}}
    return out


def step_prior_sigma(proc: Procedure) -> dict:
    """The kinematic fit's prior σ (mm) for what the steps measured: pulley points and disk radii, three
    times the circle fits' largest 1-σ (at least 1 µm). Without it the fit, whose anchors, pulley points
    and length offsets trade off along each cable, would drift from the steps' points by tenths of a mm."""
    centre = max(float(np.linalg.norm(p.circle.centre_sigma_m)) for p in proc.pulleys)
    radius = max(w.circle.radius_sigma_m for w in proc.winches)
    return {"pulley": max(3.0 * centre, 1e-6) / MM, "radius": max(3.0 * radius, 1e-6) / MM}


def calibrate_chained(nominal: Machine, truth: Machine, params: TwinParams = _NOMINAL, *,
                      tracker_noise_m: float = 0.0, seed: int = 0) -> tuple[KinematicFit, dict, Procedure]:
    """§3.3 on the twin, then the kinematic calibration from the chained machine: (the fit, the steps'
    report with, for the pulley points and disk radii, the error after the step and after the fit)."""
    vm = VirtualMachine(truth, frame_points_nominal(nominal), params, tracker_noise_m=tracker_noise_m, seed=seed)
    proc = run_procedure(nominal, vm)
    fit = fit_kinematics(proc.machine, vm.survey(proc.machine), prior_sigma=step_prior_sigma(proc))
    steps = procedure_errors(proc, vm)
    tp = np.array([c.pulley.position_m for c in truth.cables])
    fp = np.array([c.pulley.position_m for c in fit.machine.cables])
    tr = np.array([c.winch.disk_radius_m for c in truth.cables])
    fr = np.array([c.winch.disk_radius_m for c in fit.machine.cables])
    steps["pulleys"]["position_um"]["after_kinematic_max"] = _um(np.linalg.norm(fp - tp, axis=1).max())
    steps["winch_axes"]["disk_radius_um"]["after_kinematic_max"] = _um(np.abs(fr - tr).max())
    steps["preload"]["mass_percent"]["after_kinematic"] = round(100 * (fit.mass_kg / truth.platform.mass_kg - 1), 3)
    return fit, steps, proc


def config_updates(proc: Procedure, fit: KinematicFit) -> dict:
    """machine.cfg key paths → values (its units) for `config.writer`: each pulley's axis (step 2), each
    adopted θ_start/θ_end (step 4), then the kinematic fit's (pulley points, anchors, lengths, radii, E, mass)."""
    up = {}
    for p in proc.pulleys:
        up.update({k: v for k, v in p.config_updates().items() if k.endswith(".axis")})
    for f, c, c0 in zip(proc.winding, proc.machine.cables, proc.nominal.cables, strict=True):
        if c.winch.theta_start_rad != c0.winch.theta_start_rad:
            up.update({k: v for k, v in f.config_updates().items() if "theta_" in k})
    up.update(fit.config_updates())
    return up


def calibrated_controller(nominal: Machine, true_machine: Machine, spec) -> tuple[Machine, dict]:
    """What circle-test and simulate --calibrate print with: the §3.3 steps (skipped when spec.kinematic_only),
    then the survey on the twin (`twin/survey.py`: tracker poses with the spec's noise, encoders, torques) and
    the kinematic calibration of the controller's machine from it; the report compares each fitted
    parameter with the twin's truth (which only the report reads)."""
    seed = spec.mismatch.seed if spec.mismatch else 0
    noise = getattr(spec, "tracker_noise_m", TRACKER_ACCURACY_M)  # simulate: the tracker as it is
    steps = None
    if getattr(spec, "kinematic_only", False):
        fit, _survey = calibrate_on_twin(nominal, true_machine, spec.params, tracker_noise_m=noise,
                                         seed=seed + 1000)
    else:  # the §3.3 steps first, then the kinematic fit from their machine
        fit, steps, _proc = calibrate_chained(nominal, true_machine, spec.params, tracker_noise_m=noise, seed=seed)
    report = {"procedure": "kinematic only" if steps is None else "§3.3 steps, then kinematic",
              "poses": fit.n_poses, "slack_readings_left_out": fit.n_slack,
              "residual_rms_um": round(fit.rms_m * 1e6, 3),
              "residual_max_um": round(float(np.abs(fit.residual_m).max()) * 1e6, 3),
              "residual_before_rms_um": round(fit.rms_before_m * 1e6, 3),
              "tracker_noise_um": noise * 1e6,
              "errors_vs_twin": parameter_errors(fit, true_machine)}
    if steps is not None:
        report["steps"] = steps
    return fit.machine, report
