"""A print job from a G-code directory, run line by line by the thread that drives the host, with pause,
resume and cancel: what Klipper's virtual_sdcard, print_stats and pause_resume do, on a cable robot.

    PrintJob(host, gcode_dir: Path | None, *, check=check_file, clock=time.monotonic)
        registers SDCARD_PRINT_FILE, PAUSE, RESUME, CANCEL_PRINT, SDCARD_RESET_FILE, SET_PRINT_STATS_INFO
        .active -> bool              a file is open and not paused: the driving thread calls .step()
        .step()                      read and run one line (raises what Host.execute raises); EOF completes
        .fail(message)               a line of the file failed: print_stats error, heaters off, file closed
        .shutdown(message)           the machine stopped (emergency stop): the same, without touching it
        .print_stats() / .virtual_sdcard() / .pause_resume() -> dict    Klipper's fields, SI seconds, bytes
        .print_duration_s, .total_duration_s

The thread that runs the host's G-code (the API socket's G-code worker) interleaves `step()` with the
commands that arrive, so a query or a PAUSE is served between two lines of the file, as Klipper's reactor
yields to the G-code from its clients. Durations are wall-clock seconds, as Klipper's (`clock`):
`total_duration` counts from the start to the end of the job, pauses included; `print_duration` counts from
the first extrusion (after heating and homing), pauses left out. `filament_used` is the filament the drives
have fed since the start (net of retractions, `RunStats.filament_m`) divided by the extrusion factor (M221),
in mm, as Klipper's.

PAUSE waits for the moves of the lines already read (the current move ends where it was going), saves the
G-code state, retracts (`PAUSE_RETRACT_M`, when the hotend is hot enough to move filament), lifts the nozzle
(`PAUSE_LIFT_M`, less if the printing box ends sooner) and leaves every winch holding its cable: a cable
robot has no motors to switch off. RESUME travels back over the paused point at the lifted height, goes
down to it, recovers the retraction and restores the G-code state, then the file goes on at its next line.
CANCEL_PRINT waits for the queued moves, closes the file and turns the heaters off.
SDCARD_PRINT_FILE refuses a file that fails the pre-flight check (`host.preflight`): print_stats goes to
`error` with the check's summary and the command fails with it; nothing moves.
"""

from __future__ import annotations

import copy
import shlex
import threading
import time
from pathlib import Path

import numpy as np

from cdpr_printer.errors import CdprError, GCodeError
from cdpr_printer.gcode.parser import GCodeLine, parse_line
from cdpr_printer.host.preflight import check_file
from cdpr_printer.host.runlog import LOG
from cdpr_printer.units import MM

PAUSE_RETRACT_M = 1.0 * MM
PAUSE_RETRACT_SPEED_M_S = 35.0 * MM
PAUSE_LIFT_M = 5.0 * MM
PAUSE_TRAVEL_SPEED_M_S = 50.0 * MM  # Klipper's pause_resume recover_velocity default
PAUSE_LIFT_SPEED_M_S = 10.0 * MM

HELP = {
    "SDCARD_PRINT_FILE": "Check and print a file of the G-code directory: FILENAME=<path relative to it>",
    "PAUSE": "Pause the print after the current move: retract, lift, the winches hold the cables",
    "RESUME": "Resume a paused print from the paused pose: VELOCITY= (mm/s) for the way back",
    "CANCEL_PRINT": "Cancel the print after the queued moves, close the file, heaters off",
    "SDCARD_RESET_FILE": "Forget the loaded file and reset the print statistics (not while printing)",
    "SET_PRINT_STATS_INFO": "Set the layer information of the print: TOTAL_LAYER= CURRENT_LAYER=",
}


