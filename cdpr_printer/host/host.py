"""The host: G-code in, drive setpoints out, with heaters, homing, preload and supervision around it.

    Host(machine, state_dir, *, world: World | None = None, heaters: Heaters | None = None, robot=None,
         realtime=None, chunk_s=0.2, respond=None, inertial=False)
        .start() ; .run_file(path, resume: JobState | None = None) -> RunStats ; .run_line(text)
        .play(block: SetpointBlock)   a pre-sampled platform trajectory through the shaper and stream (circle-test)
        .request_stop(reason) (thread-safe) ; .coordinated_stop(reason) ; .status() -> dict ; .close()
        .break_heat_wait() -> bool (M108, thread-safe) ; .heat_loop (host/heater_loop.py)
    make_host(machine, state_dir, ...) (launch.py) builds the world and heaters from machine.cfg.

One `Host` serves `print`, `console`, `serve`, `simulate`. Its pipeline per released setpoint block
(host/stream.py): planner samples (platform poses, E) → machine model (elastic free lengths, exact tension
distribution) → winch angles − home offsets → CiA-402 targets, the extruder (with pressure advance) as the
ninth axis → `DriveBus.submit` in chunks of at most `chunk_s`. The heaters have their own fixed-rate
loop from `start` to `close`, whatever the motion does (host/heating.py, host/heater_loop.py); the preload
check, SET_PRELOAD and TENSION are host/preloading.py. Any fault
(drive, heater, E below the minimum extrusion temperature, Ctrl-C, M112) ends in `coordinated_stop`: every
drive quick-stops in the same cycle holding its cable's tension, heaters go
off, and the job state (host/job.py) is written atomically so that `print --resume` can finish the job.

The world (host/world.py) is the simulated machine behind the bus, injected: `SimWorld` (sim/world.py) for
`bus.simulated: true`, the platform twin for `simulate`, none on a real machine. Its clock is the host's:
virtual (deterministic, as fast as the CPU allows; `realtime` paces it to the wall clock) or real.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from pathlib import Path

import numpy as np

from cdpr_printer.bus.clock import RealClock
from cdpr_printer.bus.master import DriveBus
from cdpr_printer.config.machine import Machine
from cdpr_printer.errors import CdprError, ConfigError, DriveFault, GCodeError
from cdpr_printer.gcode.interpreter import GCodeInterpreter, HostHooks
from cdpr_printer.gcode.parser import parse_line, read_file
from cdpr_printer.host.heaters import HeaterFault, Heaters, heaters_for
from cdpr_printer.host.heating import Heating
from cdpr_printer.host.homing import (
    PreloadError,
    home_offsets,
    load_home,
    off_fixture,
    pose_from_encoders,
    save_home,
)
from cdpr_printer.host.input_shaping import ShaperControl
from cdpr_printer.host.job import JobState, Snapshot, load_job, restore_gcode_state, save_job
from cdpr_printer.host.preloading import Preloading
from cdpr_printer.host.pressure_advance import PressureAdvance
from cdpr_printer.host.runlog import LOG
from cdpr_printer.host.stats import RunStats
from cdpr_printer.host.stream import Accelerations, StopRequested, Streaming
from cdpr_printer.host.world import BusLink, World, axis_speed_limits, open_drive_bus
from cdpr_printer.model.motion_limits import CableRobotLimits
from cdpr_printer.model.preload import check_preload, format_preload
from cdpr_printer.model.robot import CableRobot, format_pose
from cdpr_printer.motion.planner import Planner
from cdpr_printer.motion.trajectory import SetpointBlock, platform_to_tip
from cdpr_printer.paths import input_file
from cdpr_printer.units import MM

__all__ = ["Host", "RunStats", "StopRequested"]

_MOVE_COMMANDS = frozenset(("G0", "G1", "G2", "G3", "G10", "G11", "G28"))


class Host(Streaming, Heating, Preloading, HostHooks):
    """The printer host on one machine. See the module docstring."""

    def __init__(self, machine: Machine, state_dir: str | Path, *, world: World | None = None,
                 heaters: Heaters | None = None, robot: CableRobot | None = None, realtime: bool | None = None,
                 chunk_s: float = 0.2, respond=None, inertial: bool = False):
        if world is None and machine.bus.simulated:
            # without a world the host would open the configured CAN interfaces of a real machine
            raise ConfigError(f"{machine.source}: bus.simulated is true but no simulated world was given "
                              "(launch.make_host builds it)")
        self.machine = machine
        self.state_dir = Path(state_dir)
        self.robot = robot if robot is not None else CableRobot(machine)
        self.n_cables = self.robot.n
        self.heaters = heaters if heaters is not None else heaters_for(machine)
        self.world = world
        self.simulated = world is not None
        self.clock = world.clock if world is not None else RealClock()
        # a virtual clock runs as fast as it can; `realtime` paces it to the wall clock (console, serve) so
        # that motion takes its real time and ESTOP can land mid-move
        self.realtime = (not self.clock.is_virtual) if realtime is None else realtime
        self.period_s = machine.bus.period_s
        self.chunk = max(1, int(round(chunk_s / self.period_s)))
        self.inertial = inertial  # the platform's inertial wrench in the tension distribution (simulate --dynamic)
        self._accelerations = Accelerations(self.period_s)
        self.respond_fn = respond or (lambda msg: None)
        self.bus: DriveBus | None = None
        self.offsets: np.ndarray | None = None  # home calibration
        self.pose: np.ndarray | None = None  # platform pose, known after start
        self.e_motor_offset = 0.0
        self.enabled = False
        self.stats = RunStats()
        self.pa = self._new_pressure_advance()
        self.planner_options: dict = {}  # Planner options of every planner made (serve bounds its look-ahead)
        # the planner's sink: the input shaper (host/input_shaping.py), then the stream
        self.shaping = ShaperControl(machine, self._on_block, lambda: self.flush(), self.respond)
        self.shaper = self.shaping.shaper
        self.planner = self._make_planner()
        self.gcode = GCodeInterpreter.of(machine, self.planner, self)
        self._register_host_commands()
        self._abort = threading.Event()
        self._abort_reason = ""
        self._last_targets: np.ndarray | None = None
        self._last_sample: dict | None = None
        self._snapshots: deque[Snapshot] = deque(maxlen=8192)
        self._job: dict | None = None
        self.progress_fn = None  # (offset, size, line_no, layer, motion_s) after each streamed chunk of a job
        self.wait_fn = None  # (waited_s) while the drives hold for a condition (a heating wait)
        self.log_path: Path | None = None  # the run log, when the factory opened one
        self._init_heating()  # after realtime, clock, heaters and _abort
        self.preload: object | None = None
        self._stopped_once = False
        self._deferred: deque = deque()
        self._e_at_rest = 0.0  # E where the planner was last placed, before anything streamed
        self.display_message: str | None = None  # M117, for the front ends (display_status.message)
        self.display_progress: float | None = None  # M73 P as 0..1 (display_status.progress)
        self.homing_origin_mm = np.zeros(4)  # SET_GCODE_OFFSET (host/ui_commands.py), gcode_move.homing_origin

    def _make_planner(self, source: str | None = None) -> Planner:
        self.shaper.reset()  # a new planner starts at rest where the platform is
        return Planner.of(self.machine, CableRobotLimits.of(self.robot), sink=self.shaper, source=source,
                          **self.planner_options)

    def bound_lookahead(self, moves: int, commit_moves: int = 1) -> None:
        """Plan with a look-ahead of `moves` that releases `commit_moves` each time it fills, from now on and
        after every reset (serve: Marlin's block buffer, one `ok` per move as the queue frees)."""
        self.planner_options = {"lookahead_moves": int(moves), "commit_moves": int(commit_moves)}
        self.reset_motion()

    def _new_pressure_advance(self) -> PressureAdvance:
        ext = self.machine.extruder
        return PressureAdvance(ext.pressure_advance_s, ext.pressure_advance_smooth_s, self.period_s)

    def reset_motion(self) -> None:
        """Forget queued motion; planner and G-code position restart at the platform's last streamed pose.

        After a refused move or a stop the planner may still hold the refused moves, or its clock may be
        ahead of what was streamed; a fresh planner with the same limits starts clean.
        """
        old = self.planner
        self.planner = self._make_planner(old.source)
        self.planner.set_limits(**old.limits())
        self.gcode.planner = self.planner
        self.pa = self._new_pressure_advance()
        self._accelerations = Accelerations(self.period_s)
        self._deferred.clear()
        self._last_sample = None
        self._e_at_rest = self.gcode.e_m
        if self.pose is not None:
            self._place(self.pose, self.gcode.e_m)
            self._sync_gcode_position()

    def _place(self, pose, e_m: float) -> None:
        """The planner and the input shaper at rest at platform pose (6,) and filament e_m: their position set,
        not moved to (a new planner, a pose read from the encoders, a resume)."""
        self.planner.set_position(self._tip_of(pose), e_m)
        self.shaper.set_position(pose, e_m)

    def _restart_drives(self) -> None:
        """Start the drives anew (the old bus closed) and re-read the pose, keeping the filament count."""
        self._stopped_once = False
        self.reset_motion()
        self.start()
        rad_per_m = self.machine.extruder.motor_rad_per_m
        self.e_motor_offset = float(self.bus.feedback.position_rad[self.n_cables]) - self.gcode.e_m * rad_per_m
        self.reset_motion()

    def reenable(self) -> None:
        """After a coordinated stop: restart the drives (a quick-stopped DriveBus refuses every target by
        design), re-read the pose from the encoders and re-check the preload, keeping the filament count."""
        self._abort.clear()
        self._stop_targets_c = None
        if self.bus is not None:
            bus, self.bus = self.bus, None
            bus.close()
        self._restart_drives()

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

    # --- the world behind the bus ------------------------------------------------------------------------

    def _world_load(self, torque_nm: np.ndarray) -> None:
        """The model's load torque for the setpoints about to be queued, to a simulated world (a real
        machine has its cables): (m,) or one row (K, m) per setpoint, from when they reach the drives."""
        if self.world is not None:
            delay_s = None if self.bus is None else self.bus.queued_s + self.period_s
            self.world.set_cable_load(torque_nm, delay_s)

    def _save_world(self) -> None:
        if self.world is not None and self.bus is not None:
            self.world.save(self.bus.feedback.position_rad)

    # --- start-up ----------------------------------------------------------------------------------------

    def start(self) -> None:
        """Open the bus, enable the drives, find the pose, check the preload. Motion is refused until it
        succeeds. The heater loop runs from here to `close`."""
        self.heat_loop.start()
        fresh = self.world.place(self.home_file, self.respond) if self.world is not None else False
        link = self.world.link() if self.world is not None else BusLink()  # a real machine: its interfaces
        self.bus = open_drive_bus(self.machine, self.clock, link, axis_speed_limits(self.machine))
        self.bus.start()
        enc = self.bus.feedback.position_rad
        self._last_targets = enc.copy()
        self.e_motor_offset = float(enc[self.n_cables])
        if fresh:
            LOG.info("simulated bus, first start: the platform is on its fixture at the home pose; HOME_CALIBRATE")
            self.offsets = save_home(self.home_file, self.robot, enc)
        elif self.home_file.exists():
            self.offsets = load_home(self.home_file, self.robot)
            LOG.info("home calibration read from %s", self.home_file)
        if self.offsets is None:
            self.respond("no home calibration: put the platform on its fixture and run HOME_CALIBRATE")
            return
        self._establish_pose()

    def _establish_pose(self) -> None:
        self.hold(0.5)  # let the drives settle at rest before reading torques
        enc = self.bus.feedback.position_rad
        guess = self.pose if self.pose is not None else self.machine.volume.home_pose
        self.pose, _ = pose_from_encoders(self.robot, enc, self.offsets, guess)
        self._place(self.pose, self.gcode.e_m)
        self._e_at_rest = self.gcode.e_m
        self._sync_gcode_position()
        LOG.info("pose from encoders: %s", format_pose(self.pose))
        self.check_preload()
        self.enabled = True

    def _tip_of(self, pose) -> np.ndarray:
        return platform_to_tip(np.asarray(pose, dtype=float)[None, :], self.machine.platform.tool_offset_m)[0]

    def _sync_gcode_position(self) -> None:
        tip = self._tip_of(self.pose)
        st = self.gcode.state
        st.position_mm[:3] = (tip[:3] - self.machine.volume.origin_m) / MM
        st.orientation_deg[:] = np.degrees(tip[3:])

    def home_calibrate(self) -> None:
        """HOME_CALIBRATE: the platform is on its fixture at the home pose; store the encoder offsets.

        Refused, storing nothing, when the platform is visibly elsewhere: a trusted pose (a stored calibration
        whose preload check passed) away from the home pose, or motor torques that do not balance the platform
        at the home pose with the new offsets (the preload check)."""
        self._require_bus()
        self.flush()
        refused = "HOME_CALIBRATE refused, nothing stored: "
        if self.offsets is not None and self.pose is not None and getattr(self.preload, "ok", False):
            why = off_fixture(self.robot, self.pose)
            if why is not None:
                home_tip = self._tip_of(self.machine.volume.home_pose)
                at = (home_tip[:3] - self.machine.volume.origin_m) / MM
                raise CdprError(f"{refused}{why} (pose {format_pose(self.pose)}, from the encoders and "
                                f"{self.home_file.name}); move it onto its fixture first (G1 X{at[0]:g} Y{at[1]:g} "
                                f"Z{at[2]:g} A0 B0 C0)")
        self.hold(0.5)  # at rest before reading torques, as the start-up check
        enc = self.bus.feedback.position_rad
        offsets = home_offsets(self.robot, enc)
        home = np.asarray(self.machine.volume.home_pose, dtype=float)
        tol = self.machine.tension
        chk = check_preload(self.robot, home, self.bus.feedback.torque_nm, enc[: self.n_cables] + offsets,
                            tol.preload_force_tolerance_n, tol.preload_moment_tolerance_nm)
        if not chk.ok:
            LOG.warning("HOME_CALIBRATE refused: the preload check at the home pose failed")
            raise PreloadError(f"{refused}the motor torques do not balance the platform at the home pose, so it "
                               "is not on its fixture (or a cable is slack):\n" + format_preload(chk))
        self.offsets = save_home(self.home_file, self.robot, enc)
        LOG.info("HOME_CALIBRATE: offsets %s rad stored in %s", np.round(self.offsets, 6).tolist(), self.home_file)
        self.pose = np.asarray(self.machine.volume.home_pose, dtype=float).copy()
        self.respond(f"home calibration stored in {self.home_file}")
        self._establish_pose()

    def sim_reset(self) -> None:
        """SIM_RESET (simulated bus only): forget the simulated world and the home calibration, put the platform
        back on its fixture at the home pose and calibrate there, as on a first start. Keeps the filament count."""
        reset = getattr(self.world, "reset", None)
        if reset is None:
            raise CdprError("SIM_RESET: only on the simulated bus (bus.simulated: true); a real machine is put "
                            "on its fixture by hand, then HOME_CALIBRATE")
        if self.bus is not None:
            bus, self.bus = self.bus, None
            bus.close()
        reset(self.home_file)
        self.offsets = self.pose = self.preload = None
        self.enabled = False
        self._abort.clear()
        self._restart_drives()
        LOG.info("SIM_RESET: the simulated platform is back on its fixture at the home pose")
        at = format_pose(np.round(self.pose, 9) + 0.0)  # no "-0.000" for a rounding error
        self.respond(f"simulated world reset: the platform is on its fixture at {at}, "
                     f"calibrated ({self.home_file})")

    # --- running G-code ----------------------------------------------------------------------------------

    def clear_abort(self) -> None:
        """Forget a stop request, so that motion may run again (ENABLE)."""
        self._abort.clear()
        self._stop_targets_c = None

    def require_motion(self) -> None:
        """Raise CdprError unless motion is allowed now (front-end commands such as JOG check first)."""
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
        LOG.info("command: %s", text)
        line = parse_line(text, line_no, 0, None)
        if line is None:
            return
        try:
            self.execute(line)
        except CdprError as e:
            LOG.warning("command refused: %s: %s", text, e)
            raise

    def execute(self, line) -> None:
        if line.command in _MOVE_COMMANDS:
            self.require_motion()
            self._snapshot(line.line_no, line.offset)
        try:
            self.gcode.execute(line)
        except (DriveFault, HeaterFault) as e:
            self.coordinated_stop(str(e))
            raise

    def _snapshot(self, line_no: int, offset: int) -> None:
        """G-code state before a move line, so a stop inside that move can resume it exactly."""
        g = self.gcode
        self._snapshots.append(Snapshot.take(line_no, offset, g.state, g.retraction, g.e_m))

    def flush(self) -> None:
        self.gcode.planner.flush()
        self.motion_done()

    # the start pose of `play` may differ from the host's pose by the forward model's tolerance, no more
    PLAY_START_TOL = 1e-6  # m and rad

    def play(self, block: SetpointBlock) -> None:
        """Stream a pre-sampled platform trajectory (N samples at the control period, from the host's present
        pose; E constant or the extruder hot) through the same input shaper, model, chunks and supervision as
        the planner's output, and return when the drives have run it (a block that ends at rest gets the
        shaper's tail); the planner then restarts at its last pose. Raises CdprError when motion is not
        allowed or the block does not start where the platform is."""
        self.require_motion()
        self.flush()
        step = np.abs(np.asarray(block.poses[0], dtype=float) - self.pose).max() if len(block) else 0.0
        if step > self.PLAY_START_TOL:
            raise CdprError(f"play: the trajectory starts {step:.3g} (m or rad) away from the platform's pose "
                            f"{format_pose(self.pose)}")
        try:
            self.shaper(block)  # the planner's sink: shaped as a print is (machine.cfg input_shaper)
            self._finish_stream()
        except (DriveFault, HeaterFault, StopRequested, GCodeError) as e:
            self.coordinated_stop(str(e))
            raise
        self.reset_motion()

    def motion_done(self) -> None:
        """HostHooks: after a flush every heater and fan change read with the moves is due."""
        self._finish_stream()
        self._run_deferred(math.inf)

    def begin_job(self, path: str | Path, resume: JobState | None = None) -> tuple[int, int]:
        """Make `path` the current job (its first line and byte offset: 1, 0 or where `resume` stopped)."""
        path = input_file(path)
        self.require_motion()
        self.gcode.source = str(path)
        self.planner.source = str(path)
        self._job = {"file": str(path.resolve()), "size": path.stat().st_size}
        LOG.info("job: %s (%d bytes)%s", self._job["file"], self._job["size"],
                 f", resuming at line {resume.line}" if resume is not None else "")
        if resume is not None:
            return self._prepare_resume(resume)
        # a stop before the first move resumes from the start
        self._snapshot(1, 0)
        self._last_sample = {"line_no": 1, "offset": 0, "e_m": self.gcode.e_m, "t_s": 0.0}
        return 1, 0

    def run_file(self, path: str | Path, resume: JobState | None = None) -> RunStats:
        """Print a file (from its start, or from a saved job state); raises after a coordinated stop."""
        path = Path(path)
        first_line, first_offset = self.begin_job(path, resume)
        self._abort.clear()
        self._stop_targets_c = None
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
        except (StopRequested, GCodeError, CdprError) as e:
            self.coordinated_stop(str(e))
            raise
        finally:
            self.stats.machine_time_s = self.clock.now() - t_start
        if self.job_file.exists():
            self.job_file.unlink()
        self._save_world()
        return self.stats

    @property
    def stop_reason(self) -> str | None:
        """Why a stop was requested (`request_stop`, from any thread) and not yet cleared (ENABLE); else None."""
        return self._abort_reason if self._abort.is_set() else None

    def request_stop(self, reason: str) -> None:
        """Stop a running stream (thread-safe: ESTOP from a console). On the virtual clock it stops at its
        next chunk; on the real clock the cycle loop quick-stops every axis in its next cycle, even while
        the host waits for queued motion."""
        self._abort_reason = reason
        self._abort.set()
        self._heaters_off_for_stop()  # power 0 now, not when the stream reaches its next chunk
        bus = self.bus
        if bus is not None and bus.threaded and not bus.stopped:
            bus.quick_stop_all(reason)

    # --- HostHooks: what G-code asks of the host (heaters and fan: host/heating.py) ------------------------

    def motors_off(self) -> None:
        # a CDPR cannot drop its cables: M18/M84 keep the drives holding, and say so once
        msg = "M18/M84: the winches keep holding (a cable robot cannot release its cables under load)"
        if msg not in self.stats.warnings:
            self.stats.warnings.append(msg)
        self.respond("echo:" + msg)

    def display(self, message: str) -> None:
        LOG.info("display: %s", message)
        self.display_message = message or None

    def progress(self, percent: float, remaining_s: float | None) -> None:
        self.display_progress = min(max(float(percent) / 100.0, 0.0), 1.0)

    def respond(self, message: str) -> None:
        self.respond_fn(message)

    def emergency_stop(self, reason: str) -> None:
        self.coordinated_stop(reason)

    def hotend_temperature_c(self) -> float:
        """HostHooks: the cold-extrusion rule reads the hotend as the move is queued."""
        return self.heaters["extruder"].temperature_c

    def wait_temperature(self, heater: str, minimum_c: float | None, maximum_c: float | None) -> None:
        """HostHooks (TEMPERATURE_WAIT): hold the drives until the heater is within [minimum, maximum]."""
        name = self.heater_named(heater)
        h = self.heaters[name]
        lo = -math.inf if minimum_c is None else minimum_c
        hi = math.inf if maximum_c is None else maximum_c
        self.flush()
        timeout = h.cfg.wait_timeout_s
        if not lo <= h.temperature_c <= hi and not self.hold(timeout, until=lambda: lo <= h.temperature_c <= hi):
            raise HeaterFault(f"{name}: not within [{lo:g}, {hi:g}] °C after {timeout:g} s "
                              f"(at {h.temperature_c:.1f} °C)")

    # --- host commands registered with the G-code interpreter --------------------------------------------

    def _register_host_commands(self) -> None:
        r = self.gcode.register
        r("HOME_CALIBRATE", lambda line: self.home_calibrate(),
          "Store the encoder offsets with the platform on its fixture at the home pose")
        r("SET_PRELOAD", self._cmd_set_preload,
          "Set the reference cable tension LEVEL=<N> used by the tension distribution (changes free lengths)")
        r("TENSION", lambda line: self.respond(self.tension_report()),
          "Report cable tensions from motor torques and the force and moment sums (Table 6 form)")
        self.shaping.register(self.gcode)
        if self.world is not None and hasattr(self.world, "reset"):
            r("SIM_RESET", lambda line: self.sim_reset(),
              "Simulated bus only: put the platform back on its fixture at the home pose and calibrate there "
              "(forgets sim_world.json and home.json)")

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
            except (DriveFault, StopRequested, HeaterFault):
                pass  # the stop we asked for (or a heater change read with the moves, refused in fault)
        self._deferred.clear()  # heater and fan changes of lines that will not run now
        self.enabled = False
        temps, fan = self._targets_at_stop()
        self.heaters.all_off()
        LOG.warning("coordinated stop: %s", reason)
        if self._job is not None and self._last_sample is not None:
            self._save_job(reason, temps, fan)
        self._save_world()

    def _save_job(self, reason: str, temps: dict, fan: float) -> None:
        line_no = self._last_sample["line_no"]
        snap = next((s for s in reversed(self._snapshots) if s.line <= line_no), None)
        if snap is None:
            return
        job = JobState.stopped_at(reason, self._job["file"], snap, self.pose, self._last_sample["e_m"], temps,
                                  fan)
        save_job(self.job_file, job, self.machine)
        self.respond(f"job state saved to {self.job_file} (line {snap.line}); resume with print --resume")

    def load_job(self) -> JobState:
        return load_job(self.job_file, self.machine)

    def _prepare_resume(self, job: JobState) -> tuple[int, int]:
        """Re-home, heat, travel back to the stop pose and restore the G-code state of the stopped line."""
        if Path(job.file) != Path(self._job["file"]):
            raise CdprError(f"the job state is for {job.file}, not {self._job['file']}")
        for name in ("bed", "extruder"):
            t = job.temperatures_c.get(name, 0.0)
            if t > 0:
                self.set_temperature(name, t, wait=True)
        self.heaters.fan.set(job.fan)
        g = self.gcode
        # re-home (G28: the park pose), then over the stop point at park height, then down to it
        park_tip = g.park_tip.copy()
        stop_tip = self._tip_of(job.pose)
        feed = 0.05
        self.planner.add_move(park_tip, g.e_m, feed)
        above = stop_tip.copy()
        above[2] = max(park_tip[2], stop_tip[2])
        self.planner.add_move(above, g.e_m, feed)
        self.planner.add_move(stop_tip, g.e_m, feed)
        self.flush()
        # the G-code state as it was before the stopped line, the filament where it stopped
        restore_gcode_state(job, g.state, g.retraction)
        g.e_m = job.e_before_m
        self._place(job.pose, job.e_m)  # at rest; the shaper held the E before, not a motion to blend
        # the filament motor is where it stopped: from here on E = e_stop maps to its present angle
        self.e_motor_offset = float(self._last_targets[self.n_cables]) - job.e_m * self.machine.extruder.motor_rad_per_m
        self.pa = self._new_pressure_advance()
        self._last_sample = {"line_no": job.line, "offset": job.offset, "e_m": job.e_m, "t_s": 0.0}
        self.respond(f"resuming {job.file} at line {job.line}")
        return job.line, job.offset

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
        self.heat_loop.close()  # every heater off, the loop stopped
        try:
            if self.bus is not None and not self.bus.stopped:
                self._save_world()
        finally:
            if self.bus is not None:
                self.bus.close()
            if self.world is not None:
                self.world.close()
