"""The pre-flight check of issue 4: a whole G-code file planned and verified offline before anything moves.

The file is planned by the real `Planner` (so its speeds are the ones the printer would run, slowed by the
winch limits) but with a machine model that never rejects a pose (`CableRobotLimits` with
reject_infeasible=False, the winch rates exact at every pose): the planner then plans to the end instead of
stopping at the first infeasible pose, and `Checker`, the planner's sink, verifies the sampled
`SetpointBlock`s as they are released, block by block in constant memory:

- box: the nozzle tip of every sample inside the printing box (mm past the face);
- tension / unwound / capacity / torque: the machine model at the sampled poses, with the configured
  tension margin (margin shortfall in N, mm of cable past the clamp or past the capacity, N·m over the
  motor torque), through `evaluate_poses`, which is `CableRobot.check_poses` with the amounts kept;
- winch_speed: the winch rates at the sampled velocities against the motor speed (rpm over the limit;
  the planner should have slowed these, so one here is a planner bug);
- interference: the lower cables (frame pulley below the platform) as straight segments from the
  pulley tangent point A_i to the anchor B_i against the part printed so far (`interference.HeightMap`,
  raised by the extrusion samples): the depth in mm of the deepest point and where it is.
The model and interference checks use samples at most `spacing_m` of travel apart and the first sample of
every G-code line (so every layer change); the box check uses every sample. Targets outside the box, which
the interpreter rejects, are reported as box violations and planned anyway, so the check goes on.
Consecutive violations of one kind, cable and line are one `Violation` with the worst amount.

What `print` refuses at a line, `check` refuses at the same line through the same rule:
- cold_extrusion / cross_section / extrude_only: the extruder's rules (gcode/extrusion.py), asked by the
  interpreter as each move is queued; the hotend temperature is `FollowedHeaters`' (the heater commands and
  their waits followed) where `print` reads its heater. The line is reported and planned anyway.
- no_motion: a file that moves nothing (empty, comments only, only heater commands) is refused, at line 0.
A line that cannot be run at all (a syntax error, an unknown command) raises its GCodeError, as on `print`.
The report holds no NaN or infinity: an extreme nothing was sampled for is None (JSON null).
"""

from __future__ import annotations

import math
import time

import numpy as np

from cdpr_printer.gcode.box import BOX_EPS_M, PrintingBox
from cdpr_printer.gcode.interpreter import FollowedHeaters, GCodeInterpreter, Refusal
from cdpr_printer.gcode.parser import read_file
from cdpr_printer.host.check_report import KINDS, UNITS, CheckReport, Violation
from cdpr_printer.host.input_shaping import ShaperControl
from cdpr_printer.model.interference import (
    MEET_MARGIN_M,
    HeightMap,
    StagedDeposit,
    clip_to_box,
    fan_may_meet_box,
    may_meet_box,
    penetration,
)
from cdpr_printer.model.motion_limits import CableRobotLimits
from cdpr_printer.model.pulley import tangent_points
from cdpr_printer.model.robot import CableRobot, PoseEvaluation
from cdpr_printer.motion.planner import Planner
from cdpr_printer.motion.trajectory import platform_to_tip
from cdpr_printer.units import MM, RPM

ANGLE_LENGTH_M = 0.1  # a radian of platform turn counts as this much travel when spacing the checked samples
MODEL_BATCH = 4096  # poses per evaluation of the model (see Checker._check_model)


# --- the machine model at sampled poses -------------------------------------------------------------

def evaluate_poses(robot: CableRobot, poses: np.ndarray, velocities: np.ndarray,
                   margin_n: float | None = None) -> PoseEvaluation:
    """The model's limits with their amounts and the winch rates at N sampled poses (`CableRobot.evaluate`)."""
    return robot.evaluate(poses, velocities, margin_n)


# --- the sink that verifies ---------------------------------------------------------------------------