class PrintJob:
    """The print of one file at a time on one host; see the module docstring."""

    def __init__(self, host, gcode_dir: Path | None, *, check=check_file, clock=time.monotonic):
        self.host = host
        self.gcode_dir = None if gcode_dir is None else Path(gcode_dir).expanduser().resolve()
        self.check = check
        self.clock = clock
        self._lock = threading.Lock()
        self._file = None
        self._line_no = 0
        self._paused_state = None
        self._reset_stats()
        r = host.gcode.register
        r("SDCARD_PRINT_FILE", self._cmd_print_file, HELP["SDCARD_PRINT_FILE"])
        r("PAUSE", lambda line: self.pause(), HELP["PAUSE"])
        r("RESUME", self._cmd_resume, HELP["RESUME"])
        r("CANCEL_PRINT", lambda line: self.cancel(), HELP["CANCEL_PRINT"])
        r("SDCARD_RESET_FILE", lambda line: self.reset_file(), HELP["SDCARD_RESET_FILE"])
        r("SET_PRINT_STATS_INFO", self._cmd_set_info, HELP["SET_PRINT_STATS_INFO"])

    def _reset_stats(self) -> None:
        self.state = "standby"
        self.filename = ""
        self.message = ""
        self.info = {"total_layer": None, "current_layer": None}
        self.file_path: str | None = None
        self.file_size = 0
        self.file_position = 0
        self.is_paused = False
        self._t_start: float | None = None
        self._t_end: float | None = None
        self._pause_s = 0.0
        self._paused_at: float | None = None
        self._init_s: float | None = None  # from the start to the first extrusion, pauses left out
        self._filament0_m = 0.0
        self._filament_end_mm: float | None = None

    # --- what the objects report ----------------------------------------------------------------------

    @property
    def active(self) -> bool:
        return self._file is not None and self.state == "printing"

    @property
    def total_duration_s(self) -> float:
        if self._t_start is None:
            return 0.0
        end = self._t_end if self._t_end is not None else self.clock()
        return max(end - self._t_start, 0.0)

    def _pause_total_s(self) -> float:
        pause = self._pause_s
        if self._paused_at is not None:
            pause += (self._t_end if self._t_end is not None else self.clock()) - self._paused_at
        return pause

    @property
    def print_duration_s(self) -> float:
        """Klipper's: from the first extrusion on, pauses left out (0 before the first extrusion)."""
        if self._init_s is None:
            return 0.0
        return max(self.total_duration_s - self._pause_total_s() - self._init_s, 0.0)

    @property
    def filament_used_mm(self) -> float:
        if self._t_start is None:
            return 0.0
        if self._filament_end_mm is not None:
            return self._filament_end_mm
        factor = self.host.gcode.state.extrude_factor or 1.0
        return max(self.host.stats.filament_m - self._filament0_m, 0.0) / factor / MM

    def print_stats(self) -> dict:
        with self._lock:
            return {"filename": self.filename, "total_duration": self.total_duration_s,
                    "print_duration": self.print_duration_s, "filament_used": self.filament_used_mm,
                    "state": self.state, "message": self.message, "info": dict(self.info)}

    def virtual_sdcard(self) -> dict:
        with self._lock:
            size = self.file_size
            return {"file_path": self.file_path, "progress": self.file_position / size if size else 0.0,
                    "is_active": self.active, "file_position": self.file_position, "file_size": size}

    def pause_resume(self) -> dict:
        return {"is_paused": self.is_paused}

    # --- SDCARD_PRINT_FILE --------------------------------------------------------------------------

    def _cmd_print_file(self, line: GCodeLine) -> None:
        name = filename_param(line.text)
        if name is None:
            raise GCodeError('SDCARD_PRINT_FILE: needs FILENAME=<file> (e.g. FILENAME="part.gcode")',
                             command="SDCARD_PRINT_FILE")
        self.start(name)

    def resolve(self, name: str) -> Path:
        """The file of the G-code directory that name (relative, `/`-separated) names; CdprError if none."""
        if self.gcode_dir is None:
            raise CdprError("SDCARD_PRINT_FILE: no G-code directory (serve --gcode-dir or machine.cfg gcode_dir)")
        rel = name.lstrip("/")
        path = (self.gcode_dir / rel).resolve()
        if self.gcode_dir not in path.parents:
            raise CdprError(f"Unable to open file {name!r}: outside the G-code directory {self.gcode_dir}")
        if path.is_file():
            return path
        # Klipper also finds the file when only the case differs
        wanted = rel.lower()
        for p in self.gcode_dir.rglob("*"):
            if p.is_file() and p.relative_to(self.gcode_dir).as_posix().lower() == wanted:
                return p
        raise CdprError(f"Unable to open file {name!r} in {self.gcode_dir}")

    def start(self, name: str) -> None:
        """Check the file, then start printing it; returns once the print has started."""
        if self._file is not None:
            raise CdprError("SD busy")
        path = self.resolve(name)
        rel = path.relative_to(self.gcode_dir).as_posix()
        host = self.host
        host.require_motion()
        try:
            report = self.check(host.machine, path, host.robot)
        except CdprError as e:
            self._refuse(rel, f"pre-flight check: {e}")
            raise CdprError(f"pre-flight check: {e}") from None
        if not report.ok:
            v = report.violations[0]
            who = f" {v.cable}" if v.cable else ""
            why = (f"pre-flight check failed, nothing moved: {report.summary_line()}; first: {report.file}:"
                   f"{v.line_no}: {v.kind}{who}: {v.amount:.2f} {v.unit} {v.detail}")
            self._refuse(rel, why)
            raise CdprError(why)
        LOG.info("print %s: pre-flight check passed: %s", rel, report.summary_line())
        host.begin_job(path)
        f = open(path, "rb")
        size = path.stat().st_size
        with self._lock:
            self._reset_stats()
            self._file = f
            self._line_no = 0
            self.filename = rel
            self.file_path = str(path)
            self.file_size = size
            self._t_start = self.clock()
            self._filament0_m = host.stats.filament_m
            self.state = "printing"
        host.display_progress = None  # an M73 of this file, not of the last one
        host.respond(f"File opened:{rel} Size:{size}")
        host.respond("File selected")

    def _refuse(self, rel: str, why: str) -> None:
        with self._lock:
            self._reset_stats()
            self.filename = rel
            self.state = "error"
            self.message = why

    # --- the file, line by line ---------------------------------------------------------------------

    def step(self) -> None:
        """Run the next line of the file (the caller guards it: an error is `fail`)."""
        raw = self._file.readline()
        if not raw:
            self._complete()
            return
        self._line_no += 1
        text = raw.decode("latin-1")
        line = parse_line(text, self._line_no, self.file_position, self.file_path)
        if line is not None:
            self.host.execute(line)
        with self._lock:
            self.file_position += len(raw)
            if self._init_s is None and self.host.stats.filament_m > self._filament0_m:
                self._init_s = self.total_duration_s - self._pause_total_s()

    def _complete(self) -> None:
        host = self.host
        host.flush()
        if host.job_file.exists():
            host.job_file.unlink()  # the job finished: nothing to resume
        host._job = None
        host.respond("Done printing file")
        self._close("complete")

    def _close(self, state: str, message: str = "") -> None:
        with self._lock:
            f, self._file = self._file, None
            if f is not None:
                f.close()
            self._filament_end_mm = self.filament_used_mm
            now = self.clock()
            if self._paused_at is not None:
                self._pause_s += now - self._paused_at
                self._paused_at = None
            self._t_end = now
            self.state = state
            self.message = message
            self.is_paused = False
            self._paused_state = None
            self.file_path = None
            if state != "complete":
                self.file_position = self.file_size = 0

    def fail(self, message: str) -> None:
        """A line of the file was refused or faulted: the job ends in `error`, the heaters go off (Klipper's
        on_error_gcode TURN_OFF_HEATERS)."""
        if self._file is None:
            return
        self.host.heaters.all_off()
        self.host._job = None
        LOG.warning("print %s failed: %s", self.filename, message)
        self._close("error", message)

    def shutdown(self, message: str) -> None:
        """The machine stopped under the job (emergency stop): the job ends in `error`."""
        if self._file is not None:
            self._close("error", message)

    # --- PAUSE, RESUME, CANCEL_PRINT, SDCARD_RESET_FILE ----------------------------------------------

    def pause(self) -> None:
        host = self.host
        if self.is_paused:
            host.respond("Print already paused")
            return
        if self._file is None:
            host.respond("No print is running, nothing to pause")
            return
        host.flush()
        g = host.gcode
        saved = copy.deepcopy(g.state)
        retract = 0.0
        ext = host.heaters["extruder"]
        if ext.temperature_c >= host.machine.extruder.min_extrude_temp_c and not g.retraction.retracted:
            retract = PAUSE_RETRACT_M
        lift = self._lift_m(saved)
        self._relative_move({"E": -retract / MM} if retract else {}, PAUSE_RETRACT_SPEED_M_S)
        self._relative_move({"Z": lift / MM} if lift else {}, PAUSE_LIFT_SPEED_M_S)
        host.flush()
        with self._lock:
            self._paused_state = (saved, retract)
            self.is_paused = True
            self.state = "paused"
            self._paused_at = self.clock()
        host.respond(f"Print paused: retracted {retract / MM:g} mm, lifted {lift / MM:g} mm, the winches hold "
                     "the cables")

    def _lift_m(self, state) -> float:
        """PAUSE_LIFT_M, or as much of it as the printing box allows above the paused point."""
        vol = self.host.machine.volume
        top_m = float(np.asarray(vol.box_max_m)[2] - np.asarray(vol.origin_m)[2])
        z_m = float(state.position_mm[2]) * MM
        return float(min(PAUSE_LIFT_M, max(top_m - z_m, 0.0)))

    def _relative_move(self, params_mm: dict, speed_m_s: float) -> None:
        """A relative G1 in mm (XYZ and E) through the interpreter, whatever the modal state is."""
        if not params_mm:
            return
        st = self.host.gcode.state
        modes = (st.absolute_coord, st.absolute_extrude, st.feed_mm_s, st.unit_mm)
        st.absolute_coord = st.absolute_extrude = False
        st.unit_mm = 1.0
        try:
            params = dict(params_mm)
            params["F"] = speed_m_s / MM * 60.0
            self.host.execute(GCodeLine(self._line_no, self.file_position, "G1", params))
        finally:
            st.absolute_coord, st.absolute_extrude, st.feed_mm_s, st.unit_mm = modes

    def _absolute_move(self, position_mm, speed_m_s: float) -> None:
        """An absolute G1 of the tip to a machine position (mm, G92 offsets left out)."""
        st = self.host.gcode.state
        here = np.asarray(st.position_mm[:3], dtype=float)
        delta = np.asarray(position_mm[:3], dtype=float) - here
        self._relative_move({a: float(d) for a, d in zip("XYZ", delta, strict=True) if abs(d) > 1e-9}, speed_m_s)

    def _cmd_resume(self, line: GCodeLine) -> None:
        velocity = self.host.gcode.number(line, "VELOCITY")
        if velocity is not None and not velocity > 0:
            raise self.host.gcode.error(line, f"VELOCITY={velocity:g} must be positive (mm/s)")
        self.resume(PAUSE_TRAVEL_SPEED_M_S if velocity is None else velocity * MM)

    def resume(self, speed_m_s: float = PAUSE_TRAVEL_SPEED_M_S) -> None:
        host = self.host
        if not self.is_paused or self._paused_state is None:
            host.respond("Print is not paused, resume aborted")
            return
        host.require_motion()
        saved, retract = self._paused_state
        ext = host.heaters["extruder"]
        min_c = host.machine.extruder.min_extrude_temp_c
        if retract and ext.temperature_c < min_c:
            # the recovery of the retraction would move cold filament (a fault that stops the machine)
            raise CdprError(f"RESUME refused, nothing moved: the hotend is at {ext.temperature_c:.1f} degC, below "
                            f"the {min_c:g} degC the filament needs (M109 S<temp> first)")
        st = host.gcode.state
        above = np.array(saved.position_mm[:3], dtype=float)
        above[2] = max(above[2], float(st.position_mm[2]))
        self._absolute_move(above, speed_m_s)  # over the paused point at the lifted height
        self._absolute_move(saved.position_mm, PAUSE_LIFT_SPEED_M_S)  # down to it
        self._relative_move({"E": retract / MM} if retract else {}, PAUSE_RETRACT_SPEED_M_S)
        for name in ("absolute_coord", "absolute_extrude", "unit_mm", "feed_mm_s", "speed_factor",
                     "extrude_factor"):
            setattr(st, name, getattr(saved, name))
        host.flush()
        with self._lock:
            self._paused_state = None
            self.is_paused = False
            if self._paused_at is not None:
                self._pause_s += self.clock() - self._paused_at
                self._paused_at = None
            self.state = "printing"
        host.respond("Print resumed")

    def cancel(self) -> None:
        host = self.host
        if self._file is None:
            host.respond("No print is running, nothing to cancel")
            return
        host.flush()
        host.heaters.all_off()
        host._job = None
        if host.job_file.exists():
            host.job_file.unlink()
        self._close("cancelled")
        host.respond("Print cancelled")

    def reset_file(self) -> None:
        if self._file is not None:
            raise CdprError("SDCARD_RESET_FILE: SD busy (a print is running; CANCEL_PRINT first)")
        with self._lock:
            self._reset_stats()

    def _cmd_set_info(self, line: GCodeLine) -> None:
        info = dict(self.info)
        for key, field in (("TOTAL_LAYER", "total_layer"), ("CURRENT_LAYER", "current_layer")):
            value = self.host.gcode.number(line, key)
            if value is not None:
                if value < 0 or value != int(value):
                    raise self.host.gcode.error(line, f"{key}={value:g} must be a whole number ≥ 0")
                info[field] = int(value)
        if info["total_layer"] is None:
            info["current_layer"] = None
        elif info["current_layer"] is not None:
            info["current_layer"] = min(info["current_layer"], info["total_layer"])
        with self._lock:
            self.info = info


def filename_param(text: str) -> str | None:
    """FILENAME= of an SDCARD_PRINT_FILE argument, read shell-style: Moonraker double-quotes it and escapes
    `"` as `\\"`."""
    try:
        words = shlex.split(text, posix=True)
    except ValueError:
        return None
    for w in words:
        key, sep, value = w.partition("=")
        if sep and key.upper() == "FILENAME" and value:
            return value
    return None
