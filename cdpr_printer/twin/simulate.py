"""`cdpr-printer simulate FILE`: a G-code print through the print host with the digital twin behind the bus.

    simulate_file(machine, path, SimulateSpec(...), progress=None) -> SimulateRun   one print (Ctrl-C: what ran);
                                                                       .summary() all of it as a dict
    format_report(run) -> str                                          the per-layer table and the totals
    write_plots(run, directory) -> [Path]                              PNGs of the errors
    instant_heaters(machine) -> Heaters                                every target reached at once

The pipeline is the print host's own (`Host`, host/stream.py): read_file → GCodeInterpreter → Planner (with
the CableRobot checks and winch limits) → SetpointBlock → robot.inverse(poses) (elastic, with the inertial
wrench under `dynamic`) − home offsets, the extruder with pressure advance as the ninth axis → chunks of
`DriveBus.submit` with the host's supervision → the simulated CAN bus → `TwinDrives` (twin/world.py).
Temperatures are reached at once (`instant_heaters`): no heating is simulated, and an M109/M190 holds the
drives for one chunk (0.2 s) while its wait sees the target.

Start: the platform rests on its fixture at the home pose (machine.cfg `home_pose`), the twin holding the
tension distribution the model computes there (projected onto the twin's own equilibrium when its
parameters are perturbed, as in circle-test). The host starts as on a first start of the simulated bus:
HOME_CALIBRATE from the encoders there (target = θ_model(x(t)) − θ_model(x_home) + θ_encoder), then 0.5 s
of holding and the preload check. G28 moves to `park_pose`, as on the host.

Measured: the twin's nozzle tip (platform pose → tip through the tool offset) sampled at the control rate,
against the commanded tip at the same time stamp (print time = the planner's; a sample's target reaches the
twin at the SYNC of its cycle, so the CSP interpolation's one-period delay is part of the error, see
docs/simulate.md). Tracker samples while the drives hold (heating waits) are left out. Also the distance to
the planned path (the contour error, which ignores that delay): the planner's own samples, before the input
shaper, so that a shaper's smoothing of the corners counts as path error. Each error is split into its horizontal
(xy) and vertical (z) parts; statistics per layer (`;LAYER` markers, or new Z of the extruding moves when a
file has none), and over the run: tension extremes and slack events of the twin's cables, the master's
following error, print and wall time. The vibration error of both (issue 17: RMS above 5 Hz,
`twin.metrics.vibration_stats`) per layer and over the run.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from cdpr_printer.config.machine import Machine
from cdpr_printer.gcode.interpreter import GCodeInterpreter
from cdpr_printer.gcode.parser import read_file
from cdpr_printer.host.heaters import Heaters
from cdpr_printer.host.host import Host
from cdpr_printer.host.stream import StreamChunk
from cdpr_printer.model.preload import preload_distribution
from cdpr_printer.model.robot import CableRobot
from cdpr_printer.motion.trajectory import platform_to_tip
from cdpr_printer.twin.body import Twin, TwinParams
from cdpr_printer.twin.laser_tracker import LaserTracker
from cdpr_printer.twin.metrics import (
    behind_samples,
    contour_errors,
    error_stats,
    extruding_of,
    filtered_stats,
    high_pass,
    lag_s,
    layer_z_mm,
)
from cdpr_printer.twin.mismatch import Mismatch, perturb
from cdpr_printer.twin.stability import closed_loop_modes, needed_loss_factor
from cdpr_printer.twin.world import TwinWorld

BEFORE_FIRST_LAYER = "start"  # label of what runs before the first layer (homing, the move to Z)


@dataclass(frozen=True)
class SimulateSpec:
    """One simulated print. elastic must stay on (the host's targets are elastic; circle-test compares the
    rigid model); dynamic adds the inertial wrench. max_time_s: stop after this much print time; layers: stop
    at the end of this many layers."""

    elastic: bool = True
    dynamic: bool = False
    mismatch: Mismatch | None = None
    max_time_s: float | None = None
    layers: int | None = None
    params: TwinParams = field(default_factory=TwinParams)
    calibrate: bool = False  # survey the twin and print on the kinematically calibrated model (twin/survey.py)

    @property
    def label(self) -> str:
        comp = "elastic+dynamic" if self.dynamic else "elastic"
        mis = f", mismatch {self.mismatch.describe()}" if self.mismatch else ""
        cal = ", calibrated" if self.calibrate else ""
        return f"{comp}, bus{mis}{cal}"


class InstantThermal:
    """ThermalBackend of `simulate`: the sensor reads its heater's target at once (ambient when off)."""

    def __init__(self, cfg):
        self.cfg = cfg
        self.heater = None  # set by instant_heaters

    def read_temperature(self) -> float:
        h = self.heater
        return h.target_c if h is not None and h.target_c > 0 else self.cfg.ambient_c

    def apply(self, power_fraction: float, dt_s: float) -> None:
        pass  # no heating model


