"""The planner's fast paths against their simple forms: the backward and forward speed passes
(`Planner._passes`, which skips `max_reachable_speed` where a cap decides) give the speeds, bit for bit, of
the passes written out as the docstring says (hypothesis, random input); and a planner handing the model
the poses of many moves at once (model_batch_moves) releases the same samples and stats as one that checks
each plan's new moves, with moves the model slows, limit changes and dwells between them."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from machines import make_motion, make_planner, run_gcode

from cdpr_printer.motion import blending
from cdpr_printer.motion import planner as planner_module
from cdpr_printer.motion.junctions import max_reachable_speed
from cdpr_printer.motion.planner import _REACH_MARGIN
from cdpr_printer.motion.trajectory import BLEND, DWELL, SetpointBlock, platform_rates, sample, tip_to_platform


def simple_passes(v_start, seg_len, seg_v, seg_a, seg_j, junction, commit):
    """Backward from rest, forward from v_start, every step min(reachable, caps) with reach always called."""
    ns = len(seg_len)
    vs = [0.0] * ns
    v_next = 0.0
    for k in range(ns - 1, -1, -1):
        cap = min(seg_v[k], junction[k])
        v = max_reachable_speed(v_next, seg_len[k] * _REACH_MARGIN, seg_a[k], seg_j[k]) if seg_a[k] > 0 else v_next
        v_next = vs[k] = min(v, cap)
    v0, v1 = [0.0] * ns, [0.0] * ns
    v = min(v_start, vs[0]) if ns else 0.0
    for k in range(commit):
        v = v0[k] = min(v, vs[k])
        end_cap = vs[k + 1] if k + 1 < ns else 0.0
        if seg_a[k] > 0:
            v = min(max_reachable_speed(v, seg_len[k] * _REACH_MARGIN, seg_a[k], seg_j[k]), end_cap, seg_v[k])
        else:
            v = min(v, end_cap)
        v1[k] = v
    return v0, v1


# Speeds from a few shared values too, so that caps tie with or sit a hair above the speed to reach.
speeds = st.one_of(st.floats(0.0, 0.3), st.sampled_from([0.0, 0.05, 0.05 * (1 + 1e-12), 0.1, 0.1000001, 0.15]))
lengths = st.one_of(st.floats(0.0, 0.02), st.sampled_from([0.0, 1e-12, 1e-9, 1e-7]))
rows = st.lists(st.tuples(lengths, speeds, st.sampled_from([0.0, 0.5, 2.0, 20.0]),
                          st.floats(1.0, 1e4), st.one_of(st.just(np.inf), speeds)), min_size=1, max_size=60)


@settings(max_examples=400, deadline=None)
@given(rows, speeds, st.data())
def test_passes_equal_the_simple_passes_bit_for_bit(segments, v_start, data):
    seg_len, seg_v, seg_a, seg_j, junction = (np.array(c) for c in zip(*segments, strict=True))
    commit = data.draw(st.integers(1, len(segments)))
    planner, _ = make_planner(model=None, sink=False)
    planner._v_start = v_start
    fast = planner._passes(seg_len, seg_v, seg_a, seg_j, junction, commit)
    simple = simple_passes(v_start, seg_len.tolist(), seg_v.tolist(), seg_a.tolist(), seg_j.tolist(),
                           junction.tolist(), commit)
    assert list(fast) == list(simple)


def _ring(k0: int, n: int, r_mm: float, feed: int) -> list[str]:
    """n moves round a circle of radius r_mm (blended corners), extruding."""
    return [f"G1 X{r_mm * math.cos(k * 0.3):.4f} Y{r_mm * math.sin(k * 0.3):.4f} E{0.05 * k:.4f} F{feed}"
            for k in range(k0, k0 + n)]


BATCH_GCODE = "\n".join(["G28", "G1 Z1 F3000", *_ring(0, 40, 30.0, 3600), "SET_VELOCITY_LIMIT SQUARE_CORNER_VELOCITY=2",
                          *_ring(40, 25, 60.0, 9000), "M204 S800", *_ring(65, 30, 20.0, 6000), "G4 P20",
                          "G1 X0 Y0 A4 F3000", "G1 X10 Y5 F12000", "G1 E9 F300", *_ring(95, 30, 70.0, 9000),
                          "SET_VELOCITY_LIMIT VELOCITY=80", *_ring(125, 20, 40.0, 9000)]) + "\n"


@pytest.mark.parametrize("batch", [8, 20, 64, 1000])
def test_batched_model_checks_release_the_same_samples_and_stats(batch):
    motion = make_motion(blend_tolerance_m=1e-4, lookahead_moves=8)
    # winch_speed 2 rad/s: the model slows many moves, and the caps must come after the corners are decided
    plain, pb, _, _ = run_gcode(BATCH_GCODE, motion=motion, winch_speed=2.0)
    batched, bb, _, _ = run_gcode(BATCH_GCODE, motion=motion, winch_speed=2.0, model_batch_moves=batch)
    assert plain.stats.slowed_by_joints > 20 and plain.stats.blends > 20
    assert batched.stats == plain.stats
    for name in pb.__dataclass_fields__:
        assert np.array_equal(getattr(bb, name), getattr(pb, name)), name


finite = st.floats(-1.0, 1.0, allow_subnormal=False) | st.sampled_from([0.0, -0.0, 1e-300, -1e-300])


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(finite, finite, finite, st.floats(0.0, 1.0), st.floats(0.0, 1.0)), min_size=1,
                max_size=40))
def test_sampled_point_from_the_nearer_end_is_the_two_branch_formula_bit_for_bit(rows):
    """trajectory.sample's start − d·(−s) | end − d·(length − s) with one product, against the two branches."""
    start, end, d, length, frac = (np.array(c) for c in zip(*rows, strict=True))
    s = length * frac
    first_half = s <= 0.5 * length
    two_branch = np.where(first_half, start + d * s, end - d * (length - s))
    one_product = np.where(first_half, start, end) - d * np.where(first_half, -s, length - s)
    assert one_product.tobytes() == two_branch.tobytes()  # signed zeros too


