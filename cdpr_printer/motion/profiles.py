"""From planned speeds to time-parameterised `Segments`: the ruckig adapter and the segment builder.

- `Profiler.profile(v0, v1, length, v_max, accel, jerk, line_no, source)`: the time-optimal jerk-limited 1-D
  profile of a segment (ruckig, one degree of freedom; s in the move's path units), as
  (t (7,), j (7,), a (8,), v (8,), p (8,)): phase durations and jerks, and the state at each phase start.
- `build_segments(plan, moves, queue, profiler, t0_s, first_index, source)`: the `Segments` of a `SegmentPlan` (the rows
  the planner's passes produced: lines of the queued moves and the blends between them), starting at t0_s.
- `dwell_segment(pose, e_m, seconds, t0_s, line_no, offset, first_index)`: one DWELL row.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from ruckig import InputParameter, Result, Ruckig, Trajectory

from cdpr_printer.errors import GCodeError
from cdpr_printer.motion import blending
from cdpr_printer.motion.moves import Move, QueueArrays
from cdpr_printer.motion.trajectory import BLEND, DWELL, Segments

_MIN_LENGTH = 1e-15  # a line segment shorter than this (path units) is dropped


class Profiler:
    """ruckig for one degree of freedom, its objects reused; calls counts the calculations."""

    def __init__(self):
        self.calls = 0
        self._ruckig = Ruckig(1)
        self._inp = InputParameter(1)
        self._traj = Trajectory(1)
        self._inp.current_acceleration = [0.0]
        self._inp.target_acceleration = [0.0]
        self._inp.current_position = [0.0]

    def profile(self, v0: float, v1: float, length: float, v_max: float, accel: float, jerk: float,
                line_no: int, source: str | None = None):
        """(t (7,), j (7,), a (8,), v (8,), p (8,)) of the time-optimal 1-D profile over one segment; errors
        name line_no of source."""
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
        self.calls += 1
        if result not in (Result.Working, Result.Finished):
            raise GCodeError(f"ruckig could not plan a segment ({result}): v0={v0:g} v1={v1:g} "
                             f"L={length:g} vmax={v_max:g} a={accel:g} j={jerk:g}", line_no, source)
        prof = self._traj.profiles[0][0]
        if prof.brake.duration > 0.0:
            raise GCodeError(f"internal: ruckig needed a brake profile (v0={v0:g} > vmax={v_max:g})", line_no,
                             source)
        return prof.t, prof.j, prof.a, prof.v, prof.p


@dataclass
class SegmentPlan:
    """S planned rows in order. kind (S,) LINE or BLEND; owner (S,) index of the queued move (a blend row
    belongs to the move it leads into); length, v_max, accel, jerk (S,) in path units; v0, v1 (S,) the
    planned start and end speeds. blend_rows (B,) the BLEND rows, with their Bézier control points
    blend_ctrl (B, 6, 3) and arc-length tables blend_table (B, K)."""

    kind: np.ndarray
    owner: np.ndarray
    length: np.ndarray
    v_max: np.ndarray
    accel: np.ndarray
    jerk: np.ndarray
    v0: list
    v1: list
    blend_rows: np.ndarray
    blend_ctrl: np.ndarray | None
    blend_table: np.ndarray | None


def build_segments(plan: SegmentPlan, moves: list[Move], queue: QueueArrays, profiler: Profiler, t0_s: float,
                   first_index: int, source: str | None = None) -> Segments:
    """The `Segments` of plan's rows (module text); moves and queue are the planner's queue, source the file
    that errors name."""
    kind, owner, seg_len = plan.kind, plan.owner, plan.length
    v0, v1 = plan.v0, plan.v1
    m = kind.size
    phase_t = np.zeros((m, 7))
    phase_j = np.zeros((m, 7))
    phase_a = np.zeros((m, 8))
    phase_v = np.zeros((m, 8))
    phase_p = np.zeros((m, 8))
    duration = np.zeros(m)
    keep = np.ones(m, dtype=bool)
    units = queue.unit[owner]
    ratio = queue.e_ratio[owner]
    ti = queue.trim_in[owner]
    to = queue.trim_out[owner]
    seg_start = queue.start[owner] + units * ti[:, None]
    seg_end = np.where((to > 0)[:, None], queue.end[owner] - units * to[:, None], queue.end[owner])
    seg_e0 = queue.e0[owner] + ratio * ti
    seg_e1 = np.where(to > 0, queue.e1[owner] - ratio * to, queue.e1[owner])
    direction = units.copy()
    # Blends run from the previous line's end to this line's start, at constant speed.
    b_ctrl = np.zeros((m, 6, 3))
    b_table = np.zeros((m, blending.TABLE_POINTS))
    blend_rows = plan.blend_rows
    if blend_rows.size:
        b_ctrl[blend_rows] = plan.blend_ctrl[: blend_rows.size]
        b_table[blend_rows] = plan.blend_table[: blend_rows.size]
        bo = owner[blend_rows]
        # the move a blend leads from may have been released already: read it from the reference
        prevs = [moves[i].blend_in[0] for i in bo]
        prev_end = np.array([p.end for p in prevs])
        prev_unit = np.array([p.unit for p in prevs])
        prev_e1 = np.array([p.e1 for p in prevs])
        prev_ratio = np.array([p.e_ratio for p in prevs])
        d = queue.trim_in[bo]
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
                raise GCodeError("internal: a blend planned at zero speed", moves[owner[k]].line_no, source)
            dur = length / v
            phase_t[k, 3] = dur
            phase_v[k] = v
            phase_p[k, 4:] = length
            duration[k] = dur
            continue
        if length <= _MIN_LENGTH:
            keep[k] = False
            continue
        t, j, a, vv, p = profiler.profile(v0[k], v1[k], length, float(plan.v_max[k]), float(plan.accel[k]),
                                          float(plan.jerk[k]), moves[owner[k]].line_no, source)
        phase_t[k] = t
        phase_j[k] = j
        phase_a[k] = a
        phase_v[k] = vv
        phase_v[k, 7] = min(v1[k], float(plan.v_max[k]))  # the planned end speed, not its rounding
        phase_p[k] = p
        duration[k] = sum(t)
    line_no = queue.line_no[owner]
    offset = queue.offset[owner]
    seg_len = np.asarray(seg_len, dtype=float)
    if not keep.all():
        sel = np.flatnonzero(keep)
        kind, duration, seg_len = kind[sel], duration[sel], seg_len[sel]
        phase_t, phase_j, phase_a, phase_v, phase_p = (x[sel] for x in (phase_t, phase_j, phase_a,
                                                                      phase_v, phase_p))
        seg_start, seg_end, direction = seg_start[sel], seg_end[sel], direction[sel]
        seg_e0, seg_e1, line_no, offset = seg_e0[sel], seg_e1[sel], line_no[sel], offset[sel]
        b_ctrl, b_table = b_ctrl[sel], b_table[sel]
    t0 = t0_s + np.concatenate([[0.0], np.cumsum(duration)[:-1]])
    return Segments(kind=kind, t0_s=t0, duration_s=duration, phase_t=phase_t, phase_j=phase_j,
                    phase_a=phase_a, phase_v=phase_v, phase_p=phase_p, start=seg_start, end=seg_end,
                    direction=direction, length=seg_len, e0=seg_e0, e1=seg_e1, line_no=line_no,
                    offset=offset, blend_ctrl=b_ctrl, blend_table=b_table, first_index=first_index)


def dwell_segment(pose: np.ndarray, e_m: float, seconds: float, t0_s: float, line_no: int, offset: int,
                  first_index: int) -> Segments:
    """One DWELL row holding pose (6,) tip m/rad and the filament at e_m for seconds from t0_s."""
    z8 = np.zeros((1, 8))
    z7 = np.zeros((1, 7))
    t = z7.copy()
    t[0, 3] = seconds
    return Segments(kind=np.array([DWELL]), t0_s=np.array([t0_s]), duration_s=np.array([seconds]), phase_t=t,
                    phase_j=z7, phase_a=z8, phase_v=z8.copy(), phase_p=z8.copy(), start=pose[None, :],
                    end=pose[None, :], direction=np.zeros((1, 6)), length=np.zeros(1), e0=np.array([e_m]),
                    e1=np.array([e_m]), line_no=np.array([line_no]), offset=np.array([offset]),
                    blend_ctrl=np.zeros((1, 6, 3)), blend_table=np.zeros((1, blending.TABLE_POINTS)),
                    first_index=first_index)
