"""Commands of `console` and `serve` on top of the `Host`: STATUS, JOG, ENABLE, DISABLE, ESTOP, QUIT, M115.

Each is registered with the G-code interpreter (`host.gcode.register`) with a one-line help text, so HELP
lists them with the G-code commands and both front ends run them the same way (`host.session` guards
them). `check_jog` refuses a jog before anything moves, with the printing box of `gcode.box` and the
feasibility check of `CableRobot.require_feasible`; `enable` restarts quick-stopped drives.
docs/console.md documents every command with the help texts below.
"""

from __future__ import annotations

import math

import numpy as np

from cdpr_printer import __version__
from cdpr_printer.bus.cia402 import state_from_statusword
from cdpr_printer.errors import CdprError, GCodeError, GCodeErrorKind, WorkspaceError
from cdpr_printer.gcode.box import PrintingBox
from cdpr_printer.gcode.parser import GCodeLine
from cdpr_printer.gcode.position import tip_from_gcode
from cdpr_printer.host.host import Host
from cdpr_printer.model.robot import format_pose
from cdpr_printer.motion.trajectory import tip_to_platform
from cdpr_printer.units import DEG, MM

JOG_FEED_MM_MIN = 600.0
JOG_CHECK_SPACING_M = 0.001
JOG_CHECK_SPACING_RAD = 0.5 * DEG

HELP = {
    "STATUS": "Report the pose, per cable length, free length, tension, winch angle and layer, "
              "the drive states and the temperatures",
    "JOG": "Move the nozzle tip relative to where it is: X= Y= Z= (mm), A= B= C= (deg), F= (mm/min); "
           "refused if the path leaves the workspace",
    "ENABLE": "Allow motion again: restart stopped drives, re-read the pose from the encoders, re-check the preload",
    "DISABLE": "Refuse motion until ENABLE (the drives keep holding the cables)",
    "ESTOP": "Emergency stop (as M112): all drives quick-stop holding their cables, heaters off",
    "QUIT": "Leave the console (waits for the queued commands; ESTOP stops them)",
    "M115": "Report the firmware name and capabilities",
}

RECOVERY = ("every drive quick-stopped holding its cable, heaters are off, motion is refused. "
            "To recover: check the machine, then ENABLE (restarts the drives, re-reads the pose from the "
            "encoders and re-checks the preload), then G28 or JOG")


def recovery(reason: str) -> str:
    """What a stop did and how to recover, named by its reason (ESTOP, M112, M410, a fault)."""
    return f"stopped ({reason}): {RECOVERY}"

FIRMWARE = (f"FIRMWARE_NAME:cdpr-printer {__version__} (Klipper-like CDPR host) "
            "SOURCE_CODE_URL:https://example.invalid/cdpr-printer PROTOCOL_VERSION:1.0 "
            "MACHINE_TYPE:cable-robot EXTRUDER_COUNT:1")
CAPABILITIES = {"EEPROM": 0, "AUTOREPORT_TEMP": 0, "AUTOREPORT_POS": 0, "PROGRESS": 0, "PRINT_JOB": 0,
                "AUTOLEVEL": 0, "Z_PROBE": 0, "SOFTWARE_POWER": 0, "TOGGLE_LIGHTS": 0, "SDCARD": 0,
                "EMERGENCY_PARSER": 1, "HOST_ACTION_COMMANDS": 0, "BUSY_PROTOCOL": 1, "ARCS": 1,
                "EXTENDED_M20": 0, "THERMAL_PROTECTION": 1}


class QuitRequested(Exception):
    """QUIT was given: the front end leaves after the queued commands."""


def register(host: Host) -> None:
    """Add the commands of this module to the host's G-code registry (once per host)."""
    r = host.gcode.register
    r("STATUS", lambda line: host.respond(status_text(host)), HELP["STATUS"])
    r("JOG", lambda line: jog(host, line), HELP["JOG"])
    r("ENABLE", lambda line: enable(host), HELP["ENABLE"])
    r("DISABLE", lambda line: disable(host), HELP["DISABLE"])
    r("ESTOP", lambda line: emergency_stop(host, "ESTOP"), HELP["ESTOP"])
    r("QUIT", _quit, HELP["QUIT"])
    r("M115", lambda line: host.respond(firmware_text()), HELP["M115"])


