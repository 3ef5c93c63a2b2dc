"""The paper's circle experiment (§4) on the digital twin: `cdpr-printer circle-test`.

    run_circle(machine, CircleSpec(...)) -> CircleRun      one run; .table() the Table 7 row as a dict
    controller_machine(machine, platform, start_pose (6,)) -> Machine    the host's machine for the run
    circle_block(period_s, duration_s, hold_s) -> SetpointBlock          the circle for `Host.play`
    RigidCableRobot(machine)                                 the controller's model without eq. 22
    format_table(runs) -> str                               Table 7 layout, µm
    details(run) -> str                                     lag, tensions, slack, following error, modes
    circle_path(t_s (N,), ...) -> poses (N, 6), accelerations (N, 6) ; circle_velocities -> poses, velocities
    quintic(tau) -> s, s', s''

The experiment (§3.2.2, §4.1): the platform rests at (0.1, 0, −0.2) m, orientation 0, with the initial
preload of Table 5; the controller then drives it once round the horizontal circle of radius 0.1 m about
(0, 0, −0.2) m in 6.28 s, the angle following a quintic (zero speed and acceleration at 0° and 360°).
The laser tracker samples point 1 at 200 Hz. Errors are taken against the commanded position of the same
point at the same time stamp (the paper does not consider the time delay): radial = distance from the
circle's centre in xy − 0.1 m, height = z − the commanded z.

Modelling choices (docs/twin.md):
- Point 1 is the platform anchor CB_1 of the controller's machine.cfg (the tracker ball sits in a hole of
  the plate; its true position on the twin's body is that nominal point even when the twin's cable anchors
  are perturbed).
- Preload: Table 5's tensions (measured on the prototype) do not balance our model's gravity wrench (they
  leave ≈ 3 N of F_z, as Table 6 found on the prototype). The twin starts in equilibrium with the tensions
  nearest to Table 5's, in the least-squares sense, among those that balance its own weight (the kernel
  projection of `tension.exact` with Table 5 as the per-cable reference, bounds [1 N, t_max]).
- The controller is the print host (`Host`, the same model, chunks, supervision and bus as `print` and
  `simulate`), with the twin as the world behind its simulated CAN bus (`TwinWorld`). Its machine is the
  controller's with the home pose at the circle's start and tension.min = PRELOAD_MIN_N (Table 5 goes down
  to 2.05 N) (`controller_machine`). As on the prototype it reads the initial motor angles from the
  encoders and the preload from the motor torques (t = τ / r_e(θ), §3.3.3) at its first start on the
  fixture; the measured preload becomes the per-cable reference of its tension distribution (§4.3) and it
  calibrates home again with it, so that the targets it streams are q(t) = θ_init + θ_model(x(t)) −
  θ_model(x(0)) (§3.2.2) with one θ_model. The circle, sampled at the control period (`circle_block`),
  goes through `Host.play`. The rigid model (`RigidCableRobot`, the host's robot for elastic=False) is the
  geometric chain only; `elastic` adds eq. 22 with the host's tension distribution, and `dynamic` its
  inertial wrench (`Host(inertial=True)`, from the sampled velocities).
- Input shaping (issue 17): `Host.play` hands the circle to the host's input shaper, the planner's sink, so
  the circle is shaped as a print is: machine.cfg's `input_shaper`, or `CircleSpec.shaper` in its place
  (`circle-test --shaper TYPE --shaper-freq HZ --follow`). The errors stay against the unshaped circle at the
  same time stamp, as `simulate` measures against the planner's samples before the shaper: what the shaper
  adds (its delay, in `lag_ms`; its rounding, a smaller radius) is path error. `shaped_radial_um` is the
  radial error of the streamed (shaped) commanded point 1 itself, the part of the error the shaper commands.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass, field, replace

import numpy as np

from cdpr_printer.config.machine import InputShaperConfig, Machine
from cdpr_printer.host.host import Host
from cdpr_printer.host.stream import StreamChunk
from cdpr_printer.model.preload import PRELOAD_MIN_N, preload_distribution
from cdpr_printer.model.robot import CableRobot
from cdpr_printer.motion.trajectory import LINE, SetpointBlock
from cdpr_printer.twin.body import Twin, TwinParams
from cdpr_printer.twin.laser_tracker import LaserTracker
from cdpr_printer.twin.metrics import vibration_stats
from cdpr_printer.twin.mismatch import Mismatch, perturb
from cdpr_printer.twin.procedure import calibrated_controller
from cdpr_printer.twin.simulate import instant_heaters
from cdpr_printer.twin.world import TwinWorld

# Table 5: initial preload levels in N of cables 1..8, estimated on the prototype from the motor torques
TABLE_5_PRELOAD_N = {
    "init_x": {1: (12.55, 16.41, 10.65, 14.41, 5.44, 11.15, 2.05, 6.75),
               2: (14.27, 18.04, 12.49, 14.87, 7.75, 14.14, 4.12, 8.24),
               3: (18.99, 22.22, 15.02, 19.13, 15.34, 20.59, 9.53, 12.62)},
    "optim": {1: (17.61, 15.57, 14.91, 12.80, 11.20, 13.57, 6.08, 6.17),
              2: (20.60, 17.42, 17.90, 13.03, 14.54, 17.94, 8.50, 9.39),
              3: (22.68, 22.37, 18.48, 16.71, 19.83, 23.24, 12.64, 12.39)},
}
# Table 7: the prototype's errors at point 1 without elastic compensation, µm
# [circular min, max, rms, height min, max, rms]
TABLE_7_PAPER_UM = {
    ("init_x", 1): (-248, 680, 235, -104, 100, 27), ("init_x", 2): (-229, 535, 202, -135, 85, 40),
    ("init_x", 3): (-103, 847, 290, -167, 89, 61), ("optim", 1): (-1097, 110, 461, -150, 87, 61),
    ("optim", 2): (-1727, 135, 788, -167, 74, 65), ("optim", 3): (-1400, 190, 611, -165, 63, 69),
}
CIRCLE_RADIUS_M = 0.1  # §4.1
CIRCLE_CENTRE_M = (0.0, 0.0, -0.2)
CIRCLE_DURATION_S = 6.28


@dataclass(frozen=True)
class CircleSpec:
    """One circle run, through the print host and the simulated CAN bus."""

    platform: str = "init_x"
    preload: int = 1
    elastic: bool = False
    dynamic: bool = False
    mismatch: Mismatch | None = None
    tracker_noise_m: float = 0.0
    duration_s: float = CIRCLE_DURATION_S
    hold_s: float = 0.2  # after the circle, still recorded (plots)
    params: TwinParams = field(default_factory=TwinParams)
    calibrate: bool = False  # survey the twin and run the circle on the kinematically calibrated model
    shaper: InputShaperConfig | None = None  # the input shaper in place of machine.cfg's (None: machine.cfg's)

    @property
    def label(self) -> str:
        comp = "elastic+dynamic" if self.dynamic else ("elastic" if self.elastic else "rigid")
        mis = f", mismatch {self.mismatch.describe()}" if self.mismatch else ""
        cal = ", calibrated" if self.calibrate else ""
        sh = self.shaper
        shaped = ""
        if sh is not None and sh.kind != "none":
            shaped = f", {sh.kind} {shaper_frequencies(sh.freq_hz, 'follow')}"
        return f"{self.platform} level {self.preload} {comp}{mis}{cal}{shaped}"


@dataclass
class CircleRun:
    """What one run measured. Arrays over the tracker samples of the whole record (circle + hold)."""

    spec: CircleSpec
    time_s: np.ndarray  # (K,) trajectory time (0 = first target of the circle)
    measured_m: np.ndarray  # (K, 3) point 1, tracker
    desired_m: np.ndarray  # (K, 3) point 1, commanded, same time stamp
    radial_m: np.ndarray  # (K,)
    height_m: np.ndarray  # (K,)
    preload_n: np.ndarray  # (8,) the twin's initial tensions
    measured_preload_n: np.ndarray  # (8,) what the controller read from the torques
    tension_min_n: np.ndarray  # (8,) over the circle
    tension_max_n: np.ndarray
    slack_events: np.ndarray  # (8,)
    following_error_max_rad: np.ndarray  # (8,) target − encoder, one period apart
    following_error_max_m: np.ndarray  # (8,) the same in cable (× r_e)
    lag_s: float  # along-path delay of the measured point behind the commanded one
    modes_hz: np.ndarray  # (6,) small-oscillation frequencies at the start pose
    substeps: int
    period_s: float
    commanded_poses: np.ndarray  # (M, 6) the platform poses the host streamed, one per control period
    targets_rad: np.ndarray  # (M, 8) the cable targets the host streamed for them
    position_rad: np.ndarray  # (M, 8) the encoders at the SYNC of each (the first: at rest, before the circle)
    calibration: dict | None = None  # the kinematic calibration's report (spec.calibrate)
    true_radial_m: np.ndarray | None = None  # (K,) the same errors of point 1's true position (no tracker noise)
    true_height_m: np.ndarray | None = None
    true_measured_m: np.ndarray | None = None  # (K, 3) point 1's true position (no tracker noise)
    shaper: dict | None = None  # the host's input shaper for the run: type, frequency, damping, delay_ms
    shaped_radial_m: np.ndarray | None = None  # (M,) radial error of the streamed (shaped) point 1, per period

    @property
    def on_circle(self) -> np.ndarray:
        return (self.time_s >= 0.0) & (self.time_s <= self.spec.duration_s + 1e-9)

    def table(self) -> dict:
        """Table 7's row: circular and height error min / max / RMS in µm over the circle, and the rest."""
        m = self.on_circle
        r, h = self.radial_m[m] * 1e6, self.height_m[m] * 1e6

        def stats(e):
            return {"min": float(e.min()), "max": float(e.max()), "rms": float(np.sqrt(np.mean(e * e)))}
        s = self.spec
        return {
            "platform": s.platform, "preload_level": s.preload, "elastic": s.elastic, "dynamic": s.dynamic,
            "mismatch": s.mismatch.describe() if s.mismatch else None, "drives": "bus",
            "tracker_noise_um": s.tracker_noise_m * 1e6, "duration_s": s.duration_s, "samples": int(m.sum()),
            "circular_um": stats(r), "height_um": stats(h),
            "circular_true_um": stats(self.true_radial_m[m] * 1e6) if self.true_radial_m is not None else None,
            "height_true_um": stats(self.true_height_m[m] * 1e6) if self.true_height_m is not None else None,
            "lag_ms": self.lag_s * 1e3,
            "preload_n": self.preload_n.round(3).tolist(),
            "measured_preload_n": self.measured_preload_n.round(3).tolist(),
            "tension_min_n": self.tension_min_n.round(3).tolist(),
            "tension_max_n": self.tension_max_n.round(3).tolist(),
            "slack_events": self.slack_events.tolist(),
            "following_error_max_um": (self.following_error_max_m * 1e6).round(2).tolist(),
            "modes_hz": self.modes_hz.round(2).tolist(),
            "substeps_per_period": self.substeps, "substep_ms": self.period_s / self.substeps * 1e3,
            "paper_table_7_um": (list(TABLE_7_PAPER_UM[(s.platform, s.preload)])
                                 if not s.elastic and not s.mismatch else None),
            "calibration": self.calibration,
            "vibration_um": self.vibration(),
            "vibration_true_um": self.vibration(true=True) if self.true_measured_m is not None else None,
            "shaper": self.shaper,
            "shaped_radial_um": (None if self.shaped_radial_m is None or not len(self.shaped_radial_m)
                                 else stats(self.shaped_radial_m * 1e6)),
        }

    def vibration(self, true: bool = False) -> dict:
        """The vibration error (µm, above 5 Hz; issue 17, `twin.metrics.vibration_stats`) over the circle of
        point 1's radial, tangential (along the circle, the lag's direction) and height error, at the tracker's
        samples (true: its true position, without the tracker's noise, which is white and mostly above 5 Hz).
        The record starts with the circle and ends spec.hold_s after it, so the filter's ends (0.4 s) take the
        circle's first 0.4 s and, with the default 0.2 s hold, its last 0.2 s, where the quintic is slowest."""
        measured = self.true_measured_m if true else self.measured_m
        if not len(measured):
            return vibration_stats(self.time_s, measured, "p", components=("radial", "tangential", "height"))
        point_b = self.desired_m[0] - circle_path(self.time_s[:1], self.spec.duration_s)[0][0, :3]
        d = self.desired_m[:, :2] - (np.asarray(CIRCLE_CENTRE_M) + point_b)[:2]
        d /= np.maximum(np.linalg.norm(d, axis=1), 1e-12)[:, None]
        e = measured - self.desired_m
        err = np.stack([np.einsum("ij,ij->i", e[:, :2], d), d[:, 0] * e[:, 1] - d[:, 1] * e[:, 0], e[:, 2]], axis=1)
        out = vibration_stats(self.time_s, err, "p", mask=self.on_circle, components=("radial", "tangential", "height"))
        return {k.removeprefix("p_vibration_"): v for k, v in out.items()}


