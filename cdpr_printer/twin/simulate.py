"""`cdpr-printer simulate FILE`: a G-code print through the digital twin, with its path errors per layer.

    simulate_file(machine, path, SimulateSpec(...)) -> SimulateRun   one print; .summary() all of it as a dict
    format_report(run) -> str                                          the per-layer table and the totals
    add_parser(subparsers); run(args) -> int                           the `simulate` subcommand

The pipeline is the print host's (host.py) with the platform twin in place of the hardware:
  read_file → GCodeInterpreter → Planner (with the CableRobot checks and winch limits) → SetpointBlock
  → controller: robot.inverse(poses) (elastic, optionally with the inertial wrench) − home offsets,
    the extruder as the ninth axis → DriveBus over the simulated CAN bus to `TwinDrives` (or `DirectDrives`).
Temperatures are accepted at once (`InstantHeaters`): no heating is simulated and M109/M190 do not wait.

Start: the platform rests on its fixture at the home pose (machine.cfg `home_pose`), the twin holding the
tension distribution the controller computes there (projected onto the twin's own equilibrium when its
parameters are perturbed, as in circle_test). After SETTLE_S of holding, the controller takes its home
offsets from the encoders there (HOME_CALIBRATE): target = θ_model(x(t)) − θ_model(x_home) + θ_encoder.
G28 moves to `park_pose`, as on the host.

Measured: the twin's nozzle tip (platform pose → tip through the tool offset) sampled at the control rate,
against the commanded tip at the same time stamp (planner time = twin time since the first streamed target;
like circle_test, the CSP interpolation's one-period delay is part of the error, see docs/simulate.md).
Also the distance to the commanded path (the contour error, which ignores that delay). Each error is split
into its horizontal (xy) and vertical (z) parts; statistics per layer (`;LAYER` markers, or new Z of the
extruding moves when a file has none), and over the run: tension extremes and slack events of the twin's
cables, the master's following error, print and wall time.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cdpr_printer.bus.clock import VirtualClock
from cdpr_printer.config.machine import Machine
from cdpr_printer.gcode.interpreter import GCodeInterpreter, NullHooks
from cdpr_printer.gcode.parser import read_file
from cdpr_printer.model.motion_limits import CableRobotLimits
from cdpr_printer.model.pose import angular_velocity
from cdpr_printer.model.robot import CableRobot
from cdpr_printer.motion.planner import Planner
from cdpr_printer.motion.trajectory import SetpointBlock, platform_to_tip
from cdpr_printer.twin.body import DirectDrives, Mismatch, Twin, TwinDrives, TwinParams, closed_loop_modes, perturb
from cdpr_printer.twin.circle import SETTLE_S, add_mismatch_args, mismatch_from_args, preload_distribution
from cdpr_printer.twin.laser_tracker import LaserTracker

CONTOUR_WINDOW = 25  # commanded samples either side searched for the nearest path point (±100 ms at 4 ms)
BEFORE_FIRST_LAYER = "start"  # label of what runs before the first layer (homing, the move to Z)


@dataclass(frozen=True)
class SimulateSpec:
    """One simulated print. drives: "bus" (DriveBus over the simulated CAN bus) or "direct" (no CAN).
    max_time_s: stop after this much print time; layers: stop at the end of this many layers."""

    elastic: bool = True
    dynamic: bool = False
    mismatch: Mismatch | None = None
    drives: str = "bus"
    max_time_s: float | None = None
    layers: int | None = None
    params: TwinParams = field(default_factory=TwinParams)

    @property
    def label(self) -> str:
        comp = "elastic+dynamic" if self.dynamic else ("elastic" if self.elastic else "rigid")
        mis = f", mismatch {self.mismatch.describe()}" if self.mismatch else ""
        return f"{comp}, {self.drives}{mis}"


class InstantHeaters(NullHooks):
    """HostHooks for the simulation: every temperature is reached at once (no heating model), fans and the
    display are ignored; the set temperatures and the messages are kept for the report."""

    def __init__(self):
        self.temperatures_set: list[tuple[str, float, bool]] = []
        self.messages: list[str] = []

    def set_temperature(self, heater, celsius, wait, tolerance_c=None):
        self.temperatures_set.append((heater, float(celsius), bool(wait)))

    def respond(self, message):
        self.messages.append(message)


class _Done(Exception):
    """--max-time or --layers reached: stop reading the file (internal)."""


@dataclass
class SimulateRun:
    """What one simulated print measured. Arrays over the tip samples (K,), robot frame, m and s."""

    file: str
    spec: SimulateSpec
    platform: str
    time_s: np.ndarray  # (K,) print time of each sample (0 = first streamed target)
    measured_m: np.ndarray  # (K, 3) the twin's nozzle tip
    commanded_m: np.ndarray  # (K, 3) the commanded tip at the same time stamp
    contour_m: np.ndarray  # (K, 3) measured − nearest point of the commanded path
    path_s_m: np.ndarray  # (K,) commanded tip arc length travelled
    extruding: np.ndarray  # (K,) bool: the filament advances at that sample
    layer: np.ndarray  # (K,) int index into layer_labels
    layer_labels: list[str]
    layer_lines: list[int]  # first G-code line of each layer (0 for the start)
    tension_min_n: np.ndarray  # (8,) the twin's cables over the run
    tension_max_n: np.ndarray
    tension_limits_n: tuple[float, float]
    slack_events: np.ndarray  # (8,)
    following_error_max_m: np.ndarray  # (8,) previous target − encoder, × r_e
    preload_n: np.ndarray  # (8,) the twin's tensions at rest at the start
    print_time_s: float  # streamed
    planned_time_s: float  # the planner's print time (meaningful for a whole file)
    wall_time_s: float
    stopped_by: str | None  # "max-time", "layers" or None (the whole file)
    lines: int
    temperatures_set: list
    substeps: int
    period_s: float
    origin_m: np.ndarray  # (3,) G-code X0 Y0 Z0 in the robot frame
    pose_checks: list  # per layer, at its median printing pose (None: no samples): stiffness_min (least
    # eigenvalue of the twin's static 6×6 stiffness), closed_loop_growth_per_s / _hz / _damping_ratio

    @property
    def error_m(self) -> np.ndarray:
        """(K, 3) measured − commanded tip at the same time stamp."""
        return self.measured_m - self.commanded_m

    def lag_s(self) -> float:
        """Delay (s) of the tip along the path behind the commanded one, where the tip moves fast."""
        return _lag(self.time_s, self.commanded_m, self.error_m)

    def layers(self) -> list[dict]:
        """Per layer with samples: label, first line, samples, z (G-code mm), error statistics (µm)."""
        out = []
        for i, label in enumerate(self.layer_labels):
            sel = self.layer == i
            if not sel.any():
                continue
            row = {"layer": label, "first_line": self.layer_lines[i], "samples": int(sel.sum()),
                   "extruding_samples": int((sel & self.extruding).sum()),
                   "time_s": [float(self.time_s[sel][0]), float(self.time_s[sel][-1])],
                   "z_mm": _layer_z(self.commanded_m[sel], self.extruding[sel], self.origin_m[2])}
            chk = self.pose_checks[i] or {}
            row["stiffness_min"] = chk.get("stiffness_min")
            row["statically_stable"] = None if not chk else chk["stiffness_min"] > 0
            for key in ("closed_loop_growth_per_s", "closed_loop_hz", "closed_loop_damping_ratio"):
                row[key] = chk.get(key)
            row["closed_loop_stable"] = None if not chk else chk["closed_loop_growth_per_s"] < 0
            row.update(error_stats(self.error_m[sel], "error"))
            row.update(error_stats(self.contour_m[sel], "contour"))
            out.append(row)
        return out

    def summary(self) -> dict:
        s = self.spec
        all_rows = {}
        all_rows.update(error_stats(self.error_m, "error"))
        all_rows.update(error_stats(self.contour_m, "contour"))
        ext = {}
        if self.extruding.any():
            ext.update(error_stats(self.error_m[self.extruding], "error"))
            ext.update(error_stats(self.contour_m[self.extruding], "contour"))
        lo, hi = self.tension_limits_n
        return {
            "file": self.file, "platform": self.platform, "drives": s.drives, "elastic": s.elastic,
            "dynamic": s.dynamic, "mismatch": s.mismatch.describe() if s.mismatch else None,
            "heating": "not simulated: temperatures are accepted at once",
            "temperatures_set": [{"heater": h, "celsius": c, "wait": w} for h, c, w in self.temperatures_set],
            "stopped_by": self.stopped_by, "lines_read": self.lines,
            "print_time_s": self.print_time_s,
            "planned_time_s": self.planned_time_s if self.stopped_by is None else None,
            "wall_time_s": self.wall_time_s,
            "samples": int(len(self.time_s)), "extruding_samples": int(self.extruding.sum()),
            "path_length_m": float(self.path_s_m[-1]) if len(self.path_s_m) else 0.0,
            "lag_ms": self.lag_s() * 1e3,
            "overall": all_rows, "extruding": ext or None,
            "layers": self.layers(),
            "tension_min_n": float(self.tension_min_n.min()), "tension_max_n": float(self.tension_max_n.max()),
            "tension_limits_n": [lo, hi],
            "tension_within_limits": bool(self.tension_min_n.min() >= lo and self.tension_max_n.max() <= hi),
            "tension_min_per_cable_n": self.tension_min_n.round(3).tolist(),
            "tension_max_per_cable_n": self.tension_max_n.round(3).tolist(),
            "slack_events": int(self.slack_events.sum()), "slack_events_per_cable": self.slack_events.tolist(),
            "following_error_max_um": float(self.following_error_max_m.max() * 1e6),
            "following_error_max_per_cable_um": (self.following_error_max_m * 1e6).round(2).tolist(),
            "preload_n": self.preload_n.round(3).tolist(),
            "substeps_per_period": self.substeps, "period_ms": self.period_s * 1e3,
        }


def error_stats(err_m: np.ndarray, name: str) -> dict:
    """RMS and max (µm) of the 3-D error (K, 3), of its horizontal (xy) norm and of its vertical part."""
    if len(err_m) == 0:
        nan = float("nan")
        return {f"{name}_{p}_{s}_um": nan for p in ("3d", "horizontal", "vertical") for s in ("rms", "max")}
    e = np.asarray(err_m) * 1e6
    parts = {"3d": np.linalg.norm(e, axis=1), "horizontal": np.hypot(e[:, 0], e[:, 1]), "vertical": np.abs(e[:, 2])}
    out = {}
    for p, v in parts.items():
        out[f"{name}_{p}_rms_um"] = float(np.sqrt(np.mean(v * v)))
        out[f"{name}_{p}_max_um"] = float(v.max())
    return out


def _layer_z(tips_m: np.ndarray, extruding: np.ndarray, origin_z_m: float) -> float | None:
    """G-code Z (mm) of a layer: the median commanded tip height of its extruding samples (or of all)."""
    sel = tips_m[extruding] if extruding.any() else tips_m
    return float(np.median(sel[:, 2]) - origin_z_m) * 1e3 if len(sel) else None


def _lag(time_s, commanded_m, error_m) -> float:
    """Along-path error / speed, averaged where the commanded speed is above half its maximum."""
    if len(time_s) < 3:
        return 0.0
    vel = np.gradient(commanded_m, time_s, axis=0)
    speed = np.linalg.norm(vel, axis=1)
    fast = speed > 0.5 * speed.max()
    if not fast.any() or speed.max() <= 0:
        return 0.0
    along = np.einsum("ij,ij->i", error_m[fast], vel[fast]) / speed[fast]
    return float(-np.mean(along / speed[fast]))


def contour_errors(points_m: np.ndarray, index: np.ndarray, path_m: np.ndarray,
                   window: int = CONTOUR_WINDOW) -> np.ndarray:
    """(K, 3) points (K, 3) − their nearest point on the polyline path (M, 3), searched over the segments
    within `window` samples of index (K,) (each point's same-time sample)."""
    m = len(path_m)
    if m < 2:
        return points_m - path_m[np.clip(index, 0, m - 1)] if m else np.zeros_like(points_m)
    best = np.full(len(points_m), np.inf)
    out = np.zeros_like(points_m)
    for o in range(-window, window):
        j = np.clip(index + o, 0, m - 2)
        a, b = path_m[j], path_m[j + 1]
        ab = b - a
        den = np.einsum("ij,ij->i", ab, ab)
        u = np.where(den > 0, np.einsum("ij,ij->i", points_m - a, ab) / np.where(den > 0, den, 1.0), 0.0)
        d = points_m - (a + np.clip(u, 0.0, 1.0)[:, None] * ab)
        dist = np.einsum("ij,ij->i", d, d)
        closer = dist < best
        best[closer] = dist[closer]
        out[closer] = d[closer]
    return out


# --- the drives ------------------------------------------------------------------------------------------

class _BusDrives:
    """DriveBus over the simulated CAN bus to TwinDrives; cable targets in, encoder angles at each SYNC out."""

    def __init__(self, machine: Machine, twin: Twin, theta_rest):
        from cdpr_printer.bus.master import DriveBus

        self.clock = VirtualClock()
        self.sim = TwinDrives(machine.bus, machine.motor, machine.servo, self.clock, twin)
        self.sim.hold_at(theta_rest)
        self.cable_axes = self.sim.cable_axes
        self.substeps = self.sim.model.substeps
        names = [a.axis for a in machine.bus.axes]
        self.extruder_axis = names.index("extruder") if "extruder" in names else None
        speed = np.full(len(names), machine.motor.speed_max_rad_s)
        ext = machine.extruder
        self.e_rad_per_m = 2 * math.pi / ext.rotation_distance_m
        if self.extruder_axis is not None:  # the host's limit: the extruder's own, doubled for pressure advance
            speed[self.extruder_axis] = 2.0 * ext.max_velocity_m_s * self.e_rad_per_m
        self.bus = DriveBus.open(machine.bus, self.clock, self.sim, motor=machine.motor, max_speed_rad_s=speed)
        try:
            self.bus.start()
        except BaseException:
            self.close()
            raise
        self.hold = self.bus.feedback.position_rad.copy()

    def stream(self, theta_rad: np.ndarray, e_m: np.ndarray):
        """(encoder angles (K, 8), torques (K, 8)) at the SYNC of each of the K cycles."""
        block = np.tile(self.hold, (len(theta_rad), 1))
        block[:, self.cable_axes] = theta_rad
        if self.extruder_axis is not None:
            block[:, self.extruder_axis] = self.hold[self.extruder_axis] + e_m * self.e_rad_per_m
        res = self.bus.stream(block)
        return res.position_rad[:, self.cable_axes], res.torque_nm[:, self.cable_axes]

    def close(self) -> None:
        try:
            self.bus.close() if hasattr(self, "bus") else None
        finally:
            self.sim.close()


class _DirectDrives:
    """DirectDrives (the same motor model without CAN), the same interface as _BusDrives."""

    def __init__(self, machine: Machine, twin: Twin, theta_rest):
        self.drv = DirectDrives(machine, twin)
        self.drv.hold_at(theta_rest)
        self.substeps = self.drv.model.substeps

    def stream(self, theta_rad: np.ndarray, e_m: np.ndarray):
        pos = np.empty_like(theta_rad)
        torque = np.empty_like(theta_rad)
        drv = self.drv
        for k, row in enumerate(theta_rad):
            pos[k] = drv.position_rad  # what the SYNC of cycle k samples, as on the bus
            torque[k] = drv.torque_nm
            drv.cycle(row)
        return pos, torque

    def close(self) -> None:
        pass


# --- the print ------------------------------------------------------------------------------------------

class _Layers:
    """Where the layers start, by G-code line: `;LAYER` markers, or (in a file without any) a new Z of the
    extruding moves."""

    def __init__(self):
        self.lines = [0]
        self.labels = [BEFORE_FIRST_LAYER]
        self.markers = 0
        self._z = None

    def before(self, line, interp: GCodeInterpreter) -> None:
        if line.marker == "LAYER":
            self.markers += 1
            self.lines.append(line.line_no)
            self.labels.append(line.marker_value or str(self.markers))

    def after(self, line, interp: GCodeInterpreter, e_before: float) -> None:
        if self.markers or line.command not in ("G0", "G1", "G2", "G3") or not interp.e_m > e_before:
            return
        z = float(interp.state.position_mm[2])
        if self._z is None or abs(z - self._z) > 1e-6:
            self._z = z
            self.lines.append(line.line_no)
            self.labels.append(f"Z{z - interp.state.offset_mm[2]:.3f}")

    def of_lines(self, line_no: np.ndarray) -> np.ndarray:
        return np.searchsorted(np.asarray(self.lines), line_no, side="right") - 1


class _Controller:
    """Planner blocks → motor targets through the controller's model, streamed to the drives; records
    the commanded tips."""

    def __init__(self, robot: CableRobot, spec: SimulateSpec, drives, offsets, layers: _Layers, tool_offset_m,
                 period_s: float, theta_start):
        self.robot = robot
        self.spec = spec
        self.drives = drives
        self.offsets = offsets
        self.layers = layers
        self.tool_offset_m = tool_offset_m
        self.period_s = period_s
        self.t: list[np.ndarray] = []
        self.tips: list[np.ndarray] = []
        self.poses: list[np.ndarray] = []
        self.e: list[np.ndarray] = []
        self.layer: list[np.ndarray] = []
        self.fe_max_m = np.zeros(robot.n)
        self._last_target = np.asarray(theta_start, dtype=float)
        self._last_velocity: np.ndarray | None = None
        self._last_e = 0.0
        self.stopped_by: str | None = None
        self.samples = 0

    def _accelerations(self, block: SetpointBlock, k: int) -> np.ndarray:
        """(k, 6) platform acceleration and angular acceleration: central differences of the planned
        velocities (the previous block's last sample on the left, one-sided at the block's end)."""
        v = np.empty((k, 6))
        v[:, :3] = block.velocities[:k, :3]
        v[:, 3:] = angular_velocity(block.poses[:k], block.velocities[:k])
        prev = self._last_velocity if self._last_velocity is not None else v[:1]
        padded = np.concatenate([prev, v])
        acc = np.gradient(padded, self.period_s, axis=0)[1:] if len(padded) > 1 else np.zeros((k, 6))
        self._last_velocity = v[-1:].copy()
        return acc

    def __call__(self, block: SetpointBlock) -> None:
        k = len(block)
        layer = self.layers.of_lines(block.line_no)
        spec = self.spec
        if spec.max_time_s is not None:
            over = np.flatnonzero(block.t_s > spec.max_time_s + 1e-9)
            if over.size and over[0] < k:
                k = int(over[0])
                self.stopped_by = "max-time"
        if spec.layers is not None:
            over = np.flatnonzero(layer > spec.layers)
            if over.size and over[0] < k:
                k = int(over[0])
                self.stopped_by = "layers"
        if k:
            poses = block.poses[:k]
            acc = self._accelerations(block, k) if spec.dynamic else None
            inv = self.robot.inverse(poses, elastic=spec.elastic, accel=acc)
            targets = inv.motor_angle_rad - self.offsets
            pos, _ = self.drives.stream(targets, block.e_m[:k])
            # the master's check: the previous target against the encoder at this SYNC
            prev = np.concatenate([self._last_target[None, :], targets[:-1]])
            fe = np.abs(prev - pos) * inv.radius_m
            np.maximum(self.fe_max_m, fe.max(axis=0), out=self.fe_max_m)
            self._last_target = targets[-1].copy()
            self.t.append(block.t_s[:k].copy())
            self.tips.append(platform_to_tip(poses, self.tool_offset_m)[:, :3])
            self.poses.append(poses.copy())
            self.e.append(block.e_m[:k].copy())
            self.layer.append(layer[:k])
            self.samples += k
        if self.stopped_by:
            raise _Done(self.stopped_by)


def simulate_file(machine: Machine, path, spec: SimulateSpec = SimulateSpec()) -> SimulateRun:
    """Print G-code file `path` through the twin of `machine` (with its platform); see the module docstring."""
    if spec.dynamic and not spec.elastic:
        raise ValueError("dynamic compensation acts through the elastic model: it needs elastic=True")
    if spec.drives not in ("bus", "direct"):
        raise ValueError(f"drives must be 'bus' or 'direct', got {spec.drives!r}")
    wall0 = time.perf_counter()
    robot = CableRobot(machine)
    twin = Twin(perturb(machine, spec.mismatch), spec.params)
    period = machine.bus.period_s
    tool = np.asarray(machine.platform.tool_offset_m, dtype=float)
    start = np.asarray(machine.volume.home_pose, dtype=float)
    inv0 = robot.inverse(start[None, :], elastic=spec.elastic)
    preload = preload_distribution(twin.robot, start, inv0.tension_n[0])
    theta_rest = twin.set_rest(start, preload)
    tracker = LaserTracker(tool, rate_hz=1.0 / period)
    twin.observers.append(tracker)
    drives = _BusDrives(machine, twin, theta_rest) if spec.drives == "bus" else _DirectDrives(machine, twin,
                                                                                               theta_rest)
    try:
        n_settle = int(round(SETTLE_S / period))
        hold = np.tile(theta_rest, (n_settle, 1))
        pos, _ = drives.stream(hold, np.zeros(n_settle))
        theta_enc = drives.stream(pos[-1:], np.zeros(1))[0][0]  # the encoders after settling
        offsets = inv0.motor_angle_rad[0] - theta_enc  # HOME_CALIBRATE at the home pose
        layers = _Layers()
        ctrl = _Controller(robot, spec, drives, offsets, layers, tool, period, theta_enc)
        hooks = InstantHeaters()
        planner = Planner(machine.motion, machine.extruder, machine.platform, machine.volume,
                          CableRobotLimits.of(robot), sink=ctrl, source=str(path))
        interp = GCodeInterpreter(planner, machine.volume, machine.platform, machine.extruder, hooks=hooks,
                                  source=str(path))
        t0 = twin.time_s
        tracker.restart(t0)
        twin.reset_stats()
        try:
            for line in read_file(path):
                layers.before(line, interp)
                e_before = interp.e_m
                interp.execute(line)
                layers.after(line, interp, e_before)
            planner.flush()
        except _Done:
            pass
    finally:
        drives.close()
    wall = time.perf_counter() - wall0
    t_cmd = np.concatenate(ctrl.t) if ctrl.t else np.zeros(0)
    tips = np.concatenate(ctrl.tips) if ctrl.tips else np.zeros((0, 3))
    e_cmd = np.concatenate(ctrl.e) if ctrl.e else np.zeros(0)
    layer_cmd = np.concatenate(ctrl.layer) if ctrl.layer else np.zeros(0, dtype=int)
    t_abs, measured = tracker.samples()
    time_s = t_abs - t0
    keep = time_s <= (t_cmd[-1] if len(t_cmd) else -1.0) + 1e-9
    time_s, measured = time_s[keep], measured[keep]
    commanded = np.stack([np.interp(time_s, t_cmd, tips[:, j]) for j in range(3)], axis=1) if len(t_cmd) \
        else np.zeros((0, 3))
    idx = np.clip(np.searchsorted(t_cmd, time_s - 0.5 * period), 0, max(len(t_cmd) - 1, 0))
    extruding_cmd = extruding_of(e_cmd)
    poses_cmd = np.concatenate(ctrl.poses) if ctrl.poses else np.zeros((0, 6))
    checks = [_pose_checks(twin.machine, robot, poses_cmd, layer_cmd == i, extruding_of(e_cmd), spec.params)
              for i in range(len(layers.labels))]
    s_cmd = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(tips, axis=0), axis=1))]) if len(tips) \
        else np.zeros(0)
    return SimulateRun(
        file=str(path), spec=spec, platform=machine.platform.name, time_s=time_s, measured_m=measured,
        commanded_m=commanded, contour_m=contour_errors(measured, idx, tips) if len(tips) else measured * 0,
        path_s_m=s_cmd[idx] if len(tips) else np.zeros(0),
        extruding=extruding_cmd[idx] if len(tips) else np.zeros(0, dtype=bool),
        layer=layer_cmd[idx] if len(tips) else np.zeros(0, dtype=int),
        layer_labels=list(layers.labels), layer_lines=list(layers.lines),
        tension_min_n=twin.t_min_seen.copy(), tension_max_n=twin.t_max_seen.copy(),
        tension_limits_n=(float(robot.t_min), float(robot.t_max)), slack_events=twin.slack_events.copy(),
        following_error_max_m=ctrl.fe_max_m.copy(), preload_n=preload, print_time_s=ctrl.samples * period,
        planned_time_s=planner.stats.print_time_s, wall_time_s=wall, stopped_by=ctrl.stopped_by,
        lines=interp.lines, temperatures_set=list(hooks.temperatures_set), substeps=drives.substeps,
        period_s=period, origin_m=np.asarray(machine.volume.origin_m, dtype=float), pose_checks=checks)


