"""The planned trajectory sampled at the control period: setpoint blocks for the streaming layer.

A pose is [x, y, z, a, b, c] (m, rad) with R = Rz(c)·Ry(b)·Rx(a). G-code places the nozzle tip; the
platform frame origin is tip − R·tool_offset. The planner hands over `Segments` (each a 1-D jerk-limited
profile of the path parameter s along a line, a blend or a dwell) and `sample` evaluates them in closed
form at the sample times.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cdpr_printer.motion import blending
from cdpr_printer.pose import rotation_matrices

LINE, BLEND, DWELL = 0, 1, 2


def rotation_rates(abc: np.ndarray, abc_rate: np.ndarray) -> np.ndarray:
    """dR/dt (N, 3, 3) for angles abc (N, 3) rad changing at abc_rate (N, 3) rad/s."""
    a, b, c = abc[:, 0], abc[:, 1], abc[:, 2]
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    da, db, dc = abc_rate[:, 0], abc_rate[:, 1], abc_rate[:, 2]
    r = np.empty((abc.shape[0], 3, 3))
    r[:, 0, 0] = -sc * cb * dc - cc * sb * db
    r[:, 0, 1] = (-sc * sb * sa - cc * ca) * dc + cc * cb * sa * db + (cc * sb * ca + sc * sa) * da
    r[:, 0, 2] = (-sc * sb * ca + cc * sa) * dc + cc * cb * ca * db + (-cc * sb * sa + sc * ca) * da
    r[:, 1, 0] = cc * cb * dc - sc * sb * db
    r[:, 1, 1] = (cc * sb * sa - sc * ca) * dc + sc * cb * sa * db + (sc * sb * ca - cc * sa) * da
    r[:, 1, 2] = (cc * sb * ca + sc * sa) * dc + sc * cb * ca * db + (-sc * sb * sa - cc * ca) * da
    r[:, 2, 0] = -cb * db
    r[:, 2, 1] = -sb * sa * db + cb * ca * da
    r[:, 2, 2] = -sb * ca * db - cb * sa * da
    return r


def tip_to_platform(tips: np.ndarray, tool_offset_m: np.ndarray) -> np.ndarray:
    """Platform poses (N, 6) for nozzle-tip poses (N, 6): position tip − R·tool_offset, same angles."""
    poses = np.array(tips, dtype=float)
    if np.any(tool_offset_m):
        if np.any(tips[:, 3:]):
            poses[:, :3] -= rotation_matrices(tips) @ tool_offset_m
        else:
            poses[:, :3] -= tool_offset_m
    return poses


def platform_to_tip(poses: np.ndarray, tool_offset_m: np.ndarray) -> np.ndarray:
    """Nozzle-tip poses (N, 6) for platform poses (N, 6)."""
    tips = np.array(poses, dtype=float)
    if np.any(tool_offset_m):
        tips[:, :3] += rotation_matrices(poses) @ tool_offset_m
    return tips


def platform_rates(tips: np.ndarray, tip_rates: np.ndarray, tool_offset_m: np.ndarray) -> np.ndarray:
    """d(platform pose)/dt (N, 6) for tip poses (N, 6) moving at tip_rates (N, 6) (per s or per m)."""
    rates = np.array(tip_rates, dtype=float)
    if np.any(tool_offset_m):
        turning = np.any(tip_rates[:, 3:] != 0.0, axis=1)
        if np.any(turning):
            rdot = rotation_rates(tips[turning, 3:], tip_rates[turning, 3:])
            rates[turning, :3] -= rdot @ tool_offset_m
    return rates


@dataclass
class SetpointBlock:
    """Samples at the control period for the streaming layer.

    t_s (N,) from the start of the print; poses (N, 6) platform poses [x, y, z, a, b, c] m and rad;
    velocities (N, 6) their time derivatives (m/s, rad/s); e_m (N,) filament position m, e_velocity_m_s (N,);
    line_no (N,) and offset (N,) of the G-code line each sample belongs to. path_rate/path_accel/path_jerk
    (N,) are ṡ, s̈, s⃛ of the path parameter (m for moves with XYZ travel, rad for pure turns, filament m
    for extrude-only moves, 0 in dwells). segment (N,) is the global index of the segment each sample lies in,
    kind (N,) its kind (LINE, BLEND or DWELL).
    """

    t_s: np.ndarray
    poses: np.ndarray
    velocities: np.ndarray
    e_m: np.ndarray
    e_velocity_m_s: np.ndarray
    line_no: np.ndarray
    offset: np.ndarray
    path_rate: np.ndarray
    path_accel: np.ndarray
    path_jerk: np.ndarray
    segment: np.ndarray
    kind: np.ndarray

    # where on the plan a sample lies, not how it moves: a shaped or delayed sample takes these from the input
    # sample it belongs to
    PLAN_FIELDS = ("line_no", "offset", "path_rate", "path_accel", "path_jerk", "segment", "kind")

    def __len__(self) -> int:
        return self.t_s.shape[0]

    @staticmethod
    def concatenate(blocks: list[SetpointBlock]) -> SetpointBlock:
        names = SetpointBlock.__dataclass_fields__
        return SetpointBlock(**{n: np.concatenate([getattr(b, n) for b in blocks]) for n in names})

    def rows(self, sl) -> SetpointBlock:
        """The samples sl (a slice or an index array) of every field."""
        return SetpointBlock(**{n: getattr(self, n)[sl] for n in SetpointBlock.__dataclass_fields__})

    def held(self, k: int, period_s: float, before: bool = False) -> SetpointBlock:
        """k samples at rest on the last sample, on the grid after it (before: on the first, on the grid before
        it): the same pose, E and line, every rate zero."""
        edge = self.rows(slice(0, 1) if before else slice(-1, None))
        names = SetpointBlock.__dataclass_fields__
        rep = SetpointBlock(**{n: np.repeat(getattr(edge, n), k, axis=0) for n in names})
        if before:
            rep.t_s = edge.t_s[0] - period_s * np.arange(k, 0, -1)
        else:
            rep.t_s = edge.t_s[0] + period_s * np.arange(1, k + 1)
        for name in ("velocities", "e_velocity_m_s", "path_rate", "path_accel", "path_jerk"):
            getattr(rep, name)[...] = 0.0
        return rep


@dataclass
class Segments:
    """A batch of planned segments in time order, arrays over segments (M,).

    kind: LINE, BLEND or DWELL. t0_s: start time; duration_s. Profile of the path parameter s in 7
    constant-jerk phases (ruckig's Profile): phase_t (M, 7) durations, phase_j (M, 7) jerks, and the
    state at each phase start phase_a/phase_v/phase_p (M, 8). start/end (M, 6) tip poses; direction (M, 6)
    d tip / ds; length (M,) in s units; e0/e1 (M,) filament position at the ends. blend_ctrl (M, 6, 3)
    and blend_table (M, K) (arc length at uniform σ) for blends. first_index: global index of row 0.
    """

    kind: np.ndarray
    t0_s: np.ndarray
    duration_s: np.ndarray
    phase_t: np.ndarray
    phase_j: np.ndarray
    phase_a: np.ndarray
    phase_v: np.ndarray
    phase_p: np.ndarray
    start: np.ndarray
    end: np.ndarray
    direction: np.ndarray
    length: np.ndarray
    e0: np.ndarray
    e1: np.ndarray
    line_no: np.ndarray
    offset: np.ndarray
    blend_ctrl: np.ndarray
    blend_table: np.ndarray
    first_index: int = 0

    def __len__(self) -> int:
        return self.kind.shape[0]


def sample(seg: Segments, times: np.ndarray, tool_offset_m: np.ndarray) -> SetpointBlock:
    """Evaluate the segments at times (N,) (each within [t0 of row 0, end of the last row]).

    Row gathers are ndarray.take (the same values as fancy indexing, a third of its cost), the phase of each
    sample is counted by one small matrix product, and the blends' samples go through one table search
    and one evaluation of the curve and its direction (`blending.sigma_at_rows`, `point_and_direction`)."""
    m = len(seg)
    idx = np.searchsorted(seg.t0_s, times, side="right") - 1
    np.clip(idx, 0, m - 1, out=idx)
    duration = seg.duration_s.take(idx)
    tau = np.clip(times - seg.t0_s.take(idx), 0.0, duration)
    starts = np.zeros((m, 8))
    np.cumsum(seg.phase_t, axis=1, out=starts[:, 1:])
    st = starts.take(idx, axis=0)
    # the number of phase starts 1..6 at or before tau (a count of 0/1 bytes, at most 6)
    phase = (tau[:, None] >= st[:, 1:7]).view(np.uint8) @ _ONES6
    phase = phase.astype(np.intp)
    at7 = idx * 7 + phase
    at8 = idx * 8 + phase
    dt = tau - starts.ravel().take(at8)  # st[i, phase[i]]
    j = seg.phase_j.take(at7)
    a0 = seg.phase_a.take(at8)
    v0 = seg.phase_v.take(at8)
    p0 = seg.phase_p.take(at8)
    s = p0 + dt * (v0 + dt * (0.5 * a0 + dt * j / 6.0))
    sd = v0 + dt * (a0 + 0.5 * dt * j)
    sdd = a0 + dt * j
    length = seg.length.take(idx)
    np.clip(s, 0.0, length, out=s)
    at_end = tau >= duration - 1e-12  # within a picosecond of the end is the end
    if at_end.any():
        s[at_end] = length[at_end]
        sd[at_end] = seg.phase_v[idx[at_end], 7]
        sdd[at_end] = 0.0
        j[at_end] = 0.0
    kind = seg.kind.take(idx)
    direction = seg.direction.take(idx, axis=0)
    # Measure from the nearer end so the end pose is reached exactly: start + direction·s (written as
    # start − direction·(−s), the same floats, signed zeros included) or end − direction·(length − s); one
    # gather of the start or end rows, stacked, and one product.
    first_half = s <= 0.5 * length
    back = np.where(first_half, -s, length - s)
    near = np.where(first_half, idx, idx + m)  # rows of [start; end] (and of [e0; e1])
    base = np.concatenate([seg.start, seg.end]).take(near, axis=0)
    tips = base - direction * back[:, None]
    tip_rates = direction * sd[:, None]
    dwell = kind == DWELL
    if np.any(dwell):
        tips[dwell] = seg.end[idx[dwell]]
        tip_rates[dwell] = 0.0
        sd[dwell] = sdd[dwell] = j[dwell] = 0.0
    blend = np.flatnonzero(kind == BLEND)
    if blend.size:
        bi = idx[blend]
        table = seg.blend_table
        sigma = blending.sigma_at_rows(table.ravel(), table.shape[1], bi, s[blend])
        point, tangent = blending.point_and_direction(blending.frames(seg.blend_ctrl).take(bi, axis=0), sigma)
        tips[blend, :3] = point
        tips[blend, 3:] = seg.start.take(bi, axis=0)[:, 3:]
        tip_rates[blend, :3] = tangent * sd[blend, None]
        tip_rates[blend, 3:] = 0.0
    # de/ds per segment, then gathered (an elementwise function of the gathered values: the same floats)
    with np.errstate(invalid="ignore", divide="ignore"):
        seg_ratio = np.where(seg.length > 0, (seg.e1 - seg.e0) / np.where(seg.length > 0, seg.length, 1.0), 0.0)
    ratio = seg_ratio.take(idx)
    e = np.concatenate([seg.e0, seg.e1]).take(near) - ratio * back
    if seg.direction[:, 3:].any() or seg.start[:, 3:].any() or seg.end[:, 3:].any():
        poses = tip_to_platform(tips, tool_offset_m)
        velocities = platform_rates(tips, tip_rates, tool_offset_m)
    else:
        # No segment turns or holds an angle, so every sample's angles and angle rates are ±0: what
        # tip_to_platform and platform_rates do then, on the arrays made here, without their copies.
        poses, velocities = tips, tip_rates
        if np.any(tool_offset_m):
            poses[:, :3] -= tool_offset_m
    return SetpointBlock(
        t_s=times,
        poses=poses,
        velocities=velocities,
        e_m=e,
        e_velocity_m_s=ratio * sd,
        line_no=seg.line_no.take(idx),
        offset=seg.offset.take(idx),
        path_rate=sd,
        path_accel=sdd,
        path_jerk=j,
        segment=idx + seg.first_index,
        kind=kind,
    )


_ONES6 = np.ones(6, dtype=np.uint8)
