"""The input shaper's fast paths against the plain forms they replace (motion/input_shaper.py,
rounding_limit.py, model/modes.py).

The plain forms are kept here, as they were written before the hot paths were rewritten: the taps gathered with
a 2-D fancy index and summed with `.sum`, the impulses stacked, the window sums and least strength over
sliding-window views, the E weights with masks, blend with two differences, and the mode map's 48-value
interpolation with its argmax. The fast forms give the same floats on this numpy (the bundled files' streams
are bit for bit the same); the comparisons here allow 1e-12 of each field's scale, so that a numpy that sums in
another order does not fail them, except where the fast form is exact by construction (the least strength,
blend, the mode picks)."""

from __future__ import annotations

import contextlib
import math
import shutil

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from machines import make_machine

import cdpr_printer.model.modes as modes
import cdpr_printer.motion.input_shaper as input_shaper
import cdpr_printer.motion.rounding_limit as rounding_limit
from cdpr_printer.model.modes import ModeMap, printing_box
from cdpr_printer.motion.input_shaper import FixedModes, InputShaper, OverrideModes, _e_weights, centroid_s, impulses
from cdpr_printer.motion.ordered_sums import add_pairwise
from cdpr_printer.motion.rounding_limit import _sliding_min, _window_sums, blend, limited_strength, rounding_spread
from cdpr_printer.motion.trajectory import LINE, SetpointBlock

PERIOD = 0.004
FIELDS = tuple(SetpointBlock.__dataclass_fields__)
REL = 1e-12

# --- the plain forms -------------------------------------------------------------------------------------


def plain_impulses(kind, freq_hz, damping):
    f, z = np.broadcast_arrays(np.asarray(freq_hz, dtype=float), np.asarray(damping, dtype=float))
    td = 1.0 / (f * np.sqrt(1.0 - z * z))
    if kind == "zv":
        k = np.exp(-z * math.pi / np.sqrt(1.0 - z * z))
        amps, unit = np.stack([np.ones_like(k), k], axis=-1), np.array([0.0, 0.5])
    elif kind == "mzv":
        k = np.exp(-0.75 * z * math.pi / np.sqrt(1.0 - z * z))
        amps, unit = np.stack([np.ones_like(k), math.sqrt(2.0) * k, k * k], axis=-1), np.array([0.0, 0.375, 0.75])
    else:
        return impulses(kind, f, z)  # EI's table interpolation is unchanged
    return amps / amps.sum(axis=-1, keepdims=True), unit * td[..., None]


def plain_e_weights(v, rows, window):
    speed = np.linalg.norm(v, axis=1)
    share = np.where(speed[:, None] > 0, v * v / np.where(speed > 0, speed, 1.0)[:, None], 0.0)
    c_share = np.concatenate([np.zeros((1, 3)), np.cumsum(share, axis=0)])
    c_speed = np.concatenate([[0.0], np.cumsum(speed)])
    lo = np.maximum(rows + 1 - window.astype(np.int64), 0)
    num = c_share[rows + 1] - c_share[lo]
    den = c_speed[rows + 1] - c_speed[lo]
    moving = den > 1e-300
    w = np.full(num.shape, 1.0 / 3.0)
    w[moving] = num[moving] / den[moving, None]
    return w / w.sum(axis=1, keepdims=True)


def plain_window_sums(x, half):
    return np.lib.stride_tricks.sliding_window_view(x, 2 * half + 1, axis=0).sum(axis=-1)


def plain_rounding_spread(shaped, delayed, velocities, half):
    b = shaped - delayed
    speed = np.linalg.norm(velocities, axis=1)
    tol = rounding_limit._MOVING_TOL
    u = np.where(speed[:, None] > tol, velocities / np.where(speed > tol, speed, 1.0)[:, None], 0.0)
    b = b - np.einsum("ij,ij->i", b, u)[:, None] * u
    n = 2 * half + 1
    mean = plain_window_sums(b, half) / n
    mean_sq = plain_window_sums(np.einsum("ij,ij->i", b, b), half) / n
    return np.sqrt(np.maximum(mean_sq - np.einsum("ij,ij->i", mean, mean), 0.0))


def plain_limited_strength(raw, back, ahead, half):
    least = np.lib.stride_tricks.sliding_window_view(raw, back + ahead + 1).min(axis=-1)
    return plain_window_sums(least, half) / (2 * half + 1)