def _quit(line) -> None:
    raise QuitRequested()


def firmware_text() -> str:
    """The M115 answer: the firmware line and one `Cap:` line per capability (Marlin form)."""
    return "\n".join([FIRMWARE] + [f"Cap:{k}:{v}" for k, v in CAPABILITIES.items()])


# --- STATUS ------------------------------------------------------------------------------------------


def status_text(host: Host) -> str:
    """STATUS: what a person at the machine wants to see, one fact per line, mm / deg / N / °C."""
    st = host.status()
    lines = []
    if st["stopped"]:
        lines.append(f"state: STOPPED ({st['stopped']}); ENABLE to recover")
    elif not st["enabled"]:
        lines.append("state: motion disabled; ENABLE to allow motion")
    else:
        lines.append("state: ready")
    if st["pose"] is None:
        lines.append("pose: unknown (no home calibration: HOME_CALIBRATE with the platform on its fixture)")
    else:
        lines.append(f"pose: {_pose_text(st['pose'])} (platform, mm and deg)")
    g = host.gcode.state
    pos = (g.position_mm - g.offset_mm) / g.unit_mm
    pos = np.round(pos, 9) + 0.0
    o = np.round(g.orientation_deg, 9) + 0.0
    lines.append(f"gcode: X:{pos[0]:.3f} Y:{pos[1]:.3f} Z:{pos[2]:.3f} E:{pos[3]:.4f} "
                 f"A:{o[0]:.3f} B:{o[1]:.3f} C:{o[2]:.3f}")
    lines.append(f"filament: {host.gcode.e_m / MM:.4f} mm fed in total (retraction included)")
    if "cables" in st:
        lines.append(f"{'cable':8}{'length mm':>12}{'free mm':>12}{'tension N':>11}{'winch deg':>12}{'layer':>7}")
        for c in st["cables"]:
            lines.append(f"{c['name']:8}{c['length_m'] / MM:12.3f}{c['free_length_m'] / MM:12.3f}"
                         f"{c['tension_n']:11.2f}{math.degrees(c['winch_angle_rad']):12.2f}{c['layer']:7d}")
    if "drives" in st:
        axes = [a.axis for a in host.machine.bus.axes]
        states = [_state_name(sw) for sw in st["drives"]]
        if len(set(states)) == 1:
            lines.append(f"drives: all {len(states)} {states[0]}")
        else:
            lines.append("drives: " + ", ".join(f"{a} {s}" for a, s in zip(axes, states, strict=True)))
    else:
        lines.append("drives: not started")
    lines.append(f"temperatures: {host.heaters.report()} fan {100 * host.heaters.fan.speed:.0f} %")
    return "\n".join(lines)


def _pose_text(pose) -> str:
    return format_pose(np.round(np.asarray(pose, dtype=float), 9) + 0.0)  # no "-0.000" for a rounding error


def _state_name(statusword: int) -> str:
    state = state_from_statusword(int(statusword))
    return state.value if state is not None else f"statusword 0x{int(statusword):04X}"


# --- JOG ---------------------------------------------------------------------------------------------


def _jog_error(message: str) -> GCodeError:
    return GCodeError(f"JOG: {message}", command="JOG", kind=GCodeErrorKind.BAD_PARAMETER)


def jog_deltas(line: GCodeLine) -> tuple[np.ndarray, float | None]:
    """JOG's parameters: (6,) tip displacement in mm and deg, and F in mm/min (None if not given)."""
    delta = np.zeros(6)
    feed = None
    for key, value in line.params.items():
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise _jog_error(f"{key}={value!r} is not a number") from None
        if not math.isfinite(number):
            raise _jog_error(f"{key}={value!r} is not a finite number")
        if key == "F":
            if not number > 0:
                raise _jog_error(f"F={value} must be positive (mm/min)")
            feed = number
        elif len(key) == 1 and key in "XYZABC":
            delta["XYZABC".index(key)] = number
        else:
            raise _jog_error(f"unknown parameter {key}; takes X Y Z (mm), A B C (deg), F (mm/min)")
    if not delta.any():
        raise _jog_error("nothing to move; give X=, Y=, Z= (mm) or A=, B=, C= (deg), e.g. JOG X=+10")
    return delta, feed