def instant_heaters(machine: Machine) -> Heaters:
    """The machine's heaters on `InstantThermal`: every temperature is reached at once."""
    backends = {name: InstantThermal(cfg) for name, cfg in machine.heaters.items()}
    heaters = Heaters(machine.heaters, backends)
    for name, b in backends.items():
        b.heater = heaters[name]
    return heaters


class _SimulatingHost(Host):
    """The print host, keeping the temperatures set for the report."""

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self.temperatures_set: list[tuple[str, float, bool]] = []

    def set_temperature(self, heater, celsius, wait, tolerance_c=None):
        self.temperatures_set.append((heater, float(celsius), bool(wait)))
        super().set_temperature(heater, celsius, wait, tolerance_c)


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
    following_error_max_m: np.ndarray  # (8,) previous target − encoder, × r_e (the host's check, per cable)
    preload_n: np.ndarray  # (8,) the twin's tensions at rest at the start
    print_time_s: float  # streamed
    planned_time_s: float  # the planner's print time (meaningful for a whole file)
    wall_time_s: float
    stopped_by: str | None  # "max-time", "layers", "Ctrl-C" or None (the whole file)
    lines: int
    temperatures_set: list
    substeps: int
    period_s: float
    origin_m: np.ndarray  # (3,) G-code X0 Y0 Z0 in the robot frame
    pose_checks: list  # per layer, at its median printing pose (None: no samples): stiffness_min (least
    # eigenvalue of the twin's static 6×6 stiffness), closed_loop_growth_per_s / _hz / _damping_ratio,
    # loss_factor (configured, None unless that damping model) and needed_loss_factor (what the servo needs)
    calibration: dict | None = None  # --calibrate: the kinematic calibration's report (as circle-test's)
    tracking_m: np.ndarray | None = None  # (K, 3) measured − nearest point of the streamed (shaped) path

    @property
    def error_m(self) -> np.ndarray:
        """(K, 3) measured − commanded tip at the same time stamp."""
        return self.measured_m - self.commanded_m

    def lag_s(self) -> float:
        """Delay (s) of the tip along the path behind the commanded one, where the tip moves fast."""
        return lag_s(self.time_s, self.commanded_m, self.error_m)

    @cached_property
    def _high_passed(self) -> dict:
        """The contour and the same-time error through the vibration high-pass (twin/metrics.py), once."""
        out = {"contour": high_pass(self.time_s, self.contour_m), "error": high_pass(self.time_s, self.error_m)}
        if self.tracking_m is not None:  # the platform's own ringing about what the drives were sent
            out["tracking"] = high_pass(self.time_s, self.tracking_m)
        return out

    def vibration(self, mask: np.ndarray | None = None) -> dict:
        """The vibration error (µm, above 5 Hz; issue 17) of the contour and same-time errors where mask is set
        (all samples by default): {contour,error}_vibration_{x,y,z,horizontal,3d}_rms_um, _3d_max_um; and
        tracking_vibration_* of the distance to the streamed path (after the input shaper: its smoothing left
        out, only the platform's ringing)."""
        out = {}
        for name, (hp, valid) in self._high_passed.items():
            out.update(filtered_stats(hp, valid, name, mask))
        return out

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
                   "z_mm": layer_z_mm(self.commanded_m[sel], self.extruding[sel], self.origin_m[2])}
            chk = self.pose_checks[i] or {}
            row["stiffness_min"] = chk.get("stiffness_min")
            row["statically_stable"] = None if not chk else chk["stiffness_min"] > 0
            for key in ("closed_loop_growth_per_s", "closed_loop_hz", "closed_loop_damping_ratio"):
                row[key] = chk.get(key)
            row["closed_loop_stable"] = None if not chk else chk["closed_loop_growth_per_s"] < 0
            row["needed_loss_factor"] = chk.get("needed_loss_factor")
            row["loss_factor"] = chk.get("loss_factor")
            row.update(error_stats(self.error_m[sel], "error"))
            row.update(error_stats(self.contour_m[sel], "contour"))
            row.update(self.vibration(sel))
            out.append(row)
        return out

    def summary(self) -> dict:
        s = self.spec
        all_rows = {}
        all_rows.update(error_stats(self.error_m, "error"))
        all_rows.update(error_stats(self.contour_m, "contour"))
        all_rows.update(self.vibration())
        ext = {}
        if self.extruding.any():
            ext.update(error_stats(self.error_m[self.extruding], "error"))
            ext.update(error_stats(self.contour_m[self.extruding], "contour"))
            ext.update(self.vibration(self.extruding))
        lo, hi = self.tension_limits_n
        return {
            "file": self.file, "platform": self.platform, "drives": "bus", "elastic": s.elastic,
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
            "calibration": self.calibration,
            "following_error_max_per_cable_um": (self.following_error_max_m * 1e6).round(2).tolist(),
            "preload_n": self.preload_n.round(3).tolist(),
            "substeps_per_period": self.substeps, "period_ms": self.period_s * 1e3,
        }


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