def simple_sample(seg, times, tool_offset_m):
    """trajectory.sample written plainly: fancy-index gathers, the phase by a row-wise sum, blends by
    `blending.sigma_at` of whole gathered table rows, `evaluate` and `derivative`."""
    idx = np.searchsorted(seg.t0_s, times, side="right") - 1
    np.clip(idx, 0, len(seg) - 1, out=idx)
    tau = np.clip(times - seg.t0_s[idx], 0.0, seg.duration_s[idx])
    starts = np.zeros((len(seg), 8))
    np.cumsum(seg.phase_t, axis=1, out=starts[:, 1:])
    st = starts[idx]
    phase = (tau[:, None] >= st[:, 1:7]).sum(axis=1)
    # Skip zero-length phases that end exactly at tau: they contribute nothing.
    dt = tau - st[np.arange(tau.size), phase]
    rows = (idx, phase)
    j = seg.phase_j[rows]
    a0 = seg.phase_a[rows]
    v0 = seg.phase_v[rows]
    p0 = seg.phase_p[rows]
    s = p0 + dt * (v0 + dt * (0.5 * a0 + dt * j / 6.0))
    sd = v0 + dt * (a0 + 0.5 * dt * j)
    sdd = a0 + dt * j
    length = seg.length[idx]
    np.clip(s, 0.0, length, out=s)
    at_end = tau >= seg.duration_s[idx] - 1e-12  # within a picosecond of the end is the end
    s[at_end] = length[at_end]
    sd[at_end] = seg.phase_v[idx[at_end], 7]
    sdd[at_end] = 0.0
    j = np.where(at_end, 0.0, j)
    kind = seg.kind[idx]
    direction = seg.direction[idx]
    # Measure from the nearer end so the end pose is reached exactly: start + direction·s (written as
    # start − direction·(−s), the same floats, signed zeros included) or end − direction·(length − s); one
    # gather of the start or end rows, stacked, and one product.
    m = len(seg)
    first_half = s <= 0.5 * length
    back = np.where(first_half, -s, length - s)
    base = np.concatenate([seg.start, seg.end])[np.where(first_half, idx, idx + m)]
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
        sigma = blending.sigma_at(seg.blend_table[bi], s[blend])
        ctrl = seg.blend_ctrl[bi]
        tips[blend, :3] = blending.evaluate(ctrl, sigma)
        tips[blend, 3:] = seg.start[bi, 3:]
        tangent = blending.derivative(ctrl, sigma, 1)
        tangent /= np.linalg.norm(tangent, axis=1)[:, None]
        tip_rates[blend, :3] = tangent * sd[blend, None]
        tip_rates[blend, 3:] = 0.0
    e0, e1 = seg.e0[idx], seg.e1[idx]
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(length > 0, (e1 - e0) / np.where(length > 0, length, 1.0), 0.0)
    e = np.where(first_half, e0, e1) - ratio * back
    return SetpointBlock(
        t_s=times,
        poses=tip_to_platform(tips, tool_offset_m),
        velocities=platform_rates(tips, tip_rates, tool_offset_m),
        e_m=e,
        e_velocity_m_s=ratio * sd,
        line_no=seg.line_no[idx],
        offset=seg.offset[idx],
        path_rate=sd,
        path_accel=sdd,
        path_jerk=j,
        segment=idx + seg.first_index,
        kind=kind,
    )