# --- the path -------------------------------------------------------------------------------------------

def quintic(tau: np.ndarray):
    """s(τ) = 10τ³ − 15τ⁴ + 6τ⁵ on [0, 1] (clamped outside) and its first two derivatives in τ."""
    t = np.clip(tau, 0.0, 1.0)
    s = t**3 * (10 - 15 * t + 6 * t * t)
    ds = 30 * t * t * (1 - t) ** 2
    dds = 60 * t * (1 - t) * (1 - 2 * t)
    return s, ds, dds


def circle_path(t_s: np.ndarray, duration_s: float = CIRCLE_DURATION_S, radius_m: float = CIRCLE_RADIUS_M,
                centre_m=CIRCLE_CENTRE_M):
    """Platform poses (N, 6) and accelerations (N, 6) on the circle at times t_s (N,) (§3.2.2)."""
    s, ds, dds = quintic(np.asarray(t_s, dtype=float) / duration_s)
    phi = 2 * math.pi * s
    dphi = 2 * math.pi * ds / duration_s
    ddphi = 2 * math.pi * dds / duration_s**2
    c, sn = np.cos(phi), np.sin(phi)
    n = len(phi)
    poses = np.zeros((n, 6))
    poses[:, 0] = centre_m[0] + radius_m * c
    poses[:, 1] = centre_m[1] + radius_m * sn
    poses[:, 2] = centre_m[2]
    acc = np.zeros((n, 6))
    acc[:, 0] = -radius_m * (dphi * dphi * c + ddphi * sn)
    acc[:, 1] = radius_m * (ddphi * c - dphi * dphi * sn)
    return poses, acc


