"""Input shaping of the planned platform trajectory, all six axes, with modes that may follow the pose.

    impulses(kind, freq_hz (...), damping (...)) -> (amplitudes (..., n), times_s (..., n))
    residual_vibration(amplitudes, times_s, freq_hz, damping) -> V   (Singer–Seering percentage vibration)
    duration_s(kind, freq_hz, damping) -> the shaper's length, the time from its first impulse to its last
    FixedModes(freq_hz (6,), damping (6,))   a `ModeSource` (motion/protocols.py) with one mode per axis
    compensated(amplitudes, times_s, delay_s) -> the smoothing-compensated shaper F = S·(2·D_d − S)
    InputShaper(sink, period_s, kind="none", modes=None, min_freq_hz=MIN_FREQ_HZ, compensate=False,
                max_rounding_m=None)
        a planner sink: shapes each `SetpointBlock` and hands it on to `sink`
        .configure(kind, modes, compensate=False, max_rounding_m=None)   at rest only (after a flush); .at_rest ;
        .reset() ; .set_position(pose, e_m) at rest ; .tail_s ; .delay_s (the shaped stream's delay behind the
        plan: d, 2·d when compensated, plus the rounding limit's look-ahead)
        .modes_at(poses (N, 6)) -> (freq_hz, damping) (N, 6)   the modes it shapes with there, floor and range applied
    OverrideModes(source, freq_hz=None, damping=None)   a ModeSource with fixed frequencies or damping

The families are Klipper's names for the classic shapers (Singer & Seering; Singhose): for a mode of natural
frequency f and damping ζ, with the damped period T_d = 1 / (f √(1 − ζ²)), a shaper is a few positive impulses
A_i at t_i (Σ A_i = 1) whose response cancels the mode's residual vibration:

    ZV    V(f) = 0:                     A ∝ [1, K],          t = [0, T_d/2],            K = exp(−ζπ/√(1−ζ²))
    MZV   V(f) = 0 at 3/8-period steps: A ∝ [1, √2·K, K²],   t = [0, 3/8, 3/4]·T_d,     K = exp(−¾ζπ/√(1−ζ²))
    EI    V(f) = 5 % and dV/df(f) = 0, with V = 0 at a frequency on either side (solved below, tabled in ζ)

V is the residual vibration relative to a single impulse at the last impulse's time (Singer & Seering's
measure, which Klipper's shaper estimates use too). Undamped, EI is the closed form A = [(1+V)/4, (1−V)/2,
(1+V)/4] at [0, ½, 1]·T_d; with damping the conditions are solved (scipy.optimize.root) on a grid of ζ and
interpolated (V at f within 2e-5 of 5 % between grid rows). Klipper's EI uses polynomial fits in ζ instead.

(MZV: the three impulse vectors 3π/4 apart cancel when A1 : A2 : A3 = r² : −2r·cos(3π/4) : 1 in the damped
frame, r = 1/K.) The shaped trajectory of axis j is the causal convolution y(t) = Σ_i A_ij(t) x_j(t − t_ij(t))
on the control period, the impulse times fractional (linear interpolation between samples); each sample's
shaper comes from the modes at its own pose (`ModeSource.axis_modes`), so frequencies may follow the pose.
Velocities are shaped with the same impulses. The shaper is causal and needs no look-ahead, only a history of
the longest shaper's length. Every axis is delayed by the same time `delay_s` (each shaper's impulses moved
so that their centroid Σ A_i t_i lies there, as Klipper centres its shapers): with per-axis or pose-following
frequencies each shaper alone would delay its axis by its own centroid, and on a curve at speed v axes delayed
by δ apart leave the path by v·δ (8 ms at 0.1 m/s is 0.8 mm). delay_s is the largest centroid a shaper of
this kind can have: of the fixed modes, or for modes that follow the pose at the larger of `min_freq_hz` and the
source's own lower bound `lowest_freq_hz` (a ModeMap's least grid frequency), when it has one.
When a block ends at rest (the planner's final release: the last sample's velocities and path rate zero)
the shaper appends the tail that lets every impulse reach the rest pose, so the last sample is the commanded
pose exactly with zero velocity; the stream then runs `tail_s` longer than the planner's clock.
Where the planner's position is set at rest to somewhere else than the rest pose held (not moved to: `print
--resume` puts E where the filament stopped), the host tells the shaper (`set_position`), which moves the rest
it holds there; blending the two rest poses would make a jump of the coordinate change. (The shaper cannot tell
that from a start: a block's first sample is already one period into the move.)

Extruder: E is shaped with a mix of the X, Y, Z shapers, weights the squared direction cosines of the tip's
motion (v_j²/|v|²) averaged over the shaper's window (weighted by speed). With equal X, Y, Z modes the shaped
E follows the shaped tip exactly on straight lines (the shaped tip stays on the line and E ∝ path parameter
there); with unequal ones the weights move gradually through a corner, so E has no step where one axis's
shaper hands over to another's (the flow changes by at most (Σ|Δw|) · ė_max · W1(S_i, S_j) per sample, W1 the
shapers' transport distance). Σ weights = 1 keeps the total E exact.

Each axis is a convex combination of its own values over the shaper's window (all amplitudes positive), so
a shaped pose lies inside the axis-aligned box of the unshaped poses of that window: the printing box holds.
Cable tensions are not convex in the pose; the stream evaluates the model at every shaped pose (host/stream.py).

The rounding limit (`max_rounding_m`, machine.cfg `input_shaper.max_rounding`): the shaper may hand on
x_d + α·(S x − x_d) instead of S x, α per sample chosen so that its own rounding of the path stays within the
limit (motion/rounding_limit.py, whose text says how and why).

Smoothing compensation (`compensate`): a shaper S rounds the path it shapes. Write S = e^(−sd)·G(s) with d its
centroid (the common delay) and G centred (G(0) = 1, G'(0) = 0, G''(0) = σ², σ² its variance): a smooth path
comes out as x(t − d) + ½σ²·x''(t − d) + …, rounded at second order. The compensated shaper

    F = S·(2·e^(−sd) − S) = e^(−2sd)·G·(2 − G) = e^(−2sd)·(1 − (G − 1)²),   (G − 1)² = O(s⁴)

(impulses 2·A_i at t_i + d and −A_i·A_j at t_i + t_j: 12 for MZV, 9 once merged) keeps every zero of S (the
residual vibration at the modes is S's), F(0) = 1 (total E and the final pose exact), its centroid is 2d, its
second and third central moments are 0 and its fourth −6σ⁴: the rounding of a smooth path is fourth order,
−¼σ⁴ times the path's fourth derivative. The price: the negative impulses (Σ|A| = 3 for a positive S) make a
shaped pose an affine, not a convex, combination of the window's poses, so it may leave that window's box (by
at most the window's span on an axis, the negative impulses summing to −1; in practice by the transient at an
abrupt stop: `check` finds 27–42 µm past the face for MZV at 15 Hz stopping there from 30–150 mm/s, 2 µm
at 40 Hz; it scales with the deceleration times the shaper's variance). The printing box no longer
holds by construction: `check` verifies the shaped stream and reports a sample past a face as a box
violation. E likewise may step back a little at an abrupt start or stop (a small retraction).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, replace
from functools import cache

import numpy as np

from cdpr_printer.errors import CdprError
from cdpr_printer.motion.ordered_sums import add_in_order, sum_as_numpy, sum_sequential
from cdpr_printer.motion.rounding_limit import RoundingLimit
from cdpr_printer.motion.trajectory import SetpointBlock

try:  # the compiled taps, built at install where a C compiler is (setup.py); else _shape's numpy form runs
    from cdpr_printer.motion import shaper_kernel as _kernel
except ImportError:
    _kernel = None
_use_kernel = not os.environ.get("CDPR_PRINTER_NO_KERNEL")  # set: the numpy form, as without a compiler

KINDS = ("none", "zv", "mzv", "ei")
EI_VIBRATION = 0.05  # the EI shaper's tolerated residual vibration at its design frequency (Klipper's 1/20)
MAX_DAMPING = 0.5  # damping ratios beyond this are refused (the EI table ends here)
MIN_FREQ_HZ = 5.0  # modes below this are shaped as if at this frequency (bounds the history a shaper holds)
AXES = "xyzabc"
_REST_TOL = 1e-9  # m/s, rad/s: a block whose last sample moves slower than this ends at rest

# --- the shaper families -------------------------------------------------------------------------------


def _damped_factor(damping: np.ndarray) -> np.ndarray:
    return np.sqrt(1.0 - damping * damping)


def residual_vibration(amplitudes, times_s, freq_hz, damping) -> np.ndarray:
    """V = residual vibration amplitude of a mode (freq_hz, damping) after the impulses, relative to that of
    a single unit impulse at the last impulse time (Singer & Seering's percentage vibration / 100).
    amplitudes, times_s (..., n); freq_hz, damping broadcast against (...)."""
    a = np.asarray(amplitudes, dtype=float)
    t = np.asarray(times_s, dtype=float)
    w = 2.0 * math.pi * np.asarray(freq_hz, dtype=float)[..., None]
    z = np.asarray(damping, dtype=float)[..., None]
    wd = w * np.sqrt(1.0 - z * z)
    decay = np.exp(z * w * (t - t[..., -1:]))
    return np.abs((a * decay * np.exp(1j * wd * t)).sum(axis=-1))


def _ei_equations(x: np.ndarray, damping: float) -> np.ndarray:
    """EI conditions at the design frequency 1 Hz (times in units of T_d): unknowns A1, A2, A3, t2, t3 and the
    two frequencies f_lo, f_hi where the residual vibration is zero."""
    a = x[:3]
    t = np.array([0.0, x[3], x[4]]) / math.sqrt(1.0 - damping * damping)  # in s at 1 Hz

    c = damping + 1j * math.sqrt(1.0 - damping * damping)

    def s(f):  # the residual vibration vector (complex) at frequency f, and its derivative in ω
        e = a * np.exp(2.0 * math.pi * f * c * t)
        return e.sum(), (e * c * t).sum()

    s0, ds0 = s(1.0)
    w0 = 2.0 * math.pi
    decay = math.exp(-damping * w0 * t[-1])
    mag = abs(s0)
    dv = decay * (-damping * t[-1] * mag + (s0.conjugate() * ds0).real / mag)
    lo, hi = s(x[5])[0], s(x[6])[0]
    return np.array([a.sum() - 1.0, decay * mag - EI_VIBRATION, dv, lo.real, lo.imag, hi.real, hi.imag])


@cache
def _ei_table() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(damping (K,), amplitudes (K, 3), times (K, 3) in units of T_d): EI solved on a grid of ζ by
    continuation from the undamped closed form A = [(1+V)/4, (1−V)/2, (1+V)/4], t = [0, ½, 1]·T_d."""
    from scipy.optimize import root

    v = EI_VIBRATION
    off = math.acos((1.0 - v) / (1.0 + v)) / math.pi  # the undamped zeros at f (1 ± off)
    x = np.array([(1 + v) / 4, (1 - v) / 2, (1 + v) / 4, 0.5, 1.0, 1.0 - off, 1.0 + off])
    grid = np.linspace(0.0, MAX_DAMPING, 101)
    amps, times = np.empty((grid.size, 3)), np.empty((grid.size, 3))
    for k, zeta in enumerate(grid):
        sol = root(_ei_equations, x, args=(float(zeta),), method="lm", options={"xtol": 1e-14, "ftol": 1e-14})
        x = sol.x
        if np.abs(_ei_equations(x, float(zeta))).max() > 1e-10:
            raise RuntimeError(f"EI shaper at damping {zeta:g}: {sol.message}")
        amps[k] = x[:3]
        times[k] = [0.0, x[3], x[4]]
    return grid, amps, times


def impulses(kind: str, freq_hz, damping) -> tuple[np.ndarray, np.ndarray]:
    """Amplitudes (..., n) summing to 1 and times (..., n) in s of the shaper `kind` for modes freq_hz,
    damping (arrays of one shape, or scalars); "none" is one unit impulse at 0."""
    f = np.asarray(freq_hz, dtype=float)
    z = np.asarray(damping, dtype=float)
    f, z = np.broadcast_arrays(f, z)
    if kind == "none":
        return np.ones(f.shape + (1,)), np.zeros(f.shape + (1,))
    root = _damped_factor(z)
    td = 1.0 / (f * root)
    if kind == "zv":
        k = np.exp(-z * math.pi / root)
        amps = np.empty(f.shape + (2,))
        amps[..., 0] = 1.0
        amps[..., 1] = k
        unit_times = (0.0, 0.5)
    elif kind == "mzv":
        k = np.exp(-0.75 * z * math.pi / root)
        amps = np.empty(f.shape + (3,))
        amps[..., 0] = 1.0
        np.multiply(k, math.sqrt(2.0), out=amps[..., 1])
        np.multiply(k, k, out=amps[..., 2])
        unit_times = (0.0, 0.375, 0.75)
    elif kind == "ei":
        grid, table_a, table_t = _ei_table()
        pos = np.clip(z / grid[-1] * (grid.size - 1), 0.0, grid.size - 1)
        i0 = np.minimum(pos.astype(int), grid.size - 2)
        frac = (pos - i0)[..., None]
        amps = table_a[i0] * (1.0 - frac) + table_a[i0 + 1] * frac
        times = table_t[i0] * (1.0 - frac) + table_t[i0 + 1] * frac
        return amps / amps.sum(axis=-1, keepdims=True), times * td[..., None]
    else:
        raise ValueError(f"unknown shaper kind {kind!r}; expected one of {', '.join(KINDS)}")
    # the closed forms' columns filled in place (a stack of them cost twice as much); the total in column order
    amps /= sum_sequential(amps, axis=-1)[..., None]
    times = np.empty(amps.shape)
    for i, unit in enumerate(unit_times):
        np.multiply(td, unit, out=times[..., i])
    return amps, times


def centroid_s(amplitudes: np.ndarray, times_s: np.ndarray) -> np.ndarray:
    """Σ A_i t_i (...,): the delay a shaper alone gives the motion it shapes."""
    return (amplitudes * times_s).sum(axis=-1)


@cache
def _pairs(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The pairs i ≤ j of n impulses and their multiplicity in S·S (1 for i = j, 2 otherwise)."""
    i, j = np.triu_indices(n)
    return i, j, np.where(i == j, 1.0, 2.0)


def compensated(amplitudes, times_s, delay_s) -> tuple[np.ndarray, np.ndarray]:
    """F = S·(2·D_d − S) for shapers S (amplitudes, times_s (..., n)) whose centroid is delay_s (d, scalar or
    (...)): amplitudes and times (..., n + n(n+1)/2), 2·A_i at t_i + d, then −A_i·A_j (twice for i < j) at
    t_i + t_j."""
    a = np.asarray(amplitudes, dtype=float)
    t = np.asarray(times_s, dtype=float)
    i, j, twice = _pairs(a.shape[-1])
    pair_a = -a[..., i] * a[..., j] * twice
    d = np.asarray(delay_s, dtype=float)[..., None]
    return np.concatenate([2.0 * a, pair_a], axis=-1), np.concatenate([t + d, t[..., i] + t[..., j]], axis=-1)


def duration_s(kind: str, freq_hz, damping) -> np.ndarray:
    """The time from the first impulse to the last."""
    return impulses(kind, freq_hz, damping)[1][..., -1]


# --- where the modes come from ---------------------------------------------------------------------------


@dataclass(frozen=True)
class FixedModes:
    """One mode per axis whatever the pose: freq_hz (6,) Hz and damping (6,) ratios for x, y, z, a, b, c."""

    freq_hz: tuple
    damping: tuple

    @classmethod
    def of(cls, freq_hz, damping) -> FixedModes:
        f = np.broadcast_to(np.asarray(freq_hz, dtype=float), (6,))
        z = np.broadcast_to(np.asarray(damping, dtype=float), (6,))
        return cls(tuple(float(x) for x in f), tuple(float(x) for x in z))

    def axis_modes(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = poses.shape[0]
        return np.tile(np.array(self.freq_hz), (n, 1)), np.tile(np.array(self.damping), (n, 1))


# --- the streaming shaper --------------------------------------------------------------------------------

def _e_weights(v: np.ndarray, rows: np.ndarray, window: np.ndarray) -> np.ndarray:
    """(N, 3) weights summing to 1 for rows of v (L, 3) tip velocities: Σ v_j²/|v| / Σ |v| over the `window`
    (N,) samples up to each row; equal weights where nothing moved in the window. (Running sums over the
    whole buffer, each window their difference; every step written to its own array, no masks.)"""
    vv = v * v
    speed = np.sqrt(add_in_order(vv.T))  # |v| as np.linalg.norm sums it
    c_share = np.zeros((len(v) + 1, 3))
    np.divide(vv, speed[:, None], out=c_share[1:], where=speed[:, None] > 0)
    np.cumsum(c_share[1:], axis=0, out=c_share[1:])
    c_speed = np.zeros(len(v) + 1)
    np.cumsum(speed, out=c_speed[1:])
    lo = np.maximum(rows + 1 - window.astype(np.int64), 0)
    num = c_share.take(rows + 1, axis=0) - c_share.take(lo, axis=0)
    den = c_speed.take(rows + 1) - c_speed.take(lo)
    w = np.full(num.shape, 1.0 / 3.0)
    np.divide(num, den[:, None], out=w, where=den[:, None] > 1e-300)
    w /= add_in_order(w.T)[:, None]
    return w


class InputShaper:
    """A planner sink that shapes the platform trajectory and E, then hands each block to `sink`.

    kind: one of KINDS; modes: a `ModeSource` (FixedModes, or a pose-following one). period_s: the control
    period of the blocks. min_freq_hz: modes below it are shaped as at it (the history is sized by it).
    Change the shaper with `configure` only at rest (the host flushes the planner first).
    """

    def __init__(self, sink, period_s: float, kind: str = "none", modes=None, min_freq_hz: float = MIN_FREQ_HZ,
                 compensate: bool = False, max_rounding_m: float | None = None):
        self.sink = sink
        self.period_s = float(period_s)
        self.min_freq_hz = float(min_freq_hz)
        self.kind = "none"
        self.modes = None
        self.tail_s = 0.0  # time the tails added to the stream beyond the planner's clock
        self.delay_s = 0.0  # every axis's delay behind the plan: d, or 2d compensated
        self.compensate = False  # shape with F = S·(2·D_d − S) (the module text)
        self._d_s = 0.0  # d: where each shaper S's centroid is moved
        self._floor_hz = self.min_freq_hz  # modes below this are shaped as at it: min_freq_hz or the source's lowest
        self._history: SetpointBlock | None = None  # the last samples seen, at least one once anything came
        self._rest = None  # (pose (6,), e_m) set at rest after a reset (set_position): the rest before the next block
        self._moving = False  # the history holds motion: the shaped output is not yet at rest
        self._fixed = None  # (amplitudes, times) (1, 6, n) of fixed modes as streamed (F when compensating)
        self._fixed_s = None  # and the centred shapers S they come from
        self._keep = 1  # rows of history kept
        self.max_rounding_m: float | None = None  # the rounding limit (the module text); None: full shaping
        self._limit: RoundingLimit | None = None
        self.configure(kind, modes, compensate, max_rounding_m)

    # --- settings ---------------------------------------------------------------------------------------

    @property
    def at_rest(self) -> bool:
        """True when everything handed in has been handed on and the output rests on the last input pose."""
        return not self._moving

    def configure(self, kind: str, modes=None, compensate: bool = False, max_rounding_m: float | None = None) -> None:
        """Use shaper `kind` with `modes` for the samples from now on, smoothing-compensated if `compensate`,
        its rounding limited to max_rounding_m (m; None: full shaping); only at rest."""
        if max_rounding_m is not None and not max_rounding_m > 0:
            raise ValueError(f"max_rounding_m must be positive or None, got {max_rounding_m!r}")
        if kind not in KINDS:
            raise ValueError(f"unknown shaper kind {kind!r}; expected one of {', '.join(KINDS)}")
        if kind != "none" and modes is None:
            raise ValueError(f"shaper {kind} needs modes")
        if not self.at_rest:
            raise CdprError("the input shaper can change only at rest (flush the queued moves first)")
        self.kind, self.modes = kind, modes
        self.compensate = bool(compensate) and kind != "none"
        self._history = None if self._history is None else self._history.rows(slice(-1, None))
        # fixed modes: one shaper per axis, computed once
        self._fixed = self._fixed_s = None
        lowest = getattr(modes, "lowest_freq_hz", None)  # a pose-following source's own lower bound (ModeMap)
        self._floor_hz = max(self.min_freq_hz, float(lowest)) if lowest is not None else self.min_freq_hz
        self._d_s = self._largest_centroid() if kind != "none" else 0.0
        self._shaped_delay_s = self._d_s * (2.0 if self.compensate else 1.0)  # S's (F's) delay behind the plan
        self.max_rounding_m = None if kind == "none" or max_rounding_m is None else float(max_rounding_m)
        self._limit = None if self.max_rounding_m is None else \
            RoundingLimit(self.max_rounding_m, self.period_s)
        self.delay_s = self._shaped_delay_s + (self._limit.lead_s if self._limit else 0.0)
        if isinstance(modes, FixedModes):
            self._fixed_s = self._centred(*impulses(kind, *self.modes_at(np.zeros((1, 6)))))
            self._fixed = self._final(*self._fixed_s)
        self._keep = self._history_rows() if kind != "none" else 1

    def reset(self) -> None:
        """Forget the history (a new planner after a stop: the stream restarts where the platform is)."""
        self._history = None
        self._rest = None
        self._moving = False
        if self._limit is not None:
            self._limit.reset()

    def set_position(self, pose, e_m: float) -> None:
        """The planner's position was set at rest, not moved to (`print --resume` puts E where the filament
        stopped): the rest held becomes platform pose (6,) m/rad and filament e_m, so the next move is shaped
        from there. (Forgetting the history instead, `reset`, would take the next block's first sample, already
        one period into its move, for the rest pose.) After a `reset` (a new planner after a stop) it is the rest
        the next block starts from. Only at rest."""
        if not self.at_rest:
            raise CdprError("the input shaper's position can be set only at rest (flush the queued moves first)")
        if self._history is not None:
            k = len(self._history)
            self._history = replace(self._history, poses=np.tile(np.asarray(pose, dtype=float), (k, 1)),
                                    e_m=np.full(k, float(e_m)))
        else:  # after a reset: the first block's rest before its first sample is here
            self._rest = (np.asarray(pose, dtype=float).copy(), float(e_m))

    # --- the sink ---------------------------------------------------------------------------------------

    def __call__(self, block: SetpointBlock) -> None:
        n = len(block)
        if n == 0:
            return
        if self.kind == "none":
            self._history = block.rows(slice(-1, None))
            self.sink(self._on_stream_clock(block))
            return
        if self._history is None:  # the platform rests before the first sample: where set, else on that sample
            first = block.rows(slice(0, 1))
            first.velocities = np.zeros_like(first.velocities)
            first.e_velocity_m_s = np.zeros_like(first.e_velocity_m_s)
            if self._rest is not None:
                first.poses, first.e_m = self._rest[0][None, :].copy(), np.array([self._rest[1]])
                self._rest = None
            self._history = first
        ends_at_rest = (np.abs(block.velocities[-1]).max() <= _REST_TOL
                        and abs(block.path_rate[-1]) <= _REST_TOL and abs(block.e_velocity_m_s[-1]) <= _REST_TOL)
        moving = bool(np.abs(block.velocities).max() > 0.0 or np.abs(block.e_velocity_m_s).max() > 0.0
                      or np.any(block.poses != block.poses[-1]) or np.any(block.e_m != block.e_m[-1]))
        if not (self._moving or moving):  # at rest, and stays there: nothing to shape
            self._history = block.rows(slice(-1, None))
            self.sink(self._on_stream_clock(block))
            return
        parts = [self._history, block]
        if ends_at_rest:
            tail = int(math.ceil(self._impulses(block.poses[-1:])[1][0].max() / self.period_s)) + 1
            if self._limit is not None:
                tail += self._limit.lead  # the limit's look-ahead drains onto the rest pose too
            parts.append(block.held(tail, self.period_s))
        buf = SetpointBlock.concatenate(parts)
        h = len(self._history)
        table = _fields_table(buf)
        out = self._shape(buf, h, table)
        if self._limit is not None:
            out = self._limit(out, self._delayed(buf, h, table), ends_at_rest)
        out.t_s = out.t_s + self.tail_s
        if ends_at_rest:
            self.tail_s += (len(buf) - h - n) * self.period_s
            self._moving = False
        else:
            self._moving = True
        keep = self._keep
        self._history = buf.rows(slice(max(0, len(buf) - keep), None))
        self.sink(out)

    def _on_stream_clock(self, block: SetpointBlock) -> SetpointBlock:
        """block with its times moved by the tails played so far (the stream's clock runs tail_s ahead of the
        planner's), so that the times handed on never go back."""
        if not self.tail_s:
            return block
        return replace(block, t_s=block.t_s + self.tail_s)

    def modes_at(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(freq_hz, damping) (N, 6) the shaper uses at poses (N, 6): its source's modes, none below its floor
        (min_freq_hz, or the source's own lower bound), damping within the EI table's range."""
        f, z = self.modes.axis_modes(poses)
        return np.maximum(np.asarray(f, dtype=float), self._floor_hz), \
            np.clip(np.asarray(z, dtype=float), 0.0, MAX_DAMPING)

    def _largest_centroid(self) -> float:
        """The largest centroid of this kind's shapers: of the fixed modes' six, or over damping 0..MAX_DAMPING at
        min_freq_hz (a shaper's centroid scales with its period) for modes that follow the pose."""
        if isinstance(self.modes, FixedModes):
            return float(centroid_s(*impulses(self.kind, *self.modes_at(np.zeros((1, 6))))).max())
        zeta = np.linspace(0.0, MAX_DAMPING, 26)
        return float(centroid_s(*impulses(self.kind, np.full_like(zeta, self._floor_hz), zeta)).max())

    def _centred(self, amps: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The impulses moved so that each shaper's centroid is at d (every axis delayed alike)."""
        centroid = sum_sequential(amps * times, axis=-1) if amps.shape[-1] < 8 else centroid_s(amps, times)
        moved = times + (self._d_s - centroid)[..., None]
        return amps, np.maximum(moved, 0.0, out=moved)

    def _final(self, amps: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The centred shapers S as streamed: F = S·(2·D_d − S) when compensating, else S."""
        return compensated(amps, times, self._d_s) if self.compensate else (amps, times)

    def _history_rows(self) -> int:
        """Samples of history the longest shaper can reach back: d plus the most any shaper reaches past its
        centroid (at the lowest frequency), twice that when compensated, and two rows for the interpolation."""
        if self._fixed is not None:
            longest = float(self._fixed[1].max())
        else:
            zeta = np.linspace(0.0, MAX_DAMPING, 26)
            a, t = impulses(self.kind, np.full_like(zeta, self._floor_hz), zeta)
            longest = (self._d_s + float((t[..., -1] - centroid_s(a, t)).max())) * (2.0 if self.compensate else 1.0)
        return int(math.ceil(longest / self.period_s)) + 2

    def _impulses(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(amplitudes, times) (N, 6, n) of each pose's shapers as streamed (F when compensating)."""
        if self._fixed is not None:
            shape = (poses.shape[0],) + self._fixed[0].shape[1:]
            return np.broadcast_to(self._fixed[0], shape), np.broadcast_to(self._fixed[1], shape)
        return self._final(*self._centred(*impulses(self.kind, *self.modes_at(poses))))

    def _delayed(self, buf: SetpointBlock, h: int, table: np.ndarray) -> SetpointBlock:
        """Rows h.. of buf delayed by the shaped stream's delay (d, 2d compensated): the plan where the shaper
        would put it if it did not round it (poses, velocities and E; the rest as in buf). From buf's
        `_fields_table`: compiled where the kernel was built, else one gather of each end (the same floats)."""
        length = len(buf)
        if _kernel is not None and _use_kernel:
            y = np.empty((length - h, 14))
            _kernel.delayed_rows(table, h, self._shaped_delay_s / self.period_s, y)
        else:
            pos = np.clip(np.arange(h, length) - self._shaped_delay_s / self.period_s, 0.0, length - 1)
            i0 = np.floor(pos).astype(np.int64)
            frac = pos - i0
            a = table[i0]
            y = table[i0 + 1]
            y -= a
            y *= frac[:, None]
            y += a
        out = buf.rows(slice(h, None))
        out.poses, out.velocities, out.e_m, out.e_velocity_m_s = y[:, :6], y[:, 6:12], y[:, 12], y[:, 13]
        return out

    def _shape(self, buf: SetpointBlock, h: int, table: np.ndarray) -> SetpointBlock:
        """Rows h.. of buf shaped, reaching back into rows 0..h−1 (the history): compiled (motion/shaper_kernel.pyx)
        where it was built, else `_shape_numpy`; the same sums in another order. table: buf's `_fields_table`."""
        if _kernel is None or not _use_kernel:
            return self._shape_numpy(buf, h)
        length = len(buf)
        n = length - h
        # the axes that move anywhere in the buffer; the kernel skips the others (their output is their input)
        active = np.empty(6, dtype=np.uint8)
        _kernel.moving_axes(table, active)
        if self._fixed_s is not None:
            amps = np.ascontiguousarray(np.broadcast_to(self._fixed_s[0], (n,) + self._fixed_s[0].shape[1:]))
            times = np.ascontiguousarray(np.broadcast_to(self._fixed_s[1], amps.shape))
        else:  # S's impulses per row and axis from its modes (F is expanded in shape_taps)
            f, z = self.modes_at(buf.poses[h:])
            amps, times = np.empty((n, 6, _IMPULSES[self.kind])), np.empty((n, 6, _IMPULSES[self.kind]))
            grid, ei_a, ei_t = _ei_table() if self.kind == "ei" else _NO_TABLE
            _kernel.centred_impulses(_KIND_CODE[self.kind], np.ascontiguousarray(f, dtype=float),
                                     np.ascontiguousarray(z, dtype=float), self._d_s, grid, ei_a, ei_t, active,
                                     amps, times)
        w = np.empty((n, 3))
        _kernel.e_weights(table, h, times, self.compensate, self._d_s, self.period_s, w)
        moved, centroid = np.empty((n, 14)), np.empty(n)
        _kernel.shape_taps(table, h, amps, times, w, self.period_s, self.compensate, self._d_s, active, moved,
                           centroid)
        return self._shaped_rows(buf, h, moved[:, :6], moved[:, 6:12], moved[:, 12], moved[:, 13], centroid)

    def _shaped_rows(self, buf: SetpointBlock, h: int, poses, velocities, e_m, e_rate, centroid) -> SetpointBlock:
        """Rows h.. of buf moved by the shaper's taps (poses, velocities (N, 6), E and its rate (N,), each the
        output minus the row's own value); each row belongs to the input sample at its taps' centroid (N,) s."""
        length = len(buf)
        out = buf.rows(slice(h, None))
        out.poses = buf.poses[h:] + poses
        out.velocities = buf.velocities[h:] + velocities
        out.e_m = buf.e_m[h:] + e_m
        out.e_velocity_m_s = buf.e_velocity_m_s[h:] + e_rate
        src = np.clip(np.arange(h, length) - np.rint(centroid / self.period_s).astype(np.int64), 0, length - 1)
        for name in SetpointBlock.PLAN_FIELDS:
            setattr(out, name, getattr(buf, name).take(src, axis=0))
        return out

    def _shape_numpy(self, buf: SetpointBlock, h: int) -> SetpointBlock:
        """`_shape` in numpy (where the kernel was not built).

        Each output is its own sample plus Σ_i A_i·(x(t − t_i) − x(t)), x at the fractional row k − t_i/period
        between rows i0 and i0 + 1. The taps are gathered by flat row index (a 2-D fancy index costs ~9× a
        take): poses and velocities side by side, one take of each end for all six axes and every impulse, E
        and its rate likewise; the tables carry one row past the end repeating the last, so i0 + 1 needs no
        clamp (at i0 = the last row frac is 0 and the sum is the same). The sums run in the order numpy's own
        sums over the impulses took, so the stream is that of the plain form (`axis-by-axis` gathers and
        `.sum`) bit for bit; tests/test_input_shaper_fast.py keeps the plain form and compares."""
        length = len(buf)
        k = np.arange(h, length)
        amps, times = self._impulses(buf.poses[h:])  # (N, 6, n)
        pos = times / self.period_s
        np.subtract(k[:, None, None], pos, out=pos)  # ≤ k: every time is ≥ 0, so only the lower clamp acts
        np.maximum(pos, 0.0, out=pos)
        i0 = pos.astype(np.int64)  # pos ≥ 0: truncation is the floor
        frac = pos - i0
        pv = np.empty((2, length + 1, 6))  # [(pose, velocity), row, axis], the last row twice
        pv[0, :length] = buf.poses
        pv[1, :length] = buf.velocities
        pv[:, length] = pv[:, length - 1]
        taps = _lerp_taps(pv.reshape(2, -1), i0 * 6 + _AXIS, 6, frac, pv[:, h:length, :, None])  # (2, N, 6, n)
        taps *= amps
        moved = sum_as_numpy(taps, axis=3)  # (2, N, 6)
        # E: the mix of the X, Y, Z shapers with weights w_j = v_j² / |v|² (the squared direction cosines of
        # the tip's motion), averaged over the shaper's window weighted by speed, so that they change
        # gradually through a corner instead of switching from one axis's shaper to another's at once
        xyz_times = times[:, :3].reshape(len(k), -1)  # (N, 3n)
        longest = xyz_times[:, 0].copy()  # the largest, by passes over the columns (a per-row max reduces slowly)
        for i in range(1, xyz_times.shape[1]):
            np.maximum(longest, xyz_times[:, i], out=longest)
        w = _e_weights(buf.velocities[:, :3], k, np.ceil(longest / self.period_s) + 1)
        wa = (amps[:, :3] * w[:, :, None]).reshape(len(k), -1)  # (N, 3n), sums to 1 per row
        ee = np.empty((2, length + 1))  # [(e, e rate), row], the last row twice
        ee[0, :length] = buf.e_m
        ee[1, :length] = buf.e_velocity_m_s
        ee[:, length] = ee[:, length - 1]
        e_taps = _lerp_taps(ee, i0[:, :3].reshape(len(k), -1), 1, frac[:, :3].reshape(len(k), -1),
                            ee[:, h:length, None])  # (2, N, 3n)
        e_taps *= wa
        e_moved = sum_as_numpy(e_taps, axis=2)  # (2, N)
        # what the sample belongs to: the input sample at the shaper's centroid
        centroid = sum_as_numpy(wa * xyz_times, axis=1)
        return self._shaped_rows(buf, h, moved[0], moved[1], e_moved[0], e_moved[1], centroid)


def _fields_table(buf: SetpointBlock) -> np.ndarray:
    """(L + 1, 14): per row of buf its pose (6), velocities (6), E and E's rate, and the last row once more, so
    that a linear interpolation at row i0 + frac needs no clamp of i0 + 1 (at the last row frac is 0)."""
    length = len(buf)
    table = np.empty((length + 1, 14))
    table[:length, :6] = buf.poses
    table[:length, 6:12] = buf.velocities
    table[:length, 12] = buf.e_m
    table[:length, 13] = buf.e_velocity_m_s
    table[length] = table[length - 1]
    return table


_AXIS = np.arange(6)[None, :, None]
_KIND_CODE = {"zv": 1, "mzv": 2, "ei": 3}  # shaper_kernel.centred_impulses's kinds
_IMPULSES = {"zv": 2, "mzv": 3, "ei": 3}
_NO_TABLE = (np.zeros(2), np.zeros((2, 3)), np.zeros((2, 3)))


def _lerp_taps(flat: np.ndarray, index: np.ndarray, row: int, frac: np.ndarray, own: np.ndarray) -> np.ndarray:
    """For each field (rows of `flat` (F, R)) its values at the fractional positions index + frac (index an int
    array, `row` entries per sample so that index + row is the next sample's), relative to `own`:
    a + frac·(b − a) − own (F, *index.shape), in place on the gathered b (the same floats as the expression).
    The field axis first keeps numpy's loops long and contiguous."""
    a = flat.take(index, axis=1)
    b = flat.take(index + row, axis=1)
    b -= a
    b *= frac
    b += a
    b -= own
    return b


@dataclass(frozen=True)
class OverrideModes:
    """A `ModeSource` that takes the pose-following modes of `source` and replaces their frequencies
    (freq_hz (6,)) or damping ratios (damping (6,)) by fixed ones where given (None: keep the source's)."""

    source: object
    freq_hz: tuple | None = None
    damping: tuple | None = None

    @property
    def lowest_freq_hz(self) -> float | None:
        """A lower bound of every frequency axis_modes gives: the fixed ones' least, or the source's bound."""
        if self.freq_hz is not None:
            return float(min(self.freq_hz))
        return getattr(self.source, "lowest_freq_hz", None)

    def axis_modes(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        f, z = self.source.axis_modes(poses)
        if self.freq_hz is not None:
            f = np.broadcast_to(np.array(self.freq_hz), np.shape(f))
        if self.damping is not None:
            z = np.broadcast_to(np.array(self.damping), np.shape(z))
        return f, z