def check_jog(host: Host, delta: np.ndarray) -> np.ndarray:
    """Check the straight tip path of a jog (delta (6,) mm/deg) before anything moves.

    Returns the platform poses checked (N, 6); raises WorkspaceError naming the first pose that is outside
    the printing box or the feasible workspace, how far along the path it lies and the limiting cable.
    """
    vol = host.machine.volume
    st = host.gcode.state
    # JOG moves relative to where the queued G-code leaves the nozzle tip
    start = tip_from_gcode(vol.origin_m, st.position_mm, st.orientation_deg)
    step = np.concatenate([delta[:3] * MM, delta[3:] * DEG])
    end = start + step
    what = "JOG " + " ".join(f"{a}={v:+g}" for a, v in zip("XYZABC", delta, strict=True) if v)
    box = PrintingBox(vol)
    outside = box.outside_axes(end[:3])
    if outside:
        raise WorkspaceError(f"{what} refused, nothing moved: the tip would leave the printing box on "
                             f"{outside} (box in G-code mm: {box.describe_mm(decimals=1)})", pose=tip_to_platform(
                             end[None], host.machine.platform.tool_offset_m)[0])
    n = 1 + max(1, math.ceil(max(np.linalg.norm(step[:3]) / JOG_CHECK_SPACING_M,
                                 np.abs(step[3:]).max() / JOG_CHECK_SPACING_RAD)))
    frac = np.linspace(0.0, 1.0, n)
    tips = start[None, :] + frac[:, None] * step[None, :]
    poses = tip_to_platform(tips, host.machine.platform.tool_offset_m)
    try:
        host.robot.require_feasible(poses, what="pose")
    except WorkspaceError as e:
        raise WorkspaceError(f"{what} refused, nothing moved: at {100 * frac[e.index]:.0f} % of the way the {e}",
                             pose=e.pose, cables=e.cables, index=e.index) from None
    return poses


def jog(host: Host, line: GCodeLine) -> None:
    """JOG: check the path, then run it as a relative G1 through the interpreter and planner, and wait."""
    delta, feed = jog_deltas(line)
    host.require_motion()
    check_jog(host, delta)
    g = host.gcode
    st = g.state
    unit = st.unit_mm
    params = {a: float(v / unit if i < 3 else v) for i, (a, v) in enumerate(zip("XYZABC", delta, strict=True)) if v}
    params["F"] = (feed if feed is not None else JOG_FEED_MM_MIN) / unit
    absolute, feed_before = st.absolute_coord, st.feed_mm_s
    st.absolute_coord = False
    try:
        host.execute(GCodeLine(line.line_no, line.offset, "G1", params))
    finally:
        st.absolute_coord = absolute
        st.feed_mm_s = feed_before
    host.flush()


# --- ENABLE, DISABLE, ESTOP ---------------------------------------------------------------------------


def enable(host: Host) -> None:
    """ENABLE: restart stopped drives (NMT reset, fault reset, enable), re-read the pose, re-check the preload.

    On a stopped bus the DriveBus is closed and `Host.start` opens a new one: a quick-stopped DriveBus
    refuses every further target by design.
    """
    host.clear_abort()
    if host.bus is not None and host.bus.stopped:
        host.reenable()
    elif host.bus is None:
        host.start()
    else:
        host.flush()
        host.reset_motion()
        if host.offsets is None:
            raise CdprError("ENABLE: no home calibration: put the platform on its fixture and run HOME_CALIBRATE")
        host.establish_pose()
    host.reset_motion()
    if host.enabled:
        host.respond(f"motion enabled at {_pose_text(host.pose)}; preload OK")


def disable(host: Host) -> None:
    """DISABLE: finish the queued moves, then refuse motion until ENABLE."""
    if host.bus is not None and not host.bus.stopped:
        host.flush()
    host.enabled = False
    host.respond("motion disabled (the drives keep holding the cables); ENABLE to allow motion")


def emergency_stop(host: Host, reason: str) -> None:
    """ESTOP / M112 on the thread that runs the host: the coordinated stop, then how to recover."""
    host.coordinated_stop(reason)
    if host.bus is not None and host.pose is not None:
        host.reset_motion()  # the G-code position is where the platform stopped, not where the lines led
    host.respond(recovery(reason))