def _same_blocks(a: SetpointBlock, b: SetpointBlock) -> None:
    """Every field bit for bit, but the xyz of the poses and velocities on blends: there `point_and_direction`
    (the Bernstein sums collected) and `evaluate`/`derivative` agree to rounding (a femtometre, a femtometre
    per second at these speeds)."""
    on_blend = a.kind == BLEND
    for name in SetpointBlock.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        if name in ("poses", "velocities"):
            assert x[~on_blend].tobytes() == y[~on_blend].tobytes(), name
            assert x[on_blend, 3:].tobytes() == y[on_blend, 3:].tobytes(), name
            np.testing.assert_allclose(x[on_blend, :3], y[on_blend, :3], rtol=0.0, atol=1e-15, err_msg=name)
        else:
            assert x.tobytes() == y.tobytes(), name


def _planned_segments(monkeypatch) -> list:
    """(segments, times, tool offset) of every sample call while BATCH_GCODE (blends, a tilt, a dwell, an
    extrude-only move, limit changes) is planned."""
    calls = []

    def recording(seg, times, tool_offset_m):
        calls.append((seg, times.copy(), tool_offset_m))
        return sample(seg, times, tool_offset_m)

    monkeypatch.setattr(planner_module, "sample", recording)
    run_gcode(BATCH_GCODE, motion=make_motion(blend_tolerance_m=1e-4, lookahead_moves=8), winch_speed=2.0)
    monkeypatch.undo()
    kinds = np.concatenate([seg.kind for seg, _, _ in calls])
    assert (kinds == BLEND).sum() > 20 and (kinds == DWELL).any()
    return calls


