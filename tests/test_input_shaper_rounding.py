"""The input shaper's rounding limit (motion/rounding_limit.py): the blend of the shaped
stream and the delayed plan, exact at both ends of its strength; the stream still ends at rest on the commanded
pose; E in step on a line; the strength rule against brute force; the compiled pass (motion/rounding_kernel.pyx)
against the numpy steps and their plain forms, on blocks cut anywhere; on a planned U-turn less rounding than the
full shaper; and on the twin's solid-infill U-turns less vibration than both the unshaped plan and the full shaper.
(An lsim of a bare second-order mode, with no inertial targets, rings as much after the U-turns with the limit as
without any shaper: that check is the twin's, whose drives get the host's inertial targets.)"""

import contextlib
import dataclasses
import math
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import cdpr_printer.motion.rounding_limit as rounding_limit
from cdpr_printer.config.loader import parse_machine
from cdpr_printer.errors import ConfigError, GCodeError
from cdpr_printer.motion.input_shaper import FixedModes, InputShaper
from cdpr_printer.motion.rounding_limit import blend, limited_strength, raw_strength, rounding_spread
from cdpr_printer.motion.trajectory import LINE, SetpointBlock
from cdpr_printer.twin.metrics import contour_errors, high_pass

sys.path.insert(0, str(Path(__file__).parent))
from machines import run_gcode  # noqa: E402
from test_input_shaper_fast import close, plain_rounding_limit  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
PERIOD = 0.004
MODES = FixedModes.of((15.0, 18.0, 18.0, 30.0, 33.0, 45.0), 0.02)
FIELDS = tuple(SetpointBlock.__dataclass_fields__)


def zigzag_block(corners, speed=0.05, n_rest=10):
    """Rest, then straight legs at constant speed between the corner points (N, 2) in x, y, then rest: a
    piecewise-linear path with a kink at each corner, sampled on the grid; E at 0.033 per mm of travel."""
    pts = np.concatenate([[[0.0, 0.0]], np.asarray(corners, dtype=float)])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s_knots = np.concatenate([[0.0], np.cumsum(seg)])
    n_move = int(math.ceil(s_knots[-1] / speed / PERIOD))
    n = n_rest + n_move + n_rest
    t = np.arange(n) * PERIOD
    s = np.clip((t - n_rest * PERIOD) * speed, 0.0, s_knots[-1])
    xy = np.stack([np.interp(s, s_knots, pts[:, j]) for j in range(2)], axis=1)
    poses = np.zeros((n, 6))
    poses[:, :2] = xy
    poses[:, 2] = 0.3
    vel = np.gradient(poses, PERIOD, axis=0)
    vel[:n_rest] = 0.0
    vel[-n_rest:] = 0.0
    e = 0.001 + 33.0 * s * 1e-3
    ev = np.gradient(e, PERIOD)
    return SetpointBlock(t_s=t, poses=poses, velocities=vel, e_m=e, e_velocity_m_s=ev, line_no=np.arange(n),
                         offset=np.arange(n), path_rate=np.linalg.norm(vel[:, :3], axis=1), path_accel=np.zeros(n),
                         path_jerk=np.zeros(n), segment=np.zeros(n, int), kind=np.full(n, LINE))


def split(block, cuts):
    edges = [0, *sorted(set(c for c in cuts if 0 < c < len(block))), len(block)]
    return [SetpointBlock(**{n: getattr(block, n)[a:b] for n in FIELDS})
            for a, b in zip(edges, edges[1:], strict=False)]


def shape(blocks, kind="mzv", modes=MODES, **kw):
    out = []
    sh = InputShaper(out.append, PERIOD, kind, modes, **kw)
    for b in blocks:
        sh(b)
    return SetpointBlock.concatenate(out), sh


def require_kernel():
    """The limit's compiled pass must have been built wherever a C compiler is (setup.py builds it at install)."""
    if rounding_limit._kernel is None:
        if shutil.which("cc") is None and shutil.which("gcc") is None:
            pytest.skip("no C compiler: the rounding limit's kernel is not built here and its numpy steps run")
        pytest.fail("the rounding limit's compiled kernel was not built (pip install -e . builds it; see setup.py)")