# --- one run -------------------------------------------------------------------------------------------------

class RigidCableRobot(CableRobot):
    """The controller's model without eq. 22 (Table 7's "nominal" rows): inextensible cables, the geometric
    chain only. Injected into the `Host` as its robot, so that its streaming, home calibration and pose from
    the encoders all use the same rigid model (the tension distribution is still computed, for the checks)."""

    def inverse(self, poses, elastic: bool = False, accel=None, extra_wrench=None, tensions_n=None):
        return super().inverse(poses, elastic=False, accel=accel, extra_wrench=extra_wrench, tensions_n=tensions_n)

    def forward(self, motor_angles_rad, guess=None, elastic: bool = False, lengths: bool = False):
        return super().forward(motor_angles_rad, guess=guess, elastic=False, lengths=lengths)


def controller_machine(machine: Machine, platform: str, start_pose, shaper: InputShaperConfig | None = None) \
        -> Machine:
    """The controller's machine for the experiment: `platform` mounted, the home pose at the circle's start
    (the platform rests there when the drives are enabled, as on a fixture) and the tension distribution
    of the paper (exact, nearest the reference; lower bound PRELOAD_MIN_N, since Table 5 goes down to
    2.05 N and the host's preload check must accept it); `shaper` in place of machine.cfg's input shaper."""
    m = machine.with_platform(platform)
    if shaper is not None:
        m = replace(m, input_shaper=shaper)
    volume = replace(m.volume, home_pose=np.asarray(start_pose, dtype=float).copy())
    return replace(m, volume=volume, tension=replace(m.tension, min_n=PRELOAD_MIN_N, method="exact"))