class _Recorder:
    """The host's chunk observer: the commanded samples as the drives ran them, with the twin time at which
    each target reached the drives, cut at --max-time / --layers."""

    def __init__(self, spec: SimulateSpec, layers: _Layers, twin: Twin, tool_offset_m, period_s: float, n: int):
        self.spec, self.layers, self.twin = spec, layers, twin
        self.tool_offset_m, self.period_s, self.n = tool_offset_m, period_s, n
        self.t: list[np.ndarray] = []  # print time (the planner's)
        self.twin_t: list[np.ndarray] = []
        self.tips: list[np.ndarray] = []
        self.poses: list[np.ndarray] = []
        self.e: list[np.ndarray] = []
        self.layer: list[np.ndarray] = []
        self.fe_max_m = np.zeros(n)
        self._last_target: np.ndarray | None = None
        self.stopped_by: str | None = None
        self.samples = 0
        self.planned_t: list[np.ndarray] = []  # the planner's samples before the input shaper
        self.planned_tips: list[np.ndarray] = []
        self.planned_delay_s: list[np.ndarray] = []  # the input shaper's delay behind the plan, per planned sample

    def planned(self, block, tail_s: float, delay_s: float) -> None:
        """Record a planner block as the G-code path (tap in front of the input shaper), on the stream's clock:
        the planner's time plus the tails the shaper has added to the stream before this block; and the delay
        (s) the shaper streams it with, which the contour search reaches back by."""
        self.planned_t.append(block.t_s + tail_s)
        self.planned_delay_s.append(np.full(len(block), float(delay_s)))
        self.planned_tips.append(platform_to_tip(block.poses, self.tool_offset_m)[:, :3])

    def __call__(self, chunk: StreamChunk, res) -> None:
        block, sl = chunk.block, slice(chunk.start, chunk.stop)
        k_all = len(chunk)
        # on the virtual clock the chunk has just run: its K targets reached the drives one period apart,
        # the last one a period before now
        twin_t = self.twin.time_s - (k_all - np.arange(k_all)) * self.period_s
        t = block.t_s[sl]
        layer = self.layers.of_lines(block.line_no[sl])
        k = k_all
        spec = self.spec
        if spec.max_time_s is not None:
            over = np.flatnonzero(t > spec.max_time_s + 1e-9)
            if over.size and over[0] < k:
                k, self.stopped_by = int(over[0]), "max-time"
        if spec.layers is not None:
            over = np.flatnonzero(layer > spec.layers)
            if over.size and over[0] < k:
                k, self.stopped_by = int(over[0]), "layers"
        if k:
            n = self.n
            targets = chunk.targets[:k, :n]
            prev = targets[:1] if self._last_target is None else self._last_target[None, :]
            prev = np.concatenate([prev, targets[:-1]])
            # the master's check: the previous target against the encoder at this SYNC
            fe = np.abs(prev - res.position_rad[:k, :n]) * chunk.inverse.radius_m[:k]
            np.maximum(self.fe_max_m, fe.max(axis=0), out=self.fe_max_m)
            self._last_target = targets[-1].copy()
            poses = block.poses[sl][:k]
            self.t.append(t[:k].copy())
            self.twin_t.append(twin_t[:k])
            self.tips.append(platform_to_tip(poses, self.tool_offset_m)[:, :3])
            self.poses.append(poses.copy())
            self.e.append(block.e_m[sl][:k].copy())
            self.layer.append(layer[:k])
            self.samples += k
        if self.stopped_by:
            raise _Done(self.stopped_by)

    _LISTS = ("t", "twin_t", "tips", "poses", "e", "layer")

    def trim(self) -> None:
        """Every list to the chunks all of them recorded, the sample count with them."""
        n = min(len(getattr(self, name)) for name in self._LISTS)
        for name in self._LISTS:
            del getattr(self, name)[n:]
        self.samples = int(sum(len(x) for x in self.t))

    def arrays(self, name: str, shape_tail=()) -> np.ndarray:
        parts = getattr(self, name)
        return np.concatenate(parts) if parts else np.zeros((0, *shape_tail))