@contextlib.contextmanager
def limit_form(form):
    """The rounding limit as its compiled pass ("compiled") or as its numpy steps ("numpy")."""
    if form == "compiled":
        require_kernel()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(rounding_limit, "_use_kernel", form == "compiled")
        yield


@contextlib.contextmanager
def forced_strength(alpha):
    """The rounding limit's numpy steps with the strength α forced to a constant (the compiled pass computes α
    inside: forcing it selects the numpy steps); None: the limit as it runs, α as computed."""
    if alpha is None:
        yield
        return
    real = rounding_limit.limited_strength
    with limit_form("numpy"):
        rounding_limit.limited_strength = lambda *args: np.full_like(real(*args), alpha)
        try:
            yield
        finally:
            rounding_limit.limited_strength = real


corners = st.lists(st.tuples(st.floats(-0.01, 0.01), st.floats(-0.01, 0.01)), min_size=1, max_size=5).filter(
    lambda pts: np.linalg.norm(np.diff(np.concatenate([[[0.0, 0.0]], pts]), axis=0), axis=1).min() > 1e-3)


@settings(max_examples=25, deadline=None)
@given(corners, st.lists(st.integers(1, 400), max_size=4), st.sampled_from(["zv", "mzv", "ei"]), st.booleans())
@pytest.mark.parametrize("strength", ["forced", "compiled", "numpy"])
def test_with_full_strength_the_output_is_the_full_shaper_bit_for_bit_later(strength, pts, cuts, kind, compensate):
    # α = 1 forced at a limit of 1 µm (the numpy steps), or α = 1 by the rule itself at a limit of a metre (no
    # path here is rounded by that much) in either form of the limit
    block = zigzag_block(pts)
    full, sh_full = shape(split(block, cuts), kind, compensate=compensate)
    with forced_strength(1.0) if strength == "forced" else limit_form(strength):
        limited, sh = shape(split(block, cuts), kind, compensate=compensate,
                            max_rounding_m=1e-6 if strength == "forced" else 1.0)
    assert sh._limit.limited == 0 and sh._limit.alpha_sum == sh._limit.samples > 0
    g = sh._limit.lead
    assert sh.delay_s == pytest.approx(sh_full.delay_s + g * PERIOD, abs=1e-15)
    # blocks at rest before the motion pass through alike (p rows); from the motion on, the full shaper's
    # stream g samples later, the same values bit for bit, with g samples at rest on the first pose before it
    p = 0
    for part in split(block, cuts):
        if part.velocities.any() or np.any(part.poses != block.poses[0]):
            break
        p += len(part)
    for name in ("poses", "velocities", "e_m", "e_velocity_m_s", "line_no", "segment"):
        a, b = getattr(limited, name), getattr(full, name)
        assert np.array_equal(a[:p], b[:p]) and np.array_equal(a[p + g:], b[p:]), name
    assert np.array_equal(limited.poses[p:p + g], np.repeat(block.poses[:1], g, axis=0))
    assert not limited.velocities[p:p + g].any()
    assert np.all(np.diff(limited.t_s) > 0) and len(limited) == len(full) + g


@settings(max_examples=25, deadline=None)
@given(corners, st.lists(st.integers(1, 400), max_size=4), st.booleans())
def test_with_zero_strength_the_output_is_the_delayed_plan(pts, cuts, compensate):
    # α = 0 forced (the numpy steps: the compiled pass computes α inside)
    block = zigzag_block(pts)
    with forced_strength(0.0):
        out, sh = shape(split(block, cuts), "mzv", compensate=compensate, max_rounding_m=1e-6)
    # the plan, delayed by the whole delay (the shaper's and the limit's look-ahead), linearly interpolated
    t_out = np.arange(len(out)) * PERIOD
    for j in range(6):
        expect = np.interp(t_out - sh.delay_s, block.t_s, block.poses[:, j])
        assert np.abs(out.poses[:, j] - expect).max() < 1e-15 + 1e-12 * np.abs(expect).max()
    assert np.abs(out.e_m - np.interp(t_out - sh.delay_s, block.t_s, block.e_m)).max() < 1e-15