def extruding_of(e_m: np.ndarray) -> np.ndarray:
    """(K,) bool: the filament position rises at that sample."""
    return np.diff(np.concatenate([e_m[:1], e_m])) > 0 if len(e_m) else np.zeros(0, dtype=bool)


def _pose_checks(twin_machine: Machine, robot: CableRobot, poses, in_layer, extruding, params) -> dict | None:
    """At rest at the layer's median printing pose, with the controller's tensions there: the least eigenvalue
    of the twin's static stiffness (N/m, N·m/rad mixed; negative: the platform tips over whatever the
    controller does) and the worst mode of the linearised closed loop (servo + cables + platform,
    `twin.closed_loop_modes`; growth > 0: a disturbance grows, the drives shake the platform; docs/twin.md)."""
    sel = in_layer & extruding if np.any(in_layer & extruding) else in_layer
    if not sel.any():
        return None
    rows = np.flatnonzero(sel)
    pose = poses[rows[len(rows) // 2]]
    tw = Twin(twin_machine, params)
    tensions = preload_distribution(tw.robot, pose, robot.inverse(pose[None, :]).tension_n[0])
    tw.set_rest(pose, tensions)
    loop = closed_loop_modes(twin_machine, pose, tensions, params)
    return {"stiffness_min": float(np.linalg.eigvalsh(tw.stiffness()).min()),
            "closed_loop_growth_per_s": loop.growth_per_s, "closed_loop_hz": loop.frequency_hz,
            "closed_loop_damping_ratio": loop.damping_ratio}


# --- reports -----------------------------------------------------------------------------------------------

def format_report(run: SimulateRun) -> str:
    """The per-layer table (µm) and the totals, for a person."""
    s = run.summary()
    stop = ""
    if run.stopped_by == "max-time":
        stop = f", stopped after {run.spec.max_time_s:g} s of print time (--max-time)"
    elif run.stopped_by == "layers":
        stop = f", stopped after {run.spec.layers} layer(s) (--layers)"
    lines = [f"simulate {run.file}: platform {run.platform}, {run.spec.label}{stop}",
             "  heating not simulated: temperatures are accepted at once "
             f"({len(run.temperatures_set)} temperature command(s))",
             "  tip error at the same time stamp (µm; 3-D, horizontal xy, vertical z) and distance to the path"]
    head = (f"{'layer':>8} {'line':>6} {'z mm':>7} {'samples':>7}  {'3-D rms':>8} {'max':>8}  {'xy rms':>8} "
            f"{'max':>8}  {'z rms':>7} {'max':>7}  {'path rms':>8} {'max':>8}")
    lines.append(head)

    def row(label, line, z, n, st):
        zs = f"{z:7.2f}" if z is not None else f"{'-':>7}"
        return (f"{label:>8} {line:>6} {zs} {n:>7}  {st['error_3d_rms_um']:8.1f} {st['error_3d_max_um']:8.1f}  "
                f"{st['error_horizontal_rms_um']:8.1f} {st['error_horizontal_max_um']:8.1f}  "
                f"{st['error_vertical_rms_um']:7.1f} {st['error_vertical_max_um']:7.1f}  "
                f"{st['contour_3d_rms_um']:8.1f} {st['contour_3d_max_um']:8.1f}")
    for r in s["layers"]:
        lines.append(row(str(r["layer"])[:8], r["first_line"], r["z_mm"], r["samples"], r))
    lines.append(row("all", "", None, s["samples"], s["overall"]))
    if s["extruding"]:
        lines.append(row("printing", "", None, s["extruding_samples"], s["extruding"]))
    unstable = [r["layer"] for r in s["layers"] if r["statically_stable"] is False]
    if unstable:
        lines.append(f"  warning: the platform is statically unstable (negative stiffness) in layer(s) "
                     f"{', '.join(map(str, unstable[:8]))}{' …' if len(unstable) > 8 else ''}: it tips over "
                     "on its cables whatever the controller does (docs/twin.md)")
    shaky = [r for r in s["layers"] if r["closed_loop_stable"] is False]
    if shaky:
        worst = max(shaky, key=lambda r: r["closed_loop_growth_per_s"])
        g = worst["closed_loop_growth_per_s"]
        lines.append(f"  warning: the closed loop (servo + cables + platform) is unstable at rest in layer(s) "
                     f"{', '.join(str(r['layer']) for r in shaky[:8])}{' …' if len(shaky) > 8 else ''}: a "
                     f"{worst['closed_loop_hz']:.1f} Hz mode grows ×{math.exp(g):.2f} per second (layer "
                     f"{worst['layer']}); the servo gains or the cable layout, not the path (docs/twin.md)")
    lo, hi = s["tension_limits_n"]
    lines += [
        f"  lag along the path {s['lag_ms']:.2f} ms (the CSP interpolation delay is in the same-time error)",
        f"  cable tension {s['tension_min_n']:.2f} .. {s['tension_max_n']:.2f} N (limits {lo:g} .. {hi:g} N), "
        f"{s['slack_events']} slack event(s)",
        f"  following error max {s['following_error_max_um']:.1f} µm of cable",
        f"  print time {s['print_time_s']:.1f} s, wall time {s['wall_time_s']:.1f} s "
        f"({s['print_time_s'] / max(s['wall_time_s'], 1e-9):.2f}× real time), {s['lines_read']} lines, "
        f"{run.substeps} twin sub-steps per {s['period_ms']:g} ms period",
    ]
    return "\n".join(lines)


# --- plots ------------------------------------------------------------------------------------------------

def write_plots(run: SimulateRun, directory) -> list[Path]:
    """PNGs in `directory`: the distance to the path along it (`plots.path_errors`), the same-time error's
    parts against time (`plots.error_parts_in_time`) and the per-layer RMS / max bars (`plots.layer_errors`).
    Returns the paths written."""
    from cdpr_printer import plots

    d = Path(directory)
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise plots.PlotError(f"{d}: cannot create the plot directory: {e.strerror}") from None
    stem = "simulate_" + Path(run.file).stem
    out = [plots.path_errors(run.path_s_m, np.linalg.norm(run.contour_m, axis=1), d / f"{stem}_path.png",
                             title=f"Distance of the nozzle tip to the commanded path, {run.spec.label}")]
    changes = run.time_s[np.flatnonzero(np.diff(run.layer)) + 1] if len(run.layer) else np.zeros(0)
    out.append(plots.error_parts_in_time(run.time_s, run.error_m, d / f"{stem}_time.png", marks_s=changes,
                                         title=f"Tip error at the same time stamp, {run.spec.label} "
                                               "(dotted: layer changes)"))
    out.append(plots.layer_errors(run.layers(), d / f"{stem}_layers.png",
                                  title=f"Tip error per layer, {run.spec.label}"))
    return out


# --- the command --------------------------------------------------------------------------------------------

def add_parser(subparsers):
    p = subparsers.add_parser("simulate", help="print a G-code file through the digital twin: path errors per layer",
                              description="Plan FILE as `print` does and stream it through the drives and the "
                                          "platform twin; report the nozzle tip's error per layer, tensions, "
                                          "slack and following errors. Heating is not simulated.")
    p.add_argument("file", metavar="FILE", type=Path, help="G-code file")
    p.add_argument("--elastic", action=argparse.BooleanOptionalAction, default=True,
                   help="the cables' elastic deformation in the motor targets (default on, as the host)")
    p.add_argument("--dynamic", action="store_true",
                   help="also the inertial wrench in the tension distribution (needs --elastic)")
    add_mismatch_args(p)
    p.add_argument("--direct", action="store_true", help="drive models without the CAN layer (faster)")
    p.add_argument("--max-time", type=float, default=None, metavar="SECONDS",
                   help="stop after this much print time and report what ran")
    p.add_argument("--layers", type=int, default=None, metavar="N", help="stop after the first N layers")
    p.add_argument("--json", action="store_true", help="print everything as JSON (µm, N, s)")
    p.add_argument("--plot", metavar="DIR", default=None,
                   help="write PNGs of the error along the path, against time and per layer")
    p.set_defaults(func=run)
    return p


def spec_from_args(args) -> SimulateSpec:
    mismatch = None
    if args.mismatch is not None:
        mismatch = mismatch_from_args(args)
    if args.max_time is not None and not args.max_time > 0:
        raise SystemExit("simulate: --max-time must be positive")
    if args.layers is not None and args.layers < 1:
        raise SystemExit("simulate: --layers must be at least 1")
    return SimulateSpec(elastic=args.elastic or args.dynamic, dynamic=args.dynamic, mismatch=mismatch,
                        drives="direct" if args.direct else "bus", max_time_s=args.max_time, layers=args.layers)


def run(args, machine: Machine | None = None) -> int:
    if machine is None:
        from cdpr_printer.config.loader import load_machine

        machine = load_machine(getattr(args, "config", "machine.cfg"), getattr(args, "platform", None))
    spec = spec_from_args(args)
    result = simulate_file(machine, args.file, spec)
    if args.json:
        print(json.dumps(result.summary(), indent=1))
    else:
        print(format_report(result))
    if args.plot:
        for p in write_plots(result, args.plot):
            print(f"wrote {p}", file=sys.stderr)
    return 0