def circle_block(period_s: float, duration_s: float, hold_s: float) -> SetpointBlock:
    """The circle and the hold after it sampled at the control period, as a `SetpointBlock` for `Host.play`
    (E constant at 0: nothing is extruded; one LINE segment, G-code line 0)."""
    n = int(round(duration_s / period_s)) + int(round(hold_s / period_s)) + 1
    t = np.arange(n) * period_s
    poses, vel = circle_velocities(t, duration_s)
    zeros, zi = np.zeros(n), np.zeros(n, dtype=int)
    return SetpointBlock(t_s=t, poses=poses, velocities=vel, e_m=zeros, e_velocity_m_s=zeros, line_no=zi,
                         offset=zi, path_rate=np.linalg.norm(vel[:, :3], axis=1), path_accel=zeros.copy(),
                         path_jerk=zeros.copy(), segment=zi, kind=np.full(n, LINE))


def circle_velocities(t_s: np.ndarray, duration_s: float = CIRCLE_DURATION_S, radius_m: float = CIRCLE_RADIUS_M,
                      centre_m=CIRCLE_CENTRE_M):
    """Platform poses (N, 6) and velocities (N, 6) on the circle at times t_s (N,)."""
    poses, _ = circle_path(t_s, duration_s, radius_m, centre_m)
    s, ds, _ = quintic(np.asarray(t_s, dtype=float) / duration_s)
    phi, dphi = 2 * math.pi * s, 2 * math.pi * ds / duration_s
    vel = np.zeros_like(poses)
    vel[:, 0] = -radius_m * dphi * np.sin(phi)
    vel[:, 1] = radius_m * dphi * np.cos(phi)
    return poses, vel