def turns(pts) -> bool:
    """The zigzag from the origin through pts turns by 30°–150° somewhere (a reversal stays on its line: its
    rounding is all along the path, which the limit does not count)."""
    d = np.diff(np.concatenate([[[0.0, 0.0]], pts]), axis=0)
    u = d / np.linalg.norm(d, axis=1)[:, None]
    c = np.einsum("ij,ij->i", u[1:], u[:-1])
    return bool(np.any(np.abs(c) < math.cos(math.radians(30))))


@settings(max_examples=30, deadline=None)
@given(corners.filter(turns), st.lists(st.integers(1, 400), max_size=4), st.sampled_from(["zv", "mzv", "ei"]),
       st.booleans(), st.floats(0.2e-6, 5e-6))
@pytest.mark.parametrize("form", ["compiled", "numpy"])
def test_the_limited_stream_ends_at_rest_exactly_on_the_commanded_pose(form, pts, cuts, kind, compensate, limit_m):
    block = zigzag_block(pts)
    with limit_form(form):
        out, sh = shape(split(block, cuts), kind, compensate=compensate, max_rounding_m=limit_m)
    assert np.array_equal(out.poses[-1], block.poses[-1]) and not out.velocities[-1].any()
    assert out.e_m[-1] == block.e_m[-1] and out.e_velocity_m_s[-1] == 0.0
    assert sh.at_rest and abs(sh.tail_s - (len(out) - len(block)) * PERIOD) < 1e-12
    assert np.all(np.diff(out.t_s) > 0)
    # the strength was limited somewhere: a corner of 30°–150° at 50 mm/s is rounded by more than 5 µm
    assert sh._limit.limited > 0 and 0.0 < sh._limit.alpha_sum < sh._limit.samples


def test_blend_is_exact_at_both_ends_and_continuous():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(50, 6)), rng.normal(size=(50, 6))
    assert np.array_equal(blend(a, b, np.ones(50)), a) and np.array_equal(blend(a, b, np.zeros(50)), b)
    alpha = np.linspace(0.0, 1.0, 50)
    got = blend(a, b, alpha)
    assert np.abs(got - (b + alpha[:, None] * (a - b))).max() < 1e-15 * 10


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(0.0, 1e-4), min_size=1, max_size=30), st.floats(1e-7, 1e-4))
def test_the_raw_strength_is_the_largest_that_keeps_the_rounding_within_the_limit(spreads, limit):
    # brute force: on a grid of α in [0, 1] the largest α with α·spread ≤ limit
    spread = np.array(spreads)
    grid = np.linspace(0.0, 1.0, 100001)
    got = raw_strength(spread, limit)
    for s, a in zip(spread, got, strict=True):
        best = grid[grid * s <= limit].max()
        assert best <= a <= best + 1e-5
        assert a * s <= limit * (1 + 1e-12)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=12, max_size=60), st.integers(0, 4), st.integers(0, 4),
       st.integers(0, 2))
