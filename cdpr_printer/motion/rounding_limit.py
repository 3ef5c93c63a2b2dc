"""The input shaper's rounding limit: a shaper that limits how far it rounds the path.

    RoundingLimit(max_rounding_m, period_s)(shaped, delayed, ends_at_rest) -> SetpointBlock   .lead_s ; .reset()
    rounding_spread, raw_strength, limited_strength, blend   its steps

Each block goes through the steps in one compiled pass over its rows (motion/rounding_kernel.pyx, built at install
where a C compiler is: the same arithmetic in the same order, so the same floats), else through the numpy steps
(`CDPR_PRINTER_NO_KERNEL=1` selects them, as without a compiler).

`max_rounding_m` (machine.cfg `input_shaper.max_rounding`; `InputShaper`, motion/input_shaper.py, runs it).
Every shaper that cancels a mode of period T lasts about T (MZV ¾ T_d), and it rounds any feature of the path
shorter than that: a solid infill's U-turn (a stop, 0.45 mm sideways, back: ~100 ms) is rounded by tens of µm
at 15 Hz, more than the ringing the shaper removes on a platform that rings little (docs/simulate.md, issue 17).
So the shaper limits its own rounding, per stretch of path, as Klipper limits its shapers' smoothing through
max_accel: the output is

    y = x_d + α·(S x − x_d),    α ∈ [0, 1] per sample,

x_d the plan delayed by the shaped stream's delay (what the shaper would send if it rounded nothing), S x the
shaped stream (F x when compensated). B = S x − x_d is the rounding, known exactly on the host. Per sample the
raw strength is the largest that keeps B's spread within the limit, min(1, max_rounding / spread), spread the
RMS of B about its mean over ±16 ms, counting only B's part across the path (the part along it is a shift
along the path, a delay, not a departure from it; its direction that of the summed velocities of S x and x_d,
since at a start from rest S x moves first; a constant B, the circle's steady shrink, has no spread). α is the
least raw strength from 24 ms ahead of the sample to 200 ms behind it, averaged over ±8 ms: where the path is
smooth (perimeters, the circle) α = 1 and the shaper shapes fully; at a U-turn α drops before the rounding
grows and stays low through it and through the next U-turn close behind, so the turn is followed more closely,
at the price of (1 − α) of the ringing an unshaped turn excites (linearity, for a constant α). α rises again
only after 200 ms without a feature, on a straight line at constant speed, where S x = x_d and α changes
nothing. A change of α inside a feature would itself excite the mode (α̈ times B): with α following the raw
strength (averaged over ±8–32 ms) the twin's ringing on solid-infill U-turns was higher than with no shaper at
all (7.2 against 6.0 µm on init_x); held, it is lower (5.5). The window needs a look-ahead: the limit holds
its samples back by `lead` periods (52 ms at 4 ms), added to the common delay (`delay_s`) and to the tail at
rest, so the stream stays causal. E gets the same α (its shaped and delayed values blended alike), so on a
line the tip and E stay in step (both blends sit at the same fraction between two points of the same line);
at α = 1 the output is the full shaper's bit for bit, at α = 0 the delayed plan, and a block that ends at rest
ends exactly on the commanded pose (both S x and x_d rest there). This limits the shaper's rounding, not a
metric: it is what the shaper does to the path, evaluated before the poses are sent.

(Not built: choosing α to minimise a predicted total error, α* = ∫A·(A − B) / ∫|A − B|² with A the unshaped
ringing predicted by a second-order response of each axis's mode. Against the twin, that prediction was 38×
(init_x) and 16× (optim) the twin's ringing, with a correlation of 0.02: the host's inertial targets cancel
most of what a locked-motor mode would do, and what is left is not that mode's response.)
"""

from __future__ import annotations

import os

import numpy as np

from cdpr_printer.motion.ordered_sums import add_in_order, add_pairwise
from cdpr_printer.motion.trajectory import SetpointBlock

try:  # the whole block in one compiled pass, built at install where a C compiler is (setup.py)
    from cdpr_printer.motion import rounding_kernel as _kernel
except ImportError:
    _kernel = None
_use_kernel = not os.environ.get("CDPR_PRINTER_NO_KERNEL")  # set: the numpy steps, as without a compiler