class _Recorder:
    """The host's chunk observer: what the drives ran of the circle (targets, encoders, winding radii) and
    the twin time at which the first target reached the drives."""

    def __init__(self, twin: Twin, period_s: float, n: int):
        self.twin, self.period_s, self.n = twin, period_s, n
        self.t0: float | None = None
        self.targets: list[np.ndarray] = []
        self.position: list[np.ndarray] = []
        self.radius: list[np.ndarray] = []
        self.poses: list[np.ndarray] = []

    def __call__(self, chunk: StreamChunk, res) -> None:
        if self.t0 is None:
            # on the virtual clock the chunk has just run: its first target reached the drives k periods ago
            self.t0 = self.twin.time_s - len(chunk) * self.period_s
        self.targets.append(chunk.targets[:, : self.n].copy())
        self.position.append(res.position_rad[:, : self.n].copy())
        self.radius.append(chunk.inverse.radius_m.copy())
        self.poses.append(chunk.block.poses[chunk.start:chunk.stop].copy())


def run_circle(machine: Machine, spec: CircleSpec = CircleSpec()) -> CircleRun:
    """Run the circle experiment through the print host on the twin; see the module docstring."""
    if spec.preload not in (1, 2, 3):
        raise ValueError(f"preload level must be 1, 2 or 3 (Table 5), got {spec.preload}")
    if spec.dynamic and not spec.elastic:
        raise ValueError("dynamic compensation acts through the elastic model: it needs elastic=True")
    period = machine.bus.period_s
    start = circle_path(np.zeros(1), spec.duration_s)[0][0]
    ctrl_machine = controller_machine(machine, spec.platform, start, spec.shaper)
    true_machine = perturb(ctrl_machine, spec.mismatch)
    calibration = None
    if spec.calibrate:
        ctrl_machine, calibration = calibrated_controller(ctrl_machine, true_machine, spec)
    twin = Twin(true_machine, spec.params)
    robot = (CableRobot if spec.elastic else RigidCableRobot)(ctrl_machine)
    preload = preload_distribution(twin.robot, start, TABLE_5_PRELOAD_N[spec.platform][spec.preload])
    point_b = ctrl_machine.platform.anchors_m[0]  # point 1: CB_1
    tracker = LaserTracker(point_b, noise_m=spec.tracker_noise_m, seed=0 if spec.mismatch is None else
                           spec.mismatch.seed)
    world = TwinWorld(ctrl_machine, twin, start, preload)
    modes = twin.modal_frequencies()
    truth = LaserTracker(point_b)  # point 1's true position at the same instants, for the report
    twin.observers.extend([tracker, truth])
    rec = _Recorder(twin, period, robot.n)
    with tempfile.TemporaryDirectory(prefix="cdpr-circle-") as state:
        host = Host(ctrl_machine, state, world=world, heaters=instant_heaters(ctrl_machine), robot=robot,
                    inertial=spec.dynamic)
        try:
            # first start on the fixture: HOME_CALIBRATE from the encoders, the preload read from the torques
            host.start()
            measured_preload = host.preload.tension_n.copy()
            # §4.3: the measured preload is the reference of the tension distribution; calibrating again
            # with it makes the targets θ(x) − θ(x0) + θ_encoder(x0) with one and the same θ (§3.2.2)
            robot.t_ref_n = measured_preload
            host.home_calibrate()
            host.chunk_observer = rec
            tracker.restart(twin.time_s)
            truth.restart(twin.time_s)
            twin.reset_stats()
            host.play(circle_block(period, spec.duration_s, spec.hold_s))
            shaper = shaper_report(host)
        finally:
            host.close()
    targets, position = np.concatenate(rec.targets), np.concatenate(rec.position)
    radius = np.concatenate(rec.radius)
    t_abs, measured = tracker.samples()
    time_s = t_abs - rec.t0
    poses, _ = circle_path(time_s, spec.duration_s)
    desired = poses[:, :3] + point_b  # orientation 0 all along
    centre = np.asarray(CIRCLE_CENTRE_M) + point_b
    radial = np.hypot(measured[:, 0] - centre[0], measured[:, 1] - centre[1]) - CIRCLE_RADIUS_M
    height = measured[:, 2] - desired[:, 2]
    true_m = truth.samples()[1]
    true_radial = np.hypot(true_m[:, 0] - centre[0], true_m[:, 1] - centre[1]) - CIRCLE_RADIUS_M
    fe = np.abs(targets[:-1] - position[1:])  # the master's check: previous target − actual at this SYNC
    streamed = np.concatenate(rec.poses)
    streamed_b = streamed[:, :3] + point_b  # orientation 0 all along, shaped or not
    shaped_radial = np.hypot(streamed_b[:, 0] - centre[0], streamed_b[:, 1] - centre[1]) - CIRCLE_RADIUS_M
    return CircleRun(
        spec=spec, time_s=time_s, measured_m=measured, desired_m=desired, radial_m=radial, height_m=height,
        preload_n=preload, measured_preload_n=measured_preload,
        tension_min_n=twin.t_min_seen.copy(), tension_max_n=twin.t_max_seen.copy(),
        slack_events=twin.slack_events.copy(), following_error_max_rad=fe.max(axis=0),
        following_error_max_m=(fe * radius[1:]).max(axis=0),
        lag_s=_lag(time_s, measured, desired, spec.duration_s), modes_hz=modes, substeps=world.substeps,
        period_s=period, commanded_poses=streamed, targets_rad=targets, position_rad=position,
        calibration=calibration, true_radial_m=true_radial, true_height_m=true_m[:, 2] - desired[:, 2],
        true_measured_m=true_m, shaper=shaper, shaped_radial_m=shaped_radial)


