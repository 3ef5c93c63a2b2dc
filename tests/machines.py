"""Small machines built in code for the tests (not copies of machine.cfg)."""

from __future__ import annotations

import copy
import math

import numpy as np
import yaml

from cdpr_printer.config.loader import parse_machine
from cdpr_printer.config.machine import Extruder, Motion, Platform, PrintVolume
from cdpr_printer.gcode.interpreter import GCodeInterpreter, RecordingHooks
from cdpr_printer.gcode.parser import parse_lines
from cdpr_printer.motion.planner import Planner
from cdpr_printer.motion.protocols import MoveFailure, MoveLimits, PathSamples
from cdpr_printer.motion.trajectory import SetpointBlock, rotation_rates
from cdpr_printer.pose import rotation_matrices

# Table 1 anchors (mm) of the two platforms, Table 4 transition angles (deg)
INIT_X = [[48.7, -39.3, -24.8], [47.3, 41.1, -25.1], [-47.9, 39.6, -26.9], [-46.5, -40.8, -26.6],
          [43.7, -44.2, 25.9], [43.7, 43.9, 25.9], [-44.5, 43.9, 25.9], [-44.5, -44.2, 25.9]]
OPTIM = [[87.3, -48.8, 2.5], [87.3, 48.8, 2.5], [-87.3, 48.8, 2.5], [-87.3, -48.8, 2.5],
         [96.2, -27.3, -2.5], [96.2, 27.3, -2.5], [-96.2, 27.3, -2.5], [-96.2, -27.3, -2.5]]
THETA_START = [136.58, 61.75, 234.92, 242.91, 385.11, 363.99, 206.10, 301.61]
THETA_END = [145.34, 70.5, 243.68, 251.67, 393.87, 372.75, 214.86, 310.37]
CORNERS = [(-500, -500, -500),
           (-500, 500, 500),
           (500, 500, -500),
           (500, -500, 500),
           (-500, -500, 500),
           (-500, 500, -500),
           (500, 500, 500),
           (500, -500, -500)]


def machine_dict(pulley_radius: float = 15.0, winch_kind: str = "layered") -> dict:
    cables = []
    for i, (x, y, z) in enumerate(CORNERS):
        cables.append({
            "name": f"c{i + 1}", "anchor": i + 1,
            "pulley": {"position": [x, y, z], "axis": [0, 0, 1 if z > 0 else -1],
                       "x_direction": [-1 if x > 0 else 1, -1 if y > 0 else 1, 0], "radius": pulley_radius},
            "const_length": 400, "length": 2400,
            "winch": {"configuration": 1 if i < 4 else 2, "theta_start": THETA_START[i], "theta_end": THETA_END[i]},
        })
    return {
        "platform": "init_x",
        "platforms": {
            "init_x": {"mass": 2.5984, "cog": [0, 0, 5], "inertia": [0.005, 0.005, 0.004], "tool_offset": [0, 0, -200],
                       "anchors": INIT_X},
            "optim": {"mass": 2.5648, "cog": [0, 0, 31], "inertia": [0.007, 0.007, 0.005], "tool_offset": [0, 0, -200],
                      "anchors": OPTIM},
        },
        "cable": {"diameter": 0.54, "youngs_modulus": 69.49, "breaking_load": 235, "linear_mass": 1.2},
        "tension": {"min": 5, "max": 100, "reference": 30, "margin": 5, "method": "exact"},
        "motor": {"torque_max": 6, "speed_max": 100, "peak_torque": 18, "current_at_torque_max": 5.6,
                  "rotor_inertia": 440},
        "servo": {"kp": 33.33, "kv": 0.48, "tv": 1, "ki": 40.6, "ti": 0.8},
        "winch_defaults": {"kind": winch_kind, "disk_radius": 60, "slot_width": 0.6, "pulley_radius": 10,
                           "disk_centre": [100, -40], "capacity": 1900, "encoder_counts_per_rev": 1048576,
                           "encoder_direction": 1},
        "cables": cables,
        "print_volume": {"origin": [0, 0, -300], "box_min": [-150, -150, -300], "box_max": [150, 150, 0],
                         "home_pose": [0, 0, -50, 0, 0, 0], "park_pose": [0, 0, 0, 0, 0, 0]},
        "motion": {"max_velocity": 150, "max_accel": 2000, "max_jerk": 50000, "square_corner_velocity": 5,
                   "max_angular_velocity": 20, "max_angular_accel": 200, "max_angular_jerk": 2000,
                   "blend_tolerance": 0.02, "arc_tolerance": 0.005, "lookahead_moves": 64, "winch_max_accel": 150},
        "extruder": {"filament_diameter": 1.75, "rotation_distance": 7.71, "max_velocity": 60, "max_accel": 3000,
                     "max_volumetric": 12, "min_extrude_temp": 170, "retract_length": 0.8, "retract_speed": 35,
                     "unretract_extra": 0, "unretract_speed": 35, "pressure_advance": 0.04,
                     "pressure_advance_smooth_time": 0.04, "encoder_counts_per_rev": 1048576,
                     "encoder_direction": 1},
        "heaters": {
            "extruder": {"max_power": 50, "heat_capacity": 9, "heat_loss": 0.14, "pid_kp": 4, "pid_ki": 0.2,
                         "pid_kd": 3, "max_temp": 280, "runaway_period": 40, "runaway_gain": 5,
                         "runaway_hysteresis": 10},
            "bed": {"max_power": 250, "heat_capacity": 300, "heat_loss": 1.6, "pid_kp": 20, "pid_ki": 1.0,
                    "pid_kd": 60, "max_temp": 120, "runaway_period": 90, "runaway_gain": 2,
                    "runaway_hysteresis": 8},
        },
        "bus": {"period": 4, "following_error_window": 20, "heartbeat_period": 50, "heartbeat_timeout": 150,
                "channels": [{"name": "can0", "interface": "virtual", "channel": "test", "bitrate": 1000000}],
                "nodes": {**{f"c{i + 1}": {"node": i + 1} for i in range(8)}, "extruder": {"node": 9}}},
    }


