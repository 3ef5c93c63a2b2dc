"""The host: G-code in, drive setpoints out, with heaters, homing, preload and supervision around it.

One `Host` serves `print`, `console` and `serve`. Its pipeline per released setpoint block:
  planner samples (platform poses, E) → machine model (elastic free lengths, exact tension distribution)
  → winch angles − home offsets → CiA-402 targets, the extruder (with pressure advance) as the ninth axis
  → `DriveBus.submit` in chunks of at most `chunk_s`, heaters stepped on the same clock. On the virtual
  clock a chunk runs at once; on the real clock the drives' cycle thread runs the chunks while the host
  plans the next ones (up to `bus.buffer_time` ahead), and each chunk is accounted (statistics, the
  job state's last sample, deferred M104/M106) when its feedback is back.
Any fault (drive, heater, E below the minimum extrusion temperature, Ctrl-C, M112) ends in
`coordinated_stop`: every drive quick-stops in the same cycle holding its cable's tension, heaters go off,
and the job state (file, line, byte offset, pose, E, temperatures, G-code state) is written atomically so
that `print --resume` can finish the job.

On the simulated bus (the default) the drives are `SimulatedDrives` on the virtual clock: deterministic
and as fast as the CPU allows. The simulated world remembers where its encoders were (`sim_world.json` in
the state directory), so a restart finds the platform where it was left. With `bus.sim_process` they run
in a process of their own (`SimulatedDrivesProcess`) and the host takes the hardware path on wall time.
"""

from __future__ import annotations

import copy
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cdpr_printer.bus.clock import RealClock, VirtualClock
from cdpr_printer.bus.master import DriveBus
from cdpr_printer.config.machine import Machine
from cdpr_printer.errors import CdprError, DriveFault, GCodeError
from cdpr_printer.gcode.interpreter import GCodeInterpreter, HostHooks
from cdpr_printer.gcode.parser import parse_line, read_file
from cdpr_printer.host.heaters import HeaterFault, Heaters
from cdpr_printer.host.homing import (
    PreloadError,
    check_preload,
    load_home,
    pose_from_encoders,
    preload_report,
    save_home,
)
from cdpr_printer.host.runlog import LOG
from cdpr_printer.host.state_files import read_checked, write_atomic
from cdpr_printer.model.motion_limits import CableRobotLimits
from cdpr_printer.model.robot import CableRobot, format_pose
from cdpr_printer.motion.planner import Planner
from cdpr_printer.motion.trajectory import SetpointBlock, platform_to_tip, tip_to_platform
from cdpr_printer.sim.drives import SimulatedDrives
from cdpr_printer.sim.process import SimulatedDrivesProcess

JOB_KIND = "cdpr-printer job state"
JOB_VERSION = 1
SIM_KIND = "cdpr-printer simulated world"
SIM_VERSION = 1
_MOVE_COMMANDS = frozenset(("G0", "G1", "G2", "G3", "G10", "G11", "G28"))


class StopRequested(CdprError):
    """The print was stopped on request (Ctrl-C, ESTOP, M112); the job state has been saved."""


@dataclass
class RunStats:
    """What the print summary reports."""

    samples: int = 0
    motion_time_s: float = 0.0  # streamed trajectory (moves and dwells)
    wait_time_s: float = 0.0  # drives holding while heaters come to temperature
    machine_time_s: float = 0.0  # from the start of the job to its end, on the machine's clock
    filament_m: float = 0.0
    tension_min_n: float = math.inf
    tension_max_n: float = -math.inf
    margin_min_n: float = math.inf
    following_error_max_m: float = 0.0
    torque_max_nm: float = 0.0
    warnings: list = field(default_factory=list)


class PressureAdvance:
    """Klipper-style pressure advance: E + K·Ė, the advance term averaged over a trailing window."""

    def __init__(self, k_s: float, smooth_s: float, period_s: float):
        self.k_s = k_s
        self.n = max(1, int(round(smooth_s / period_s)))
        self._tail = np.zeros(self.n - 1)

    def apply(self, e_m: np.ndarray, e_velocity_m_s: np.ndarray, printing: np.ndarray) -> np.ndarray:
        """printing (N,) bool: the nozzle moves while extruding; as Klipper, retracts and extrude-only
        moves get no advance."""
        if self.k_s == 0.0:
            return e_m
        adv = self.k_s * e_velocity_m_s * printing
        ext = np.concatenate([self._tail, adv])
        c = np.cumsum(np.concatenate([[0.0], ext]))
        smooth = (c[self.n:] - c[:-self.n]) / self.n
        self._tail = ext[len(ext) - (self.n - 1):] if self.n > 1 else self._tail
        return e_m + smooth