def _on_print_time(t_twin: np.ndarray, twin_cmd: np.ndarray, t_cmd: np.ndarray, period_s: float):
    """(keep (K,) bool, print time (kept,)) of tracker samples at twin times t_twin (K,): those while a
    streamed target (reaching the drives at twin_cmd (M,), print time t_cmd (M,)) is the latest, not the
    drives holding between moves."""
    if not len(twin_cmd):
        return np.zeros(len(t_twin), dtype=bool), np.zeros(0)
    j = np.searchsorted(twin_cmd, t_twin + 1e-9, side="right") - 1
    jc = np.clip(j, 0, None)
    since = t_twin - twin_cmd[jc]
    keep = (j >= 0) & (since < period_s - 1e-9) & (t_twin <= twin_cmd[-1] + 1e-9)
    return keep, t_cmd[jc[keep]] + since[keep]


def simulate_file(machine: Machine, path, spec: SimulateSpec = SimulateSpec(), progress=None) -> SimulateRun:
    """Print G-code file `path` through the host and the twin of `machine`; see the module docstring.

    progress: the host's progress_fn (offset, size, line_no, layer, print_time_s) after each streamed chunk.
    A KeyboardInterrupt (Ctrl-C) ends the run early and the report covers what ran (stopped_by "Ctrl-C")."""
    if not spec.elastic:
        raise ValueError("simulate runs the print host, whose targets are elastic (circle-test compares the rigid "
                         "model)")
    wall0 = time.perf_counter()
    true_machine = perturb(machine, spec.mismatch)
    calibration = None
    if spec.calibrate:  # the controller prints with the model calibrated on the twin (circle-test's procedure)
        from cdpr_printer.twin.procedure import calibrated_controller

        machine, calibration = calibrated_controller(machine, true_machine, spec)
    robot = CableRobot(machine)
    twin = Twin(true_machine, spec.params)
    period = machine.bus.period_s
    tool = np.asarray(machine.platform.tool_offset_m, dtype=float)
    start = np.asarray(machine.volume.home_pose, dtype=float)
    preload = preload_distribution(twin.robot, start, robot.inverse(start[None, :]).tension_n[0])
    world = TwinWorld(machine, twin, start, preload)
    tracker = LaserTracker(tool, rate_hz=1.0 / period)
    twin.observers.append(tracker)
    layers = _Layers()
    rec = _Recorder(spec, layers, twin, tool, period, robot.n)
    with tempfile.TemporaryDirectory(prefix="cdpr-simulate-") as state:
        host = _SimulatingHost(machine, state, world=world, heaters=instant_heaters(machine), robot=robot,
                               inertial=spec.dynamic)
        try:
            host.start()
            host.begin_job(path)
            host.chunk_observer = rec
            shaped = host.planner.sink
            host.planner.sink = lambda block: (rec.planned(block, host.shaper.tail_s, host.shaper.delay_s),
                                               shaped(block))
            host.progress_fn = progress
            tracker.restart(twin.time_s)
            twin.reset_stats()
            try:
                for line in read_file(path):
                    layers.before(line, host.gcode)
                    e_before = host.gcode.e_m
                    host.execute(line)
                    layers.after(line, host.gcode, e_before)
                host.flush()
            except _Done:
                pass
            except KeyboardInterrupt:
                rec.stopped_by = "Ctrl-C"
                rec.trim()  # an interrupt between the recorder's appends leaves its lists uneven
        finally:
            host.close()
    wall = time.perf_counter() - wall0
    t_cmd, twin_cmd = rec.arrays("t"), rec.arrays("twin_t")
    tips, e_cmd = rec.arrays("tips", (3,)), rec.arrays("e")
    layer_cmd = rec.arrays("layer").astype(int)
    t_abs, measured = tracker.samples()
    keep, time_s = _on_print_time(t_abs, twin_cmd, t_cmd, period)
    measured = measured[keep]
    commanded = np.stack([np.interp(time_s, t_cmd, tips[:, j]) for j in range(3)], axis=1) if len(t_cmd) \
        else np.zeros((0, 3))
    idx = np.clip(np.searchsorted(t_cmd, time_s - 0.5 * period), 0, max(len(t_cmd) - 1, 0))
    extruding_cmd = extruding_of(e_cmd)
    poses_cmd = rec.arrays("poses", (6,))
    needed_cache: dict = {}
    checks = [_pose_checks(twin.machine, robot, poses_cmd, layer_cmd == i, extruding_cmd, spec.params, needed_cache)
              for i in range(len(layers.labels))]
    s_cmd = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(tips, axis=0), axis=1))]) if len(tips) \
        else np.zeros(0)
    t_plan, plan_tips = rec.arrays("planned_t"), rec.arrays("planned_tips", (3,))
    idx_plan = np.clip(np.searchsorted(t_plan, time_s - 0.5 * period), 0, max(len(t_plan) - 1, 0))
    behind = behind_samples(rec.arrays("planned_delay_s")[idx_plan], period) if len(t_plan) else 0
    return SimulateRun(
        file=str(path), spec=spec, platform=machine.platform.name, time_s=time_s, measured_m=measured,
        commanded_m=commanded,
        contour_m=contour_errors(measured, idx_plan, plan_tips, behind=behind) if len(plan_tips) else measured * 0,
        tracking_m=contour_errors(measured, idx, tips) if len(tips) else measured * 0,
        path_s_m=s_cmd[idx] if len(tips) else np.zeros(0),
        extruding=extruding_cmd[idx] if len(tips) else np.zeros(0, dtype=bool),
        layer=layer_cmd[idx] if len(tips) else np.zeros(0, dtype=int),
        layer_labels=list(layers.labels), layer_lines=list(layers.lines),
        tension_min_n=twin.t_min_seen.copy(), tension_max_n=twin.t_max_seen.copy(),
        tension_limits_n=(float(robot.t_min_n), float(robot.t_max_n)), slack_events=twin.slack_events.copy(),
        following_error_max_m=rec.fe_max_m.copy(), preload_n=preload, print_time_s=rec.samples * period,
        planned_time_s=host.planner.stats.print_time_s, wall_time_s=wall, stopped_by=rec.stopped_by,
        lines=host.gcode.lines, temperatures_set=list(host.temperatures_set), substeps=world.substeps,
        period_s=period, origin_m=np.asarray(machine.volume.origin_m, dtype=float), pose_checks=checks,
        calibration=calibration)