def shaper_report(host: Host) -> dict:
    """The host's input shaper as the run used it: type, frequencies (Hz) and damping ratios per axis (None
    where they follow the modes), whether it is smoothing-compensated, its rounding limit (µm, None: full
    shaping) and the common delay of every axis (ms)."""
    st = host.shaping.settings
    return {"type": st.kind, "freq_hz": None if st.follow_freq else list(st.freq_hz),
            "damping_ratio": None if st.follow_damping else list(st.damping), "compensate": st.compensate,
            "max_rounding_um": None if st.max_rounding_m is None else round(st.max_rounding_m * 1e6, 6),
            "delay_ms": host.shaper.delay_s * 1e3}


def _lag(time_s, measured, desired, duration_s) -> float:
    """Delay (s) of the measured point along the path: tangential error / speed where the speed is high."""
    poses_a, _ = circle_path(time_s + 1e-4, duration_s)
    poses_b, _ = circle_path(time_s - 1e-4, duration_s)
    vel = (poses_a[:, :3] - poses_b[:, :3]) / 2e-4
    speed = np.linalg.norm(vel, axis=1)
    fast = speed > 0.5 * speed.max() if len(speed) else np.zeros(0, dtype=bool)
    if not fast.any():
        return 0.0
    along = np.einsum("ij,ij->i", measured[fast] - desired[fast], vel[fast]) / speed[fast]
    return float(-np.mean(along / speed[fast]))