class Host(HostHooks):
    """The printer host on one machine. See the module docstring."""

    def __init__(self, machine: Machine, state_dir: str | Path, *, sim_faults=(), realtime: bool | None = None,
                 chunk_s: float = 0.2, respond=None, seed: int = 0):
        self.machine = machine
        self.state_dir = Path(state_dir)
        self.robot = CableRobot(machine)
        self.n_cables = self.robot.n
        self.heaters = Heaters(machine.heaters)
        self.simulated = machine.bus.simulated
        # simulated drives in their own process take the hardware path: wall time, a cycle thread
        self.sim_process = self.simulated and machine.bus.sim_process
        # the simulated bus in this process runs on the virtual clock; `realtime` paces it to the wall clock
        # (console, serve) so that motion takes its real time and ESTOP can land mid-move
        self.realtime = (not self.simulated or self.sim_process) if realtime is None else realtime
        self.clock = VirtualClock() if self.simulated and not self.sim_process else RealClock()
        self.period_s = machine.bus.period_s
        self.chunk = max(1, int(round(chunk_s / self.period_s)))
        self.respond_fn = respond or (lambda msg: None)
        self.sim = None
        if self.sim_process:
            self.sim = SimulatedDrivesProcess(machine.bus, machine.motor, machine.servo, faults=sim_faults)
        elif self.simulated:
            self.sim = SimulatedDrives(machine.bus, machine.motor, machine.servo, self.clock, faults=sim_faults)
        self.bus: DriveBus | None = None
        self.offsets: np.ndarray | None = None  # home calibration
        self.pose: np.ndarray | None = None  # platform pose, known after start
        self.e_motor_offset = 0.0
        self.enabled = False
        self.stats = RunStats()
        self.pa = PressureAdvance(machine.extruder.pressure_advance_s, machine.extruder.pressure_advance_smooth_s,
                                  self.period_s)
        self.planner = self._make_planner()
        self.gcode = GCodeInterpreter(self.planner, machine.volume, machine.platform, machine.extruder, hooks=self)
        self._register_host_commands()
        self._abort = threading.Event()
        self._abort_reason = ""
        self._last_targets: np.ndarray | None = None
        self._last_sample: dict | None = None
        self._snapshots: deque = deque(maxlen=8192)
        self._job: dict | None = None
        self.progress_fn = None
        self._t_last_heater = 0.0
        self.preload: object | None = None
        self._stopped_once = False
        self._deferred: deque = deque()
        self._e_at_rest = 0.0  # E where the planner was last placed, before anything streamed

    def _make_planner(self, source: str | None = None) -> Planner:
        m = self.machine
        return Planner(m.motion, m.extruder, m.platform, m.volume, CableRobotLimits.of(self.robot),
                       sink=self._on_block, source=source)

    def reset_motion(self) -> None:
        """Forget queued motion; planner and G-code position restart at the platform's last streamed pose.

        After a refused move or a stop the planner may still hold the refused moves, or its clock may be
        ahead of what was streamed; a fresh planner with the same limits starts clean.
        """
        old = self.planner
        self.planner = self._make_planner(old.source)
        self.planner.set_limits(**old.limits())
        self.gcode.planner = self.planner
        ext = self.machine.extruder
        self.pa = PressureAdvance(ext.pressure_advance_s, ext.pressure_advance_smooth_s, self.period_s)
        self._deferred.clear()
        self._last_sample = None
        self._e_at_rest = self.gcode.e_m
        if self.pose is not None:
            self.planner.set_position(self._tip_of(self.pose), self.gcode.e_m)
            self._sync_gcode_position()

    def reenable(self) -> None:
        """After a coordinated stop: restart the drives (a quick-stopped DriveBus refuses every target by
        design), re-read the pose from the encoders and re-check the preload, keeping the filament count."""
        self._abort.clear()
        if self.bus is not None:
            bus, self.bus = self.bus, None
            bus.close()
        self._stopped_once = False
        self.reset_motion()
        self.start()
        rd = self.machine.extruder.rotation_distance_m
        self.e_motor_offset = float(self.bus.feedback.position_rad[self.n_cables]) - self.gcode.e_m / rd * 2 * np.pi
        self.reset_motion()

    def establish_pose(self) -> None:
        """Pose from the encoders, then the preload check (public for ENABLE)."""
        self._establish_pose()

    # --- files in the state directory --------------------------------------------------------------------

    @property
    def home_file(self) -> Path:
        return self.state_dir / "home.json"

    @property
    def job_file(self) -> Path:
        return self.state_dir / "job.json"

    @property
    def sim_file(self) -> Path:
        return self.state_dir / "sim_world.json"

    # --- start-up ----------------------------------------------------------------------------------------

    def _sim_encoder_offsets(self) -> np.ndarray:
        """The simulated encoders' arbitrary zeros: encoder = model angle − this (fixed, like real ones)."""
        return np.random.default_rng(20240917).uniform(-np.pi, np.pi, len(self.machine.bus.axes))

    def start(self) -> None:
        """Open the bus, enable the drives, find the pose, check the preload. Motion is refused until it
        succeeds."""
        if self.simulated and self.home_file.exists():
            try:
                load_home(self.home_file, self.robot)
            except CdprError as e:
                # another machine.cfg (platform, cables) ran in this state directory: on the simulator the
                # platform goes back on its fixture and is calibrated again
                LOG.info("simulated bus: %s; starting the simulated world afresh", e)
                self.respond(f"simulated bus: {e}; the simulated platform is back on its fixture")
                for f in (self.home_file, self.sim_file):
                    f.unlink(missing_ok=True)
        fresh = self.simulated and not self.sim_file.exists() and not self.home_file.exists()
        if self.simulated:
            self._place_simulated_world()
        ext = self.machine.extruder
        speed = np.full(len(self.machine.bus.axes), self.machine.motor.speed_max_rad_s)
        # the extruder's own limit, doubled for the pressure-advance term
        speed[self.n_cables] = 2.0 * ext.max_velocity_m_s / ext.rotation_distance_m * 2 * np.pi
        in_process = None if self.sim_process else self.sim
        factory = self.sim.bus_factory if self.sim_process else None
        self.bus = DriveBus.open(self.machine.bus, self.clock, in_process, motor=self.machine.motor,
                                 max_speed_rad_s=speed, bus_factory=factory)
        self.bus.start()
        enc = self.bus.feedback.position_rad
        self._last_targets = enc.copy()
        self.e_motor_offset = float(enc[self.n_cables])
        if fresh:
            LOG.info("simulated bus, first start: the platform is on its fixture at the home pose; HOME_CALIBRATE")
            self.offsets = save_home(self.home_file, self.robot, enc)
        elif self.home_file.exists():
            self.offsets = load_home(self.home_file, self.robot)
        if self.offsets is None:
            self.respond("no home calibration: put the platform on its fixture and run HOME_CALIBRATE")
            return
        self._establish_pose()

    def _place_simulated_world(self) -> None:
        n = len(self.machine.bus.axes)
        if self.sim_file.exists():
            data = read_checked(self.sim_file, SIM_KIND, SIM_VERSION)
            enc = np.array(data["encoder_rad"], dtype=float)
            if enc.shape != (n,):
                raise CdprError(f"{self.sim_file}: {enc.shape[0]} axes, machine.cfg has {n}: delete it")
        else:
            home = np.asarray(self.machine.volume.home_pose, dtype=float)
            enc = np.zeros(n)
            enc[: self.n_cables] = self.robot.inverse(home).motor_angle_rad[0]
            enc -= self._sim_encoder_offsets()
        self.sim.initial_position_rad = enc
        self._sim_load_for_pose(None, enc)

    def _sim_load_for_pose(self, pose, enc) -> None:
        """Without a platform twin the simulated motors carry the tensions the model predicts."""
        if self.sim is None:
            return
        if pose is None:
            off = self._sim_encoder_offsets()[: self.n_cables]
            pose, _ = self.robot.forward(enc[: self.n_cables] + off, guess=self.machine.volume.home_pose)
        inv = self.robot.inverse(pose)
        self._sim_load(inv.tension_n[0] * inv.radius_m[0])

    def _sim_load(self, torque_nm: np.ndarray) -> None:
        """The simulated winches' load torque, (m,) or one row (K, m) per setpoint about to be queued: it
        starts when those setpoints reach the drives (on the real clock up to buffer_time later)."""
        if self.sim is None:
            return
        delay_s = None if self.bus is None else self.bus.queued_s + self.period_s
        self.sim.set_cable_load(torque_nm, delay_s)

    def _radius_of_encoders(self, enc_rad: np.ndarray) -> np.ndarray:
        angles = enc_rad[: self.n_cables] + (self.offsets if self.offsets is not None else 0.0)
        return np.array([p.radius_at(a) for p, a in zip(self.robot.profiles, angles, strict=True)])

    def _establish_pose(self) -> None:
        self.hold(0.5)  # let the drives settle at rest before reading torques
        enc = self.bus.feedback.position_rad
        guess = self.pose if self.pose is not None else self.machine.volume.home_pose
        self.pose, _ = pose_from_encoders(self.robot, enc, self.offsets, guess)
        self.gcode.planner.set_position(self._tip_of(self.pose), self.gcode.e_m)
        self._e_at_rest = self.gcode.e_m
        self._sync_gcode_position()
        self.check_preload()
        self.enabled = True
        LOG.info("pose from encoders: %s", format_pose(self.pose))

    def _tip_of(self, pose) -> np.ndarray:
        return platform_to_tip(np.asarray(pose, dtype=float)[None, :], self.machine.platform.tool_offset_m)[0]

    def _sync_gcode_position(self) -> None:
        tip = self._tip_of(self.pose)
        st = self.gcode.state
        st.position_mm[:3] = (tip[:3] - self.machine.volume.origin_m) / 1e-3
        st.orientation_deg[:] = np.degrees(tip[3:])

    def check_preload(self) -> None:
        fb = self.bus.feedback
        angles = fb.position_rad[: self.n_cables] + self.offsets
        chk = check_preload(self.robot, self.pose, fb.torque_nm, angles, self.machine.tension.preload_force_tolerance_n,
                              self.machine.tension.preload_moment_tolerance_nm)
        self.preload = chk
        if not chk.ok:
            self.enabled = False
            raise PreloadError("preload check failed, motion is disabled:\n"
                               + preload_report(chk, [c.name for c in self.machine.cables]))

    def home_calibrate(self) -> None:
        """HOME_CALIBRATE: the platform is on its fixture at the home pose; store the encoder offsets."""
        self._require_bus()
        self.flush()
        self.offsets = save_home(self.home_file, self.robot, self.bus.feedback.position_rad)
        self.pose = np.asarray(self.machine.volume.home_pose, dtype=float).copy()
        self.respond(f"home calibration stored in {self.home_file}")
        self._establish_pose()

    # --- running G-code ----------------------------------------------------------------------------------

    def require_motion(self) -> None:
        """Raise CdprError unless motion is allowed now (front-end commands such as JOG check first)."""
        self._require_motion()

    def clear_abort(self) -> None:
        """Forget a stop request, so that motion may run again (ENABLE)."""
        self._abort.clear()

    def _require_motion(self) -> None:
        self._require_bus()
        if self.offsets is None or self.pose is None:
            raise CdprError("motion refused: the pose is not known (no home calibration; run HOME_CALIBRATE "
                            "with the platform on its fixture)")
        if not self.enabled:
            raise CdprError("motion refused: motion is disabled (preload check or a stop); ENABLE to retry")

    def _require_bus(self) -> None:
        if self.bus is None:
            raise CdprError("the drives are not started")
        if self.bus.stopped:
            raise CdprError(f"the drives are stopped: {self.bus.fault}")

    def run_line(self, text: str, line_no: int = 1) -> None:
        """One line of G-code or a host command (console, serial)."""
        line = parse_line(text, line_no, 0, None)
        if line is None:
            return
        self.execute(line)

    def execute(self, line) -> None:
        if line.command in _MOVE_COMMANDS:
            self._require_motion()
            self._snapshot(line)
        try:
            self.gcode.execute(line)
        except (DriveFault, HeaterFault) as e:
            self.coordinated_stop(str(e))
            raise

    def _snapshot(self, line) -> None:
        """G-code state before a move line, so a stop inside that move can resume it exactly."""
        g = self.gcode
        self._snapshots.append((line.line_no, line.offset, copy.deepcopy(g.state), copy.copy(g.retraction), g.e_m))

    def flush(self) -> None:
        self.gcode.planner.flush()
        self.motion_done()

    def motion_done(self) -> None:
        """HostHooks: after a flush every heater and fan change read with the moves is due."""
        self._finish_stream()
        self._run_deferred(math.inf)

    def run_file(self, path: str | Path, resume: dict | None = None) -> RunStats:
        """Print a file (from its start, or from a saved job state); raises after a coordinated stop."""
        path = Path(path)
        self._require_motion()
        self.gcode.source = str(path)
        self.planner.source = str(path)
        self._job = {"file": str(path.resolve()), "size": path.stat().st_size}
        first_line, first_offset = 1, 0
        if resume is not None:
            first_line, first_offset = self._prepare_resume(resume)
        else:
            # a stop before the first move resumes from the start
            g = self.gcode
            self._snapshots.append((1, 0, copy.deepcopy(g.state), copy.copy(g.retraction), g.e_m))
            self._last_sample = {"line_no": 1, "offset": 0, "e_m": g.e_m, "t_s": 0.0}
        self._abort.clear()
        t_start = self.clock.now()
        try:
            for line in read_file(path, first_line=first_line, first_offset=first_offset):
                if self._abort.is_set():
                    raise StopRequested(self._abort_reason)
                self.execute(line)
            self.flush()
        except KeyboardInterrupt:
            self.coordinated_stop("Ctrl-C")
            raise StopRequested("stopped by Ctrl-C") from None
        except StopRequested as e:
            self.coordinated_stop(str(e))
            raise
        except (GCodeError, CdprError) as e:
            self.coordinated_stop(str(e))
            raise
        finally:
            self.stats.machine_time_s = self.clock.now() - t_start
        if self.job_file.exists():
            self.job_file.unlink()
        self._save_sim_world()
        return self.stats

    def request_stop(self, reason: str) -> None:
        """Stop a running stream (thread-safe: ESTOP from a console). On the virtual clock it stops at its
        next chunk; on the real clock the cycle loop quick-stops every axis in its next cycle, even while
        the host waits for queued motion."""
        self._abort_reason = reason
        self._abort.set()
        bus = self.bus
        if bus is not None and bus.threaded and not bus.stopped:
            bus.quick_stop_all(reason)

    # --- the stream --------------------------------------------------------------------------------------

    def _on_block(self, block: SetpointBlock) -> None:
        """Stream one planner block through the model and the drives."""
        self._require_bus()
        moving = np.flatnonzero(np.diff(np.concatenate([[self._last_e()], block.e_m])) != 0.0)
        hot = self.heaters["extruder"]
        n = len(block)
        for start in range(0, n, self.chunk):
            stop = min(n, start + self.chunk)
            if self._abort.is_set():
                raise StopRequested(self._abort_reason)
            if hot.temperature_c < self.machine.extruder.min_extrude_temp_c:
                first = moving[(moving >= start) & (moving < stop)]
                if first.size:  # stream up to the sample that would move E, then refuse
                    k = int(first[0])
                    self._stream(block, start, k)
                    raise GCodeError(f"cold extrusion prevented: the hotend is at {hot.temperature_c:.1f} °C, below "
                                     f"min_extrude_temp {self.machine.extruder.min_extrude_temp_c:g} °C (M109 first)",
                                     int(block.line_no[k]), self.gcode.source)
            self._stream(block, start, stop)

    def _last_e(self) -> float:
        """The filament position of the last streamed sample (the interpreter's `e_m` reads ahead of it)."""
        return self._last_sample["e_m"] if self._last_sample else self._e_at_rest

    def _stream(self, block: SetpointBlock, start: int, stop: int) -> None:
        if stop <= start:
            return
        poses = block.poses[start:stop]
        inv = self.robot.inverse(poses)
        targets = np.empty((stop - start, len(self.machine.bus.axes)))
        targets[:, : self.n_cables] = inv.motor_angle_rad - self.offsets
        printing = np.abs(block.velocities[start:stop, :3]).sum(axis=1) > 1e-9
        e = self.pa.apply(block.e_m[start:stop], block.e_velocity_m_s[start:stop], printing)
        targets[:, self.n_cables] = self.e_motor_offset + e / self.machine.extruder.rotation_distance_m * 2 * np.pi
        self._sim_load(inv.tension_n * inv.radius_m)
        wall0, t0 = time.monotonic(), self.clock.now()
        try:
            self.bus.submit(targets, (block, start, stop, inv, targets))
        except DriveFault:
            self._collect()  # what ran, and the stop as the reason it was asked for
            raise
        self._collect()
        self._step_heaters(self.clock.now())
        self._pace(wall0, t0)

    def _collect(self) -> None:
        """Account the chunks the drives have run (on the real clock they run behind the planner)."""
        if self.bus is None:
            return
        for ctx, res in self.bus.take_completed():
            if ctx is None:
                continue
            block, start, stop, inv, targets = ctx
            if len(res.cycle) != stop - start:
                continue  # cut short by a stop: the job state keeps the last whole chunk
            self._account(block, start, stop, inv, res, targets)
            if self._deferred:
                self._run_deferred(self._last_sample["line_no"])
        if self.bus.stopped:
            if self._abort.is_set():
                raise StopRequested(self._abort_reason)
            raise DriveFault(str(self.bus.fault))

    def _finish_stream(self) -> None:
        """Wait until the drives have run everything queued, and account it."""
        if self.bus is None:
            return
        try:
            self.bus.drain()
        except DriveFault:
            self._collect()
            raise
        self._collect()

    def _pace(self, wall0: float, t0: float) -> None:
        """With `realtime` on the simulated bus, let the wall clock catch up with the virtual one."""
        if self.realtime and isinstance(self.clock, VirtualClock):
            lag = (self.clock.now() - t0) - (time.monotonic() - wall0)
            if lag > 0:
                time.sleep(lag)

    def _account(self, block, start, stop, inv, res, targets) -> None:
        st = self.stats
        k = stop - start
        st.samples += k
        st.motion_time_s += k * self.period_s
        st.filament_m += float(block.e_m[stop - 1] - self._last_e())  # net: retracts and their recovery cancel
        st.tension_min_n = min(st.tension_min_n, float(inv.tension_n.min()))
        st.tension_max_n = max(st.tension_max_n, float(inv.tension_n.max()))
        st.margin_min_n = min(st.margin_min_n, float(inv.margin_n.min()))
        st.torque_max_nm = max(st.torque_max_nm, float(inv.torque_nm.max()))
        if len(res.position_rad) > 1:
            # the drives interpolate towards each target over one period: compare with the previous one
            fe = np.abs(res.position_rad[1:, : self.n_cables] - res.target_rad[:-1, : self.n_cables])
            fe *= res.fresh()[1:, : self.n_cables]  # a late TPDO's position is an earlier cycle's
            st.following_error_max_m = max(st.following_error_max_m, float((fe * inv.radius_m[1:]).max()))
        self._last_targets = targets[-1].copy()
        self.pose = block.poses[stop - 1].copy()
        self._last_sample = {"line_no": int(block.line_no[stop - 1]), "offset": int(block.offset[stop - 1]),
                             "e_m": float(block.e_m[stop - 1]), "t_s": float(block.t_s[stop - 1])}
        if self.progress_fn is not None and self._job:
            self.progress_fn(self._last_sample["offset"], self._job["size"], self._last_sample["line_no"],
                             self.gcode.state.layer, self.stats.motion_time_s)

    def _step_heaters(self, now: float) -> None:
        dt = now - self._t_last_heater
        while dt > 1e-12:
            step = min(dt, 0.25)
            self._t_last_heater += step
            self.heaters.step(step, self._t_last_heater)
            dt -= step

    def hold(self, seconds: float, until=None) -> bool:
        """Keep every drive at its last target for a while (heating waits); True if `until()` came true."""
        self._require_bus()
        self._finish_stream()
        cycles = max(1, int(round(seconds / self.period_s)))
        done = 0
        while done < cycles:
            if self._abort.is_set():
                raise StopRequested(self._abort_reason)
            k = min(self.chunk, cycles - done)
            wall0, t0 = time.monotonic(), self.clock.now()
            self.bus.stream(np.repeat(self._last_targets[None, :], k, axis=0))
            self.stats.wait_time_s += k * self.period_s
            self._pace(wall0, t0)
            if self.bus.stopped:
                raise DriveFault(str(self.bus.fault))
            done += k
            self._step_heaters(self.clock.now())
            if until is not None and until():
                return True
        return until() if until is not None else True

    # --- HostHooks: what G-code asks of the host ---------------------------------------------------------

    def _at_motion(self, action) -> None:
        """Run action when the stream reaches the G-code line being executed now (as Klipper's lookahead
        callbacks): M104, M140 and M106 take effect where they stand in the file, not when read ahead."""
        self._deferred.append((self.gcode.lines, action))

    def _run_deferred(self, up_to_line: float) -> None:
        while self._deferred and self._deferred[0][0] <= up_to_line:
            self._deferred.popleft()[1]()

    def set_temperature(self, heater: str, celsius: float, wait: bool, tolerance_c: float | None = None):
        name = "bed" if heater in ("bed", "heater_bed") else "extruder"
        h = self.heaters[name]
        if h.fault:
            raise HeaterFault(f"{name}: heater is in fault ({h.fault})")
        if not wait:
            self._at_motion(lambda: (h.set_target(celsius, self.clock.now()),
                                     LOG.info("%s target %.1f °C", name, celsius)))
            return
        self.flush()
        h.set_target(celsius, self.clock.now())
        LOG.info("%s target %.1f °C (wait)", name, celsius)
        if celsius > 0:
            timeout = h.cfg.wait_timeout_s
            if not self.hold(timeout, until=h.at_target):
                raise HeaterFault(f"{name}: did not reach {celsius:g} °C within {timeout:g} s "
                                  f"(at {h.temperature_c:.1f} °C)")

    def temperatures(self) -> str:
        return self.heaters.report()

    def set_fan(self, speed: float) -> None:
        self._at_motion(lambda: self.heaters.fan.set(speed))

    def motors_off(self) -> None:
        # a CDPR cannot drop its cables: M18/M84 keep the drives holding, and say so once
        msg = "M18/M84: the winches keep holding (a cable robot cannot release its cables under load)"
        if msg not in self.stats.warnings:
            self.stats.warnings.append(msg)
        self.respond("echo:" + msg)

    def display(self, message: str) -> None:
        LOG.info("display: %s", message)

    def respond(self, message: str) -> None:
        self.respond_fn(message)

    def emergency_stop(self, reason: str) -> None:
        self.coordinated_stop(reason)

    # --- host commands registered with the G-code interpreter --------------------------------------------

    def _register_host_commands(self) -> None:
        r = self.gcode.register
        r("HOME_CALIBRATE", lambda line: self.home_calibrate(),
          "Store the encoder offsets with the platform on its fixture at the home pose")
        r("SET_PRELOAD", self._cmd_set_preload,
          "Set the reference cable tension LEVEL=<N> used by the tension distribution (changes free lengths)")
        r("TENSION", lambda line: self.respond(self.tension_report()),
          "Report cable tensions from motor torques and the force and moment sums (Table 6 form)")

    def _cmd_set_preload(self, line) -> None:
        value = self.gcode.number(line, "LEVEL")
        if value is None:
            raise GCodeError("SET_PRELOAD: needs LEVEL=<tension in N>", line.line_no, self.gcode.source)
        lo, hi = self.robot.t_min + self.robot.margin, self.robot.t_max - self.robot.margin
        if not lo <= value <= hi:
            raise GCodeError(f"SET_PRELOAD: LEVEL={value:g} N is outside [{lo:g}, {hi:g}] N (tension limits "
                             "less the margin)", line.line_no, self.gcode.source)
        self.set_preload(value)

    def set_preload(self, level_n: float) -> None:
        """Change the reference tension and move the winches so the free lengths match at this pose."""
        self._require_motion()
        self.flush()
        load_before = self.robot.inverse(self.pose)
        self.robot.t_ref = float(level_n)
        inv = self.robot.inverse(self.pose)
        target = self._last_targets.copy()
        target[: self.n_cables] = inv.motor_angle_rad[0] - self.offsets
        steps = max(2, int(round(1.0 / self.period_s)))  # one second, smooth
        s = 0.5 - 0.5 * np.cos(np.linspace(0, np.pi, steps))[:, None]
        path = self._last_targets[None, :] + s * (target - self._last_targets)[None, :]
        torque_before = load_before.tension_n[0] * load_before.radius_m[0]
        self._sim_load(torque_before + s * (inv.tension_n[0] * inv.radius_m[0] - torque_before))
        self.bus.stream(path)
        self._last_targets = target
        self.respond(f"preload reference {level_n:g} N: tensions {np.round(inv.tension_n[0], 2).tolist()} N")

    def tension_report(self) -> str:
        self._require_bus()
        fb = self.bus.feedback
        angles = fb.position_rad[: self.n_cables] + self.offsets
        chk = check_preload(self.robot, self.pose, fb.torque_nm, angles, self.machine.tension.preload_force_tolerance_n,
                              self.machine.tension.preload_moment_tolerance_nm)
        return preload_report(chk, [c.name for c in self.machine.cables])

    # --- stopping and resuming ---------------------------------------------------------------------------

    def coordinated_stop(self, reason: str) -> None:
        """All axes hold together (quick stop in one cycle), heaters off, the job state saved."""
        if self._stopped_once:
            return
        self._stopped_once = True
        if self.bus is not None and not self.bus.stopped:
            self.bus.quick_stop_all(reason)
        if self.bus is not None:
            try:
                self._collect()
            except (DriveFault, StopRequested):
                pass  # the stop we asked for
        self.enabled = False
        temps = {n: h.target_c for n, h in self.heaters.by_name.items()}
        self.heaters.all_off()
        LOG.warning("coordinated stop: %s", reason)
        if self._job is not None and self._last_sample is not None:
            self._save_job(reason, temps)
        self._save_sim_world()

    def _save_job(self, reason: str, temps: dict) -> None:
        line_no = self._last_sample["line_no"]
        snap = None
        for s in reversed(self._snapshots):
            if s[0] <= line_no:
                snap = s
                break
        if snap is None:
            return
        _, offset, state, retraction, e_before = snap
        data = {
            "reason": reason, "file": self._job["file"], "line": snap[0], "offset": offset,
            "pose": self.pose.tolist(), "e_m": self._last_sample["e_m"], "e_before_m": e_before,
            "temperatures_c": temps, "fan": self.heaters.fan.speed,
            "gcode_state": {"absolute_coord": state.absolute_coord, "absolute_extrude": state.absolute_extrude,
                            "unit_mm": state.unit_mm, "feed_mm_s": state.feed_mm_s,
                            "speed_factor": state.speed_factor, "extrude_factor": state.extrude_factor,
                            "plane": state.plane, "position_mm": state.position_mm.tolist(),
                            "offset_mm": state.offset_mm.tolist(), "orientation_deg": state.orientation_deg.tolist(),
                            "layer": state.layer, "layers": state.layers, "feature": state.feature},
            "retraction": {"length_m": retraction.length_m, "speed_m_s": retraction.speed_m_s,
                           "unretract_extra_m": retraction.unretract_extra_m,
                           "unretract_speed_m_s": retraction.unretract_speed_m_s, "retracted": retraction.retracted},
        }
        write_atomic(self.job_file, JOB_KIND, JOB_VERSION, data)
        self.respond(f"job state saved to {self.job_file} (line {snap[0]}); resume with print --resume")

    def _save_sim_world(self) -> None:
        if self.sim is not None and self.bus is not None:
            write_atomic(self.sim_file, SIM_KIND, SIM_VERSION, {"encoder_rad": self.bus.feedback.position_rad.tolist()})

    def load_job(self) -> dict:
        return read_checked(self.job_file, JOB_KIND, JOB_VERSION)

    def _prepare_resume(self, job: dict) -> tuple[int, int]:
        """Re-home, heat, travel back to the stop pose and restore the G-code state of the stopped line."""
        if Path(job["file"]) != Path(self._job["file"]):
            raise CdprError(f"the job state is for {job['file']}, not {self._job['file']}")
        stop_pose = np.array(job["pose"])
        for name in ("bed", "extruder"):
            t = job["temperatures_c"].get(name, 0.0)
            if t > 0:
                self.set_temperature(name, t, wait=True)
        self.heaters.fan.set(job.get("fan", 0.0))
        g = self.gcode
        # re-home (G28: the park pose), then over the stop point at park height, then down to it
        park_tip = g.park_tip.copy()
        stop_tip = self._tip_of(stop_pose)
        feed = 0.05
        self.planner.add_move(park_tip, g.e_m, feed)
        above = stop_tip.copy()
        above[2] = max(park_tip[2], stop_tip[2])
        self.planner.add_move(above, g.e_m, feed)
        self.planner.add_move(stop_tip, g.e_m, feed)
        self.flush()
        # the G-code state as it was before the stopped line, the filament where it stopped
        st = job["gcode_state"]
        for key in ("absolute_coord", "absolute_extrude", "unit_mm", "feed_mm_s", "speed_factor", "extrude_factor",
                    "plane", "layer", "layers", "feature"):
            setattr(g.state, key, st[key])
        g.state.position_mm[:] = st["position_mm"]
        g.state.offset_mm[:] = st["offset_mm"]
        g.state.orientation_deg[:] = st["orientation_deg"]
        for key, value in job["retraction"].items():
            setattr(g.retraction, key, value)
        g.e_m = float(job["e_before_m"])
        e_stop = float(job["e_m"])
        self.planner.set_position(stop_tip, e_stop)
        # the filament motor is where it stopped: from here on E = e_stop maps to its present angle
        rd = self.machine.extruder.rotation_distance_m
        self.e_motor_offset = float(self._last_targets[self.n_cables]) - e_stop / rd * 2 * np.pi
        self.pa = PressureAdvance(self.machine.extruder.pressure_advance_s,
                                  self.machine.extruder.pressure_advance_smooth_s, self.period_s)
        self._last_sample = {"line_no": job["line"], "offset": job["offset"], "e_m": float(job["e_m"]), "t_s": 0.0}
        self.respond(f"resuming {job['file']} at line {job['line']}")
        return int(job["line"]), int(job["offset"])

    # --- status ------------------------------------------------------------------------------------------

    def status(self) -> dict:
        out = {"enabled": self.enabled, "pose": None if self.pose is None else self.pose.tolist(),
               "temperatures": {n: h.status() for n, h in self.heaters.by_name.items()},
               "fan": self.heaters.fan.speed, "stopped": None if self.bus is None or not self.bus.stopped
               else str(self.bus.fault)}
        if self.pose is not None:
            inv = self.robot.inverse(self.pose)
            out["cables"] = [{"name": c.name, "length_m": float(inv.length_m[0, i]),
                              "free_length_m": float(inv.free_length_m[0, i]), "tension_n": float(inv.tension_n[0, i]),
                              "winch_angle_rad": float(inv.motor_angle_rad[0, i]), "layer": int(inv.layer[0, i])}
                             for i, c in enumerate(self.machine.cables)]
        if self.bus is not None:
            out["drives"] = [int(s) for s in self.bus.feedback.statusword]
        return out

    def close(self) -> None:
        try:
            if self.bus is not None and not self.bus.stopped:
                self._save_sim_world()
        finally:
            if self.bus is not None:
                self.bus.close()
            if self.sim is not None:
                self.sim.close()


def tips_to_poses(tips, machine: Machine) -> np.ndarray:
    return tip_to_platform(np.asarray(tips, dtype=float), machine.platform.tool_offset_m)
