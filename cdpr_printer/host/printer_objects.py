"""The host's state as Klipper's printer objects (names, fields, types and units of Klipper's `get_status`), for
the API socket and through it Moonraker, Mainsail and Fluidd; plus `cable_robot`, which no other host has.

    PrinterObjects(host, job: PrintJob, webhooks: Callable[[], dict], *, config_file=None, busy=lambda: False)
        .names() -> [str]                      what objects/list reports
        .status(name) -> dict                  every field of one object ({} for an unknown name)
        .query(request: {name: None | [field]}) -> {name: {field: value}}   unknown fields come back None

Klipper's units at this edge: positions are 4-lists [X, Y, Z, E] in G-code mm (`toolhead.position`: the
commanded machine position without G92 offsets; `gcode_move.gcode_position`: with them), speeds mm/s,
accelerations mm/s², temperatures °C, durations s, heater power and fan speed 0..1. Every value is built from
the host's real state (Host, its heaters, gcode state and planner limits, `PrintJob`); a value that would be
NaN or infinite is sent as null, since a browser's JSON.parse rejects them.

`cable_robot`: `pose` (the platform pose streamed last: x, y, z in mm, a, b, c in degrees), `cables` (per
cable: name, length_mm, free_length_mm, tension_n, winch_angle_deg, layer, drive: the CiA-402 state),
`tension_margin_n` (the smallest distance of a tension from its limits, N), `tension_min_n`/`tension_max_n`,
`enabled` and `stopped` (the stop reason or null), from the machine model at that pose (`CableRobot.inverse`).

`input_shaper` (host/input_shaping.py): Klipper's per-axis names, for all six axes a in x y z a b c:
`shaper_type_<a>` (none, zv, mzv, ei: one type for every axis here), `shaper_freq_<a>` (Hz) and
`damping_ratio_<a>`, as Klipper's SET_INPUT_SHAPER reports them (Klipper's `InputShaperParams.get_status`;
Klipper formats them as text, here they are numbers). While they follow the platform's modes they are the
mode the shaper uses at the pose streamed last (null before the pose is known). Ours: `shaper_type`,
`follow_freq`, `follow_damping` (FOLLOW=1), `delay` (s: every axis's common delay, the largest centroid, plus the
rounding limit's look-ahead) and `max_rounding` (µm, the rounding limit, or null).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from cdpr_printer.bus.cia402 import state_from_statusword
from cdpr_printer.gcode.position import tip_from_gcode
from cdpr_printer.motion.input_shaper import AXES
from cdpr_printer.motion.trajectory import platform_to_tip
from cdpr_printer.units import DEG, MM, UM

# Klipper's names for our two heaters
HEATER_NAMES = {"extruder": "extruder", "heater_bed": "bed"}
# Fluidd treats `winch` (Klipper's own cable-winch kinematics) as a round bed; Mainsail shows the toolhead
KINEMATICS = "winch"


def _finite(v):
    """A float for JSON: NaN and infinities become None."""
    v = float(v)
    return v if math.isfinite(v) else None


def _list(a) -> list:
    return [_finite(x) for x in np.asarray(a, dtype=float).ravel()]


def _mem_available_kb() -> int | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


class PrinterObjects:
    """See the module docstring."""

    def __init__(self, host, job, webhooks: Callable[[], dict], *, config_file: str | None = None,
                 busy: Callable[[], bool] = lambda: False):
        self.host = host
        self.job = job
        self.webhooks = webhooks
        self.config_file = config_file
        self.busy = busy
        self._busy_since: float | None = None
        self._live: tuple | None = None  # (wall time, live position (4,), velocity, e velocity)
        self._inverse_cache: tuple | None = None
        self._builders: dict[str, Callable[[], dict]] = {
            "webhooks": self.webhooks, "configfile": self._configfile, "print_stats": job.print_stats,
            "virtual_sdcard": job.virtual_sdcard, "pause_resume": job.pause_resume,
            "display_status": self._display_status, "idle_timeout": self._idle_timeout,
            "toolhead": self._toolhead, "gcode_move": self._gcode_move, "motion_report": self._motion_report,
            "extruder": lambda: self._heater("extruder"), "heater_bed": lambda: self._heater("heater_bed"),
            "heaters": self._heaters, "fan": self._fan, "gcode": self._gcode, "system_stats": self._system_stats,
            "cable_robot": self._cable_robot, "input_shaper": self._input_shaper,
        }

    def names(self) -> list[str]:
        return list(self._builders)

    def status(self, name: str) -> dict:
        build = self._builders.get(name)
        return {} if build is None else build()

    def query(self, request: dict) -> dict:
        out = {}
        for name, fields in request.items():
            full = self.status(name)
            out[name] = full if fields is None else {f: full.get(f) for f in fields}
        return out

    # --- print state --------------------------------------------------------------------------------

    def _display_status(self) -> dict:
        progress = self.host.display_progress
        if progress is None:
            progress = self.job.virtual_sdcard()["progress"]
        return {"progress": progress, "message": self.host.display_message}

    def _idle_timeout(self) -> dict:
        # a cable robot cannot release its motors, so there is no idle timeout: `Printing` while G-code runs
        # (or a print is active), `Ready` otherwise
        printing = self.busy() or self.job.active
        now = time.monotonic()
        if printing and self._busy_since is None:
            self._busy_since = now
        elif not printing:
            self._busy_since = None
        return {"state": "Printing" if printing else "Ready",
                "printing_time": 0.0 if self._busy_since is None else now - self._busy_since, "idle_timeout": 0.0}

    # --- motion -------------------------------------------------------------------------------------

    def _box_mm(self):
        vol = self.host.machine.volume
        origin = np.asarray(vol.origin_m, dtype=float)
        return (np.asarray(vol.box_min_m) - origin) / MM, (np.asarray(vol.box_max_m) - origin) / MM

    def _toolhead(self) -> dict:
        host = self.host
        st = host.gcode.state
        lim = host.planner.limits()
        lo, hi = self._box_mm()
        return {
            "homed_axes": "xyz" if host.pose is not None and host.enabled else "",
            "position": _list(st.position_mm),
            "axis_minimum": _list([*lo, 0.0]), "axis_maximum": _list([*hi, 0.0]),
            "extruder": "extruder",
            "max_velocity": _finite(lim["velocity_m_s"] / MM), "max_accel": _finite(lim["accel_m_s2"] / MM),
            "square_corner_velocity": _finite(lim["square_corner_velocity_m_s"] / MM),
            "minimum_cruise_ratio": 0.0,
            "print_time": _finite(host.clock.now()), "estimated_print_time": _finite(host.clock.now()),
            "stalls": 0,
        }

    def _gcode_move(self) -> dict:
        st = self.host.gcode.state
        return {
            "gcode_position": _list(np.asarray(st.position_mm) - np.asarray(st.offset_mm)),
            "position": _list(st.position_mm), "homing_origin": _list(self.host.homing_origin_mm),
            "speed": _finite(st.feed_mm_s), "speed_factor": _finite(st.speed_factor),
            "extrude_factor": _finite(st.extrude_factor), "absolute_coordinates": bool(st.absolute_coord),
            "absolute_extrude": bool(st.absolute_extrude),
        }

    def _live_position(self) -> np.ndarray:
        """The nozzle tip of the pose streamed last, in G-code machine mm, and E (mm fed)."""
        host = self.host
        if host.pose is None:
            st = host.gcode.state
            tip = tip_from_gcode(host.machine.volume.origin_m, st.position_mm, st.orientation_deg)
        else:
            tip = platform_to_tip(np.asarray(host.pose, dtype=float)[None, :], host.machine.platform.tool_offset_m)[0]
        xyz = (tip[:3] - np.asarray(host.machine.volume.origin_m)) / MM
        sample = host._last_sample
        e_m = sample["e_m"] if sample else host.gcode.e_m
        return np.array([*xyz, e_m / MM])

    def _motion_report(self) -> dict:
        pos = self._live_position()
        now = time.monotonic()
        v = ve = 0.0
        if self._live is not None:
            t0, p0, v0, ve0 = self._live
            dt = now - t0
            if dt > 1e-3:
                v = float(np.linalg.norm(pos[:3] - p0[:3]) / dt)
                ve = float((pos[3] - p0[3]) / dt)
            else:
                v, ve = v0, ve0
        self._live = (now, pos, v, ve)
        return {"live_position": _list(pos), "live_velocity": _finite(v), "live_extruder_velocity": _finite(ve),
                "steppers": [a.axis for a in self.host.machine.bus.axes], "trapq": ["toolhead", "extruder"]}

    # --- heaters and fan ----------------------------------------------------------------------------

    def _heater(self, klipper_name: str) -> dict:
        h = self.host.heaters[HEATER_NAMES[klipper_name]]
        out = {"temperature": round(float(h.temperature_c), 2), "target": float(h.target_c),
               "power": float(h.power)}
        if klipper_name == "extruder":
            ext = self.host.machine.extruder
            out.update({"can_extrude": bool(h.temperature_c >= ext.min_extrude_temp_c),
                        "pressure_advance": float(ext.pressure_advance_s),
                        "smooth_time": float(ext.pressure_advance_smooth_s), "motion_queue": None})
        return out

    def _heaters(self) -> dict:
        names = list(HEATER_NAMES)
        return {"available_heaters": names, "available_sensors": names, "available_monitors": []}

    def _fan(self) -> dict:
        return {"speed": float(self.host.heaters.fan.speed), "rpm": None}

    # --- configuration and commands -----------------------------------------------------------------

    def _configfile(self) -> dict:
        m = self.host.machine
        ext = m.extruder
        heaters = {"extruder": m.heaters["extruder"], "heater_bed": m.heaters["bed"]}
        lo, hi = self._box_mm()
        settings = {
            "printer": {"kinematics": KINEMATICS, "max_velocity": m.motion.max_velocity_m_s / MM,
                        "max_accel": m.motion.max_accel_m_s2 / MM,
                        "square_corner_velocity": m.motion.square_corner_velocity_m_s / MM,
                        "minimum_cruise_ratio": 0.0},
            "extruder": {"min_extrude_temp": ext.min_extrude_temp_c,
                         "filament_diameter": ext.filament_diameter_m / MM,
                         "max_extrude_only_velocity": ext.max_velocity_m_s / MM,
                         "pressure_advance": ext.pressure_advance_s,
                         "min_temp": heaters["extruder"].min_temp_c, "max_temp": heaters["extruder"].max_temp_c},
            "heater_bed": {"min_temp": heaters["heater_bed"].min_temp_c,
                           "max_temp": heaters["heater_bed"].max_temp_c},
            "virtual_sdcard": {"path": str(self.job.gcode_dir) if self.job.gcode_dir else ""},
            "pause_resume": {}, "display_status": {},
        }
        shaper = m.input_shaper  # machine.cfg's start-up values, under Klipper's option names
        settings["input_shaper"] = {"shaper_type": shaper.kind}
        for i, axis in enumerate(AXES):
            settings["input_shaper"][f"shaper_freq_{axis}"] = "follow" if shaper.freq_hz is None else \
                float(shaper.freq_hz[i])
            settings["input_shaper"][f"damping_ratio_{axis}"] = "follow" if shaper.damping is None else \
                float(shaper.damping[i])
        settings["input_shaper"]["compensate"] = shaper.compensate
        settings["input_shaper"]["max_rounding"] = "none" if shaper.max_rounding_m is None else \
            shaper.max_rounding_m / UM
        for i, axis in enumerate("xyz"):
            settings[f"stepper_{axis}"] = {"position_min": float(lo[i]), "position_max": float(hi[i])}
        for macro in ("pause", "resume", "cancel_print"):
            # built-in commands that do what Klipper's usual macros of these names do
            settings[f"gcode_macro {macro}"] = {"description": "built into cdpr-printer"}
        config = {name: {k: _raw(v) for k, v in opts.items()} for name, opts in settings.items()}
        return {"config": config, "settings": settings, "warnings": [], "save_config_pending": False,
                "save_config_pending_items": {}, "config_file": self.config_file}

    def _gcode(self) -> dict:
        return {"commands": {name: {"help": c.help} for name, c in self.host.gcode.commands.items()}}

    def _system_stats(self) -> dict:
        return {"sysload": round(os.getloadavg()[0], 2), "cputime": time.process_time(),
                "memavail": _mem_available_kb()}

    # --- the cable robot ----------------------------------------------------------------------------

    def _inverse(self):
        host = self.host
        pose = host.pose
        if pose is None:
            return None
        cached = self._inverse_cache
        if cached is not None and cached[0] is pose:
            return cached[1]
        inv = host.robot.inverse(np.asarray(pose, dtype=float))
        self._inverse_cache = (pose, inv)
        return inv

    def _cable_robot(self) -> dict:
        host = self.host
        inv = self._inverse()
        bus = host.bus
        states = []
        if bus is not None:
            for sw in bus.feedback.statusword[: host.n_cables]:
                s = state_from_statusword(int(sw))
                states.append(s.value if s is not None else f"statusword 0x{int(sw):04X}")
        cables = []
        for i, c in enumerate(host.machine.cables):
            entry = {"name": c.name, "drive": states[i] if i < len(states) else None}
            if inv is not None:
                entry.update({"length_mm": _finite(inv.length_m[0, i] / MM),
                              "free_length_mm": _finite(inv.free_length_m[0, i] / MM),
                              "tension_n": _finite(inv.tension_n[0, i]),
                              "winch_angle_deg": _finite(inv.motor_angle_rad[0, i] / DEG),
                              "layer": int(inv.layer[0, i])})
            cables.append(entry)
        pose = None
        if host.pose is not None:
            p = np.asarray(host.pose, dtype=float)
            pose = {"x": _finite(p[0] / MM), "y": _finite(p[1] / MM), "z": _finite(p[2] / MM),
                    "a": _finite(p[3] / DEG), "b": _finite(p[4] / DEG), "c": _finite(p[5] / DEG)}
        stopped = None if bus is None or not bus.stopped else str(bus.fault)
        return {"pose": pose, "cables": cables,
                "tension_margin_n": None if inv is None else _finite(inv.margin_n[0]),
                "tension_min_n": None if inv is None else _finite(inv.tension_n[0].min()),
                "tension_max_n": None if inv is None else _finite(inv.tension_n[0].max()),
                "enabled": bool(host.enabled), "stopped": stopped}


    # --- the input shaper ---------------------------------------------------------------------------

    def _input_shaper(self) -> dict:
        host = self.host
        st = host.shaping.settings
        freq, damping = list(st.freq_hz), list(st.damping)
        if st.kind != "none" and (st.follow_freq or st.follow_damping):
            at = self._shaper_modes()
            if st.follow_freq:
                freq = at[0]
            if st.follow_damping:
                damping = at[1]
        out = {}
        for i, a in enumerate(AXES):
            out[f"shaper_type_{a}"] = st.kind
            out[f"shaper_freq_{a}"] = None if freq is None else _finite(freq[i])
            out[f"damping_ratio_{a}"] = None if damping is None else _finite(damping[i])
        out.update({"shaper_type": st.kind, "follow_freq": bool(st.follow_freq),
                    "follow_damping": bool(st.follow_damping), "compensate": bool(st.compensate),
                    "delay": _finite(host.shaper.delay_s),
                    "max_rounding": None if st.max_rounding_m is None else _finite(st.max_rounding_m / UM)})
        return out

    def _shaper_modes(self) -> tuple:
        """(freq_hz (6,), damping (6,)) the following shaper uses at the pose streamed last, or (None, None)."""
        host = self.host
        if host.pose is None or host.shaper.modes is None:
            return None, None
        f, z = host.shaper.modes_at(np.asarray(host.pose, dtype=float)[None, :])
        return f[0], z[0]


def _raw(value) -> str:
    """An option as configfile.config shows it: the text a person would write."""
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


def klipper_path_dirs(root: Path) -> bool:
    """Whether root has the `config` and `docs` directories Moonraker registers from `klipper_path`."""
    return (root / "config").is_dir() and (root / "docs").is_dir()