def machine_text(d: dict | None = None) -> str:
    return yaml.safe_dump(d if d is not None else machine_dict(), sort_keys=False, default_flow_style=False)


def make_machine(platform: str | None = None, **kw):
    return parse_machine(machine_text(machine_dict(**kw)), "test.cfg", platform)


def modified(fn) -> dict:
    d = copy.deepcopy(machine_dict())
    fn(d)
    return d


# --- parts of a machine for the planner, and a fake model ---------------------------------------------------

def make_motion(**kw) -> Motion:
    d = dict(max_velocity_m_s=0.2, max_accel_m_s2=3.0, max_jerk_m_s3=100.0, square_corner_velocity_m_s=0.005,
             max_angular_velocity_rad_s=1.0, max_angular_accel_rad_s2=10.0, max_angular_jerk_rad_s3=200.0,
             blend_tolerance_m=5e-5, arc_tolerance_m=1e-5, lookahead_moves=16, control_period_s=0.004,
             winch_max_accel_rad_s2=400.0)
    d.update(kw)
    return Motion(**d)


def make_extruder(**kw) -> Extruder:
    d = dict(filament_diameter_m=1.75e-3, rotation_distance_m=0.02, max_velocity_m_s=0.05, max_accel_m_s2=2.0,
             max_volumetric_m3_s=15e-9, min_extrude_temp_c=170.0, retract_length_m=0.8e-3,
             retract_speed_m_s=0.035, unretract_extra_m=0.0, unretract_speed_m_s=0.02, pressure_advance_s=0.0,
             pressure_advance_smooth_s=0.04, encoder_counts_per_rev=4096, encoder_direction=1)
    d.update(kw)
    return Extruder(**d)


def make_volume() -> PrintVolume:
    """G-code origin at the bed centre, bottom of a 300 mm box."""
    return PrintVolume(origin_m=np.array([0.0, 0.0, 0.1]), box_min_m=np.array([-0.15, -0.15, 0.1]),
                       box_max_m=np.array([0.15, 0.15, 0.4]), home_pose=np.array([0.0, 0.0, 0.3, 0, 0, 0]),
                       park_pose=np.array([0.0, 0.0, 0.35, 0, 0, 0]))


def make_platform(offset=(0.0, 0.0, -0.05)) -> Platform:
    b = 0.05
    anchors = np.array([[sx * b, sy * b, sz * b] for sz in (-1, 1) for sy in (-1, 1) for sx in (-1, 1)])
    return Platform(name="test", mass_kg=1.0, cog_m=np.zeros(3), inertia_kg_m2=np.eye(3) * 0.01,
                    anchors_m=anchors, tool_offset_m=np.array(offset, dtype=float))