def plain_blend(shaped, delayed, alpha):
    a = alpha.reshape((-1,) + (1,) * (shaped.ndim - 1))
    return np.where(a >= 0.5, shaped + (1.0 - a) * (delayed - shaped), delayed + a * (shaped - delayed))


class PlainShaper(InputShaper):
    """The shaper with its per-block work in the plain forms."""

    def _impulses(self, poses):
        if self._fixed is not None:
            return super()._impulses(poses)
        amps, times = plain_impulses(self.kind, *self.modes_at(poses))
        times = np.maximum(times + (self._d_s - centroid_s(amps, times))[..., None], 0.0)
        return self._final(amps, times)

    def _delayed(self, buf, h, table=None):
        pos = np.clip(np.arange(h, len(buf)) - self._shaped_delay_s / self.period_s, 0.0, len(buf) - 1)
        i0 = np.floor(pos).astype(np.int64)
        frac = pos - i0
        i1 = np.minimum(i0 + 1, len(buf) - 1)
        out = buf.rows(slice(h, None))
        for name in ("poses", "velocities", "e_m", "e_velocity_m_s"):
            x = getattr(buf, name)
            f = frac.reshape((-1,) + (1,) * (x.ndim - 1))
            setattr(out, name, x[i0] + f * (x[i1] - x[i0]))
        return out

    def _shape(self, buf, h, table=None):
        length = len(buf)
        k = np.arange(h, length)
        amps, times = self._impulses(buf.poses[h:])
        pos = np.clip(k[:, None, None] - times / self.period_s, 0.0, length - 1)
        i0 = np.floor(pos).astype(np.int64)
        frac = pos - i0
        i1 = np.minimum(i0 + 1, length - 1)
        axis = np.arange(6)[None, :, None]

        def taps(x):
            a, b = x[i0, axis], x[i1, axis]
            return a + frac * (b - a) - x[k][:, :, None]

        out = buf.rows(slice(h, None))
        out.poses = buf.poses[h:] + (amps * taps(buf.poses)).sum(axis=2)
        out.velocities = buf.velocities[h:] + (amps * taps(buf.velocities)).sum(axis=2)
        w = plain_e_weights(buf.velocities[:, :3], k, np.ceil(times[:, :3].max(axis=(1, 2)) / self.period_s) + 1)
        wa = amps[:, :3] * w[:, :, None]
        for field in ("e_m", "e_velocity_m_s"):
            x = getattr(buf, field)
            ea, eb = x[i0[:, :3]], x[i1[:, :3]]
            d = ea + frac[:, :3] * (eb - ea) - x[k][:, None, None]
            setattr(out, field, x[h:] + (wa * d).sum(axis=(1, 2)))
        centroid = (wa * times[:, :3]).sum(axis=(1, 2))
        src = np.clip(k - np.rint(centroid / self.period_s).astype(np.int64), 0, length - 1)
        for name in ("line_no", "offset", "path_rate", "path_accel", "path_jerk", "segment", "kind"):
            setattr(out, name, getattr(buf, name)[src])
        return out


@contextlib.contextmanager
def plain_rounding_limit():
    """The rounding limit's steps in their plain forms (the numpy form calls them by module name)."""
    saved = {n: getattr(rounding_limit, n) for n in ("rounding_spread", "limited_strength", "blend", "_use_kernel")}
    rounding_limit._use_kernel = False  # the compiled pass does not call the steps
    rounding_limit.rounding_spread = plain_rounding_spread
    rounding_limit.limited_strength = plain_limited_strength
    rounding_limit.blend = plain_blend
    try:
        yield
    finally:
        for n, f in saved.items():
            setattr(rounding_limit, n, f)


def require_kernel():
    """The compiled kernel must have been built wherever a C compiler is (setup.py builds it at install)."""
    if input_shaper._kernel is None:
        if shutil.which("cc") is None and shutil.which("gcc") is None:
            pytest.skip("no C compiler: the shaper's kernel is not built here and its numpy form runs")
        pytest.fail("the shaper's compiled kernel was not built (pip install -e . builds it; see setup.py)")


def close(got, want, what):
    got, want = np.asarray(got, dtype=float), np.asarray(want, dtype=float)
    assert got.shape == want.shape, what
    scale = max(float(np.abs(want).max(initial=0.0)), 1e-300)
    assert np.abs(got - want).max(initial=0.0) <= REL * scale, what