class Checker:
    """Verifies `SetpointBlock`s as the planner releases them (a planner sink); keeps only running state.

    spacing_m: travel between the samples checked against the model and for interference. cell_m: height
    map cell. tolerance_m: how far below the part's top a cable point may lie before it counts (the cells
    over-estimate the part). layer_allowance_m: added to the tip z where filament is laid. chunk: samples
    per step of the part's growth (cables are tested against the part as it was before their step).
    """

    def __init__(self, machine, robot: CableRobot, spacing_m: float = 1e-3, cell_m: float = 1e-3,
                 tolerance_m: float = 0.2e-3, layer_allowance_m: float = 0.0, chunk: int = 256):
        self.machine = machine
        self.robot = robot
        vol = machine.volume
        self.origin_m = np.asarray(vol.origin_m, dtype=float)
        self.box_min_m = np.asarray(vol.box_min_m, dtype=float)
        self.box_max_m = np.asarray(vol.box_max_m, dtype=float)
        self.box = PrintingBox(vol)
        self.tool_offset_m = np.asarray(machine.platform.tool_offset_m, dtype=float)
        self.speed_max_rad_s = machine.motor.speed_max_rad_s if machine.motor is not None else math.inf
        self.margin_n = robot.margin_n
        self.spacing_m = spacing_m
        self.tolerance_m = tolerance_m
        self.layer_allowance_m = layer_allowance_m
        self.chunk = max(1, int(chunk))
        self.names = [c.name for c in machine.cables]
        self.hmap = HeightMap.over_box(self.box_min_m, self.box_max_m, cell_m)
        self.pulley_z_m = robot.pz[:, 0]
        self.pulley_reach_m = 2.0 * float(robot.r_p.max())  # |A_i − P_i| ≤ 2 r_p
        self._pulleys = np.stack([robot.px[:, 0], robot.py[:, 0], robot.pz[:, 0]], axis=1)  # P_i (8, 3)
        self._levers = np.array(robot.anchors_world(np.zeros((1, 6)))[:3])[:, :, 0]  # (3, 8) lever arms, no turn
        self.violations: dict = {}  # (kind, cable, line) -> Violation, in order of first occurrence
        self.samples = 0
        self.checked = 0
        self.tension_min_n = math.inf
        self.tension_max_n = -math.inf
        self.margin_min_n = math.inf
        self.speed_peak_rad_s = 0.0
        self.torque_peak_nm = 0.0
        self._travel = 0.0  # since the last checked sample
        self._last_tip = None  # (6,) tip of the previous sample
        self._last_line = None
        self._last_e = None
        self._pending: list = []  # picked (poses, velocities, tips (6, M), lines) the model has not seen yet
        self._pending_n = 0

    # --- recording -------------------------------------------------------------------------------------

    def _record(self, kind: str, line_no: int, cable: int | None, amount: float, detail: str) -> None:
        name = self.names[cable] if cable is not None and cable >= 0 else None
        key = (kind, name, int(line_no))
        old = self.violations.get(key)
        if old is None:
            self.violations[key] = Violation(kind, int(line_no), name, float(amount), UNITS[kind], detail)
        elif amount > old.amount:
            old.amount, old.detail = float(amount), detail

    def _runs(self, kind: str, lines: np.ndarray, cables: np.ndarray, amounts: np.ndarray, describe) -> None:
        """Record per-sample violations (time order): one entry per run of equal (line, cable), the worst."""
        if lines.size == 0:
            return
        change = np.flatnonzero((lines[1:] != lines[:-1]) | (cables[1:] != cables[:-1])) + 1
        starts = np.concatenate([[0], change])
        ends = np.append(change, lines.size)
        for s, e in zip(starts.tolist(), ends.tolist(), strict=True):
            k = s + int(np.argmax(amounts[s:e]))
            c = int(cables[k])
            self._record(kind, int(lines[k]), c, float(amounts[k]), describe(k))

    def _gcode(self, tip) -> str:
        g = (np.asarray(tip[:3]) - self.origin_m) / MM
        return f"X{g[0]:.2f} Y{g[1]:.2f} Z{g[2]:.2f}"

    def refused(self, line_no: int, refusal: Refusal) -> None:
        """A line the extruder's rules refuse (the interpreter's on_refusal); planned all the same."""
        self._record(refusal.kind, line_no, None, refusal.amount, refusal.message)

    def box_target(self, line_no: int, tip_m: np.ndarray, message: str = "") -> None:
        """A target the interpreter rejected as outside the box (robot-frame tip (3,)); planned all the same."""
        excess = self.box.excess_m(tip_m)
        axis = int(np.argmax(excess))
        self._record("box", line_no, None, float(excess[axis]) / MM,
                     f"past the {self.box.face(tip_m, axis)} face of the printing box: target {self._gcode(tip_m)} "
                     "(G-code mm)")

    # --- the sink ----------------------------------------------------------------------------------------

    def __call__(self, block) -> None:
        n = len(block)
        if n == 0:
            return
        self.samples += n
        tips = self._tips(block.poses)
        flat = not tips[3:].any()  # no sample turns (most blocks of a print): the tips turn as the poses
        lines = np.asarray(block.line_no)
        self._check_box(tips, lines)
        prev = tips[:, 0] if self._last_tip is None else self._last_tip
        steps = np.empty_like(tips)  # tip change into each sample: np.diff, without the stacked copy
        np.subtract(tips[:, 1:], tips[:, :-1], out=steps[:, 1:])
        steps[:, 0] = tips[:, 0] - prev
        pick, xy_sq = self._pick(steps, lines, flat and not prev[3:].any())
        poses = block.poses.take(pick, axis=0)  # the picked poses (take: faster than a fancy index)
        if pick.size:
            self._check_model(block, poses, tips, lines, pick)
        self._grow_and_test(block, poses, tips, steps, xy_sq, prev, lines, pick, flat)
        self._last_tip = tips[:, -1].copy()
        self._last_line = int(lines[-1])
        self._last_e = float(block.e_m[-1])

    def _tips(self, poses) -> np.ndarray:
        """`platform_to_tip` as (6, N) rows (the column passes below run on contiguous rows), with the poses
        that do not turn (most of a print) shifted by the offset alone: the rotation there is the identity, so
        the values are the same to the bit."""
        tips = np.array(poses.T, order="C")
        if not tips[3:].any():
            tips[:3] += self.tool_offset_m[:, None]
            return tips
        turned = np.flatnonzero((poses[:, 3] != 0.0) | (poses[:, 4] != 0.0) | (poses[:, 5] != 0.0))
        if turned.size == poses.shape[0]:
            return np.array(platform_to_tip(poses, self.tool_offset_m).T, order="C")
        tips[:3] += self.tool_offset_m[:, None]
        if turned.size:
            tips[:, turned] = platform_to_tip(poses[turned], self.tool_offset_m).T
        return tips

    def _check_box(self, tips, lines) -> None:
        """Every sample's tip (tips (6, N)) in the box. A block whose extremes are inside is passed on them:
        lo − t and t − hi round monotonically in t, so their maxima over the block are lo − min t and
        max t − hi, to the bit."""
        xyz = tips[:3]
        if (self.box.lo_m - xyz.min(axis=1)).max() <= BOX_EPS_M and \
                (xyz.max(axis=1) - self.box.hi_m).max() <= BOX_EPS_M:
            return
        excess = self.box.excess_m(xyz.T)
        worst = np.maximum(np.maximum(excess[:, 0], excess[:, 1]), excess[:, 2])  # a reduction over 3 is slow
        bad = np.flatnonzero(worst > BOX_EPS_M)
        if bad.size == 0:
            return
        axis = np.argmax(excess[bad], axis=1)

        def describe(k):
            i = bad[k]
            a = int(axis[k])
            return f"past the {self.box.face(tips[:, i], a)} face of the printing box: tip at " \
                   f"{self._gcode(tips[:, i])}"

        self._runs("box", lines[bad], np.full(bad.size, -1), worst[bad] / MM, describe)

    def _pick(self, steps, lines, flat: bool) -> np.ndarray:
        """Indices of the samples to check (every spacing_m of travel and the first of each line) and each
        step's dx² + dy² (for `_laid`). steps (6, N): the tip change into each sample; flat: none turns, so
        the turn adds nothing (0 to the bit) to the travel."""
        sq = steps * steps if not flat else steps[:3] * steps[:3]
        xy_sq = sq[0] + sq[1]
        travel = np.sqrt(xy_sq + sq[2])  # the sums over 3 written out: the same additions, in order
        if not flat:
            travel += ANGLE_LENGTH_M * np.sqrt(sq[3] + sq[4] + sq[5])
        cum = self._travel + np.cumsum(travel)
        units = np.floor(cum / self.spacing_m)
        new = np.empty(units.shape, dtype=bool)  # past a spacing mark, or on another line than the one before
        np.greater(units[1:], units[:-1], out=new[1:])
        new[1:] |= lines[1:] != lines[:-1]
        new[0] = units[0] > math.floor(self._travel / self.spacing_m) or \
            lines[0] != (-1 if self._last_line is None else self._last_line)
        self._travel = float(cum[-1] - self.spacing_m * units[-1])
        return np.flatnonzero(new), xy_sq

    def _check_model(self, block, poses, tips, lines, pick) -> None:
        """Queue the picked samples for the model; it runs once MODEL_BATCH poses are queued (or at finish):
        its time per pose falls by a sixth from a block's thousand poses to four thousand."""
        self._pending.append((poses, block.velocities.take(pick, axis=0), tips.take(pick, axis=1), lines[pick]))
        self._pending_n += pick.size
        if self._pending_n >= MODEL_BATCH:
            self._run_model()

    def finish(self) -> None:
        """Check what is still queued; the running figures and the violations are complete after it."""
        if self._pending:
            self._run_model()

    def _run_model(self) -> None:
        """The model at the queued samples (in time order): the limits, the extremes, the winch speeds."""
        parts = list(zip(*self._pending, strict=True))
        poses, velocities, lines = (np.concatenate(parts[k]) for k in (0, 1, 3))
        tips = np.concatenate(parts[2], axis=1)  # (6, N)
        self._pending, self._pending_n = [], 0
        n = poses.shape[0]
        ev = evaluate_poses(self.robot, poses, velocities, self.margin_n)
        self.checked += n
        self.tension_min_n = min(self.tension_min_n, float(ev.tension_n.min()))
        self.tension_max_n = max(self.tension_max_n, float(ev.tension_n.max()))
        self.margin_min_n = min(self.margin_min_n, float(ev.margin_n.min()))
        self.torque_peak_nm = max(self.torque_peak_nm, float(ev.torque_nm.max()))
        speed = np.abs(ev.winch_rate_rad_s)
        self.speed_peak_rad_s = max(self.speed_peak_rad_s, float(speed.max()))
        failed = np.flatnonzero(ev.kind != "")  # one pass over the object array; the kinds among those
        failed_kind = ev.kind[failed]
        for kind in ("tension", "unwound", "capacity", "torque") if failed.size else ():
            bad = failed[failed_kind == kind]
            if bad.size == 0:
                continue

            def describe(k, bad=bad, kind=kind):
                i = bad[k]
                where = f"at {self._gcode(tips[:, i])} A{math.degrees(tips[3, i]):.1f} " \
                        f"B{math.degrees(tips[4, i]):.1f} C{math.degrees(tips[5, i]):.1f}"
                if kind == "tension":
                    return (f"short of the {self.margin_n:g} N tension margin: no tensions within "
                            f"[{self.robot.t_min_n + self.margin_n:g}, {self.robot.t_max_n - self.margin_n:g}] N "
                            f"{where}")
                if kind == "unwound":
                    return f"unwound past its clamp {where}"
                if kind == "capacity":
                    return f"wound past the winch capacity {where}"
                return f"over the motor torque: {ev.amount[bad[k]] + self.robot.torque_max_nm:.2f} N·m " \
                       f"(limit {self.robot.torque_max_nm:g}) {where}"

            self._runs(kind, lines[bad], ev.cable[bad], ev.amount[bad], describe)
        fast = speed > self.speed_max_rad_s * (1.0 + 1e-6)
        if fast.any():
            rows, cols = np.nonzero(fast)
            excess = (speed[rows, cols] - self.speed_max_rad_s) / RPM

            def describe_fast(k):
                rpm = speed[rows[k], cols[k]] / RPM
                return (f"over the motor speed: winch at {rpm:.1f} rpm (limit "
                        f"{self.speed_max_rad_s / RPM:.1f}) at {self._gcode(tips[:, rows[k]])}; "
                        "the planner should have slowed this move")

            self._runs("winch_speed", lines[rows], cols, excess, describe_fast)

    def _grow_and_test(self, block, poses, tips, steps, xy_sq, prev, lines, pick, flat: bool) -> None:
        """Test the picked samples' lower cables against the part, then add the filament laid, in steps of
        `chunk` samples: a step's cables meet the part as it was before the step. The whole block at once
        (`interference.StagedDeposit`), with the same result as going step by step."""
        e = np.asarray(block.e_m)
        de = np.empty_like(e)
        np.subtract(e[1:], e[:-1], out=de[1:])
        de[0] = e[0] - (e[0] if self._last_e is None else self._last_e)
        x, y, z, step = self._laid(tips, steps, xy_sq, prev, de, np.asarray(block.e_velocity_m_s))
        n = tips.shape[1]
        stages = -(-n // self.chunk)
        staged = StagedDeposit(self.hmap, x, y, z + self.layer_allowance_m, step // self.chunk, stages,
                               ascending=True)
        if pick.size:
            rows = self._cable_rows(float(poses[:, 2].max()))
            if rows.size:
                anchors = self._anchors(poses, rows, flat)  # B_i (L, M) each, of the cables rows
                ends = _TangentPoints(self.robot, rows, anchors)
                self._test_bed(rows, anchors, ends, tips, lines, pick)
                if not staged.empty(np.array([stages - 1]))[0]:
                    self._test_cables(rows, poses, anchors, ends, tips, lines, pick, staged, pick // self.chunk)
        staged.commit()

    def _laid(self, tips, steps, xy_sq, prev, de, e_rate1):
        """Points (x, y, z, each (P,)) every half a cell or less along the steps into the samples (tips (6, N),
        steps (6, N) from prev (6,), xy_sq (N,) their dx² + dy², de (N,) the E change) that lay filament (E
        rises, XY moves and the step ends while extruding: not the travel after the last extrusion of a layer),
        and the sample (P,) whose step each belongs to."""
        n = de.shape[0]
        rising = (de > 1e-12) & (e_rate1 > 0.0)
        every = bool(rising.all())
        laying = np.arange(n) if every else np.flatnonzero(rising)
        sq = xy_sq if every else xy_sq.take(laying)
        half = 0.5 * self.hmap.cell_m
        if laying.size and sq.min() > _MOVED_SQ_M2 and sq.max() < (half * (1.0 - 1e-12)) ** 2:
            counts = np.ones(1, dtype=np.int64)  # every step moved and is under half a cell: one point each
        else:
            dx, dy = (steps[0], steps[1]) if every else (steps[0].take(laying), steps[1].take(laying))
            dist, counts = _step_lengths(dx, dy, sq, half)  # counts: points along each step, ≤ half a cell apart
            moved = dist > 1e-9
            if not moved.all():
                laying, counts = laying[moved], counts[moved]
                every = False
        if laying.size == 0:
            empty = np.zeros(0)
            return empty, empty, empty, np.zeros(0, dtype=np.int64)
        if counts.max() == 1:  # one point per step, its end: tip0 + (tip1 − tip0)·1
            if every:  # every step lays: no gathers
                pts = np.empty((3, n))
                np.add(tips[:3, :-1], steps[:3, 1:], out=pts[:, 1:])
                pts[:, 0] = prev[:3] + steps[:3, 0]
                return pts[0], pts[1], pts[2], laying
            owner, frac = laying, None
        else:
            owner = np.repeat(laying, counts)
            first = np.cumsum(counts) - counts
            frac = (np.arange(owner.size) - np.repeat(first, counts) + 1) / np.repeat(counts, counts)
        # the tip before each point's step (index −1: the last column, fixed below); take: 4× a fancy index
        start = tips[:3].take(owner - 1, axis=1)
        if owner[0] == 0:
            start[:, owner == 0] = prev[:3, None]
        d = steps[:3].take(owner, axis=1)
        pts = start + d if frac is None else start + d * frac
        return pts[0], pts[1], pts[2], owner

    def _cable_rows(self, pose_z_max_m: float) -> np.ndarray:
        """The cables the bed or the part tests may take: a frame pulley below the bed or below some pose."""
        return np.flatnonzero(self.pulley_z_m < max(self.box_min_m[2], pose_z_max_m))

    def _anchors(self, poses, rows, flat: bool):
        """The platform anchors B_i (bx, by, bz, each (L, M)) of the cables rows at M poses: `anchors_world`'s
        values; for poses that do not turn, its lever arms at the identity plus the position (the same to
        the bit: a rotation by zero angles multiplies by ones and adds zeros)."""
        if not flat:
            return tuple(v[rows] for v in self.robot.anchors_world(poses)[3:])
        lever = self._levers[:, rows]
        return tuple(lever[k][:, None] + poses[:, k] for k in range(3))

    def _test_bed(self, rows, anchors, ends, tips, lines, pick) -> None:
        """A lower cable must not pass through the bed: the plane of the box bottom over the box footprint."""
        bx, by, bz = anchors  # (L, M)
        z_bed = self.box_min_m[2]
        lower = (self.pulley_z_m[rows, None] < z_bed) & (bz > z_bed)
        if not lower.any():
            return
        lower &= self._may_cross_bed(rows, bx, by, bz)
        if not lower.any():
            return
        ax, ay, az = ends.at(np.flatnonzero(self.pulley_z_m[rows] < z_bed), np.flatnonzero(lower.any(axis=0)))
        with np.errstate(divide="ignore", invalid="ignore"):
            f = np.where(lower, (bz - z_bed) / (bz - az), np.nan)
        cx, cy = bx + f * (ax - bx), by + f * (ay - by)
        inside = np.minimum.reduce([cx - self.box_min_m[0], self.box_max_m[0] - cx,
                                    cy - self.box_min_m[1], self.box_max_m[1] - cy])
        hit_c, hit_s = np.nonzero(np.nan_to_num(inside, nan=-1.0) > 0.0)
        if hit_s.size == 0:
            return
        order = np.lexsort((hit_c, hit_s))
        hit_c, hit_s = hit_c[order], hit_s[order]

        def describe(k):
            c, m = hit_c[k], hit_s[k]
            g = (np.array([cx[c, m], cy[c, m], z_bed]) - self.origin_m) / MM
            return (f"through the bed at X{g[0]:.1f} Y{g[1]:.1f} ({inside[c, m] / MM:.1f} mm inside its edge) "
                    f"with the tip at {self._gcode(tips[:, pick[m]])}")

        self._runs("bed", lines[pick[hit_s]], rows[hit_c], inside[hit_c, hit_s] / MM, describe)

    def _may_cross_bed(self, rows, bx, by, bz) -> np.ndarray:
        """(L, M) False where a cable (of rows) cannot cross the bed plane inside the box footprint, found with
        the pulley point P_i instead of the tangent point A_i (|A_i − P_i| ≤ ρ = 2 r_p): the central projection
        from B_i onto the plane moves by at most ρ·(1 + |P_i − B_i|_xy / (b_z − p_z)) between the two when A_i
        and P_i lie below the plane (h/(b_z − a_z) ≤ 1), and the distance inside the footprint by no more, so a
        P-crossing farther than that (and a micrometre) outside it is no hit. Cables whose pulley is within ρ
        of the plane are always kept."""
        r = self.robot
        rho = self.pulley_reach_m
        z_bed = self.box_min_m[2]
        px, py, pz = r.px[rows], r.py[rows], r.pz[rows]  # (L, 1)
        lo, hi = self.box_min_m, self.box_max_m
        with np.errstate(divide="ignore", invalid="ignore"):
            drop = bz - pz
            ux, uy = px - bx, py - by
            f = (bz - z_bed) / drop
            # the bound plus the micrometre, which also holds sqrt's rounding against hypot's
            margin = rho * (1.0 + np.sqrt(ux * ux + uy * uy) / drop) + 1e-6
            cx, cy = bx + f * ux, by + f * uy
            # more than margin outside the footprint: inside < −margin, one side at a time
            out = (cx < lo[0] - margin) | (cx > hi[0] + margin) | (cy < lo[1] - margin) | (cy > hi[1] + margin)
        return ~(out & (drop > 0) & (pz + rho < z_bed))

    def _test_cables(self, rows, poses, anchors, ends, tips, lines, pick, staged, stage) -> None:
        """The lower cables (of rows) of M picked samples against the part as it was before each one's stage
        (M,)."""
        robot = self.robot
        bx, by, bz = anchors  # (L, M)
        lower = (self.pulley_z_m[rows, None] < poses[None, :, 2]) & ~staged.empty(stage)[None, :]
        if not lower.any():
            return
        # a coarse pass with the pulley point P_i, within 2 r_p of A_i, against the part's box grown by that:
        # first against the box of all the block prints (holding every stage's), then each stage's own
        reach = self.pulley_reach_m
        lo, hi = staged.outer_bounds()
        lo, hi = lo - (reach + MEET_MARGIN_M), hi + (reach + MEET_MARGIN_M)
        fan = fan_may_meet_box(self._pulleys[rows], np.stack([bx.min(axis=1), by.min(axis=1), bz.min(axis=1)], axis=1),
                               np.stack([bx.max(axis=1), by.max(axis=1), bz.max(axis=1)], axis=1), lo, hi)
        lower &= fan[:, None]  # whole cables first: the block's anchors all in one box
        if not lower.any():
            return
        lower &= may_meet_box(robot.px[rows], robot.py[rows], robot.pz[rows], bx, by, bz, lo, hi)
        cab, smp = np.nonzero(lower)
        if cab.size == 0:
            return
        b = np.stack([bx[cab, smp], by[cab, smp], bz[cab, smp]], axis=1)
        p = np.stack([robot.px[rows[cab], 0], robot.py[rows[cab], 0], robot.pz[rows[cab], 0]], axis=1)
        lo, hi = staged.bounds(stage[smp])
        _t0, _t1, near = clip_to_box(p, b - p, lo - reach, hi + reach)
        if not near.any():
            return
        cab, smp, b = cab[near], smp[near], b[near]
        ax, ay, az = ends.at(np.unique(cab), np.unique(smp))
        a = np.stack([ax[cab, smp], ay[cab, smp], az[cab, smp]], axis=1)
        pen = penetration(self.hmap, a, b, self.tolerance_m, staged=staged, stage=stage[smp])
        hit = np.flatnonzero(pen.depth_m > 0)
        if hit.size == 0:
            return
        order = hit[np.lexsort((cab[hit], smp[hit]))]  # time order, then cable

        def describe(k):
            i = order[k]
            g = (np.array([pen.x_m[i], pen.y_m[i], pen.z_m[i]]) - self.origin_m) / MM
            return (f"deep into the printed part at X{g[0]:.1f} Y{g[1]:.1f} Z{g[2]:.1f} (its deepest point, "
                    f"G-code mm) with the tip at {self._gcode(tips[:, pick[smp[i]]])}")

        self._runs("interference", lines[pick[smp[order]]], rows[cab[order]], pen.depth_m[order] / MM, describe)

    # --- the result ----------------------------------------------------------------------------------

    def sorted_violations(self) -> list[Violation]:
        self.finish()
        rank = {k: i for i, k in enumerate(KINDS)}
        return sorted(self.violations.values(), key=lambda v: (v.line_no, rank[v.kind], v.cable or ""))


_MOVED_SQ_M2 = (1e-9 * (1.0 + 1e-12)) ** 2  # dx² + dy² above this: hypot(dx, dy) > 1e-9 (a few ulp apart)


def _step_lengths(dx, dy, sq, half: float):
    """(np.hypot(dx, dy), ceil(hypot / half) as int64) where they decide anything, through sqrt(sq), sq the
    sum dx² + dy²:
    within a few ulp of hypot (no overflow at these sizes, and where the squares underflow both are far below
    1e-9), so it decides `> 1e-9` and the count as hypot would wherever it lies more than 1e-12 (relative) from
    1e-9 or from a whole number of halves; hypot itself is taken on the few that do not (about 4× slower)."""
    dist = np.sqrt(sq)
    q = dist / half
    counts = np.ceil(q)
    edge = (np.abs(q - np.rint(q)) <= 1e-12 * q) | (np.abs(dist - 1e-9) <= 1e-21)
    if edge.any():
        at = np.flatnonzero(edge)
        dist[at] = np.hypot(dx[at], dy[at])
        counts[at] = np.ceil(dist[at] / half)
    return dist, counts.astype(np.int64)


class _TangentPoints:
    """The frame pulleys' tangent points A_i ((L, M) each) of the cables rows at M poses with anchors B_i,
    computed on first use for the cables (indices into rows) and poses (columns) asked, each value once."""

    def __init__(self, robot: CableRobot, rows, anchors):
        self.robot = robot
        self.rows = rows
        self.anchors = anchors
        self.done = np.zeros(anchors[0].shape, dtype=bool)
        self.values = tuple(np.zeros_like(anchors[0]) for _ in range(3))

    def at(self, rows: np.ndarray, cols: np.ndarray):
        """(ax, ay, az), each (L, M), valid at least on rows × cols."""
        todo = cols[~self.done[np.ix_(rows, cols)].all(axis=0)]
        if todo.size:
            r = self.robot
            grid = np.ix_(rows, todo)
            c = self.rows[rows]
            bx, by, bz = (v[grid] for v in self.anchors)
            a, _m = tangent_points(bx, by, bz, r.px[c], r.py[c], r.pz[c], r.rot[c], r.r_p[c])
            for dst, src in zip(self.values, a, strict=True):
                dst[grid] = src
            self.done[grid] = True
        return self.values


MODEL_BATCH_MOVES = 2048  # moves whose poses the planner's model checks at once (it rejects nothing here)


def check_file(machine, path, robot: CableRobot | None = None, *, spacing_m: float = 1e-3, cell_m: float = 1e-3,
               tolerance_m: float = 0.2e-3, layer_allowance_m: float = 0.0) -> CheckReport:
    """Plan the G-code file at path on machine and verify it (see the module text). GCodeError (a line that
    cannot be run at all) and ConfigError propagate; every other finding is a `Violation` in the report."""
    start = time.perf_counter()
    robot = robot if robot is not None else CableRobot(machine)
    checker = Checker(machine, robot, spacing_m=spacing_m, cell_m=cell_m, tolerance_m=tolerance_m,
                      layer_allowance_m=layer_allowance_m)
    # The checker verifies every limit on the sampled output, so the planner's model only slows the moves;
    # it sees the poses the drives would get: shaped by machine.cfg's input shaper, and SET_INPUT_SHAPER
    shaping = ShaperControl(machine, checker, lambda: planner.flush(), lambda message: None)
    shaper = shaping.shaper
    planner = Planner.of(machine, CableRobotLimits.of(robot, reject_infeasible=False), sink=shaper,
                         source=str(path), model_batch_moves=MODEL_BATCH_MOVES)
    interp = GCodeInterpreter.of(machine, planner, FollowedHeaters.of(machine), source=str(path),
                                 on_box_violation=checker.box_target, on_refusal=checker.refused, run_across=True)
    shaping.register(interp)
    interp.run(read_file(path))
    checker.finish()
    st = planner.stats
    if st.moves == 0:
        checker._record("no_motion", 0, None, 0.0, "the file moves nothing (no G0-G3, G10/G11 or G28 that travels "
                                                   "or extrudes): nothing to print")
    finite = math.isfinite
    return CheckReport(
        file=str(path), lines=interp.lines, moves=st.moves, layers=interp.state.layers,
        print_time_s=st.print_time_s + shaper.tail_s, filament_m=st.filament_m, samples=checker.samples,
        checked_poses=checker.checked,
        tension_min_n=checker.tension_min_n if finite(checker.tension_min_n) else None,
        tension_max_n=checker.tension_max_n if finite(checker.tension_max_n) else None,
        margin_min_n=checker.margin_min_n if finite(checker.margin_min_n) else None,
        winch_speed_max_rad_s=checker.speed_peak_rad_s, torque_max_nm=checker.torque_peak_nm,
        part_height_m=max(checker.hmap.top_m - checker.hmap.bed_z_m, 0.0) if not checker.hmap.empty else 0.0,
        wall_s=time.perf_counter() - start, violations=checker.sorted_violations())