class FakeModel:
    """A `MotionModel`: eight cables from the corners of a 1 m frame to the platform anchors, 20 mm drums.

    limit_moves rejects platform origins with x beyond forbid_x_m (cable 3, "tension") and caps each move so
    that no drum turns faster than speed_max_rad_s or accelerates harder than accel_max_rad_s2, from the exact
    cable-length rates at every sample (no cache); checked counts the poses it was given.
    """

    def __init__(self, platform: Platform, forbid_x_m: float = math.inf, drum_radius_m: float = 0.02,
                 speed_max_rad_s: float = 10.5, accel_max_rad_s2: float = 400.0):
        h = 0.5
        self.frame = np.array([[sx * h, sy * h, z] for z in (0.0, 0.9) for sy in (-1, 1) for sx in (-1, 1)])
        self.anchors = platform.anchors_m
        self.forbid_x_m = forbid_x_m
        self.drum = drum_radius_m
        self.speed_max_rad_s = speed_max_rad_s
        self.accel_max_rad_s2 = accel_max_rad_s2
        self.checked = 0

    def winch_rates(self, poses, pose_rates):
        """(N, 8) drum rates rad/s for platform poses (N, 6) moving at pose_rates (N, 6)."""
        r = rotation_matrices(poses)
        rdot = rotation_rates(poses[:, 3:], pose_rates[:, 3:])
        anchor = poses[:, None, :3] + np.einsum("nij,kj->nki", r, self.anchors)
        anchor_rate = pose_rates[:, None, :3] + np.einsum("nij,kj->nki", rdot, self.anchors)
        cable = anchor - self.frame[None]
        unit = cable / np.linalg.norm(cable, axis=2, keepdims=True)
        return (unit * anchor_rate).sum(axis=2) / self.drum

    def limit_moves(self, samples: PathSamples) -> MoveLimits:
        self.checked += len(samples.poses)
        bad = np.flatnonzero(samples.poses[:, 0] > self.forbid_x_m)
        failure = None
        if bad.size:
            k = int(bad[0])
            failure = MoveFailure(sample=k, move=int(samples.move[k]), limit="tension", joint=2,
                                  joint_name="cable 3", amount=float(samples.poses[k, 0] - self.forbid_x_m) * 1e3,
                                  unit="mm", reason="tension")
        worst = np.zeros(samples.moves)
        np.maximum.at(worst, samples.move, np.abs(self.winch_rates(samples.poses, samples.rates)).max(axis=1))
        with np.errstate(divide="ignore"):
            return MoveLimits(speed=self.speed_max_rad_s / worst, accel=self.accel_max_rad_s2 / worst,
                              failure=failure)


def make_planner(model="fake", motion=None, extruder=None, sink=True, winch_speed=10.5, **kw):
    """A Planner on the parts above with FakeModel (or the given model, or None); blocks collects the output."""
    motion = motion or make_motion()
    extruder = extruder or make_extruder()
    platform = make_platform()
    if model == "fake":
        model = FakeModel(platform, speed_max_rad_s=winch_speed, accel_max_rad_s2=motion.winch_max_accel_rad_s2)
    blocks: list[SetpointBlock] = []
    planner = Planner(motion, extruder, platform, make_volume(), model, sink=blocks.append if sink else None, **kw)
    return planner, blocks


def run_gcode(text: str, **kw):
    """Plan text through the interpreter: (planner, all samples, interpreter, hooks)."""
    planner, blocks = make_planner(**kw)
    hooks = RecordingHooks()
    interp = GCodeInterpreter(planner, make_volume(), make_platform(), planner.extruder, hooks)
    interp.run(parse_lines(text.splitlines(True)))
    return planner, SetpointBlock.concatenate(blocks), interp, hooks


def held_twin(machine, pose):
    """(twin, drives, held angles): the twin at rest at `pose` with the model's tensions, its drives (Table 3
    cascade, DirectDrives) holding those angles for 25 periods, so that a kick starts from rest."""
    from cdpr_printer.twin.body import Twin
    from cdpr_printer.twin.coupling import DirectDrives

    twin = Twin(machine)
    theta = twin.set_rest(pose, twin.robot.inverse(pose[None, :]).tension_n[0])
    drv = DirectDrives(machine, twin)
    drv.hold_at(theta)
    hold = drv.position_rad
    for _ in range(25):
        drv.cycle(hold)
    return twin, drv, hold