def test_sample_equals_the_simple_sample_on_a_planned_print(monkeypatch):
    for seg, times, offset in _planned_segments(monkeypatch):
        _same_blocks(sample(seg, times, offset), simple_sample(seg, times, offset))


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_sample_equals_the_simple_sample_at_random_and_boundary_times(seed):
    """Times anywhere in the planned segments, on their phase boundaries and their ends too."""
    import _pytest.monkeypatch
    with _pytest.monkeypatch.MonkeyPatch.context() as mp:
        calls = _planned_segments(mp)
    rng = np.random.default_rng(seed)
    for seg, _, offset in calls[:: max(1, len(calls) // 6)]:
        t0, t1 = seg.t0_s[0], seg.t0_s[-1] + seg.duration_s[-1]
        bounds = (seg.t0_s[:, None] + np.cumsum(seg.phase_t, axis=1)).ravel()
        times = np.sort(np.concatenate([rng.uniform(t0, t1, 200), rng.choice(bounds, 50), [t0, t1]]))
        times = np.clip(times, t0, t1)
        # the planned tool offset and another one: batches that tilt and batches that do not, each with both
        for off in (offset, np.array([0.003, -0.002, -0.05])):
            _same_blocks(sample(seg, times, off), simple_sample(seg, times, off))


# Moves for add_moves against add_move: travel in xyz (some tilting), pure turns, extrude-only moves,
# moves to where the tip is (nothing queued), retractions, and a feed of 0 now and then (refused).
_step = st.one_of(st.floats(-0.004, 0.004), st.just(0.0), st.sampled_from([1e-13, -1e-13, 2e-12]))
_moves = st.lists(st.tuples(
    st.tuples(_step, _step, _step),
    st.sampled_from(["none", "none", "none", "tilt", "turn", "still"]),
    st.one_of(st.just(0.0), st.floats(-2e-4, 4e-4), st.sampled_from([1e-16, 1e-4])),
    st.one_of(st.floats(0.005, 0.3), st.just(math.inf), st.sampled_from([0.05, 0.15])),
), min_size=1, max_size=80)


def _targets(moves, zero_feed_at):
    pos = np.array([0.0, 0.0, 0.01, 0.0, 0.0, 0.0])
    e = 0.0
    rows = []
    for k, ((dx, dy, dz), how, de, feed) in enumerate(moves):
        pos = pos.copy()
        if how != "still":
            pos[:3] += (0.0, 0.0, 0.0) if how == "turn" else (dx, dy, dz)
        if how in ("tilt", "turn"):
            pos[3:] += (dx * 2.0, -dy, dz * 0.5)
        e += de
        rows.append((pos, e, 0.0 if k in zero_feed_at else feed, 100 + k, 10 * k))
    return rows


@settings(max_examples=150, deadline=None)
@given(_moves, st.data())
def test_add_moves_queues_what_add_move_queues_bit_for_bit(moves, data):
    """The same samples, stats and position as one add_move per move, the moves split into random runs
    between single add_move calls; a refused move (F 0) raises at its own line in both, nothing after it
    queued, with move_index naming it."""
    zero_at = set(data.draw(st.lists(st.integers(0, len(moves) - 1), max_size=2)))
    rows = _targets(moves, zero_at)
    lookahead = data.draw(st.sampled_from([4, 8, 16]))
    batch = data.draw(st.sampled_from([None, 20]))
    cuts = sorted(set(data.draw(st.lists(st.integers(0, len(rows)), max_size=6))))
    motion = make_motion(blend_tolerance_m=1e-4, lookahead_moves=lookahead)
    results = []
    for batched in (False, True):
        planner, blocks = make_planner(motion=motion, winch_speed=2.0, model_batch_moves=batch)
        error = None
        try:
            if not batched:
                for k, (pos, e, feed, line_no, offset) in enumerate(rows):
                    try:
                        planner.add_move(pos, e, feed, line_no, offset)
                    except Exception as err:
                        err.move_index = k
                        raise
            else:
                bounds = [0, *cuts, len(rows)]
                for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
                    run = rows[lo:hi]
                    if len(run) == 1:  # a run of one goes through add_move, as the interpreter might
                        pos, e, feed, line_no, offset = run[0]
                        try:
                            planner.add_move(pos, e, feed, line_no, offset)
                        except Exception as err:
                            err.move_index = lo
                            raise
                    elif run:
                        cols = list(zip(*run, strict=True))
                        try:
                            planner.add_moves(np.array(cols[0]), np.array(cols[1]), np.array(cols[2]),
                                              np.array(cols[3]), np.array(cols[4]))
                        except Exception as err:
                            err.move_index += lo
                            raise
        except Exception as err:
            error = (type(err).__name__, str(err), err.move_index)
        state = (planner.stats.moves, list(planner.position), planner._e, planner.queued_moves)
        planner.flush()
        out = SetpointBlock.concatenate(blocks) if blocks else None
        results.append((error, state, planner.stats, out))
    (e0, s0, st0, b0), (e1, s1, st1, b1) = results
    assert e1 == e0
    assert s1 == s0
    assert st1 == st0
    assert (b0 is None) == (b1 is None)
    if b0 is not None:
        _same_blocks(b1, b0)