# --- reports -----------------------------------------------------------------------------------------------

def format_table(runs: list[CircleRun]) -> str:
    """Table 7's layout for the runs (µm), one row each, with the run's label."""
    labels = [r.spec.label for r in runs]
    width = max(20, *(len(s) for s in labels))
    head = f"{'':{width}}  {'Circular (µm)':^26}  {'Height (µm)':^26}"
    sub = f"{'':{width}}  " + "  ".join(f"{'Min':>8}{'Max':>9}{'RMS':>9}" for _ in range(2))
    lines = [head, sub]
    for label, r in zip(labels, runs, strict=True):
        t = r.table()
        c, h = t["circular_um"], t["height_um"]
        lines.append(f"{label:{width}}  {c['min']:8.1f}{c['max']:9.1f}{c['rms']:9.1f}  "
                     f"{h['min']:8.1f}{h['max']:9.1f}{h['rms']:9.1f}")
    return "\n".join(lines)


def details(r: CircleRun) -> str:
    t = r.table()
    slack = sum(t["slack_events"])
    return (f"  lag {t['lag_ms']:.2f} ms; tensions {min(t['tension_min_n']):.2f}..{max(t['tension_max_n']):.2f} N, "
            f"{slack} slack event(s); following error max {max(t['following_error_max_um']):.1f} µm of cable; "
            f"modes {', '.join(f'{f:.1f}' for f in t['modes_hz'])} Hz; "
            f"{t['substeps_per_period']} sub-steps of {t['substep_ms']:.3f} ms{_shaper_details(t)}")


def shaper_frequencies(freq_hz, following: str) -> str:
    """A shaper's frequencies for people: `following` when they follow the modes (None), else the distinct
    ones joined by "/" in Hz ("15/18 Hz")."""
    if freq_hz is None:
        return following
    return "/".join(f"{x:g}" for x in dict.fromkeys(freq_hz)) + " Hz"


def _shaper_details(t: dict) -> str:
    sh = t["shaper"]
    if sh is None or sh["type"] == "none":
        return ""
    r = t["shaped_radial_um"]
    f = shaper_frequencies(sh["freq_hz"], "following the modes")
    if sh["compensate"]:
        f += ", smoothing compensated"
    if sh["max_rounding_um"] is not None:
        f += f", rounding limited to {sh['max_rounding_um']:g} µm"
    return (f"\n  input shaper {sh['type']} {f}: every axis delayed {sh['delay_ms']:.2f} ms; "
            f"the shaped command's own radial error {r['min']:.1f}..{r['max']:.1f} µm")