# --- the map's picks -------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def maps():
    out = {}
    for name in ("init_x", "optim"):
        m = make_machine(name)
        out[name] = (m, ModeMap.build(m), ModeMap.build(m, grid=4))
    return out


def poses_in(machine, fracs, tilt):
    lo, hi = printing_box(machine)
    p = np.zeros((len(fracs), 6))
    p[:, :3] = lo + (hi - lo) * np.asarray(fracs, dtype=float)
    p[:, 3:] = tilt
    return p


frac3 = st.tuples(st.floats(-0.2, 1.2), st.floats(-0.2, 1.2), st.floats(-0.2, 1.2))


LOOKUPS = ("compiled", "numpy")


@contextlib.contextmanager
def lookup(form):
    """`ModeMap.axis_modes` in one form: its compiled loop (model/modes_kernel.pyx, which must have been built
    wherever a C compiler is) or its numpy form (what runs without one)."""
    if form == "compiled" and modes._kernel is None:
        if shutil.which("cc") is None and shutil.which("gcc") is None:
            pytest.skip("no C compiler: the mode map's kernel is not built here and its numpy form runs")
        pytest.fail("the mode map's compiled kernel was not built (pip install -e . builds it; see setup.py)")
    saved = modes._use_kernel
    modes._use_kernel = form == "compiled"
    try:
        yield
    finally:
        modes._use_kernel = saved


@pytest.mark.parametrize("form", LOOKUPS)
@settings(max_examples=40, deadline=None)
@given(platform=st.sampled_from(["init_x", "optim"]), coarse=st.booleans(),
       fracs=st.lists(frac3, min_size=1, max_size=60), tilt=st.floats(-0.05, 0.05))
def test_axis_modes_are_the_plain_interpolation_and_argmax(maps, form, platform, coarse, fracs, tilt):
    """Poses in and around the box (clamped to it), decided cells and open ones alike: the same frequencies and
    damping as interpolating all 48 values and taking each axis's largest share, compiled and numpy alike."""
    m, fine, rough = maps[platform]
    mm = rough if coarse else fine
    p = poses_in(m, fracs, tilt)
    with lookup(form):
        f, z = mm.axis_modes(p)
    f_ref, z_ref = mm.axis_modes_reference(p)
    close(f, f_ref, "frequency")
    close(z, z_ref, "damping")


def test_both_kinds_of_cell_are_there(maps):
    """The comparison above meets decided cells and cells whose pick changes inside (else the fallback would go
    untested): on both platforms the default grid has some of each."""
    for _, mm, _ in maps.values():
        assert 0 < mm._cell_decided.sum() < mm._cell_decided.size


@pytest.mark.parametrize("form", LOOKUPS)
@settings(max_examples=60, deadline=None)
@given(platform=st.sampled_from(["init_x", "optim"]), coarse=st.booleans(), seed=st.integers(0, 2**32 - 1))
def test_in_a_decided_cell_the_interpolated_argmax_is_the_cells_pick(maps, form, platform, coarse, seed):
    """The proof's claim itself: anywhere in a decided cell (corners and faces included) the argmax of the
    interpolated shares is the pick the cell stores, and its frequency is the picked mode's interpolated one."""
    m, fine, rough = maps[platform]
    mm = rough if coarse else fine
    rng = np.random.default_rng(seed)
    cells = np.flatnonzero(mm._cell_decided)
    cell = cells[rng.integers(len(cells))]
    nx, ny, nz = (n - 1 for n in mm.shape)
    ijk = np.array([cell // (ny * nz), (cell // nz) % ny, cell % nz])
    frac = rng.random((50, 3))
    frac[:8] = mm._corners  # the corners themselves
    frac[8:14] = np.round(frac[8:14])  # and points on faces and edges
    p = np.zeros((50, 6))
    p[:, :3] = mm._lo + (ijk + frac) * mm._step
    v = mm.interpolate(p)
    pick = np.argmax(v[:, 12:].reshape(-1, 6, 6), axis=1)
    assert np.all(pick == pick[0])
    with lookup(form):
        f, z = mm.axis_modes(p)
    close(f, np.take_along_axis(v[:, :6], pick, axis=1), "frequency of the pick")
    close(z, np.take_along_axis(v[:, 6:12], pick, axis=1), "damping of the pick")


# --- the rounding limit's steps ----------------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=1, max_size=200), st.integers(1, 80))
def test_the_sliding_minimum_is_exact(raw, width):
    x = np.array(raw)
    got = _sliding_min(x, width)
    if len(x) < width:
        assert got.size == 0
    else:
        assert np.array_equal(got, np.lib.stride_tricks.sliding_window_view(x, width).min(axis=-1))


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(12, 300), st.integers(0, 10), st.sampled_from([1, 3]))
def test_the_window_sums_are_each_windows_own_sum(seed, n, half, cols):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, cols)) * 10.0 ** rng.integers(-9, 0, (n, cols))
    x = x[:, 0] if cols == 1 else x
    if n < 2 * half + 1:
        assert _window_sums(x, half).shape == (0,) + x.shape[1:]
        return
    close(_window_sums(x, half), plain_window_sums(x, half), "window sums")
    assert np.all(_window_sums(np.ones(n), half) == 2 * half + 1)  # no rounding carried from row to row


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=80, max_size=200), st.integers(0, 50), st.integers(0, 8),
       st.integers(0, 3))