ROUNDING_HALF_WINDOW_S = 0.016  # the rounding limit: its spread is taken over ±16 ms about each sample,
STRENGTH_AHEAD_S = 0.024  # the strength is the least the spread allows from this far ahead of a sample
STRENGTH_HOLD_S = 0.2  # to this far behind it (held low through a feature and the next one close behind),
STRENGTH_HALF_WINDOW_S = 0.008  # then averaged over ±8 ms (no step)
_MOVING_TOL = 1e-9  # m/s: a summed velocity slower than this has no direction along the path


def _window_sums(x: np.ndarray, half: int) -> np.ndarray:
    """Sums of x (L, ...) over the rows within ±half of each row that has all of them: (L − 2·half, ...); each
    window summed on its own (a running sum would carry its rounding from row to row: a window of ones sums to
    exactly 2·half + 1), by shifted adds in the order numpy's sum over a sliding window view takes (pairwise
    for one column, in order for several): the same floats, without the reduction over a strided view that
    cost 30× as much."""
    m = len(x) - 2 * half
    if m <= 0:  # no row has a whole window
        return np.zeros((0,) + x.shape[1:])
    parts = [x[i:i + m] for i in range(2 * half + 1)]
    return add_pairwise(parts) if x.ndim == 1 else add_in_order(parts)