def _pose_checks(twin_machine: Machine, robot: CableRobot, poses, in_layer, extruding, params,
                 needed_cache: dict | None = None) -> dict | None:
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
            "closed_loop_damping_ratio": loop.damping_ratio,
            "loss_factor": loop.loss_factor if tw.params.damping_model == "loss_factor" else None,
            "needed_loss_factor": _needed_loss_factor(twin_machine, pose, tensions, params, loop, needed_cache)}


NEEDED_CELL_M = 0.005  # layers whose pose is within the same 5 mm cell share one needed_loss_factor


def _needed_loss_factor(twin_machine: Machine, pose, tensions, params, loop, cache: dict | None) -> float:
    """The cables' loss factor the servo needs at `pose` (`twin.needed_loss_factor`), made cheap: one secant
    through η = 0 and the configured loss factor's modes `loop` (already computed), i.e. one more
    `closed_loop_modes` (≈ 0.4 s), and that only once per NEEDED_CELL_M cell of position (same orientation
    to 1 mrad): the layers of a print share a few cells. With another damping model, the second point is
    η = 4 % (two more)."""
    pose = np.asarray(pose, dtype=float)
    key = tuple(np.round(pose[:3] / NEEDED_CELL_M).astype(int)) + tuple(np.round(pose[3:] * 1e3).astype(int))
    if cache is not None and key in cache:
        return cache[key]
    known = (loop.loss_factor, loop.growth_per_s) if loop.loss_factor > 0.0 else None
    eta = needed_loss_factor(twin_machine, pose, tensions, params, iterations=0, known=known)
    if cache is not None:
        cache[key] = eta
    return eta