def test_the_limited_strength_is_the_plain_one(raw, back, ahead, half):
    x = np.array(raw)
    close(limited_strength(x, back, ahead, half), plain_limited_strength(x, back, ahead, half), "strength")


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 50), st.booleans())
def test_blend_is_the_plain_blend_exactly(seed, n, one_column):
    """delayed − α·d and shaped + (1 − α)·d with d = delayed − shaped are the plain form's floats exactly
    (−d is shaped − delayed exactly, x + (−y) is x − y)."""
    rng = np.random.default_rng(seed)
    shape = (n,) if one_column else (n, 6)
    z, x = rng.normal(size=shape), rng.normal(size=shape)
    alpha = rng.choice([0.0, 0.5, 1.0, rng.random()], size=n)
    assert np.array_equal(blend(z, x, alpha), plain_blend(z, x, alpha))


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(13, 200), st.integers(1, 6))
def test_the_rounding_spread_is_the_plain_one(seed, n, half):
    rng = np.random.default_rng(seed)
    delayed = rng.normal(size=(n, 3)) * 0.1
    shaped = delayed + rng.normal(size=(n, 3)) * 1e-5
    v = rng.normal(size=(n, 3)) * (rng.random((n, 1)) > 0.2)  # some rows at rest
    close(rounding_spread(shaped, delayed, v, half), plain_rounding_spread(shaped, delayed, v, half), "spread")


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(2, 200))
def test_the_e_weights_are_the_plain_ones(seed, n):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3)) * (rng.random((n, 1)) > 0.3)
    v[rng.random(n) < 0.2, rng.integers(0, 3)] = 0.0
    rows = np.arange(rng.integers(0, n), n)
    window = rng.integers(1, 40, len(rows)).astype(float)
    close(_e_weights(v, rows, window), plain_e_weights(v, rows, window), "weights")


@settings(max_examples=100, deadline=None)
@given(st.sampled_from(["zv", "mzv", "ei"]), st.lists(st.tuples(st.floats(5.0, 60.0), st.floats(0.0, 0.5)),
                                                       min_size=1, max_size=20))
def test_the_impulses_are_the_stacked_closed_forms(kind, modes):
    f, z = np.array(modes).T
    a, t = impulses(kind, f, z)
    a_ref, t_ref = plain_impulses(kind, f, z)
    close(a, a_ref, "amplitudes")
    close(t, t_ref, "times")


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 40), st.integers(0, 2**32 - 1))
def test_the_pairwise_order_is_a_sum(k, seed):
    x = np.random.default_rng(seed).normal(size=(k, 7))
    close(add_pairwise(list(x)), x.sum(axis=0), "sum")


# --- the whole stream --------------------------------------------------------------------------------------


def path_block(machine, corners, speed, n_rest=8):
    """Rest, straight legs at constant speed through corners (fractions of the printing box), rest."""
    lo, hi = printing_box(machine)
    pts = lo + (hi - lo) * np.concatenate([[[0.5, 0.5, 0.3]], np.asarray(corners, dtype=float)])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    knots = np.concatenate([[0.0], np.cumsum(seg)])
    n = 2 * n_rest + int(math.ceil(knots[-1] / speed / PERIOD))
    t = np.arange(n) * PERIOD
    s = np.clip((t - n_rest * PERIOD) * speed, 0.0, knots[-1])
    poses = np.zeros((n, 6))
    poses[:, :3] = np.stack([np.interp(s, knots, pts[:, j]) for j in range(3)], axis=1)
    vel = np.gradient(poses, PERIOD, axis=0)
    vel[:n_rest] = vel[-n_rest:] = 0.0
    e = 0.002 + 0.033 * s
    return SetpointBlock(t_s=t, poses=poses, velocities=vel, e_m=e, e_velocity_m_s=np.gradient(e, PERIOD),
                         line_no=np.arange(n), offset=np.arange(n), path_rate=np.linalg.norm(vel[:, :3], axis=1),
                         path_accel=np.zeros(n), path_jerk=np.zeros(n), segment=np.zeros(n, int),
                         kind=np.full(n, LINE))