def test_the_strength_is_the_least_raw_one_about_each_row_then_averaged(raw, back, ahead, half):
    # brute force: the least over rows k − back .. k + ahead, then the mean over ±half of those
    raw = np.array(raw)
    if len(raw) <= back + ahead + 2 * half:
        return
    got = limited_strength(raw, back, ahead, half)
    least = np.array([raw[k - back:k + ahead + 1].min() for k in range(back, len(raw) - ahead)])
    expect = np.array([least[i - half:i + half + 1].mean() for i in range(half, len(least) - half)])
    assert got.shape == expect.shape and np.allclose(got, expect, rtol=0, atol=1e-15)
    # never above the raw strength of its own row: the rounding stays within the limit where α is held
    assert np.all(got <= raw[back + half:len(raw) - ahead - half] + 1e-15) or half > 0
    assert np.all((got >= 0) & (got <= 1))
    if np.all(raw == 1.0):
        assert np.all(got == 1.0)  # exactly: full shaping where nothing is limited


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2 ** 32 - 1), st.tuples(*[st.floats(-1e-3, 1e-3)] * 3))
def test_the_spread_ignores_a_constant_offset_and_shifts_along_the_path(seed, offset):
    # on a straight stretch (one direction, any speeds), a constant rounding and one along the path have none
    rng = np.random.default_rng(seed)
    n, half = 40, 4
    u = rng.normal(size=3)
    u /= np.linalg.norm(u)
    v = rng.uniform(0.01, 0.1, size=n)[:, None] * u
    delayed = np.cumsum(v, axis=0) * PERIOD
    across = rng.normal(size=(n, 3)) * 1e-6
    across -= (across @ u)[:, None] * u
    along = rng.normal(size=n)[:, None] * u * 1e-5
    base = rounding_spread(delayed + across, delayed, v, half)
    moved = rounding_spread(delayed + across + along + np.array(offset), delayed, v, half)
    assert np.allclose(moved, base, rtol=1e-7, atol=1e-13)
    assert np.all(rounding_spread(delayed + along + np.array(offset), delayed, v, half) < 1e-10)  # cancellation
    # the spread of a rounding is its RMS about the window mean: brute force for one row
    k = 10
    w = across[k - half:k + half + 1]
    assert base[k - half] == pytest.approx(math.sqrt(np.mean(np.sum((w - w.mean(axis=0)) ** 2, axis=1))), rel=1e-9)


def test_e_stays_in_step_with_the_tip_on_a_straight_line_with_speed_changes():
    # a line along (3, 4, 0)/5 at speeds changing with time: the shaped and the delayed tips lie on the line
    # at (generally different) path parameters; the blend keeps the tip on it and E ∝ the distance travelled
    n = 600
    t = np.arange(n) * PERIOD
    speed = np.where((t > 0.2) & (t < 2.2), 0.03 + 0.02 * np.sin(7 * t) ** 2, 0.0)
    s = np.cumsum(speed) * PERIOD
    u = np.array([0.6, 0.8, 0.0])
    poses = np.zeros((n, 6))
    poses[:, :3] = np.array([0.01, -0.02, 0.3]) + s[:, None] * u
    vel = np.zeros((n, 6))
    vel[:, :3] = speed[:, None] * u
    e = 0.002 + 0.033 * s
    block = SetpointBlock(t_s=t, poses=poses, velocities=vel, e_m=e, e_velocity_m_s=0.033 * speed,
                          line_no=np.arange(n), offset=np.arange(n), path_rate=speed, path_accel=np.zeros(n),
                          path_jerk=np.zeros(n), segment=np.zeros(n, int), kind=np.full(n, LINE))
    modes = FixedModes.of(16.0, 0.05)  # equal x, y, z modes: the shaped E follows the shaped tip on a line
    for alpha, form in ((None, "numpy"), (0.0, None), (0.37, None), (1.0, None), (None, "compiled")):
        with forced_strength(alpha) if form is None else limit_form(form):
            out, _ = shape([block], "mzv", modes, max_rounding_m=1e-6)
        rel = out.poses[:, :3] - poses[0, :3]
        along = rel @ u
        assert np.abs(rel - along[:, None] * u).max() < 1e-15  # on the line
        assert np.abs((out.e_m - 0.002) - 0.033 * along).max() < 1e-15  # E in step
        assert out.e_m[-1] == e[-1]


@settings(max_examples=30, deadline=None)
@given(corners.filter(turns), st.lists(st.integers(1, 400), max_size=5), st.sampled_from(["zv", "mzv", "ei"]),
       st.booleans(), st.floats(0.2e-6, 5e-6))
