"""The cables' preload, as part of `Host`: the check at rest, its reference level, the tension report.

    Preloading   a mixin on the Host's robot, bus, pose, offsets, machine, gcode and streaming state
        .check_preload()               the Table 6 check of the motor torques at the present pose: PreloadError
                                       (motion disabled) if the cables do not balance the platform
        .set_preload(level_n)          SET_PRELOAD: a new reference tension, checked at the present pose (the
                                       inverse model's limits and model/preload.py's equilibrium) before the
                                       winches move, in one second, to the free lengths it gives
        .tension_report() -> str       TENSION: the tensions from the motor torques, in Table 6's form
"""

from __future__ import annotations

import logging

import numpy as np

from cdpr_printer.errors import GCodeError
from cdpr_printer.host.homing import PreloadError
from cdpr_printer.host.runlog import LOG
from cdpr_printer.model.preload import check_preload, format_preload
from cdpr_printer.model.robot import format_pose


class Preloading:
    """The preload part of `Host` (see the module docstring)."""

    def _preload_now(self):
        fb = self.bus.feedback
        angles = fb.position_rad[: self.n_cables] + self.offsets
        tol = self.machine.tension
        return check_preload(self.robot, self.pose, fb.torque_nm, angles, tol.preload_force_tolerance_n,
                             tol.preload_moment_tolerance_nm)

    def check_preload(self) -> None:
        chk = self._preload_now()
        self.preload = chk
        LOG.log(logging.INFO if chk.ok else logging.WARNING, "preload check %s:\n%s",
                "passed" if chk.ok else "FAILED", format_preload(chk))
        if not chk.ok:
            self.enabled = False
            raise PreloadError("preload check failed, motion is disabled:\n"
                               + format_preload(chk))

    def _cmd_set_preload(self, line) -> None:
        value = self.gcode.number(line, "LEVEL")
        if value is None:
            raise GCodeError("SET_PRELOAD: needs LEVEL=<tension in N>", line.line_no, self.gcode.source)
        lo, hi = self.robot.t_min_n + self.robot.margin_n, self.robot.t_max_n - self.robot.margin_n
        if not lo <= value <= hi:
            raise GCodeError(f"SET_PRELOAD: LEVEL={value:g} N is outside [{lo:g}, {hi:g}] N (tension limits "
                             "less the margin)", line.line_no, self.gcode.source)
        self.set_preload(value, line.line_no)

    def _preload_refusal(self, inv) -> str | None:
        """Why the model's answer at a new reference tension cannot be streamed here, or None: a limit of the
        inverse model (tension, clamp, capacity, torque) or the equilibrium check of model/preload.py on the
        torques it predicts."""
        if not inv.feasible[0]:
            return str(inv.reason[0])
        tol = self.machine.tension
        chk = check_preload(self.robot, self.pose, inv.torque_nm[0], inv.motor_angle_rad[0],
                            tol.preload_force_tolerance_n, tol.preload_moment_tolerance_nm)
        return None if chk.ok else "; ".join(chk.problems)

    def set_preload(self, level_n: float, line_no: int | None = None) -> None:
        """Change the reference tension and move the winches so the free lengths match at this pose. The new
        tensions are checked at this pose first; a level that is not feasible is refused and nothing moves."""
        self.require_motion()
        self.flush()
        load_before = self.robot.inverse(self.pose)
        old_level = self.robot.t_ref_n
        self.robot.t_ref_n = float(level_n)
        inv = self.robot.inverse(self.pose)
        why = self._preload_refusal(inv)
        if why is not None:
            self.robot.t_ref_n = old_level
            raise GCodeError(f"SET_PRELOAD: LEVEL={level_n:g} N is not feasible at the present pose "
                             f"{format_pose(self.pose)}: {why}", line_no, self.gcode.source)
        target = self._last_targets.copy()
        target[: self.n_cables] = inv.motor_angle_rad[0] - self.offsets
        steps = max(2, int(round(1.0 / self.period_s)))  # one second, smooth
        s = 0.5 - 0.5 * np.cos(np.linspace(0, np.pi, steps))[:, None]
        path = self._last_targets[None, :] + s * (target - self._last_targets)[None, :]
        torque_before = load_before.torque_nm[0]
        self._world_load(torque_before + s * (inv.torque_nm[0] - torque_before))
        self.bus.stream(path)
        self._last_targets = target
        self.respond(f"preload reference {level_n:g} N: tensions {np.round(inv.tension_n[0], 2).tolist()} N")

    def tension_report(self) -> str:
        self._require_bus()
        return format_preload(self._preload_now())