def stream(cls, blocks, kind, modes, **kw):
    out = []
    sh = cls(out.append, PERIOD, kind, modes, **kw)
    for b in blocks:
        sh(b)
    return SetpointBlock.concatenate(out), sh


corner = st.tuples(st.floats(0.0, 1.0), st.floats(0.0, 1.0), st.floats(0.0, 1.0))


@settings(max_examples=30, deadline=None)
@given(platform=st.sampled_from(["init_x", "optim"]), corners=st.lists(corner, min_size=1, max_size=4),
       speed=st.floats(0.02, 0.15), cuts=st.lists(st.integers(1, 3000), max_size=4),
       kind=st.sampled_from(["zv", "mzv", "ei"]), follow=st.sampled_from(["map", "coarse", "fixed", "fixed_f"]),
       compensate=st.booleans(), max_rounding_um=st.sampled_from([None, 3.0, 30.0]))
@pytest.mark.parametrize("taps", ["compiled", "numpy"])
def test_the_stream_is_the_plain_shapers(maps, platform, corners, speed, cuts, kind, follow, compensate,
                                         max_rounding_um, taps):
    """The whole stream (every field of every sample, the tails and the times) of the fast shaper against the
    shaper with every hot path in its plain form, on paths through the box cut into blocks anywhere: the
    pose-following map (fine and coarse grids: open cells too), fixed modes, and fixed frequencies with the
    map's damping; compensated or not; with and without the rounding limit. Both forms of the taps: the compiled
    kernel (motion/shaper_kernel.pyx) and numpy's (where no compiler built the kernel)."""
    if taps == "compiled":
        require_kernel()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(input_shaper, "_use_kernel", taps == "compiled")
        compare_streams(maps, platform, corners, speed, cuts, kind, follow, compensate, max_rounding_um,
                        exact_counts=taps == "numpy")


def compare_streams(maps, platform, corners, speed, cuts, kind, follow, compensate, max_rounding_um, exact_counts):
    m, fine, rough = maps[platform]
    modes = {"map": fine, "coarse": rough, "fixed": FixedModes.of((15.0, 18.0, 18.0, 30.0, 33.0, 45.0), 0.05),
             "fixed_f": OverrideModes(fine, freq_hz=(14.0, 16.0, 20.0, 30.0, 30.0, 40.0))}[follow]
    block = path_block(m, corners, speed)
    edges = [0, *sorted({c for c in cuts if 0 < c < len(block)}), len(block)]
    blocks = [SetpointBlock(**{n: getattr(block, n)[a:b] for n in FIELDS})
              for a, b in zip(edges, edges[1:], strict=False)]
    kw = {"compensate": compensate, "max_rounding_m": None if max_rounding_um is None else max_rounding_um * 1e-6}
    got, fast = stream(InputShaper, blocks, kind, modes, **kw)
    with plain_rounding_limit():
        want, plain = stream(PlainShaper, blocks, kind, modes, **kw)
    for name in FIELDS:
        close(getattr(got, name), getattr(want, name), name)
    assert fast.tail_s == plain.tail_s
    if fast._limit is not None:
        counts = np.array([fast._limit.samples, fast._limit.limited])
        want_counts = np.array([plain._limit.samples, plain._limit.limited])
        if exact_counts:  # numpy's sums in numpy's order: the same floats, so the same rows counted
            assert np.array_equal(counts, want_counts)
            assert fast._limit.alpha_sum == pytest.approx(plain._limit.alpha_sum, rel=REL)
        else:  # the compiled taps sum in another order: a rate that cancels to exactly 0 in one may be 1e-20 in
            # the other, and a strength of exactly 1 may be 1 − 1 ulp, so a row at that edge may count or not
            assert np.all(np.abs(counts - want_counts) <= 2 + 0.01 * want_counts)
            assert abs(fast._limit.alpha_sum - plain._limit.alpha_sum) <= 2 + 0.01 * plain._limit.samples