def test_the_compiled_limit_is_the_numpy_steps_on_blocks_cut_anywhere(pts, cuts, kind, compensate, limit_m):
    """The stream through the compiled pass, of the zigzag cut into blocks anywhere, against the numpy steps and
    their plain forms (tests/test_input_shaper_fast.py's) on the same blocks: every field of every sample within
    1e-12 of its scale, the same samples counted and limited; and against itself on the uncut block: the same
    times, poses, E and rates (the line and segment of the rest after the motion are the shaper's, which picks
    them from the rows it holds: they depend on where the blocks were cut with or without the limit)."""
    require_kernel()
    block = zigzag_block(pts)
    kw = {"compensate": compensate, "max_rounding_m": limit_m}
    with limit_form("compiled"):
        got, sh = shape(split(block, cuts), kind, **kw)
        whole, sh_whole = shape([block], kind, **kw)
    with limit_form("numpy"):
        steps, sh_steps = shape(split(block, cuts), kind, **kw)
        with plain_rounding_limit():
            plain, sh_plain = shape(split(block, cuts), kind, **kw)
    blended = ("t_s", "poses", "velocities", "e_m", "e_velocity_m_s")
    for other, sh_other in ((steps, sh_steps), (plain, sh_plain), (whole, sh_whole)):
        for name in FIELDS if other is not whole else blended:
            close(getattr(got, name), getattr(other, name), name)
        assert (sh._limit.samples, sh._limit.limited) == (sh_other._limit.samples, sh_other._limit.limited)
        assert sh._limit.alpha_sum == pytest.approx(sh_other._limit.alpha_sum, rel=1e-12)
    assert sh._limit.limited > 0  # α below 1: a corner of 30°–150° at 50 mm/s is rounded by more than 5 µm


def arbitrary_rows(rng, n, limit_m):
    """A shaped stream and a delayed plan (n rows each) no shaper makes: the plan a random walk, its rate at
    rest on some rows, the rounding B = S x − x_d noise of about limit_m to 10·limit_m that changes size along
    the rows; the delayed plan's fields views of one array (strided), as the shaper hands them."""
    v = rng.normal(size=(n, 6)) * 0.05 * (rng.random((n, 1)) > 0.15)
    p = 0.1 + np.cumsum(v, axis=0) * PERIOD
    e = 0.002 + np.cumsum(np.abs(v[:, 0])) * PERIOD * 0.033
    packed = np.empty((n, 14))
    packed[:, :6], packed[:, 6:12], packed[:, 12], packed[:, 13] = p, v, e, np.abs(v[:, 0]) * 0.033
    size = limit_m * 10.0 ** rng.uniform(0.0, 1.0, size=(n, 1)) * (rng.random((n, 1)) > 0.1)
    b = rng.normal(size=(n, 14)) * size
    b[:, 6:] *= 10.0
    shaped = packed + b
    t = np.arange(n) * PERIOD
    other = {"line_no": np.arange(n), "offset": np.arange(n) * 7, "path_rate": rng.random(n),
             "path_accel": rng.random(n), "path_jerk": rng.random(n), "segment": np.arange(n) // 5,
             "kind": np.full(n, LINE)}
    z = SetpointBlock(t_s=t, poses=shaped[:, :6].copy(), velocities=shaped[:, 6:12].copy(), e_m=shaped[:, 12].copy(),
                      e_velocity_m_s=shaped[:, 13].copy(), **other)
    x = SetpointBlock(t_s=t, poses=packed[:, :6], velocities=packed[:, 6:12], e_m=packed[:, 12],
                      e_velocity_m_s=packed[:, 13], **other)
    return z, x


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.lists(st.integers(1, 120), min_size=2, max_size=8).filter(lambda s: sum(s) > 100),
       st.lists(st.booleans(), min_size=8, max_size=8), st.floats(1e-7, 1e-5), st.sampled_from([0.001, 0.004, 0.01]))