def _sliding_min(x: np.ndarray, width: int) -> np.ndarray:
    """The least of x (L,) over each run of `width` rows: (L − width + 1,), exactly (van Herk / Gil–Werman: the
    minimum from each row to the end of its block of `width` rows, and from that block's start to each row;
    a run spans at most two blocks). Three passes instead of one reduction of width values a row."""
    n = len(x) - width + 1
    if n <= 0:
        return np.empty(0)
    blocks = -(-len(x) // width)
    padded = np.full(blocks * width, np.inf)
    padded[:len(x)] = x
    grid = padded.reshape(blocks, width)
    from_start = np.minimum.accumulate(grid, axis=1).reshape(-1)
    to_end = np.minimum.accumulate(grid[:, ::-1], axis=1)[:, ::-1].reshape(-1)
    return np.minimum(to_end[:n], from_start[width - 1:width - 1 + n])


def rounding_spread(shaped: np.ndarray, delayed: np.ndarray, velocities: np.ndarray, half: int) -> np.ndarray:
    """The shaper's rounding across the path, its spread over ±half samples: for rows (L, 3) of the shaped and
    the delayed plan's positions and the sum of their velocities, the RMS about its window mean of
    B = shaped − delayed without its component along the path (a shift along the path is a delay, not a
    departure from it), (L − 2·half,) m. A constant B (a circle's steady shrink) has none. The direction is
    that of the summed velocities: at a start from rest the shaped stream moves before the delayed plan does,
    and B then lies along the direction the shaped one moves."""
    b = shaped - delayed
    speed = np.sqrt(add_in_order((velocities * velocities).T))  # |v| as np.linalg.norm sums it
    u = np.zeros(velocities.shape)
    np.divide(velocities, speed[:, None], out=u, where=speed[:, None] > _MOVING_TOL)
    along = np.einsum("ij,ij->i", b, u)[:, None] * u
    b -= along
    n = 2 * half + 1
    mean = _window_sums(b, half) / n
    mean_sq = _window_sums(np.einsum("ij,ij->i", b, b), half) / n
    return np.sqrt(np.maximum(mean_sq - np.einsum("ij,ij->i", mean, mean), 0.0))


def raw_strength(spread_m: np.ndarray, max_rounding_m: float) -> np.ndarray:
    """The largest α ≤ 1 with α·spread ≤ max_rounding, per row of spread_m (from `rounding_spread`)."""
    return np.minimum(1.0, max_rounding_m / np.maximum(spread_m, 1e-300))


def limited_strength(raw: np.ndarray, back: int, ahead: int, half: int) -> np.ndarray:
    """α (L − back − ahead − 2·half,): the least of the raw strengths (L,) from `back` rows before each row to
    `ahead` rows after it, averaged over ±half rows. Held at its least over a feature of the path and a while
    after it, α changes where the rounding is nil (on a straight line at constant speed S x = x_d, so α changes
    nothing there) instead of inside the feature, where its change would itself excite the mode (α̈ times B)."""
    least = _sliding_min(raw, back + ahead + 1)
    return _window_sums(least, half) / (2 * half + 1)


def blend(shaped: np.ndarray, delayed: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """delayed + α·(shaped − delayed), rows (N, ...) with α (N,): exactly `shaped` where α = 1 and exactly
    `delayed` where α = 0 (each half of [0, 1] is computed from its nearer end: shaped + (1 − α)·d, or
    delayed − α·d, with d = delayed − shaped, so one difference serves both halves)."""
    near = alpha >= 0.5
    weight = np.where(near, 1.0 - alpha, -alpha)
    base = np.where(near.reshape((-1,) + (1,) * (shaped.ndim - 1)), shaped, delayed)
    out = delayed - shaped
    out *= weight.reshape((-1,) + (1,) * (shaped.ndim - 1))
    out += base
    return out


class RoundingLimit:
    """The rounding limit behind the shaper (the module text): holds the shaped rows (S x) and the delayed plan
    (x_d) of the last 2·`lead` samples and the raw strengths of the last `back` and more, picks each sample's α
    from the samples about it, and hands on x_d + α·(S x − x_d), `lead` samples later. α's look-ahead is the
    stream's extra delay lead_s."""

    def __init__(self, max_rounding_m: float, period_s: float):
        self.max_rounding_m = float(max_rounding_m)
        self.period_s = float(period_s)
        self.spread_half = max(1, int(round(ROUNDING_HALF_WINDOW_S / period_s)))
        self.ahead = max(1, int(round(STRENGTH_AHEAD_S / period_s)))
        self.back = max(1, int(round(STRENGTH_HOLD_S / period_s)))
        self.strength_half = max(1, int(round(STRENGTH_HALF_WINDOW_S / period_s)))
        # rows after a sample that its α depends on; +1 for the central difference of α
        self.lead = self.spread_half + self.ahead + self.strength_half + 1
        self.lead_s = self.lead * self.period_s
        self._shaped: SetpointBlock | None = None  # the last 2·lead shaped rows: lead handed on, lead held
        self._delayed: SetpointBlock | None = None
        self._raw: np.ndarray | None = None  # raw strengths up to the newest row with a whole spread window
        self.samples = 0  # samples handed on while moving, Σα over them, and how many had α < 1
        self.alpha_sum = 0.0
        self.limited = 0

    def reset(self) -> None:
        self._shaped = self._delayed = self._raw = None

    def __call__(self, shaped: SetpointBlock, delayed: SetpointBlock, ends_at_rest: bool) -> SetpointBlock:
        g = self.lead
        if self._shaped is None:  # at rest on the first pose before the first sample
            self._shaped = shaped.held(2 * g, self.period_s, before=True)
            self._delayed = delayed.held(2 * g, self.period_s, before=True)
        if self._raw is None:  # the rows before the first sample rest: no rounding, full strength
            self._raw = np.ones(self.back + self.ahead + 2 * self.strength_half + 2)
        if _kernel is not None and _use_kernel:
            out = self._limit_compiled(shaped, delayed)
        else:
            out = self._limit_numpy(shaped, delayed)
        if ends_at_rest:  # the rows held are the rest pose: the next motion starts from it afresh
            self.reset()
        return out

    def _limit_compiled(self, shaped: SetpointBlock, delayed: SetpointBlock) -> SetpointBlock:
        """`_limit_numpy` in one compiled pass (motion/rounding_kernel.pyx): the same floats, without
        concatenating the held rows to the new ones (the pass reads each where it lies)."""
        g, n = self.lead, len(shaped)
        z, x = self._shaped, self._delayed
        keep = len(self._raw)
        raw = np.empty(keep + n)
        raw[:keep] = self._raw
        poses, velocities, e_m, e_rate = np.empty((n, 6)), np.empty((n, 6)), np.empty(n), np.empty(n)
        samples, alpha_sum, limited = _kernel.limit_rows(
            z.poses, z.velocities, z.e_m, z.e_velocity_m_s, x.poses, x.velocities, x.e_m, x.e_velocity_m_s,
            shaped.poses, shaped.velocities, shaped.e_m, shaped.e_velocity_m_s,
            delayed.poses, delayed.velocities, delayed.e_m, delayed.e_velocity_m_s,
            raw, g, self.spread_half, self.back, self.ahead, self.strength_half, self.max_rounding_m, _MOVING_TOL,
            self.period_s, poses, velocities, e_m, e_rate)
        self._raw = raw[n:]
        self.samples += samples
        self.alpha_sum += alpha_sum
        self.limited += limited
        # the rest of each row as the shaped stream has it, g rows later: held rows g.., then the new ones
        fields = {}
        for name in SetpointBlock.PLAN_FIELDS:
            held = getattr(z, name)[g:g + n]
            fields[name] = np.concatenate([held, getattr(shaped, name)[:n - g]]) if n > g else held.copy()
        # the clock of the rows that came in: the output is lead_s later
        out = SetpointBlock(t_s=shaped.t_s.copy(), poses=poses, velocities=velocities, e_m=e_m,
                            e_velocity_m_s=e_rate, **fields)
        self._shaped = _last_rows(z, shaped, 2 * g)
        self._delayed = _last_rows(x, delayed, 2 * g)
        return out

    def _limit_numpy(self, shaped: SetpointBlock, delayed: SetpointBlock) -> SetpointBlock:
        """The block through the limit in numpy's steps: the held rows and the new ones side by side, the new
        rows' raw strengths, α over the rows handed on (one more each side for α̇), the blend."""
        g = self.lead
        zs = SetpointBlock.concatenate([self._shaped, shaped])
        xs = SetpointBlock.concatenate([self._delayed, delayed])
        n = len(shaped)
        out_rows = slice(g, g + n)  # rows handed on now: g behind the newest; each has g rows either side
        sh, back, ahead, half = self.spread_half, self.back, self.ahead, self.strength_half
        keep = len(self._raw)  # raw rows before the new ones that the next α reach back to
        # the new rows' raw strength: rows 2g − sh .. 2g + n − 1 − sh of zs have a whole spread window now
        lo = 2 * g - 2 * sh
        spread = rounding_spread(zs.poses[lo:, :3], xs.poses[lo:, :3],
                                 zs.velocities[lo:, :3] + xs.velocities[lo:, :3], sh)
        raw = np.concatenate([self._raw, raw_strength(spread, self.max_rounding_m)])
        # α on rows g−1 .. g+n (one more each side for α̇): raw rows g − 1 − half − back .. 2g + n − 1 − sh
        alpha = limited_strength(raw[len(raw) - (n + keep):], back, ahead, half)
        self._raw = raw[len(raw) - keep:]
        a, rate = alpha[1:-1], (alpha[2:] - alpha[:-2]) / (2.0 * self.period_s)
        z, x = zs.rows(out_rows), xs.rows(out_rows)
        out = zs.rows(out_rows)
        out.poses = blend(z.poses, x.poses, a)
        out.e_m = blend(z.e_m, x.e_m, a)
        # d/dt of x_d + α(S x − x_d): the blend of the rates plus α̇ times the rounding
        out.velocities = blend(z.velocities, x.velocities, a) + rate[:, None] * (z.poses - x.poses)
        out.e_velocity_m_s = blend(z.e_velocity_m_s, x.e_velocity_m_s, a) + rate * (z.e_m - x.e_m)
        out.t_s = zs.t_s[g + g: g + g + n]  # the clock of the rows that came in: the output is lead_s later
        moving = out.e_velocity_m_s != 0.0  # any rate not zero (column by column: a per-row any reduces slowly)
        for j in range(6):
            moving |= out.velocities[:, j] != 0.0
        self.samples += int(moving.sum())
        self.alpha_sum += float(a[moving].sum())
        self.limited += int((a[moving] < 1.0).sum())
        self._shaped = zs.rows(slice(len(zs) - 2 * g, None))
        self._delayed = xs.rows(slice(len(xs) - 2 * g, None))
        return out


def _last_rows(held: SetpointBlock, new: SetpointBlock, k: int) -> SetpointBlock:
    """The last k rows of held followed by new (held has k)."""
    n = len(new)
    if n >= k:
        return new.rows(slice(n - k, None))
    return SetpointBlock.concatenate([held.rows(slice(n, None)), new])
