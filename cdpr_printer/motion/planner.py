"""The look-ahead planner: moves in, jerk-limited time-optimal segments and setpoint blocks out.

Moves arrive as nozzle-tip poses (m, rad) with a filament position (m) and a feed rate (m/s). Each is
checked against the machine model (tension feasibility, cable capacity: `robot.check_poses`) and its
speed and acceleration are capped by the winch limits through the cable-velocity Jacobian
(`robot.winch_rates`), the extruder and the volumetric rate. Corners within the blend tolerance become
quintic blends run at constant speed (`blending.py`); other junctions get Klipper's square-corner
(junction deviation) speed. A backward and a forward pass over the bounded queue make every segment's
end speed reachable from its start speed with a jerk-limited acceleration, then ruckig computes the
time-optimal 1-D profile of each segment, which `trajectory.sample` evaluates at the control period.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from ruckig import InputParameter, Result, Ruckig, Trajectory

from cdpr_printer.errors import GCodeError
from cdpr_printer.motion import blending
from cdpr_printer.motion.trajectory import (
    BLEND,
    DWELL,
    LINE,
    Segments,
    SetpointBlock,
    platform_rates,
    sample,
    tip_to_platform,
)

_EPS_M = 1e-12
_REACH_MARGIN = 1.0 - 1e-9  # plan speed changes over a hair less than the distance ruckig gets
XYZ, TURN, EXTRUDE = 0, 1, 2
BLEND_SHARE = 0.25  # the most of a line a blend may take at each end
# The pose cache of `_check`. A cell is check_spacing_m × check_spacing_rad per axis of the tip pose; a pose
# whose cell's first pose passed `check_poses` with a tension margin of at least the configured one plus
# _CELL_SAFETY_* × (the farthest a pose in the cell can be from it, √3 cells) is not checked again.
# Measured with machine.cfg over the printing box on a 5 mm grid and 0.01 rad steps: the margin changes by
# at most 0.09 N/mm and 43 N/rad; the figures below are about twice and 1.2 times that (5.2 N of room
# with the default spacing). The first pose's 8 × 6 Jacobian stands for the cell's winch rates, raised by
# _CELL_RATE_FACTOR: over 17.3 mm the largest winch rate per unit path changed by at most 2.7 %.
# Capacity and torque are taken to hold across a cell that passed (cable lengths change by ≤ 17 mm in it).
# A robot whose check has no margin_n, or that has no `margin`, is checked at every pose as before.
_CELL_SAFETY_N_PER_M = 200.0
_CELL_SAFETY_N_PER_RAD = 50.0
_CELL_RATE_FACTOR = 1.05
_CACHE_CELLS = 50_000


def max_reachable_speed(v0: float, length: float, accel: float, jerk: float) -> float:
    """Highest speed (m/s) reachable from v0 over length with acceleration ≤ accel and jerk ≤ jerk.

    The acceleration rises from 0 and returns to 0 (a trapezoid, or a triangle when accel is not
    reached). Either way the mean speed is (v0 + v1)/2, so the distance is (v0 + v1)/2·T(v1 − v0).
    The same bound holds for braking from v1 to v0.
    """
    if length <= 0.0 or accel <= 0.0:
        return v0
    aj = accel * accel / jerk  # the speed change at which accel is first reached
    # Trapezoid: T = Δv/a + a/j  ⇒  v1² + v1·aj + (v0·aj − v0² − 2·a·L) = 0.
    c = v0 * aj - v0 * v0 - 2.0 * accel * length
    v1 = 0.5 * (-aj + math.sqrt(aj * aj - 4.0 * c))
    if v1 - v0 >= aj:
        return v1
    # Triangle: T = 2·sqrt(Δv/j)  ⇒  x³ + 2·v0·x − L·sqrt(j) = 0 with x = sqrt(Δv) (Cardano, one root).
    p = 2.0 * v0
    q = length * math.sqrt(jerk)
    disc = math.sqrt(0.25 * q * q + p * p * p / 27.0)
    u = 0.5 * q + disc
    w = 0.5 * q - disc
    x = u ** (1.0 / 3.0) - (-w) ** (1.0 / 3.0) if w < 0 else u ** (1.0 / 3.0) + w ** (1.0 / 3.0)
    return v0 + x * x


@dataclass
class PlanStats:
    """What planning a file found. Times in s, lengths in m, speeds in m/s."""

    moves: int = 0
    segments: int = 0
    blends: int = 0
    dwells: int = 0
    print_time_s: float = 0.0
    filament_m: float = 0.0  # net filament fed (retractions subtract)
    path_length_m: float = 0.0  # tip travel of XYZ segments as planned (blends replace corners)
    max_speed_m_s: float = 0.0
    slowed_by_joints: int = 0
    samples: int = 0
    ruckig_calls: int = 0


class _Move:
    """One queued move (internal). Tip poses as 6-lists; limits in path units (see `Planner.add_move`)."""

    __slots__ = ("start", "end", "e0", "e1", "kind", "length", "unit", "u_xyz", "u_ang", "e_ratio",
                 "v_cap", "accel", "jerk", "line_no", "offset", "trim_in", "trim_out", "blend_in",
                 "checked", "blend_geometry")

    def __init__(self, start, end, e0, e1, kind, length, unit, u_xyz, u_ang, e_ratio, v_cap, accel, jerk,
                 line_no, offset):
        self.start, self.end, self.e0, self.e1 = start, end, e0, e1
        self.kind, self.length, self.unit = kind, length, unit
        self.u_xyz, self.u_ang, self.e_ratio = u_xyz, u_ang, e_ratio
        self.v_cap, self.accel, self.jerk = v_cap, accel, jerk
        self.line_no, self.offset = line_no, offset
        self.trim_in = 0.0
        self.trim_out = 0.0
        self.blend_in = None  # (previous move, d) when the corner into this move is blended
        self.checked = False
        self.blend_geometry = None  # (control points (6, 3), arc-length table (K,)) once computed


class Planner:
    """Bounded look-ahead queue from moves to time-parameterised segments and setpoint blocks.

    motion, extruder, platform, volume: from machine.py. robot: the machine model (check_poses,
    winch_rates) or None to skip workspace checks and joint limits. winch_speed_max_rad_s: the motor
    speed limit (machine.motor.speed_max_rad_s). sink: called with each `SetpointBlock` as it is released;
    None plans without sampling. check_spacing_m: distance between the poses checked along a move.
    blend_e_ratio_tolerance: corners are blended only where the two moves' E per mm differ by less than
    this fraction (the blend then spreads their filament evenly over its length).
    """

    def __init__(self, motion, extruder, platform, volume=None, robot=None,
                 winch_speed_max_rad_s: float | None = None,
                 sink: Callable[[SetpointBlock], None] | None = None,
                 check_spacing_m: float = 0.01, check_spacing_rad: float = 0.02,
                 extruder_jerk_m_s3: float | None = None,
                 extruder_corner_velocity_m_s: float = 0.001,
                 blend_e_ratio_tolerance: float = 0.05,
                 source: str | None = None):
        self.motion = motion
        self.extruder = extruder
        self.platform = platform
        self.volume = volume
        self.robot = robot
        self.sink = sink
        self.source = source
        self.tool_offset_m = np.asarray(platform.tool_offset_m, dtype=float)
        self.winch_speed_max_rad_s = winch_speed_max_rad_s
        self.check_spacing_m = check_spacing_m
        self.check_spacing_rad = check_spacing_rad
        self.velocity_m_s = motion.max_velocity_m_s
        self.accel_m_s2 = motion.max_accel_m_s2
        self.jerk_m_s3 = motion.max_jerk_m_s3
        self.square_corner_velocity_m_s = motion.square_corner_velocity_m_s
        self.extruder_velocity_m_s = extruder.max_velocity_m_s
        self.extruder_jerk_m_s3 = extruder_jerk_m_s3 if extruder_jerk_m_s3 is not None else \
            100.0 * extruder.max_accel_m_s2
        self.extruder_corner_velocity_m_s = extruder_corner_velocity_m_s
        self.blend_e_ratio_tolerance = blend_e_ratio_tolerance
        self.filament_area_m2 = math.pi * 0.25 * extruder.filament_diameter_m ** 2
        self.lookahead = max(4, int(motion.lookahead_moves))
        self.period_s = motion.control_period_s
        self.stats = PlanStats()
        self._queue: list[_Move] = []
        self._pos = [0.0] * 6
        self._e = 0.0
        self._v_start = 0.0  # fixed speed at the start of the queue
        self._t = 0.0  # end time of what was released
        self._next_sample = 0  # index of the next sample on the control-period grid
        self._segment_count = 0
        self._first_checked = False
        self._jacobians: dict = {}  # cache cell -> (8, 6) winch-rate Jacobian at its first pose
        self._ruckig = Ruckig(1)
        self._inp = InputParameter(1)
        self._traj = Trajectory(1)
        self._inp.current_acceleration = [0.0]
        self._inp.target_acceleration = [0.0]
        self._inp.current_position = [0.0]

    # --- settings -------------------------------------------------------------------------------------

    def set_position(self, tip_pose, e_m: float) -> None:
        """Where the tip is now (6,) m/rad and the filament position (m); flushes the queue first."""
        self.flush()
        self._pos = [float(x) for x in tip_pose]
        self._e = float(e_m)
        self._first_checked = False

    def set_limits(self, velocity_m_s=None, accel_m_s2=None, jerk_m_s3=None,
                   square_corner_velocity_m_s=None, extruder_velocity_m_s=None) -> None:
        """Change the Cartesian limits for the moves added from now on (None leaves one as it is)."""
        if velocity_m_s is not None:
            self.velocity_m_s = float(velocity_m_s)
        if accel_m_s2 is not None:
            self.accel_m_s2 = float(accel_m_s2)
        if jerk_m_s3 is not None:
            self.jerk_m_s3 = float(jerk_m_s3)
        if square_corner_velocity_m_s is not None:
            self.square_corner_velocity_m_s = float(square_corner_velocity_m_s)
        if extruder_velocity_m_s is not None:
            self.extruder_velocity_m_s = float(extruder_velocity_m_s)

    def limits(self) -> dict:
        return {"velocity_m_s": self.velocity_m_s, "accel_m_s2": self.accel_m_s2,
                "jerk_m_s3": self.jerk_m_s3, "square_corner_velocity_m_s": self.square_corner_velocity_m_s,
                "extruder_velocity_m_s": self.extruder_velocity_m_s}

    @property
    def position(self) -> np.ndarray:
        return np.array(self._pos)

    # --- input ----------------------------------------------------------------------------------------

    def add_move(self, target, e_m: float, feed_m_s: float, line_no: int = 0, offset: int = 0) -> None:
        """Queue a straight move of the tip to target (6,) m/rad with the filament at e_m (m).

        feed_m_s caps the tip speed of moves with XYZ travel, the filament speed of extrude-only moves,
        and is ignored by pure turns (they use the angular limits). math.inf means "as fast as allowed".
        """
        end = target.tolist() if isinstance(target, np.ndarray) else [float(x) for x in target]
        start = self._pos
        dx, dy, dz = end[0] - start[0], end[1] - start[1], end[2] - start[2]
        da, db, dc = end[3] - start[3], end[4] - start[4], end[5] - start[5]
        l_xyz = math.sqrt(dx * dx + dy * dy + dz * dz)
        l_ang = math.sqrt(da * da + db * db + dc * dc)
        de = e_m - self._e
        motion, ext = self.motion, self.extruder
        if l_xyz > _EPS_M:
            kind, length = XYZ, l_xyz
            v = min(feed_m_s, self.velocity_m_s)
            a, j = self.accel_m_s2, self.jerk_m_s3
            if l_ang > 0.0:
                r = l_ang / l_xyz
                v = min(v, motion.max_angular_velocity_rad_s / r)
                a = min(a, motion.max_angular_accel_rad_s2 / r)
                j = min(j, motion.max_angular_jerk_rad_s3 / r)
            if de != 0.0:
                r = abs(de) / l_xyz
                v = min(v, self.extruder_velocity_m_s / r)
                a = min(a, ext.max_accel_m_s2 / r)
                j = min(j, self.extruder_jerk_m_s3 / r)
                if de > 0.0 and ext.max_volumetric_m3_s > 0:
                    v = min(v, ext.max_volumetric_m3_s / (r * self.filament_area_m2))
        elif l_ang > 1e-12:
            kind, length = TURN, l_ang
            v = motion.max_angular_velocity_rad_s
            a, j = motion.max_angular_accel_rad_s2, motion.max_angular_jerk_rad_s3
            if de != 0.0:
                r = abs(de) / l_ang
                v = min(v, self.extruder_velocity_m_s / r)
                a = min(a, ext.max_accel_m_s2 / r)
                j = min(j, self.extruder_jerk_m_s3 / r)
        elif abs(de) > 1e-15:
            kind, length = EXTRUDE, abs(de)
            v = min(feed_m_s, self.extruder_velocity_m_s)
            a, j = ext.max_accel_m_s2, self.extruder_jerk_m_s3
        else:
            self._pos = end  # nothing moves (a feed-rate-only G1, or a move to where we are)
            self._e = e_m
            return
        if not v > 0.0:
            raise GCodeError(f"move speed would be {v:g} m/s; check F and the limits", line_no, self.source)
        inv = 1.0 / length
        unit = [dx * inv, dy * inv, dz * inv, da * inv, db * inv, dc * inv]
        u_xyz = (dx / l_xyz, dy / l_xyz, dz / l_xyz) if kind == XYZ else None
        move = _Move(start, end, self._e, e_m, kind, length, unit, u_xyz, (da * inv, db * inv, dc * inv),
                     de * inv, v, a, j, line_no, offset)
        queue = self._queue
        if queue:
            self._consider_blend(queue[-1], move)
        queue.append(move)
        self._pos = end
        self._e = e_m
        self.stats.moves += 1
        if len(queue) >= self.lookahead:
            self._plan(final=False)

    def _consider_blend(self, prev: _Move, move: _Move) -> None:
        """Decide now whether the corner prev → move is blended; the speed is set when planning."""
        tol = self.motion.blend_tolerance_m
        if tol <= 0 or prev.kind != XYZ or move.kind != XYZ:
            return
        if prev.u_ang != (0.0, 0.0, 0.0) or move.u_ang != (0.0, 0.0, 0.0):
            return
        r0, r1 = prev.e_ratio, move.e_ratio
        # Both travel, or both extrude at nearly the same rate (slicers round E, so never exactly).
        if (r0 == 0.0) != (r1 == 0.0) or abs(r0 - r1) > self.blend_e_ratio_tolerance * max(abs(r0), abs(r1)):
            return
        u, w = prev.u_xyz, move.u_xyz
        cos = u[0] * w[0] + u[1] * w[1] + u[2] * w[2]
        if cos > 1.0 - 1e-10 or cos < -0.7:  # straight on: nothing to blend; > 135°: junction rule
            return
        theta = math.acos(min(1.0, max(-1.0, cos)))
        d = blending.blend_distance(tol, theta)
        # A quarter of each line at most: the rest is where the speed can change (blends keep it).
        d = min(d, BLEND_SHARE * prev.length, BLEND_SHARE * move.length)
        if d < 1e-7:
            return
        # Blend only where that is not slower than the square-corner rule would allow.
        accel, jerk = min(prev.accel, move.accel), min(prev.jerk, move.jerk)
        v_blend = min(blending.estimated_speed(theta, d, accel, jerk), prev.v_cap, move.v_cap)
        if v_blend < self._corner_speed(prev, move, -cos):
            return
        prev.trim_out = d
        move.trim_in = d
        move.blend_in = (prev, d, theta)  # prev's limits are read when planning; cleared once released

    def _corner_speed(self, prev: _Move, move: _Move, junction_cos_theta: float) -> float:
        """Square-corner speed of an unblended XYZ corner (scalar form of `_junction_speeds`)."""
        sin_d2 = math.sqrt(max(0.5 * (1.0 - junction_cos_theta), 0.0))
        cos_d2 = math.sqrt(max(0.5 * (1.0 + junction_cos_theta), 0.0))
        if cos_d2 <= 1e-12:
            return 0.0
        if 1.0 - sin_d2 <= 1e-12:
            return min(prev.v_cap, move.v_cap)
        scv = self.square_corner_velocity_m_s
        v2 = sin_d2 / (1.0 - sin_d2) * scv * scv * (math.sqrt(2.0) - 1.0)
        quarter_tan = 0.25 * sin_d2 / cos_d2
        v2 = min(v2, 2.0 * prev.length * prev.accel * quarter_tan, 2.0 * move.length * move.accel * quarter_tan)
        return min(math.sqrt(v2), prev.v_cap, move.v_cap)

    def dwell(self, seconds: float, line_no: int = 0, offset: int = 0) -> None:
        """Stop, then hold the pose for seconds."""
        self.flush()
        if seconds <= 0:
            return
        end = np.array(self._pos)
        seg = _segments_dwell(end, self._e, seconds, self._t, line_no, offset, self._segment_count)
        self._segment_count += 1
        self.stats.dwells += 1
        self._release(seg, final=True)

    def flush(self) -> None:
        """Plan and release everything queued, ending at rest (M400, dwell, end of input)."""
        if self._queue:
            self._plan(final=True)

    # --- planning -------------------------------------------------------------------------------------

    def _check(self, moves: list[_Move]) -> None:
        """Workspace check and joint-limit caps of the moves not yet checked, in one batch."""
        todo = [m for m in moves if not m.checked]
        if not todo:
            return
        for m in todo:
            m.checked = True
        if self.robot is None:
            return
        counts = np.array([max(1, math.ceil(m.length / (self.check_spacing_m if m.kind != TURN
                                                         else self.check_spacing_rad)))
                           if m.kind != EXTRUDE else 1 for m in todo])
        include_start = not self._first_checked
        self._first_checked = True
        starts = np.array([m.start for m in todo])
        units = np.array([m.unit for m in todo])
        lengths = np.array([m.length for m in todo])
        owner = np.repeat(np.arange(len(todo)), counts)
        # Fractions i/k, i = 1..k per move (the start was the previous move's end, already checked).
        first = np.cumsum(counts) - counts
        frac = (np.arange(owner.size) - first[owner] + 1) / counts[owner]
        if include_start:
            owner = np.concatenate([[0], owner])
            frac = np.concatenate([[0.0], frac])
        tips = starts[owner] + units[owner] * (frac * lengths[owner])[:, None]
        ends = np.array([m.end for m in todo])
        tips[frac == 1.0] = ends[owner[frac == 1.0]]
        poses = tip_to_platform(tips, self.tool_offset_m)
        per_s = platform_rates(tips, units[owner], self.tool_offset_m)
        rates = self._joint_rates(tips, poses, per_s, todo, owner)
        worst = np.zeros(len(todo))
        np.maximum.at(worst, owner, rates)
        speed_max = self.winch_speed_max_rad_s
        accel_max = self.motion.winch_max_accel_rad_s2
        for m, w in zip(todo, worst, strict=True):
            if w <= 0.0:
                continue
            slowed = False
            if speed_max is not None and m.v_cap * w > speed_max:
                m.v_cap = speed_max / w
                slowed = True
            if accel_max and m.accel * w > accel_max:
                m.accel = accel_max / w
                slowed = True
            if slowed:
                self.stats.slowed_by_joints += 1

    def _joint_rates(self, tips, poses, per_s, todo, owner) -> np.ndarray:
        """Check poses (N, 6) against the model and return the largest winch rate per unit of path at each.

        A pose in a cell of the cache (check_spacing_m × check_spacing_rad, see `_CELL_SAFETY`) whose first
        pose passed with room to spare is not checked again, and its winch rates come from that pose's
        Jacobian; the others are checked one by one, and the first that fails raises.
        """
        robot = self.robot
        margin_cfg = getattr(robot, "margin", None)
        keys = None
        rates = np.empty(len(poses))
        miss = np.arange(len(poses))
        cache = self._jacobians
        if margin_cfg is not None:
            cells = np.floor(np.concatenate([tips[:, :3] / self.check_spacing_m, tips[:, 3:] / self.check_spacing_rad],
                                            axis=1)).astype(np.int64)
            keys = list(map(tuple, cells.tolist()))
            found = [cache.get(k) for k in keys]
            hit = np.array([j is not None for j in found])
            if hit.any():
                h = np.flatnonzero(hit)
                jac = np.stack([found[i] for i in h])  # (H, 8, 6)
                rates[h] = np.abs(np.einsum("hij,hj->hi", jac, per_s[h])).max(axis=1) * _CELL_RATE_FACTOR
                miss = np.flatnonzero(~hit)
        if miss.size == 0:
            return rates
        check = robot.check_poses(poses[miss])
        ok = np.asarray(check.ok, dtype=bool)
        if not ok.all():
            k = int(miss[np.flatnonzero(~ok)[0]])
            m = todo[owner[k]]
            j = int(np.flatnonzero(~ok)[0])
            raise GCodeError(self._pose_message(tips[k], int(check.cable[j]), str(check.reason[j])),
                             m.line_no, self.source)
        new = []
        margin = getattr(check, "margin_n", None)
        if keys is not None and margin is not None:
            safety = _CELL_SAFETY_N_PER_M * math.sqrt(3.0) * self.check_spacing_m + \
                _CELL_SAFETY_N_PER_RAD * math.sqrt(3.0) * self.check_spacing_rad
            seen = set()
            for j in np.flatnonzero(np.asarray(margin) >= margin_cfg + safety).tolist():
                key = keys[miss[j]]
                if key not in seen and key not in cache:
                    seen.add(key)
                    new.append((key, int(miss[j])))
        # one call: the rates along the moves at the checked poses, and the Jacobians of new cache cells
        # (winch rates are linear in the pose rate, so the six unit rates give the 8 × 6 Jacobian)
        stack_poses = poses[miss]
        stack_rates = per_s[miss]
        if new:
            rows = np.array([i for _, i in new])
            stack_poses = np.concatenate([stack_poses, np.repeat(poses[rows], 6, axis=0)])
            stack_rates = np.concatenate([stack_rates, np.tile(np.eye(6), (rows.size, 1))])
        out = np.asarray(robot.winch_rates(stack_poses, stack_rates))
        rates[miss] = np.abs(out[:miss.size]).max(axis=1)
        if new:
            if len(cache) + len(new) > _CACHE_CELLS:
                cache.clear()
            jac = out[miss.size:].reshape(len(new), 6, -1).transpose(0, 2, 1)
            for (key, _), jj in zip(new, jac, strict=True):
                cache[key] = jj
        return rates

    def _pose_message(self, tip, cable: int, reason: str) -> str:
        origin = self.volume.origin_m if self.volume is not None else np.zeros(3)
        g = (np.asarray(tip[:3]) - origin) * 1e3
        deg = np.degrees(tip[3:])
        where = (f"X{g[0]:.3f} Y{g[1]:.3f} Z{g[2]:.3f} A{deg[0]:.3f} B{deg[1]:.3f} C{deg[2]:.3f} "
                 "(G-code mm, deg)")
        who = f"cable {cable + 1}" if cable >= 0 else "no single cable"
        return f"pose {where} is not feasible: {who} limits it ({reason or 'infeasible'})"

    def _plan(self, final: bool) -> None:
        moves = self._queue
        self._check(moves)
        n = len(moves)
        n_commit = n if final else n - self.lookahead // 2
        if n_commit <= 0:
            return
        # Segments: [blend into move i], line of move i.
        kinds: list[int] = []
        owners: list[int] = []
        for i, m in enumerate(moves):
            if m.blend_in is not None:
                kinds.append(BLEND)
                owners.append(i)
            kinds.append(LINE)
            owners.append(i)
        kind = np.array(kinds)
        owner = np.array(owners)
        ns = kind.size
        length = np.array([m.length for m in moves])
        trim_in = np.array([m.trim_in for m in moves])
        trim_out = np.array([m.trim_out for m in moves])
        plan_trim_out = trim_out.copy()
        if not final:
            plan_trim_out[-1] = 0.5 * length[-1]  # the next move may still blend into the last one
        v_cap_m = np.array([m.v_cap for m in moves])
        acc_m = np.array([m.accel for m in moves])
        jerk_m = np.array([m.jerk for m in moves])
        seg_len = np.where(kind == LINE,
                           np.maximum(length[owner] - trim_in[owner] - plan_trim_out[owner], 0.0), 0.0)
        seg_v = v_cap_m[owner].copy()
        seg_a = acc_m[owner].copy()
        seg_j = jerk_m[owner].copy()
        junction = np.full(ns, np.inf)  # cap on the speed at the start of each segment
        blend_rows = np.flatnonzero(kind == BLEND)
        ctrl = table = None
        if blend_rows.size:
            bi = owner[blend_rows]
            prevs = [moves[i].blend_in[0] for i in bi]
            corner = np.array([p.end[:3] for p in prevs])
            u_in = np.array([p.u_xyz for p in prevs])
            u_out = np.array([moves[i].u_xyz for i in bi])
            dist = np.array([moves[i].blend_in[1] for i in bi])
            # Each blend's curve and arc-length table are computed once, when it first enters a plan.
            todo = [k for k, i in enumerate(bi) if moves[i].blend_geometry is None]
            if todo:
                new_ctrl = blending.control_points(corner[todo], u_in[todo], u_out[todo], dist[todo])
                _, new_table = blending.arc_length_table(new_ctrl)
                for row, k in enumerate(todo):
                    moves[bi[k]].blend_geometry = (new_ctrl[row], new_table[row])
            ctrl = np.array([moves[i].blend_geometry[0] for i in bi])
            table = np.array([moves[i].blend_geometry[1] for i in bi])
            kappa, g = blending.shape_bounds(np.array([moves[i].blend_in[2] for i in bi]), dist)
            a_b = np.minimum(acc_m[bi], [p.accel for p in prevs])
            j_b = np.minimum(jerk_m[bi], [p.jerk for p in prevs])
            v_b = np.minimum(blending.max_speed(kappa, g, a_b, j_b),
                             np.minimum(v_cap_m[bi], [p.v_cap for p in prevs]))
            seg_len[blend_rows] = table[:, -1]
            seg_v[blend_rows] = v_b
            seg_a[blend_rows] = 0.0  # constant speed on blends
            junction[blend_rows] = v_b
        # Junctions between lines without a blend: Klipper's square-corner / junction-deviation rule.
        line_rows = np.flatnonzero(kind == LINE)
        first_line = line_rows[owner[line_rows] > 0]
        plain = first_line[kind[first_line - 1] == LINE]
        if plain.size:
            junction[plain] = self._junction_speeds(moves, owner[plain])
        # Backward pass: end at rest at the end of the queue.
        v_start_max = np.empty(ns)
        v_next = 0.0
        reach = max_reachable_speed
        seg_len_l = seg_len.tolist()
        seg_v_l = seg_v.tolist()
        seg_a_l = seg_a.tolist()
        seg_j_l = seg_j.tolist()
        junction_l = junction.tolist()
        vs_l = [0.0] * ns
        for k in range(ns - 1, -1, -1):
            cap = min(seg_v_l[k], junction_l[k])
            v = reach(v_next, seg_len_l[k] * _REACH_MARGIN, seg_a_l[k], seg_j_l[k]) if seg_a_l[k] > 0 \
                else v_next
            v = min(v, cap)
            vs_l[k] = v
            v_next = v
        v_start_max[:] = vs_l
        # Forward pass from the fixed start speed.
        v0 = [0.0] * ns
        v1 = [0.0] * ns
        v = min(self._v_start, vs_l[0]) if ns else 0.0
        for k in range(ns):
            v = min(v, vs_l[k])
            v0[k] = v
            end_cap = vs_l[k + 1] if k + 1 < ns else 0.0
            if seg_a_l[k] > 0:
                v = min(reach(v, seg_len_l[k] * _REACH_MARGIN, seg_a_l[k], seg_j_l[k]), end_cap, seg_v_l[k])
            else:
                v = min(v, end_cap)
            v1[k] = v
        # Commit the segments of the first n_commit moves.
        commit = int(np.searchsorted(owner, n_commit, side="left"))
        if commit == 0:
            return
        seg = self._build_segments(moves, kind[:commit], owner[:commit], seg_len[:commit],
                                   seg_v[:commit], seg_a[:commit], seg_j[:commit], v0[:commit],
                                   v1[:commit], trim_in, trim_out, blend_rows[blend_rows < commit], ctrl,
                                   table)
        self._v_start = v1[commit - 1]
        for m in moves[:n_commit]:
            m.blend_in = None  # no chain of references back through the released moves
        self._queue = moves[n_commit:]
        self._release(seg, final=final)

    def _junction_speeds(self, moves: list[_Move], after: np.ndarray) -> np.ndarray:
        """Highest speed (m/s) at the junctions into moves[after] from the move before each (no blend)."""
        prev = [moves[i - 1] for i in after]
        cur = [moves[i] for i in after]
        both_xyz = np.array([p.kind == XYZ and c.kind == XYZ for p, c in zip(prev, cur, strict=True)])
        out = np.zeros(after.size)
        if not both_xyz.any():
            return out
        sel = np.flatnonzero(both_xyz)
        u0 = np.array([prev[i].u_xyz for i in sel])
        u1 = np.array([cur[i].u_xyz for i in sel])
        l0 = np.array([prev[i].length for i in sel])
        l1 = np.array([cur[i].length for i in sel])
        a0 = np.array([prev[i].accel for i in sel])
        a1 = np.array([cur[i].accel for i in sel])
        cos_theta = -(u0 * u1).sum(axis=1)  # Klipper's junction_cos_theta
        sin_d2 = np.sqrt(np.clip(0.5 * (1.0 - cos_theta), 0.0, 1.0))
        cos_d2 = np.sqrt(np.clip(0.5 * (1.0 + cos_theta), 0.0, 1.0))
        one_minus = 1.0 - sin_d2
        v2 = np.full(sel.size, np.inf)
        bend = (one_minus > 1e-12) & (cos_d2 > 1e-12)
        scv = self.square_corner_velocity_m_s
        r_jd = sin_d2[bend] / one_minus[bend]
        # junction_deviation·accel = scv²·(√2 − 1), the same for both moves.
        v2[bend] = r_jd * scv * scv * (math.sqrt(2.0) - 1.0)
        quarter_tan = 0.25 * sin_d2[bend] / cos_d2[bend]
        v2[bend] = np.minimum(v2[bend], 2.0 * l0[bend] * a0[bend] * quarter_tan)
        v2[bend] = np.minimum(v2[bend], 2.0 * l1[bend] * a1[bend] * quarter_tan)
        v2[cos_d2 <= 1e-12] = 0.0  # a full reversal stops
        v = np.sqrt(v2)
        # Jumps in the orientation rate and the extrusion ratio have their own corner speeds.
        ang_corner = self.motion.max_angular_velocity_rad_s * (scv / max(self.velocity_m_s, 1e-12))
        d_ang = np.array([math.dist(prev[i].u_ang, cur[i].u_ang) for i in sel])
        d_e = np.array([abs(prev[i].e_ratio - cur[i].e_ratio) for i in sel])
        with np.errstate(divide="ignore"):
            v = np.minimum(v, np.where(d_ang > 0, ang_corner / np.where(d_ang > 0, d_ang, 1.0), np.inf))
            v = np.minimum(v, np.where(d_e > 0, self.extruder_corner_velocity_m_s / np.where(d_e > 0, d_e, 1),
                                       np.inf))
        out[sel] = v
        return out

    def _profile(self, v0: float, v1: float, length: float, v_max: float, accel: float, jerk: float,
                 line_no: int):
        """(t (7,), j (7,), a (8,), v (8,), p (8,)) of the time-optimal 1-D profile over one segment."""
        if abs(v0 - v_max) <= 1e-12 * v_max and abs(v1 - v_max) <= 1e-12 * v_max:
            v = v_max
            return ([0.0, 0.0, 0.0, length / v, 0.0, 0.0, 0.0], [0.0] * 7, [0.0] * 8, [v] * 8,
                    [0.0, 0.0, 0.0, 0.0, length, length, length, length])
        inp = self._inp
        inp.current_velocity = [min(v0, v_max)]
        inp.target_velocity = [min(v1, v_max)]
        inp.target_position = [length]
        inp.max_velocity = [v_max]
        inp.max_acceleration = [accel]
        inp.max_jerk = [jerk]
        result = self._ruckig.calculate(inp, self._traj)
        self.stats.ruckig_calls += 1
        if result not in (Result.Working, Result.Finished):
            raise GCodeError(f"ruckig could not plan a segment ({result}): v0={v0:g} v1={v1:g} "
                             f"L={length:g} vmax={v_max:g} a={accel:g} j={jerk:g}", line_no, self.source)
        prof = self._traj.profiles[0][0]
        if prof.brake.duration > 0.0:
            raise GCodeError(f"internal: ruckig needed a brake profile (v0={v0:g} > vmax={v_max:g})", line_no,
                             self.source)
        return prof.t, prof.j, prof.a, prof.v, prof.p

    def _build_segments(self, moves, kind, owner, seg_len, seg_v, seg_a, seg_j, v0, v1, trim_in, trim_out,
                        blend_rows, ctrl, table) -> Segments:
        m = kind.size
        phase_t = np.zeros((m, 7))
        phase_j = np.zeros((m, 7))
        phase_a = np.zeros((m, 8))
        phase_v = np.zeros((m, 8))
        phase_p = np.zeros((m, 8))
        duration = np.zeros(m)
        keep = np.ones(m, dtype=bool)
        starts = np.array([moves[i].start for i in owner])
        ends = np.array([moves[i].end for i in owner])
        units = np.array([moves[i].unit for i in owner])
        e0m = np.array([moves[i].e0 for i in owner])
        e1m = np.array([moves[i].e1 for i in owner])
        ratio = np.array([moves[i].e_ratio for i in owner])
        ti = trim_in[owner]
        to = trim_out[owner]
        seg_start = starts + units * ti[:, None]
        seg_end = np.where((to > 0)[:, None], ends - units * to[:, None], ends)
        seg_e0 = e0m + ratio * ti
        seg_e1 = np.where(to > 0, e1m - ratio * to, e1m)
        direction = units.copy()
        # Blends run from the previous line's end to this line's start, at constant speed.
        b_ctrl = np.zeros((m, 6, 3))
        b_table = np.zeros((m, blending.TABLE_POINTS))
        if blend_rows.size:
            b_ctrl[blend_rows] = ctrl[: blend_rows.size]
            b_table[blend_rows] = table[: blend_rows.size]
            bo = owner[blend_rows]
            prevs = [moves[i].blend_in[0] for i in bo]
            prev_end = np.array([p.end for p in prevs])
            prev_unit = np.array([p.unit for p in prevs])
            prev_e1 = np.array([p.e1 for p in prevs])
            prev_ratio = np.array([p.e_ratio for p in prevs])
            d = np.array([moves[i].trim_in for i in bo])
            seg_end[blend_rows] = seg_start[blend_rows]
            seg_e1[blend_rows] = seg_e0[blend_rows]
            seg_start[blend_rows] = prev_end - prev_unit * d[:, None]
            seg_e0[blend_rows] = prev_e1 - prev_ratio * d
            direction[blend_rows] = 0.0
        for k in range(m):
            length = float(seg_len[k])
            if kind[k] == BLEND:
                v = v0[k]
                if not v > 0.0:
                    raise GCodeError("internal: a blend planned at zero speed", moves[owner[k]].line_no,
                                     self.source)
                dur = length / v
                phase_t[k, 3] = dur
                phase_v[k] = v
                phase_p[k, 4:] = length
                duration[k] = dur
                continue
            if length <= _EPS_M * 1e-3:
                keep[k] = False
                continue
            t, j, a, vv, p = self._profile(v0[k], v1[k], length, float(seg_v[k]), float(seg_a[k]),
                                           float(seg_j[k]), moves[owner[k]].line_no)
            phase_t[k] = t
            phase_j[k] = j
            phase_a[k] = a
            phase_v[k] = vv
            phase_v[k, 7] = min(v1[k], float(seg_v[k]))  # the planned end speed, not its rounding
            phase_p[k] = p
            duration[k] = sum(t)
        line_no = np.array([moves[i].line_no for i in owner])
        offset = np.array([moves[i].offset for i in owner])
        seg_len = np.asarray(seg_len, dtype=float)
        if not keep.all():
            sel = np.flatnonzero(keep)
            kind, duration, seg_len = kind[sel], duration[sel], seg_len[sel]
            phase_t, phase_j, phase_a, phase_v, phase_p = (x[sel] for x in (phase_t, phase_j, phase_a,
                                                                          phase_v, phase_p))
            seg_start, seg_end, direction = seg_start[sel], seg_end[sel], direction[sel]
            seg_e0, seg_e1, line_no, offset = seg_e0[sel], seg_e1[sel], line_no[sel], offset[sel]
            b_ctrl, b_table = b_ctrl[sel], b_table[sel]
        t0 = self._t + np.concatenate([[0.0], np.cumsum(duration)[:-1]])
        seg = Segments(kind=kind, t0_s=t0, duration_s=duration, phase_t=phase_t, phase_j=phase_j,
                       phase_a=phase_a, phase_v=phase_v, phase_p=phase_p, start=seg_start, end=seg_end,
                       direction=direction, length=seg_len, e0=seg_e0, e1=seg_e1, line_no=line_no,
                       offset=offset, blend_ctrl=b_ctrl, blend_table=b_table,
                       first_index=self._segment_count)
        self._segment_count += len(seg)
        st = self.stats
        st.segments += len(seg)
        st.blends += int((kind == BLEND).sum())
        st.filament_m += float((seg_e1 - seg_e0).sum())
        moving_xyz = (kind == BLEND) | (np.abs(direction[:, :3]).sum(axis=1) > 0)
        st.path_length_m += float(seg_len[moving_xyz].sum())
        if moving_xyz.any():
            st.max_speed_m_s = max(st.max_speed_m_s, float(phase_v[moving_xyz].max()))
        return seg

    def _release(self, seg: Segments, final: bool) -> None:
        """Advance the clock over seg and hand its samples to the sink."""
        if len(seg) == 0:
            return
        t_end = float(seg.t0_s[-1] + seg.duration_s[-1])
        if self.sink is not None:
            period = self.period_s
            last = math.ceil(t_end / period - 1e-9) if final else math.ceil(t_end / period - 1e-9) - 1
            k = np.arange(self._next_sample, last + 1)
            if k.size:
                times = k * period
                at = np.minimum(times, t_end)
                if final:
                    at[-1] = t_end  # the last sample is the end pose, even when t_end is a hair past the grid
                block = sample(seg, at, self.tool_offset_m)
                block.t_s = times
                self.stats.samples += k.size
                self._next_sample = int(last) + 1
                self.sink(block)
        if final:
            # Rest until the next grid point so every sample stays on the control-period grid.
            t_end = max(t_end, math.ceil(t_end / self.period_s - 1e-9) * self.period_s)
        self._t = t_end
        self.stats.print_time_s = t_end


def _segments_dwell(pose: np.ndarray, e_m: float, seconds: float, t0: float, line_no: int, offset: int,
                    first_index: int) -> Segments:
    z8 = np.zeros((1, 8))
    z7 = np.zeros((1, 7))
    t = z7.copy()
    t[0, 3] = seconds
    return Segments(kind=np.array([DWELL]), t0_s=np.array([t0]), duration_s=np.array([seconds]), phase_t=t,
                    phase_j=z7, phase_a=z8, phase_v=z8.copy(), phase_p=z8.copy(), start=pose[None, :],
                    end=pose[None, :], direction=np.zeros((1, 6)), length=np.zeros(1), e0=np.array([e_m]),
                    e1=np.array([e_m]), line_no=np.array([line_no]), offset=np.array([offset]),
                    blend_ctrl=np.zeros((1, 6, 3)), blend_table=np.zeros((1, blending.TABLE_POINTS)),
                    first_index=first_index)