def test_the_compiled_pass_is_the_numpy_steps_on_any_rows(seed, sizes, at_rest, limit_m, period_s):
    """RoundingLimit itself on rows no shaper makes (`arbitrary_rows`) in blocks of one row to more than it holds
    (2·lead), some of them ending at rest (the limit starts afresh after them), at control periods whose windows
    are shorter and longer than 8 rows (the sums' two orders): the compiled pass and the numpy steps hand on the
    same rows (every field, within 1e-12 of its scale) and count alike."""
    require_kernel()
    rng = np.random.default_rng(seed)
    z, x = arbitrary_rows(rng, sum(sizes), limit_m)
    edges = np.concatenate([[0], np.cumsum(sizes)])
    got = {}
    for form in ("compiled", "numpy"):
        limit = rounding_limit.RoundingLimit(limit_m, period_s)
        with limit_form(form):
            out = [limit(z.rows(slice(a, b)), x.rows(slice(a, b)), at_rest[k])
                   for k, (a, b) in enumerate(zip(edges, edges[1:], strict=False))]
        got[form] = (SetpointBlock.concatenate(out), limit)
    (out, limit), (want, limit_steps) = got["compiled"], got["numpy"]
    for name in FIELDS:
        close(getattr(out, name), getattr(want, name), name)
    assert (limit.samples, limit.limited) == (limit_steps.samples, limit_steps.limited)
    assert limit.alpha_sum == pytest.approx(limit_steps.alpha_sum, rel=1e-12)
    assert limit.limited > 0  # α below 1: the rounding exceeds the limit somewhere


UTURN = ("G90\nM83\nG1 X0 Y0 F6000\nM400\nG1 X20 Y0 E0.66 F3000\nG1 X20 Y0.45 E0.015\nG1 X0 Y0.45 E0.66\n"
         "G1 X0 Y0.9 E0.015\nG1 X20 Y0.9 E0.66\nM400\n")


def test_on_a_planned_u_turn_the_limit_rounds_less_than_the_full_shaper():
    _, raw, _, _ = run_gcode(UTURN)
    modes = FixedModes.of(15.0, 0.02)
    full, sh_full = shape([raw], "mzv", modes)
    limited, sh = shape([raw], "mzv", modes, max_rounding_m=3e-6)
    assert 0.0 < sh._limit.alpha_sum / sh._limit.samples < 1.0

    def rounding(out, delay_s):
        """The high-passed 3-D distance (µm RMS) of out's positions to the planned path."""
        t = np.arange(len(out)) * PERIOD
        idx = np.clip(np.searchsorted(raw.t_s, t - delay_s), 0, len(raw) - 1)
        c = contour_errors(out.poses[:, :3], idx, raw.poses[:, :3])
        hp, valid = high_pass(t, c, edge_s=0.1)
        return math.sqrt(np.mean(np.sum(hp[valid] ** 2, axis=1))) * 1e6

    assert rounding(limited, sh.delay_s) < 0.5 * rounding(full, sh_full.delay_s)


def infill_gcode(legs: int) -> str:
    """A solid infill patch: legs of 20 mm at 50 mm/s, each joined to the next by a 0.45 mm step (a U-turn)."""
    g = ["M104 S210", "M109 S210", "G28", "G90", "M83", "G1 Z0.2 F3000", "G1 X-10 Y-10 F6000"]
    y = -10.0
    for k in range(legs):
        g.append(f"G1 X{10 if k % 2 == 0 else -10} Y{y:.2f} E0.66 F3000")
        y += 0.45
        g.append(f"G1 X{10 if k % 2 == 0 else -10} Y{y:.2f} E0.015")
    return "\n".join(g + ["M400"]) + "\n"


