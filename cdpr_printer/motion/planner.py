"""The look-ahead planner: moves in, jerk-limited time-optimal segments and setpoint blocks out.

Moves arrive as nozzle-tip poses (m, rad) with a filament position (m) and a feed rate (m/s). Their speed
and acceleration are capped by the Cartesian, angular, extruder and volumetric limits here, and by the
machine model (`protocols.MotionModel`: the poses sampled along each move are checked and the joint limits
become per-move caps). Corners within the blend tolerance become quintic blends run at constant speed
(`blending.py`) where that is not slower than the square-corner rule (`junctions.corner_speeds`), which
caps the other junctions. A backward and a forward pass over the bounded queue make every segment's end
speed reachable from its start speed with a jerk-limited acceleration (`junctions.max_reachable_speed`),
then ruckig computes the time-optimal 1-D profile of each segment (`profiles.py`), which
`trajectory.sample` evaluates at the control period.

    Planner(motion, extruder, platform, volume=None, model=None, sink=None, ...)   (see the class)
        lookahead_moves (default motion.lookahead_moves), commit_moves (released when the queue fills:
        half of it by default, 1 = commit as you go); queued_moves: the queue's depth now
    Planner.of(machine, model=None, sink=None, source=None)   with a Machine's motion, extruder, platform, volume
    add_move(target (6,), e_m, feed_m_s, line_no, offset); dwell(seconds); flush(); set_position(tip (6,), e_m)
    add_moves(targets (N, 6), e_m, feed_m_s, line_no, offset (N,))   N add_move calls in one, the same rows
    InfeasibleMoveError(GCodeError): raised by add_move/flush when the model rejects a pose; .failure
    set_limits(...), limits() -> dict; position -> (6,); stats: PlanStats
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cdpr_printer.errors import GCodeError
from cdpr_printer.motion import blending
from cdpr_printer.motion import moves as mq
from cdpr_printer.motion.junctions import corner_speeds
from cdpr_printer.motion.moves import EXTRUDE, TRAVEL, TURN, MoveQueue
from cdpr_printer.motion.profiles import Profiler, SegmentPlan, build_segments, dwell_segment
from cdpr_printer.motion.protocols import MotionModel, MoveFailure, PathSamples
from cdpr_printer.motion.trajectory import (
    BLEND,
    LINE,
    Segments,
    SetpointBlock,
    platform_rates,
    sample,
    tip_to_platform,
)

_EPS_M = 1e-12
_THIRD = 1.0 / 3.0
_REACH_MARGIN = 1.0 - 1e-9  # plan speed changes over a hair less than the distance ruckig gets
BLEND_SHARE = 0.25  # the most of a line a blend may take at each end


class InfeasibleMoveError(GCodeError):
    """The machine model rejected a pose along a move: failure says where (the sample), what and how far."""

    def __init__(self, message: str, failure: MoveFailure, line_no: int | None = None, source: str | None = None):
        super().__init__(message, line_no, source)
        self.failure = failure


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


class Planner:
    """Bounded look-ahead queue from moves to time-parameterised segments and setpoint blocks.

    motion, extruder, platform, volume: from machine.py. model: the machine model (`MotionModel`) or None
    to skip workspace checks and joint limits. sink: called with each `SetpointBlock` as it is released;
    None plans without sampling. check_spacing_m / check_spacing_rad: distance between the poses handed to
    the model along a move (m of tip travel; rad for pure turns). blend_e_ratio_tolerance: corners are
    blended only where the two moves' E per mm differ by less than this fraction (the blend then spreads
    their filament evenly over its length). model_batch_moves: hand the model the poses of this many moves
    (at least the look-ahead) at once, ahead of planning them; the plans are the same, but the blocks go
    to the sink later and a rejected pose is raised when its batch is checked, so it is for models that
    reject nothing (the pre-flight check's). None: the moves of each plan, as they enter the queue.
    """

    @classmethod
    def of(cls, machine, model: MotionModel | None = None, sink: Callable[[SetpointBlock], None] | None = None,
           source: str | None = None, **options) -> Planner:
        """The planner of a `Machine` (config/machine.py): its motion limits, extruder, platform and box."""
        return cls(machine.motion, machine.extruder, machine.platform, machine.volume, model, sink=sink,
                   source=source, **options)

    def __init__(self, motion, extruder, platform, volume=None, model: MotionModel | None = None,
                 sink: Callable[[SetpointBlock], None] | None = None,
                 check_spacing_m: float = 0.01, check_spacing_rad: float = 0.02,
                 extruder_jerk_m_s3: float | None = None,
                 extruder_corner_velocity_m_s: float = 0.001,
                 blend_e_ratio_tolerance: float = 0.05,
                 source: str | None = None, lookahead_moves: int | None = None,
                 commit_moves: int | None = None, model_batch_moves: int | None = None):
        self.motion = motion
        self.extruder = extruder
        self.platform = platform
        self.volume = volume
        self.model = model
        self.sink = sink
        self.source = source
        self.tool_offset_m = np.asarray(platform.tool_offset_m, dtype=float)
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
        self.lookahead = max(4, int(motion.lookahead_moves if lookahead_moves is None else lookahead_moves))
        # moves released each time the queue fills: half of it by default; 1 commits as it goes (serve)
        self.commit_moves = self.lookahead - self.lookahead // 2 if commit_moves is None else \
            min(self.lookahead, max(1, int(commit_moves)))
        self.period_s = motion.control_period_s
        self.stats = PlanStats()
        self._moves = MoveQueue(self.lookahead)
        self._batch = max(self.lookahead, int(model_batch_moves)) if model_batch_moves else 0
        self._take = self.lookahead  # plan (or check a batch) when this many moves are pending
        self._decided = 0  # the corners into queue[1:_decided] are decided (blended or not)
        self._pos = [0.0] * 6
        self._e = 0.0
        self._v_start = 0.0  # fixed speed at the start of the queue
        self._t = 0.0  # end time of what was released
        self._next_sample = 0  # index of the next sample on the control-period grid
        self._segment_count = 0
        self._first_checked = False
        self._profiler = Profiler()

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
        if self._batch and len(self._moves):
            self._advance(final=False)  # the plans due so far use the limits they would have used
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

    @property
    def queued_moves(self) -> int:
        """Moves in the look-ahead queue, not yet released to the sink."""
        return len(self._moves)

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
        # `if x < v: v = x` is min(v, x) (the same value, NaN included) without the call
        if l_xyz > _EPS_M:
            kind, length = TRAVEL, l_xyz
            v = feed_m_s
            if self.velocity_m_s < v:
                v = self.velocity_m_s
            a, j = self.accel_m_s2, self.jerk_m_s3
            if l_ang > 0.0:
                r = l_ang / l_xyz
                v = min(v, motion.max_angular_velocity_rad_s / r)
                a = min(a, motion.max_angular_accel_rad_s2 / r)
                j = min(j, motion.max_angular_jerk_rad_s3 / r)
            if de != 0.0:
                r = abs(de) / l_xyz
                x = self.extruder_velocity_m_s / r
                if x < v:
                    v = x
                x = ext.max_accel_m_s2 / r
                if x < a:
                    a = x
                x = self.extruder_jerk_m_s3 / r
                if x < j:
                    j = x
                if de > 0.0 and ext.max_volumetric_m3_s > 0:
                    x = ext.max_volumetric_m3_s / (r * self.filament_area_m2)
                    if x < v:
                        v = x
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
        if kind == TRAVEL:
            ux, uy, uz = dx / l_xyz, dy / l_xyz, dz / l_xyz
        else:
            ux = uy = uz = 0.0
        # One row in the order of moves.py's columns; the corner into it is decided when the queue is planned.
        queue = self._moves
        pending = queue.pending
        pending.append((*start, *end, dx * inv, dy * inv, dz * inv, da * inv, db * inv, dc * inv, ux, uy, uz,
                        self._e, e_m, de * inv, length, v, a, j, kind, line_no, offset))
        self._pos = end
        self._e = e_m
        self.stats.moves += 1
        if len(pending) >= self._take:
            self._advance(final=False)

    def add_moves(self, targets, e_m, feed_m_s, line_no, offset) -> None:
        """`add_move` of N moves in order, the same rows bit for bit (numpy, the same float operations): targets
        (N, 6) m/rad, e_m, feed_m_s, line_no, offset (N,).

        Moves are queued in runs up to the point where the queue plans, as add_move plans it. A move that
        raises (its speed would not be > 0; the model rejects a pose when the plan it starts is made) raises
        as add_move would, with everything before it queued and, for the speed, nothing of it; the error's
        `move_index` says which move (the moves after it are not queued)."""
        ends = np.asarray(targets, dtype=float).reshape(-1, 6)
        n = ends.shape[0]
        if not n:
            return
        e1 = np.asarray(e_m, dtype=float).reshape(n)
        feed = np.asarray(feed_m_s, dtype=float).reshape(n)
        starts = np.empty_like(ends)
        starts[0] = self._pos
        starts[1:] = ends[:-1]
        e0 = np.empty(n)
        e0[0] = self._e
        e0[1:] = e1[:-1]
        d = ends - starts
        dx, dy, dz, da, db, dc = d.T
        l_xyz = np.sqrt(dx * dx + dy * dy + dz * dz)
        l_ang = np.sqrt(da * da + db * db + dc * dc)
        de = e1 - e0
        ade = np.abs(de)
        motion, ext = self.motion, self.extruder
        travel = l_xyz > _EPS_M
        turn = ~travel & (l_ang > 1e-12)
        extrude = ~travel & ~turn & (ade > 1e-15)
        moving = travel | turn | extrude
        where = np.where
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            # TRAVEL: `if x < v: v = x` as where(x < v, x, v), in add_move's order
            vel = self.velocity_m_s
            v = where(vel < feed, vel, feed)
            a = np.full(n, self.accel_m_s2)
            j = np.full(n, self.jerk_m_s3)
            r = l_ang / l_xyz
            tilt = travel & (l_ang > 0.0)
            zero_div = tilt & (r == 0.0)  # where add_move's float division raises ZeroDivisionError
            if tilt.any():
                x = motion.max_angular_velocity_rad_s / r
                v = where(tilt & (x < v), x, v)
                x = motion.max_angular_accel_rad_s2 / r
                a = where(tilt & (x < a), x, a)
                x = motion.max_angular_jerk_rad_s3 / r
                j = where(tilt & (x < j), x, j)
            feeds = travel & (de != 0.0)
            r = ade / l_xyz
            zero_div |= feeds & (r == 0.0)
            x = self.extruder_velocity_m_s / r
            v = where(feeds & (x < v), x, v)
            x = ext.max_accel_m_s2 / r
            a = where(feeds & (x < a), x, a)
            x = self.extruder_jerk_m_s3 / r
            j = where(feeds & (x < j), x, j)
            if ext.max_volumetric_m3_s > 0:
                x = ext.max_volumetric_m3_s / (r * self.filament_area_m2)
                zero_div |= feeds & (de > 0.0) & (r * self.filament_area_m2 == 0.0)
                v = where(feeds & (de > 0.0) & (x < v), x, v)
            if turn.any():
                vt = np.full(n, motion.max_angular_velocity_rad_s)
                at = np.full(n, motion.max_angular_accel_rad_s2)
                jt = np.full(n, motion.max_angular_jerk_rad_s3)
                r = ade / l_ang
                x = self.extruder_velocity_m_s / r
                ok = de != 0.0
                zero_div |= turn & ok & (r == 0.0)
                vt = where(ok & (x < vt), x, vt)
                x = ext.max_accel_m_s2 / r
                at = where(ok & (x < at), x, at)
                x = self.extruder_jerk_m_s3 / r
                jt = where(ok & (x < jt), x, jt)
                v, a, j = where(turn, vt, v), where(turn, at, a), where(turn, jt, j)
            if extrude.any():
                ev = self.extruder_velocity_m_s
                v = where(extrude, where(ev < feed, ev, feed), v)
                a = where(extrude, ext.max_accel_m_s2, a)
                j = where(extrude, self.extruder_jerk_m_s3, j)
            length = where(travel, l_xyz, where(turn, l_ang, ade))
            inv = 1.0 / length
            unit = d * inv[:, None]
            u_xyz = where(travel[:, None], d[:, :3] / l_xyz[:, None], 0.0)
            e_ratio = de * inv
        kind = where(travel, float(TRAVEL), where(turn, float(TURN), float(EXTRUDE)))
        bad = np.flatnonzero(moving & (zero_div | ~(v > 0.0)))
        stop = int(bad[0]) if bad.size else n
        rows = np.empty((n, mq.ROW))
        rows[:, mq.START] = starts
        rows[:, mq.END] = ends
        rows[:, mq.UNIT] = unit
        rows[:, mq.U_XYZ] = u_xyz
        rows[:, mq.E0] = e0
        rows[:, mq.E1] = e1
        rows[:, mq.E_RATIO] = e_ratio
        rows[:, mq.LENGTH] = length
        rows[:, mq.V_CAP] = v
        rows[:, mq.ACCEL] = a
        rows[:, mq.JERK] = j
        rows[:, mq.KIND] = kind
        rows[:, mq.LINE_NO] = line_no
        rows[:, mq.OFFSET] = offset
        take = np.flatnonzero(moving[:stop])  # the rows to queue, in order; the others only move the position
        q = self._moves
        if q.pending:
            q.chunks.append(np.array(q.pending, dtype=float))
            self._take -= len(q.pending)  # the trigger below counts the tuples only
            q.pending.clear()
        at = 0
        try:
            while at < take.size:
                k = min(self._take, take.size - at)
                sel = take[at:at + k]
                q.chunks.append(rows[sel])
                at += k
                self._take -= k
                last = int(sel[-1])
                self.stats.moves += k
                if self._take <= 0:
                    self._pos = ends[last].tolist()
                    self._e = float(e1[last])
                    self._advance(final=False)
        except Exception as err:
            err.move_index = last
            raise
        end = stop - 1
        if end >= 0:
            self._pos = ends[end].tolist()
            self._e = float(e1[end])
        if stop < n:
            if zero_div[stop]:
                err = ZeroDivisionError("float division by zero")
            else:
                err = GCodeError(f"move speed would be {float(v[stop]):g} m/s; check F and the limits",
                                 int(line_no[stop]), self.source)
            err.move_index = stop
            raise err

    # --- stopping -------------------------------------------------------------------------------------

    def dwell(self, seconds: float, line_no: int = 0, offset: int = 0) -> None:
        """Stop, then hold the pose for seconds."""
        self.flush()
        if seconds <= 0:
            return
        end = np.array(self._pos)
        seg = dwell_segment(end, self._e, seconds, self._t, line_no, offset, self._segment_count)
        self._segment_count += 1
        self.stats.dwells += 1
        self._release(seg, final=True)

    def flush(self) -> None:
        """Plan and release everything queued, ending at rest (M400, dwell, end of input)."""
        if len(self._moves):
            self._advance(final=True)

    # --- blend decisions ------------------------------------------------------------------------------

    def _corner_caps(self) -> tuple[float, float]:
        """The orientation-rate and extrusion-ratio jumps allowed at a corner (rad/s, m/s of filament)."""
        scv = self.square_corner_velocity_m_s
        return self.motion.max_angular_velocity_rad_s * (scv / max(self.velocity_m_s, 1e-12)), \
            self.extruder_corner_velocity_m_s

    def _decide_blends(self, q: MoveQueue) -> None:
        """Decide whether the corners into the queued moves from _decided on are blended (the speed is set
        when planning).

        A corner is blended where both moves travel in xyz without turning, extrude at nearly the same
        rate, turn by at most 135°, and the blend is not slower than the corner speed without it."""
        lo = max(1, self._decided)
        n = q.n
        self._decided = n
        tol = self.motion.blend_tolerance_m
        if tol <= 0 or lo >= n:
            return
        rows = q.rows
        cur = np.arange(lo, n) + 1  # rows of the moves, and of the ones before them
        prev = cur - 1
        kind, u_xyz, u_ang, e_ratio = rows[:, mq.KIND], rows[:, mq.U_XYZ], rows[:, mq.U_ANG], rows[:, mq.E_RATIO]
        r0, r1 = e_ratio[prev], e_ratio[cur]
        cos = (u_xyz[prev] * u_xyz[cur]).sum(axis=1)
        # Both travel, or both extrude at nearly the same rate (slicers round E, so never exactly).
        cand = (kind[prev] == TRAVEL) & (kind[cur] == TRAVEL) & ~u_ang[prev].any(axis=1) \
            & ~u_ang[cur].any(axis=1) & ((r0 == 0.0) == (r1 == 0.0)) \
            & ~(np.abs(r0 - r1) > self.blend_e_ratio_tolerance * np.maximum(np.abs(r0), np.abs(r1))) \
            & (cos <= 1.0 - 1e-10) & (cos >= -0.7)  # straight on: nothing to blend; > 135°: junction rule
        ks = np.flatnonzero(cand)
        if not ks.size:
            return
        i, p = cur[ks], prev[ks]
        length, accel, jerk, v_cap = rows[:, mq.LENGTH], rows[:, mq.ACCEL], rows[:, mq.JERK], rows[:, mq.V_CAP]
        # math.acos and math.sin per corner (numpy's SIMD versions may differ in the last bit)
        # (the candidates' cos lie in [-0.7, 1 − 1e-10], so no clip; 0.5·θ in numpy is the same product)
        theta = np.array(list(map(math.acos, cos[ks].tolist())))
        half_sin = np.array(list(map(math.sin, (0.5 * theta).tolist())))
        with np.errstate(divide="ignore"):
            d = np.where(half_sin <= 0.0, np.inf, tol / (blending.MID_DEVIATION * half_sin))
        # A quarter of each line at most: the rest is where the speed can change (blends keep it).
        d = np.minimum(np.minimum(d, BLEND_SHARE * length[p]), BLEND_SHARE * length[i])
        keep = np.flatnonzero(d >= 1e-7)
        if not keep.size:
            return
        i, p, d, theta = i[keep], p[keep], d[keep], theta[keep]
        v_blend = np.minimum(np.minimum(blending.estimated_speeds(theta, d, np.minimum(accel[p], accel[i]),
                                                                  np.minimum(jerk[p], jerk[i])),
                                        v_cap[p]), v_cap[i])
        ang_corner, e_corner = self._corner_caps()
        corner = corner_speeds(u_xyz[p], u_xyz[i], length[p], accel[p], length[i], accel[i],
                               np.linalg.norm(u_ang[p] - u_ang[i], axis=1), np.abs(e_ratio[p] - e_ratio[i]),
                               self.square_corner_velocity_m_s, ang_corner, e_corner)
        corner = np.minimum(corner, np.minimum(v_cap[p], v_cap[i]))
        # Blend only where that is not slower than the corner speed without a blend.
        yes = v_blend >= corner
        ii, pp, dd = i[yes], p[yes], d[yes]
        rows[pp, mq.TRIM_OUT] = dd
        rows[ii, mq.TRIM_IN] = dd
        rows[ii, mq.BLEND] = 1.0
        rows[ii, mq.TURN_RAD] = theta[yes]

    # --- the machine model ----------------------------------------------------------------------------

    def _check(self, rows: np.ndarray) -> None:
        """Hand the poses along the moves of rows (K, COLUMNS) (not yet checked) to the model in one batch;
        write its caps into their CAP_V and CAP_A columns (inf without a model)."""
        rows[:, mq.CHECKED] = 1.0
        if self.model is None or not rows.shape[0]:
            rows[:, mq.CAP_V] = rows[:, mq.CAP_A] = np.inf
            return
        todo = np.arange(rows.shape[0])
        kind, lengths = rows[:, mq.KIND], rows[:, mq.LENGTH]
        spacing = np.where(kind == TURN, self.check_spacing_rad, self.check_spacing_m)
        counts = np.where(kind == EXTRUDE, 1, np.maximum(1, np.ceil(lengths / spacing))).astype(int)
        include_start = not self._first_checked
        self._first_checked = True
        starts, units, ends = rows[:, mq.START], rows[:, mq.UNIT], rows[:, mq.END]
        owner = np.repeat(np.arange(todo.size), counts)
        # Fractions i/k, i = 1..k per move (the start was the previous move's end, already checked).
        first_sample = np.cumsum(counts) - counts
        frac = (np.arange(owner.size) - first_sample[owner] + 1) / counts[owner]
        if include_start:
            owner = np.concatenate([[0], owner])
            frac = np.concatenate([[0.0], frac])
        tips = starts[owner] + units[owner] * (frac * lengths[owner])[:, None]
        tips[frac == 1.0] = ends[owner[frac == 1.0]]
        samples = PathSamples(poses=tip_to_platform(tips, self.tool_offset_m),
                              rates=platform_rates(tips, units[owner], self.tool_offset_m), move=owner,
                              moves=todo.size)
        limits = self.model.limit_moves(samples)
        if limits.failure is not None:
            f = limits.failure
            raise InfeasibleMoveError(self._pose_message(tips[f.sample], f), f, int(rows[f.move, mq.LINE_NO]),
                                      self.source)
        rows[:, mq.CAP_V] = limits.speed
        rows[:, mq.CAP_A] = limits.accel

    def _apply_caps(self, q: MoveQueue, first: int) -> None:
        """Lower the limits of the queued moves from first on to the model's caps (checking them first where
        that is not done yet), after their corners are decided."""
        rows = q.rows[first + 1:q.n + 1]
        if not rows.shape[0]:
            return
        if not rows[:, mq.CHECKED].all():
            self._check(rows)
        if self.model is None:
            return
        speed, accel = rows[:, mq.CAP_V], rows[:, mq.CAP_A]
        v_cap, a_cap = rows[:, mq.V_CAP], rows[:, mq.ACCEL]
        slow_v, slow_a = v_cap > speed, a_cap > accel
        rows[slow_v, mq.V_CAP] = speed[slow_v]
        rows[slow_a, mq.ACCEL] = accel[slow_a]
        self.stats.slowed_by_joints += int((slow_v | slow_a).sum())

    def _pose_message(self, tip, failure: MoveFailure) -> str:
        origin = self.volume.origin_m if self.volume is not None else np.zeros(3)
        g = (np.asarray(tip[:3]) - origin) * 1e3
        deg = np.degrees(tip[3:])
        where = (f"X{g[0]:.3f} Y{g[1]:.3f} Z{g[2]:.3f} A{deg[0]:.3f} B{deg[1]:.3f} C{deg[2]:.3f} "
                 "(G-code mm, deg)")
        return f"pose {where} is not feasible: {failure.joint_name} limits it ({failure.reason or failure.limit})"

    # --- planning -------------------------------------------------------------------------------------

    def _advance(self, final: bool) -> None:
        """Stage the pending moves (checked by the model here when batching), then make the plans due: one
        each time the queue holds lookahead moves, and with final the last one, ending at rest."""
        q = self._moves
        lookahead = self.lookahead
        try:
            block = q.stage()
            if self._batch and block.shape[0]:
                self._check(block)
            q.push_ready(block)
            while q.n + q.ready_left >= lookahead:
                self._plan(q.admit(lookahead - q.n), final=False)
                if q.n >= lookahead:
                    break  # nothing was released (cannot happen with commit_moves >= 1)
            if final and len(q):
                self._plan(q.admit(q.ready_left), final=True)
        finally:  # after a rejected pose too: the next move plans the queue again, as before the batching
            self._take = self._batch or max(1, lookahead - q.n)

    def _plan(self, first_new: int, final: bool) -> None:
        """Plan the queue, whose moves from first_new on are new in it, and release what is committed."""
        q = self._moves
        self._decide_blends(q)
        self._apply_caps(q, first_new)
        n = q.n
        n_commit = n if final else n - (self.lookahead - self.commit_moves)
        if n_commit <= 0:
            return
        rows = q.rows
        cur = rows[1:n + 1]
        # Segments: [blend into move i], line of move i.
        blended = cur[:, mq.BLEND] != 0.0
        per_move = 1 + blended
        owner = np.repeat(np.arange(n), per_move)
        ns = owner.size
        blend_rows = (np.cumsum(per_move) - per_move)[blended]
        kind = np.full(ns, LINE)
        kind[blend_rows] = BLEND
        length, trim_in = cur[:, mq.LENGTH], cur[:, mq.TRIM_IN]
        plan_trim_out = cur[:, mq.TRIM_OUT].copy()
        if not final:
            plan_trim_out[-1] = 0.5 * length[-1]  # the next move may still blend into the last one
        seg_len = np.where(kind == LINE,
                           np.maximum(length[owner] - trim_in[owner] - plan_trim_out[owner], 0.0), 0.0)
        seg_v = cur[owner, mq.V_CAP]
        seg_a = cur[owner, mq.ACCEL]
        seg_j = cur[owner, mq.JERK]
        junction = np.full(ns, np.inf)  # cap on the speed at the start of each segment
        ctrl = table = None
        if blend_rows.size:
            bi = np.flatnonzero(blended)  # the moves blended into; rows[bi + 1] and the ones before, rows[bi]
            dist = trim_in[bi]
            # Each blend's curve and arc-length table are computed once, when it first enters a plan.
            todo = bi[~q.has_geometry[bi + 1]]
            if todo.size:
                new_ctrl = blending.control_points(rows[todo, 6:9], rows[todo, mq.U_XYZ], rows[todo + 1, mq.U_XYZ],
                                                   rows[todo + 1, mq.TRIM_IN])
                _, new_table = blending.arc_length_table(new_ctrl)
                q.ctrl[todo + 1] = new_ctrl
                q.table[todo + 1] = new_table
                q.has_geometry[todo + 1] = True
            ctrl = q.ctrl[bi + 1]
            table = q.table[bi + 1]
            kappa, g = blending.shape_bounds(cur[bi, mq.TURN_RAD], dist)
            a_b = np.minimum(cur[bi, mq.ACCEL], rows[bi, mq.ACCEL])
            j_b = np.minimum(cur[bi, mq.JERK], rows[bi, mq.JERK])
            v_b = np.minimum(blending.max_speed(kappa, g, a_b, j_b),
                             np.minimum(cur[bi, mq.V_CAP], rows[bi, mq.V_CAP]))
            seg_len[blend_rows] = table[:, -1]
            seg_v[blend_rows] = v_b
            seg_a[blend_rows] = 0.0  # constant speed on blends
            junction[blend_rows] = v_b
        # Junctions between lines without a blend: the corner speed, 0 unless both moves travel in xyz.
        line_rows = np.flatnonzero(kind == LINE)
        first_line = line_rows[owner[line_rows] > 0]
        plain = first_line[kind[first_line - 1] == LINE]
        if plain.size:
            c = owner[plain] + 1  # rows of the moves, and of the ones before them
            both = (rows[c - 1, mq.KIND] == TRAVEL) & (rows[c, mq.KIND] == TRAVEL)
            v_plain = np.zeros(plain.size)
            if both.any():
                c = c[both]
                p = c - 1
                ang_corner, e_corner = self._corner_caps()
                u_ang, e_ratio = rows[:, mq.U_ANG], rows[:, mq.E_RATIO]
                v_plain[both] = corner_speeds(rows[p, mq.U_XYZ], rows[c, mq.U_XYZ], rows[p, mq.LENGTH],
                                              rows[p, mq.ACCEL], rows[c, mq.LENGTH], rows[c, mq.ACCEL],
                                              np.linalg.norm(u_ang[p] - u_ang[c], axis=1),
                                              np.abs(e_ratio[p] - e_ratio[c]), self.square_corner_velocity_m_s,
                                              ang_corner, e_corner)
            junction[plain] = v_plain
        # Commit the segments of the first n_commit moves.
        commit = int(np.searchsorted(owner, n_commit, side="left"))
        if commit == 0:
            return
        v0, v1 = self._passes(seg_len, seg_v, seg_a, seg_j, junction, commit)
        plan = SegmentPlan(kind=kind[:commit], owner=owner[:commit], length=seg_len[:commit], v_max=seg_v[:commit],
                           accel=seg_a[:commit], jerk=seg_j[:commit], v0=v0[:commit], v1=v1[:commit],
                           blend_rows=blend_rows[blend_rows < commit], blend_ctrl=ctrl, blend_table=table)
        seg = build_segments(plan, q, self._profiler, self._t, self._segment_count, self.source)
        self._count(seg)
        self._v_start = v1[commit - 1]
        q.release(n_commit)
        self._decided -= n_commit
        self._release(seg, final=final)

    def _passes(self, seg_len, seg_v, seg_a, seg_j, junction, commit: int | None = None) -> tuple[list, list]:
        """Start and end speeds (S,) of the segments: a backward pass from rest at the end of the queue and a
        forward pass from the fixed start speed, each change reachable with the segment's accel and jerk. The
        forward pass stops after the first `commit` segments (the ones released; the rest stay 0)."""
        ns = seg_len.size
        sqrt = math.sqrt
        seg_len_l = seg_len.tolist()
        seg_v_l = seg_v.tolist()
        seg_a_l = seg_a.tolist()
        seg_j_l = seg_j.tolist()
        junction_l = junction.tolist()
        vs_l = [0.0] * ns
        v_next = 0.0
        # reach(v, ...) >= v, so where the cap is at most the speed to reach, the cap is the answer and the
        # speed to reach is not computed (the same speeds, bit for bit).
        for k in range(ns - 1, -1, -1):
            cap = seg_v_l[k]
            if junction_l[k] < cap:
                cap = junction_l[k]
            if cap <= v_next:
                v_next = cap
            elif seg_a_l[k] > 0:
                # max_reachable_speed inline (its expressions, so the same floats; no call per segment)
                a, length = seg_a_l[k], seg_len_l[k] * _REACH_MARGIN
                if not length <= 0.0:
                    aj = a * a / seg_j_l[k]
                    c = v_next * aj - v_next * v_next - 2.0 * a * length
                    v = 0.5 * (-aj + sqrt(aj * aj - 4.0 * c))
                    if not v - v_next >= aj:  # the triangle (accel not reached)
                        pp = 2.0 * v_next
                        qq = length * sqrt(seg_j_l[k])
                        disc = sqrt(0.25 * qq * qq + pp * pp * pp / 27.0)
                        u = 0.5 * qq + disc
                        w = 0.5 * qq - disc
                        x = u ** _THIRD - (-w) ** _THIRD if w < 0 else u ** _THIRD + w ** _THIRD
                        v = v_next + x * x
                else:
                    v = v_next
                if v < cap:
                    v_next = v
                else:
                    v_next = cap
            vs_l[k] = v_next
        v0 = [0.0] * ns
        v1 = [0.0] * ns
        v = min(self._v_start, vs_l[0]) if ns else 0.0
        for k in range(ns if commit is None else commit):
            if vs_l[k] < v:
                v = vs_l[k]
            v0[k] = v
            cap = vs_l[k + 1] if k + 1 < ns else 0.0
            if seg_v_l[k] < cap and seg_a_l[k] > 0:
                cap = seg_v_l[k]
            if cap < v:
                v = cap
            elif seg_a_l[k] > 0:
                a, length = seg_a_l[k], seg_len_l[k] * _REACH_MARGIN
                if not length <= 0.0:
                    aj = a * a / seg_j_l[k]
                    c = v * aj - v * v - 2.0 * a * length
                    r = 0.5 * (-aj + sqrt(aj * aj - 4.0 * c))
                    if not r - v >= aj:  # the triangle (accel not reached)
                        pp = 2.0 * v
                        qq = length * sqrt(seg_j_l[k])
                        disc = sqrt(0.25 * qq * qq + pp * pp * pp / 27.0)
                        u = 0.5 * qq + disc
                        w = 0.5 * qq - disc
                        x = u ** _THIRD - (-w) ** _THIRD if w < 0 else u ** _THIRD + w ** _THIRD
                        r = v + x * x
                else:
                    r = v
                v = r if r < cap else cap
            v1[k] = v
        return v0, v1

    def _count(self, seg: Segments) -> None:
        st = self.stats
        self._segment_count += len(seg)
        st.segments += len(seg)
        st.blends += int((seg.kind == BLEND).sum())
        st.filament_m += float((seg.e1 - seg.e0).sum())
        moving_xyz = (seg.kind == BLEND) | (np.abs(seg.direction[:, :3]).sum(axis=1) > 0)
        st.path_length_m += float(seg.length[moving_xyz].sum())
        if moving_xyz.any():
            st.max_speed_m_s = max(st.max_speed_m_s, float(seg.phase_v[moving_xyz].max()))
        st.ruckig_calls = self._profiler.calls

    def set_sink(self, sink) -> None:
        """Hand the samples to sink from now on (None: plan without sampling). The samples start at the grid
        point at or after the planner's clock, as if there had been a sink all along: none are made for the
        time planned without one."""
        if self.sink is None and sink is not None:
            self._next_sample = max(self._next_sample, math.ceil(self._t / self.period_s - 1e-9))
        self.sink = sink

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