def test_on_the_twin_u_turns_with_the_limit_vibrate_less_than_unshaped_and_than_fully_shaped(tmp_path):
    # the twin (simulate_file: planner, stream, drives, twin) on init_x's solid-infill U-turns: with a 3 µm limit
    # the distance to the plan above 5 Hz is below both the unshaped plan's and the full shaper's, and the
    # platform's own ringing about the stream below the unshaped plan's
    from cdpr_printer.config.writer import update_text
    from cdpr_printer.twin.simulate import SimulateSpec, simulate_file

    path = tmp_path / "infill.gcode"
    path.write_text(infill_gcode(8))
    text = (ROOT / "machine.cfg").read_text()
    follow = {"motion.max_jerk": "none", "input_shaper.type": "mzv", "input_shaper.frequency": "follow",
              "input_shaper.damping_ratio": "follow", "input_shaper.compensate": False,
              "input_shaper.max_rounding": "none"}  # each key set: not machine.cfg's compensated, limited shaper
    got = {}
    for name, upd in (("none", {"motion.max_jerk": "none", "input_shaper.type": "none"}), ("full", follow),
                      ("limited", {**follow, "input_shaper.max_rounding": 3})):
        m = parse_machine(update_text(text, upd, "m.cfg"), "m.cfg", "init_x")
        s = simulate_file(m, path, SimulateSpec(dynamic=True)).summary()["extruding"]
        got[name] = (s["contour_vibration_3d_rms_um"], s["tracking_vibration_3d_rms_um"])
    assert got["limited"][0] < got["none"][0] and got["limited"][0] < 0.5 * got["full"][0]
    assert got["limited"][1] < got["none"][1]
    assert got["full"][1] < 0.5 * got["none"][1]  # the full shaper removes most of the ringing: the check can fail


def test_max_rounding_option_and_set_input_shaper(tmp_path):
    text = (ROOT / "machine.cfg").read_text()
    from cdpr_printer.config.writer import update_text

    m = parse_machine(update_text(text, {"input_shaper.type": "mzv", "input_shaper.max_rounding": 2.5}, "m.cfg"),
                      "m.cfg", "init_x")
    assert m.input_shaper.max_rounding_m == pytest.approx(2.5e-6)
    m = parse_machine(update_text(text, {"input_shaper.max_rounding": "none"}, "m.cfg"), "m.cfg", "init_x")
    assert m.input_shaper.max_rounding_m is None
    for bad in (0, -1, "loose", True):
        with pytest.raises(ConfigError, match="max_rounding"):
            parse_machine(update_text(text, {"input_shaper.max_rounding": bad}, "m.cfg"), "m.cfg", "init_x")
    from test_print import MACHINE

    from cdpr_printer.config.machine import InputShaperConfig
    from cdpr_printer.launch import make_host

    h = make_host(dataclasses.replace(MACHINE, input_shaper=InputShaperConfig("mzv", (20.0,) * 6, (0.1,) * 6)),
                  tmp_path)
    h.start()
    said = []
    h.respond_fn = said.append
    try:
        h.run_line("G28")
        h.run_line("SET_INPUT_SHAPER MAX_ROUNDING=3")
        assert h.shaper.max_rounding_m == pytest.approx(3e-6) and said[-1].endswith("; rounding limited to 3 µm")
        assert h.shaper.delay_s == pytest.approx(h.shaper._shaped_delay_s + h.shaper._limit.lead_s)
        h.run_line("G1 X10 Y5 F3000")
        h.run_line("G1 X10 Y5.45")
        h.run_line("G1 X0 Y5.45")
        h.flush()
        assert np.allclose(h._tip_of(h.pose), h.planner.position, atol=1e-12)  # ended on the commanded pose
        assert h.shaper._limit.limited > 0  # the U-turn was followed more closely than the full shaper would
        h.run_line("SET_INPUT_SHAPER MAX_ROUNDING=NONE")
        assert h.shaper.max_rounding_m is None and "rounding" not in said[-1]
        assert h.shaper.delay_s == pytest.approx(h.shaper._shaped_delay_s)
        with pytest.raises(GCodeError, match="MAX_ROUNDING=0 must be a rounding in µm > 0, or NONE"):
            h.run_line("SET_INPUT_SHAPER MAX_ROUNDING=0")
        with pytest.raises(GCodeError, match="MAX_ROUNDING='loose' is not a number"):
            h.run_line("SET_INPUT_SHAPER MAX_ROUNDING=loose")
    finally:
        h.close()
