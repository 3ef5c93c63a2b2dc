"""Input shaping (motion/input_shaper.py): the families' conditions against independent oscillator responses,
the streamed convolution against its closed form, the extruder in step with the shaped path, a print through
the simulated host, the `input_shaper:` options and SET_INPUT_SHAPER."""

import dataclasses
import math
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import signal

from cdpr_printer.config.loader import parse_machine
from cdpr_printer.config.machine import InputShaperConfig
from cdpr_printer.errors import ConfigError, GCodeError
from cdpr_printer.motion.input_shaper import FixedModes, InputShaper, duration_s, impulses
from cdpr_printer.motion.trajectory import LINE, SetpointBlock, platform_to_tip

sys.path.insert(0, str(Path(__file__).parent))
from machines import run_gcode  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
PERIOD = 0.004


# --- the families: residual vibration of a damped oscillator after the last impulse ------------------------

def step_response(t, freq_hz, zeta):
    """Unit-step response of x'' + 2ζωx' + ω²x = ω²u (closed form), 0 for t < 0."""
    w = 2 * math.pi * freq_hz
    wd = w * math.sqrt(1 - zeta * zeta)
    tt = np.maximum(t, 0.0)
    x = 1 - np.exp(-zeta * w * tt) * (np.cos(wd * tt) + zeta / math.sqrt(1 - zeta * zeta) * np.sin(wd * tt))
    return np.where(t >= 0, x, 0.0)


def residual_ratio(kind, freq_hz, zeta, design_freq_hz=None):
    """Residual vibration of the shaped step after its last impulse over that of a plain step at the last
    impulse's time (Singer & Seering's measure, Klipper's too): both are e^(−ζωt)·(α cos ω_d t + β sin ω_d t)
    there; α, β fitted to the closed-form responses by least squares."""
    amps, times = impulses(kind, design_freq_hz or freq_hz, zeta)
    w = 2 * math.pi * freq_hz
    wd = w * math.sqrt(1 - zeta * zeta)
    t = times[-1] + np.linspace(0.0, 2.0 / freq_hz, 401)
    basis = np.exp(-zeta * w * t)[:, None] * np.stack([np.cos(wd * t), np.sin(wd * t)], axis=1)

    def amplitude(x):
        return np.linalg.norm(np.linalg.lstsq(basis, x - 1, rcond=None)[0])

    shaped = sum(a * step_response(t - ti, freq_hz, zeta) for a, ti in zip(amps, times, strict=True))
    return amplitude(shaped) / amplitude(step_response(t - times[-1], freq_hz, zeta))


@settings(max_examples=60, deadline=None)
@given(st.floats(5.0, 120.0), st.floats(0.0, 0.4), st.sampled_from(["zv", "mzv"]))
def test_zv_and_mzv_leave_no_vibration_at_their_frequency(freq_hz, zeta, kind):
    amps, times = impulses(kind, freq_hz, zeta)
    assert abs(amps.sum() - 1) < 1e-15 and np.all(amps > 0) and times[0] == 0
    assert residual_ratio(kind, freq_hz, zeta) < 1e-9
    assert residual_ratio(kind, freq_hz * 1.3, zeta, design_freq_hz=freq_hz) > 1e-3  # the ratio can fail


@settings(max_examples=40, deadline=None)
@given(st.floats(5.0, 120.0), st.floats(0.0, 0.4))
def test_ei_keeps_vibration_within_five_percent_around_its_frequency(freq_hz, zeta):
    amps, times = impulses("ei", freq_hz, zeta)
    assert abs(amps.sum() - 1) < 1e-12 and np.all(amps > 0)
    at_design = residual_ratio("ei", freq_hz, zeta)
    assert abs(at_design - 0.05) < 1e-4  # the hump: 5 % at the design frequency (2e-5 off between table rows)
    for r in (0.9, 0.95, 1.05, 1.1):  # and no more than 5 % beside it (dV/df = 0 there)
        assert residual_ratio("ei", freq_hz * r, zeta, design_freq_hz=freq_hz) < 0.05 + 1e-4
    # wider than ZV's: at ±10 % ZV leaves more
    assert residual_ratio("zv", freq_hz * 0.9, zeta, design_freq_hz=freq_hz * 1.0) > \
        residual_ratio("ei", freq_hz * 0.9, zeta, design_freq_hz=freq_hz)


@settings(max_examples=30, deadline=None)
@given(st.sampled_from(["zv", "mzv", "ei"]), st.floats(5.0, 80.0), st.floats(0.0, 0.3), st.floats(0.6, 1.6))
def test_the_frequency_domain_measure_agrees_with_the_time_domain_one(kind, freq_hz, zeta, off):
    from cdpr_printer.motion.input_shaper import residual_vibration

    amps, times = impulses(kind, freq_hz, zeta)
    v = residual_vibration(amps, times, freq_hz * off, zeta)
    assert abs(v - residual_ratio(kind, freq_hz * off, zeta, design_freq_hz=freq_hz)) < 1e-9


@pytest.mark.parametrize("kind", ["zv", "mzv"])
def test_an_lsim_oscillator_rests_after_the_shaped_step(kind):
    # scipy.signal's exact zero-order-hold simulation; impulse times on its 0.1 ms grid (T_d = 40 ms)
    zeta, dt = 0.05, 1e-4
    freq = 1 / (0.04 * math.sqrt(1 - zeta * zeta))
    amps, times = impulses(kind, freq, zeta)
    t = np.arange(0, 0.3, dt)
    u = sum(a * (t >= ti - 1e-9) for a, ti in zip(amps, times, strict=True))
    w = 2 * math.pi * freq
    sys_ = signal.lti([w * w], [1, 2 * zeta * w, w * w])
    _, y, _ = signal.lsim(sys_, u, t, interp=False)
    after = t > times[-1] + dt
    _, y0, _ = signal.lsim(sys_, (t >= 0).astype(float), t, interp=False)
    assert np.abs(y[after] - 1).max() < 1e-9 * np.abs(y0[after] - 1).max() + 1e-12
    assert np.abs(y0[after] - 1).max() > 0.1


# --- the streamed convolution -------------------------------------------------------------------------------

def ramp_block(n_rest=20, n_move=200, n_after=3, speed=(0.05, -0.02, 0.01, 0.1, 0.0, -0.05)):
    """Rest, constant velocity, rest: a piecewise-linear input whose kinks lie on the sample grid."""
    n = n_rest + n_move + n_after
    t = np.arange(n) * PERIOD
    v = np.zeros((n, 6))
    v[n_rest:n_rest + n_move] = speed
    tau = np.clip(t - n_rest * PERIOD, 0, n_move * PERIOD)
    poses = np.array([0.01, 0.02, 0.3, 0, 0, 0]) + tau[:, None] * np.array(speed)
    e = 0.001 + 0.03 * tau
    return SetpointBlock(t_s=t, poses=poses, velocities=v, e_m=e, e_velocity_m_s=np.where(v[:, 0] != 0, 0.03, 0),
                         line_no=np.arange(n), offset=np.arange(n), path_rate=np.abs(v[:, 0]),
                         path_accel=np.zeros(n), path_jerk=np.zeros(n), segment=np.zeros(n, int),
                         kind=np.full(n, LINE))


def shape(blocks, kind, modes):
    out = []
    sh = InputShaper(out.append, PERIOD, kind, modes)
    for b in blocks:
        sh(b)
    return SetpointBlock.concatenate(out), sh


def split(block, cuts):
    edges = [0, *sorted(set(cuts)), len(block)]
    names = SetpointBlock.__dataclass_fields__
    return [SetpointBlock(**{n: getattr(block, n)[a:b] for n in names}) for a, b in zip(edges, edges[1:], strict=False)
            if b > a]


FREQS = (23.0, 31.0, 40.0, 17.0, 19.0, 13.0)


@settings(max_examples=30, deadline=None)
@given(st.sampled_from(["zv", "mzv", "ei"]), st.lists(st.integers(1, 220), max_size=6))
def test_a_ramp_streamed_in_any_blocks_is_the_closed_form_convolution(kind, cuts):
    block = ramp_block()
    modes = FixedModes.of(FREQS, 0.1)
    out, sh = shape(split(block, cuts), kind, modes)
    t_in = block.t_s
    t_out = np.arange(len(out)) * PERIOD
    # every axis delayed alike: each shaper's impulses moved so that its centroid is the largest of the six
    shapers = [impulses(kind, f, 0.1) for f in FREQS]
    delay = max(float(np.dot(a, t)) for a, t in shapers)
    for j in range(6):
        amps, times = shapers[j]
        times = times + delay - float(np.dot(amps, times))
        expect = sum(a * np.interp(t_out - ti, t_in, block.poses[:, j]) for a, ti in zip(amps, times, strict=True))
        assert np.abs(out.poses[:, j] - expect).max() < 1e-12
        vexp = sum(a * np.interp(t_out - ti, t_in, block.velocities[:, j]) for a, ti in zip(amps, times, strict=True))
        assert np.abs(out.velocities[:, j] - vexp).max() < 1e-12
    # the tail: every impulse reaches the rest pose; the last sample is it exactly, at zero velocity
    assert np.array_equal(out.poses[-1], block.poses[-1]) and not out.velocities[-1].any()
    assert out.e_m[-1] == block.e_m[-1]
    longest = max(delay - float(np.dot(a, t)) + t[-1] for a, t in shapers)
    assert len(out) - len(block) == math.ceil(longest / PERIOD) + 1
    assert sh.at_rest and abs(sh.tail_s - (len(out) - len(block)) * PERIOD) < 1e-12
    assert np.all(np.diff(out.t_s) > 0)


def test_the_stream_clock_never_goes_back_over_a_dwell_after_a_tail():
    """A move that ends at rest (the shaper plays its tail), a dwell (a block at rest, handed on unshaped), then
    another move: the times handed on rise by one period throughout, the dwell's moved by the tail too."""
    move = ramp_block()
    n = len(move)
    dwell = ramp_block(n_rest=50, n_move=0, n_after=0)
    dwell.t_s = dwell.t_s + (move.t_s[-1] + PERIOD)
    dwell.poses[:] = move.poses[-1]
    dwell.e_m[:] = move.e_m[-1]
    again = ramp_block()
    again.t_s = again.t_s + (dwell.t_s[-1] + PERIOD)
    again.poses = again.poses - again.poses[0] + move.poses[-1]
    again.e_m = again.e_m - again.e_m[0] + move.e_m[-1]
    out, sh = shape([move, dwell, again], "mzv", FixedModes.of(FREQS, 0.1))
    assert sh.tail_s > 0 and len(out) == 2 * n + 50 + round(sh.tail_s / PERIOD)
    assert np.allclose(np.diff(out.t_s), PERIOD, atol=1e-12)


@pytest.mark.parametrize("kind", ["zv", "mzv", "ei"])
def test_a_move_from_rest_continues_the_history_and_reset_restarts_it(kind):
    """A block that ends at rest, then a move whose first sample is already one period into it (as the
    planner's are): shaped as one stream with the rest before it, the same as one block. After `reset()` (the
    host's, where it sets the planner's position elsewhere at rest: print --resume's E) the next move is shaped
    as a fresh shaper shapes it alone, not blended with the old rest pose."""
    modes = FixedModes.of(FREQS, 0.1)
    whole = ramp_block(n_rest=20, n_move=120, n_after=40)
    whole.velocities[20], whole.e_velocity_m_s[20], whole.path_rate[20] = 0.0, 0.0, 0.0  # rows 0..20 rest
    rest, move = split(whole, [21])
    assert np.any(move.poses[0] != rest.poses[-1])  # the move's first sample has left the rest pose
    out, _ = shape([rest, move], kind, modes)
    one, _ = shape([whole], kind, modes)
    np.testing.assert_allclose(out.poses, one.poses, rtol=0, atol=1e-15)
    np.testing.assert_allclose(out.e_m, one.e_m, rtol=0, atol=1e-15)

    again = ramp_block()
    again.t_s = again.t_s + (whole.t_s[-1] + PERIOD)
    again.poses = again.poses + np.array([0.002, -0.001, 0.0005, 0, 0, 0])
    again.e_m = again.e_m + 0.005
    got = []
    sh = InputShaper(got.append, PERIOD, kind, modes)
    sh(whole)
    sh.reset()
    sh(again)
    alone, fresh = shape([again], kind, modes)
    second = SetpointBlock.concatenate(got[1:])
    np.testing.assert_array_equal(second.poses, alone.poses)
    np.testing.assert_array_equal(second.e_m, alone.e_m)
    np.testing.assert_allclose(second.t_s, alone.t_s + (sh.tail_s - fresh.tail_s), rtol=0, atol=1e-12)


@pytest.mark.parametrize("kind", ["zv", "mzv", "ei"])
def test_a_position_set_at_rest_is_the_rest_the_next_move_starts_from(kind):
    """A move that ends at rest, then `set_position` elsewhere (print --resume's E): a move from there whose first
    sample is already one period into it is shaped as one block with a rest at the new position before it."""
    modes = FixedModes.of(FREQS, 0.1)
    shift, de = np.array([0.002, -0.001, 0.0005, 0, 0, 0]), 0.005
    first = ramp_block()
    whole = ramp_block(n_rest=20, n_move=120, n_after=40)
    whole.velocities[20], whole.e_velocity_m_s[20], whole.path_rate[20] = 0.0, 0.0, 0.0  # rows 0..20 rest
    whole.poses, whole.e_m = whole.poses + shift, whole.e_m + de
    rest, move = split(whole, [21])
    got = []
    sh = InputShaper(got.append, PERIOD, kind, modes)
    sh(first)
    sh.set_position(rest.poses[-1], rest.e_m[-1])
    sh(move)
    one, _ = shape([rest, move], kind, modes)
    n = len(got[-1])
    np.testing.assert_allclose(got[-1].poses, one.poses[-n:], rtol=0, atol=1e-15)
    np.testing.assert_allclose(got[-1].e_m, one.e_m[-n:], rtol=0, atol=1e-15)


@pytest.mark.parametrize("kind", ["zv", "mzv", "ei"])
def test_a_step_shaped_reaches_the_step_and_rests(kind):
    n = 60
    block = ramp_block(n_rest=n, n_move=0, n_after=0)
    block.poses[20:, 0] += 0.001  # a 1 mm step in x at sample 20, nothing else moves
    out, sh = shape([block], kind, FixedModes.of(25.0, 0.05))
    x = out.poses[:, 0] - block.poses[0, 0]
    amps, times = impulses(kind, 25.0, 0.05)
    assert np.all(np.diff(x) >= 0)  # positive impulses: the shaped step never goes back
    t_out = np.arange(len(out)) * PERIOD
    expect = sum(a * np.interp(t_out - ti, block.t_s, block.poses[:, 0] - block.poses[0, 0])
                 for a, ti in zip(amps, times, strict=True))
    assert np.abs(x - expect).max() < 1e-15
    k_last = 20 + math.ceil(times[-1] / PERIOD)
    assert np.all(out.poses[k_last:] == block.poses[-1]) and sh.at_rest  # at rest on the step from the last impulse
    assert x[k_last - 1] < 0.001 - 1e-6  # and not before


class PoseModes:
    """A pose-following ModeSource for the test: frequency rises with x, damping with z."""

    def axis_modes(self, poses):
        f = 20.0 + 400.0 * np.abs(poses[:, :1]) + np.array([0, 3, 6, 9, 12, 15])
        z = 0.05 + 0.1 * poses[:, 2:3] + np.zeros((1, 6))
        return f, z


def test_modes_that_follow_the_pose_shape_each_sample_with_its_own_shaper():
    block = ramp_block()
    out, sh = shape(split(block, [50, 51, 130]), "mzv", PoseModes())
    f, z = PoseModes().axis_modes(np.concatenate([block.poses, np.repeat(block.poses[-1:], len(out) - len(block), 0)]))
    t_out = np.arange(len(out)) * PERIOD
    # modes that follow the pose: every axis delayed by the largest centroid an MZV shaper can have, the undamped
    # one at the 5 Hz floor, whose impulses [1, √2, 1] at [0, 3/8, 3/4]·T are symmetric about 3/8·T
    delay = 0.375 / 5.0
    assert sh.delay_s == pytest.approx(delay, abs=1e-12)
    for j in range(6):
        amps, times = impulses("mzv", f[:, j], z[:, j])
        times = times + (delay - (amps * times).sum(axis=1))[:, None]
        expect = sum(amps[:, i] * np.interp(t_out - times[:, i], block.t_s, block.poses[:, j]) for i in range(3))
        assert np.abs(out.poses[:, j] - expect).max() < 1e-12
    assert np.array_equal(out.poses[-1], block.poses[-1]) and sh.at_rest
    # the frequencies differ along the path: a fixed shaper at the start's modes gives another path
    fixed, _ = shape([block], "mzv", FixedModes.of(f[0], z[0]))
    n = min(len(fixed), len(out))
    assert np.abs(fixed.poses[:n] - out.poses[:n]).max() > 1e-6


def test_none_hands_blocks_on_unchanged():
    block = ramp_block()
    out, sh = shape([block], "none", None)
    assert np.array_equal(out.poses, block.poses) and np.array_equal(out.e_m, block.e_m) and sh.tail_s == 0


def test_the_shaper_changes_only_at_rest():
    block = ramp_block()
    got = []
    sh = InputShaper(got.append, PERIOD, "zv", FixedModes.of(30.0, 0.1))
    sh(split(block, [100])[0])
    assert not sh.at_rest
    with pytest.raises(Exception, match="only at rest"):
        sh.configure("ei", FixedModes.of(30.0, 0.1))
    sh(split(block, [100])[1])
    sh.configure("ei", FixedModes.of(30.0, 0.1))


# --- the planner's output shaped: path, corners, box, extruder ---------------------------------------------

SIDES = ((10, -10), (10, 10), (-10, 10), (-10, -10))
SQUARE = "G90\nM83\nG1 X-10 Y-10 F6000\nM400\n" + "".join(
    f"G1 X{x} Y{y} E{20 * 0.033:.4f} F3000\n" for x, y in SIDES) + "M400\n"
TRAVEL_SQUARE = "G90\n" + "".join(f"G1 X{x} Y{y} F6000\n" for x, y in SIDES) + "M400\n"


def planned_and_shaped(kind="zv", modes=None, text=SQUARE):
    planner, raw, _, _ = run_gcode(text)
    out, sh = shape([raw], kind, modes or FixedModes.of(30.0, 0.1))
    return planner, raw, out


def test_the_shaped_square_keeps_the_filament_per_mm_and_rounds_corners_within_the_shaper_bound():
    _, raw, _, _ = run_gcode(SQUARE)
    travel = raw.line_no <= 3  # the travel to the corner, then M400: at rest there
    parts = split(raw, [int(travel.sum())])
    got = []
    sh = InputShaper(got.append, PERIOD, "zv", FixedModes.of(30.0, 0.1))
    for p in parts:
        sh(p)
    # the printed square from rest to rest, from the rest sample before it; out[k] is shaped from plain[..k]
    plain, out = (SetpointBlock.concatenate([split(b[0], [len(b[0]) - 1])[-1], b[1]]) for b in (parts, got))
    ratio = 0.033  # E per mm of the G-code
    d = duration_s("zv", 30.0, 0.1)
    assert np.array_equal(out.poses[-1], plain.poses[-1]) and out.e_m[-1] == plain.e_m[-1]
    tip = out.poses[:, :3]
    ds = np.linalg.norm(np.diff(tip, axis=0), axis=1)
    de = np.diff(out.e_m)
    # straight where every impulse of a sample falls on one side: the input direction is the same over the
    # shaper's window, so the shaped tip stays on the line and E follows it exactly
    n_win = math.ceil(d / PERIOD) + 1
    v = plain.velocities[:, :3]
    speed = np.linalg.norm(v, axis=1)
    unit = v / np.maximum(speed, 1e-300)[:, None]
    straight = np.zeros(len(out) - 1, bool)
    assert len(got[0]) > len(parts[0])  # the first rest had its tail
    for k in range(n_win, len(plain) - 1):
        w = slice(k - n_win, k + 2)
        straight[k] = np.all(speed[w] > 1e-6) and np.abs(unit[w] - unit[k]).max() < 1e-12
    assert straight.sum() > 100
    assert np.abs(de[straight] / ds[straight] - ratio).max() < 1e-9 * ratio
    # over the whole square: E is exact, and the shaped path is shorter by at most the three corner cuts: a
    # shaped velocity mixes directions within the corner's cone, |Σ wᵢuᵢ| ≥ cos(θ/2)·Σ wᵢ, during at most the
    # shaper's duration d at a speed ≤ v_max: ΔL ≤ 3 (1 − cos 45°) v_max d
    l_plain = np.linalg.norm(np.diff(plain.poses[:, :3], axis=0), axis=1).sum()
    l_shaped = ds.sum()
    v_max = speed.max()
    assert abs((out.e_m[-1] - out.e_m[0]) - 80 * ratio * 1e-3) < 1e-15
    cut = 3 * (1 - math.cos(math.pi / 4)) * v_max * d
    assert l_plain - cut <= l_shaped <= l_plain + 1e-12
    assert l_shaped < l_plain - 0.01 * cut  # the corners are cut
    # so the filament per mm of the whole shaped square lies within [ratio, ratio · L / (L − cut)]
    per_mm = (out.e_m[-1] - out.e_m[0]) / l_shaped
    assert ratio <= per_mm <= ratio * 80e-3 / (l_plain - cut)  # l_plain: 80 mm less what the blends cut
    # every shaped tip lies within v_max·d of the planned path (a mean of the path over the last d)
    gap = np.min(np.linalg.norm(tip[:, None, :] - plain.poses[None, :, :3], axis=2), axis=1)
    assert gap.max() <= v_max * d + 1e-12
    assert gap.max() > 0.05 * v_max * d  # the corners are rounded, not followed


def test_with_unequal_x_and_y_shapers_e_hands_over_gradually_and_stays_exact():
    # E = Σ_j w_j (S_j * e): per sample ΔE = Σ w_j ΔE_j + Σ Δw_j (E_j − E_x), |ΔE_j| ≤ max planned ΔE (a mix of
    # planned increments) and |E_j − E_x| ≤ ė_max · W1(S_j, S_x) (Kantorovich–Rubinstein, W1 the shapers'
    # transport distance). The weights, recomputed here from their definition (squared direction cosines
    # averaged over the shaper's window, weighted by speed), bound Σ|Δw_j|.
    _, raw, _, _ = run_gcode(SQUARE)
    freqs = (20.0, 30.0, 25.0, 20.0, 20.0, 20.0)
    out, _ = shape([raw], "zv", FixedModes.of(freqs, 0.1))
    assert out.e_m[-1] == raw.e_m[-1] and np.array_equal(out.poses[-1], raw.poses[-1])
    amps, times = impulses("zv", np.array(freqs[:3]), 0.1)
    grid = np.linspace(0, times.max() * 1.01, 20001)
    cdf = [sum(a * (grid >= t) for a, t in zip(amps[j], times[j], strict=True)) for j in range(3)]
    w1 = max(np.trapezoid(np.abs(cdf[i] - cdf[j]), grid) for i in range(3) for j in range(3))
    n = len(out)
    v = np.concatenate([raw.velocities[:, :3], np.zeros((n - len(raw), 3))])
    window = math.ceil(times.max() / PERIOD) + 1
    w = np.full((n, 3), 1 / 3)
    all_moving = np.zeros(n, bool)
    for k in range(n):
        rows = v[max(0, k + 1 - window):k + 1]
        sp = np.linalg.norm(rows, axis=1)
        all_moving[k] = k + 1 >= window and np.all(sp > 0)
        if sp.sum() > 0:
            w[k] = (rows ** 2 / np.where(sp > 0, sp, 1)[:, None]).sum(axis=0) / sp.sum()
    dw = np.abs(np.diff(w, axis=0)).sum(axis=1)
    de_plan = np.abs(np.diff(raw.e_m)).max()
    edot = np.abs(raw.e_velocity_m_s).max()
    de = np.abs(np.diff(out.e_m))
    assert np.all(de <= de_plan + dw * edot * w1 + 1e-15)
    # while moving (not just leaving or reaching rest, where E_j − E_x is 0) the weights move by a fraction
    # per sample through the corners, not from one axis's shaper to another's at once
    turning = all_moving[:-1] & all_moving[1:]
    assert 0.0 < dw[turning].max() < 0.5


def test_shaped_poses_stay_inside_the_box_of_their_window():
    # each axis is a convex mix of its own values over the shaper's window: the printing box (axis-aligned)
    # holds for shaped poses wherever it held for the planned ones
    _, raw, out = planned_and_shaped("ei", FixedModes.of((20, 25, 30, 12, 14, 16), 0.15))
    n_win = math.ceil(duration_s("ei", 12.0, 0.15) / PERIOD) + 2
    padded = np.concatenate([np.repeat(raw.poses[:1], n_win, 0), raw.poses,
                             np.repeat(raw.poses[-1:], len(out) - len(raw), 0)])
    for k in range(len(out)):
        w = padded[k:k + n_win + 1]
        assert np.all(out.poses[k] >= w.min(axis=0) - 1e-15) and np.all(out.poses[k] <= w.max(axis=0) + 1e-15)


def test_no_jerk_limit_plans_trapezoids_that_are_faster():
    from machines import make_motion

    slow, raw_j, _, _ = run_gcode(TRAVEL_SQUARE, motion=make_motion(max_jerk_m_s3=20.0))
    fast, raw_inf, _, _ = run_gcode(TRAVEL_SQUARE, motion=make_motion(max_jerk_m_s3=math.inf))
    assert fast.stats.print_time_s < slow.stats.print_time_s
    assert np.array_equal(raw_inf.poses[-1], raw_j.poses[-1])
    acc = np.diff(raw_inf.path_rate) / PERIOD
    assert np.abs(acc).max() <= 3.0 * (1 + 1e-6)  # max_accel holds without a jerk limit
    assert np.all(raw_inf.path_jerk == 0)


# --- machine.cfg and SET_INPUT_SHAPER through the host -----------------------------------------------------

def test_input_shaper_options_and_their_errors():
    text = (ROOT / "machine.cfg").read_text()
    m = parse_machine(text, "machine.cfg")
    # the shipped default (issue 17): MZV following the modes, compensated, rounding ≤ 0.5 µm, no jerk limit
    assert m.input_shaper == InputShaperConfig("mzv", None, None, compensate=True, max_rounding_m=0.5e-6)
    assert m.motion.max_jerk_m_s3 == math.inf
    cfg = re.sub(r"\n  type: mzv", "\n  type: ei", text)
    cfg = re.sub(r"\n  frequency: follow", "\n  frequency: [30, 31, 32, 10, 11, 12]", cfg)
    cfg = re.sub(r"\n  damping_ratio: follow", "\n  damping_ratio: 0.1", cfg)
    cfg = re.sub(r"\n  compensate: true", "\n  compensate: false", cfg)
    cfg = re.sub(r"\n  max_rounding: 0.5", "\n  max_rounding: none", cfg)
    m = parse_machine(cfg, "machine.cfg")
    assert m.input_shaper == InputShaperConfig("ei", (30.0, 31.0, 32.0, 10.0, 11.0, 12.0), (0.1,) * 6)
    line = text[:text.index("\n  frequency: follow")].count("\n") + 2
    with pytest.raises(ConfigError, match=rf"^machine.cfg:{line}: input_shaper.frequency: .* got 0.5$"):
        parse_machine(text.replace("\n  frequency: follow", "\n  frequency: 0.5"), "machine.cfg")
    with pytest.raises(ConfigError, match=r"input_shaper.type: expected one of none, zv, mzv, ei, got 'zx'"):
        parse_machine(text.replace("\n  type: mzv", "\n  type: zx"), "machine.cfg")
    jerk = parse_machine(text.replace("max_jerk: none", "max_jerk: 50000"), "m.cfg").motion.max_jerk_m_s3
    assert jerk == pytest.approx(50.0)  # 50 000 mm/s³


def unshaped(machine):
    """machine without its input shaper (machine.cfg ships one): the plain stream a shaped one is compared with."""
    return dataclasses.replace(machine, input_shaper=InputShaperConfig("none"))


def _host(tmp_path, kind="none"):
    from test_print import MACHINE

    from cdpr_printer.launch import make_host

    m = dataclasses.replace(MACHINE, input_shaper=InputShaperConfig(kind, (30.0,) * 6, (0.1,) * 6))
    h = make_host(m, tmp_path)
    h.start()
    return h


def test_set_input_shaper_reports_changes_after_the_queued_moves_and_refuses_bad_values(tmp_path):
    h = _host(tmp_path)
    said = []
    h.respond_fn = said.append
    try:
        h.run_line("SET_INPUT_SHAPER")
        assert said[-1] == "input shaper: none"
        h.run_line("G28")
        h.run_line("G1 X10 Y5 F6000")
        assert h.planner.queued_moves >= 1
        h.run_line("SET_INPUT_SHAPER SHAPER_TYPE=MZV SHAPER_FREQ_X=35 SHAPER_FREQ_Y=33.5 DAMPING_RATIO_Z=0.2")
        assert h.planner.queued_moves == 0 and h.shaper.at_rest  # the move ran before the change
        assert h.shaper.kind == "mzv" and h.shaper.modes.freq_hz[:3] == (35.0, 33.5, 30.0)
        assert h.shaper.modes.damping[2] == 0.2
        assert said[-1].startswith("input shaper: mzv; frequency (Hz) x=35 y=33.5 z=30")
        for bad, msg in (("SHAPER_TYPE=foo", "not one of none, zv, mzv, ei"),
                         ("SHAPER_FREQ_X=0", r"SHAPER_FREQ_X=0 must be a frequency in Hz within \[5, 500\]"),
                         ("DAMPING_RATIO_B=0.7", "must be a damping ratio"), ("FOLLOW=2", "must be 0 or 1"),
                         ("SHAPER_TYPE_X=zv", "unknown parameter SHAPER_TYPE_X")):
            with pytest.raises(GCodeError, match=msg):
                h.run_line(f"SET_INPUT_SHAPER {bad}")
        assert h.shaper.kind == "mzv" and h.shaper.modes.freq_hz[0] == 35.0  # nothing changed
        h.run_line("SET_INPUT_SHAPER FOLLOW=1 DAMPING_RATIO_X=0.1")
        assert h.shaping.settings.follow_freq and not isinstance(h.shaper.modes, FixedModes)
        f_follow, _ = h.shaper.modes.axis_modes(np.zeros((1, 6)))
        assert 14.0 < f_follow[0, 0] < 16.0  # the x mode of both platforms (docs/twin.md, "Modes across the workspace")
        h.run_line("SET_INPUT_SHAPER FOLLOW=0")
        assert isinstance(h.shaper.modes, FixedModes) and h.shaper.modes.freq_hz[0] == 35.0
        h.run_line("G1 X-10 F6000")
        h.flush()
        assert np.allclose(h._tip_of(h.pose), h.planner.position, atol=1e-12)  # the shaped stream ended there
    finally:
        h.close()


def test_set_input_shaper_help_is_in_the_docs():
    from cdpr_printer.host.input_shaping import HELP

    for doc in ("console.md", "gcode.md"):
        assert f"| `SET_INPUT_SHAPER` | {HELP} |" in (ROOT / "docs" / doc).read_text()


def test_a_print_with_the_shaper_ends_on_the_commanded_pose_with_the_same_filament(tmp_path):
    from test_print import square_layers

    gcode = square_layers(tmp_path / "sq.gcode", layers=2)
    runs = {}
    for kind in ("none", "zv"):
        h = _host(tmp_path / kind, kind)
        tips = []
        h.chunk_observer = lambda c, r, tips=tips, off=h.machine.platform.tool_offset_m: tips.append(
            platform_to_tip(c.block.poses[c.start:c.stop], off))
        try:
            stats = h.run_file(gcode)
            runs[kind] = (stats, h.pose.copy(), np.concatenate(tips), h.shaper.tail_s)
        finally:
            h.close()
    (s0, p0, t0, _), (s1, p1, t1, tail) = runs["none"], runs["zv"]
    assert np.array_equal(p0, p1)
    assert abs(s1.filament_m - s0.filament_m) < 1e-12 and s0.filament_m > 0
    assert tail > 0 and abs(s1.motion_time_s - (s0.motion_time_s + tail)) < 1e-9
    assert s1.margin_min_n > 0  # the stream evaluated the model at every shaped pose, all feasible
    d = duration_s("zv", 30.0, 0.1)
    v_max = np.linalg.norm(np.diff(t0[:, :3], axis=0), axis=1).max() / PERIOD
    gap = np.min(np.linalg.norm(t1[::3, None, :3] - t0[None, :, :3], axis=2), axis=1)
    assert gap.max() <= v_max * d + 1e-9


def test_a_print_stopped_and_resumed_with_the_shaper_ends_as_the_whole_print(tmp_path):
    """print --resume with a shaper: the resume sets E to where the filament stopped, at rest; the shaped stream
    restarts from there (the extruder's drive had refused the jump) and ends on the same pose and filament."""
    from test_print import square_layers, stop_partway

    g = square_layers(tmp_path / "part.gcode", layers=3)
    ref = _host(tmp_path / "ref", "mzv")
    try:
        ref.run_file(g)
        want_pose, want_e = ref.pose.copy(), ref.gcode.e_m
    finally:
        ref.close()
    stopped_e = stop_partway(_host(tmp_path / "run", "mzv"), g, 0.55)["e_m"]
    h2 = _host(tmp_path / "run", "mzv")
    try:
        h2.run_file(g, resume=h2.load_job())
        assert np.allclose(h2.pose, want_pose, atol=1e-9)
        assert h2.gcode.e_m == pytest.approx(want_e, abs=1e-12) and h2.gcode.e_m > stopped_e
    finally:
        h2.close()


def test_check_verifies_the_shaped_poses(tmp_path):
    # `cdpr-printer check` plans through machine.cfg's shaper: its checker gets the shaped stream, tail included
    from test_print import MACHINE, square_layers

    from cdpr_printer.host.preflight import check_file

    gcode = square_layers(tmp_path / "sq.gcode", layers=1)
    plain = check_file(unshaped(MACHINE), gcode)
    shaped_machine = dataclasses.replace(MACHINE, input_shaper=InputShaperConfig("ei", (20.0,) * 6, (0.1,) * 6))
    shaped = check_file(shaped_machine, gcode)
    tail_samples = shaped.samples - plain.samples
    assert tail_samples > 0 and abs(shaped.print_time_s - plain.print_time_s - tail_samples * PERIOD) < 1e-9
    assert shaped.violations == plain.violations == []
    assert shaped.margin_min_n != plain.margin_min_n  # other poses were evaluated


def test_plan_counts_the_shapers_tails_as_check_does_and_takes_set_input_shaper(tmp_path):
    """`plan` with a shaper (machine.cfg's, or SET_INPUT_SHAPER in the file, which it had refused as unknown)
    reports the print time `check` reports: the planner's plus the tail the shaper plays at each stop."""
    from test_print import MACHINE, square_layers

    from cdpr_printer.host.plan import plan_file
    from cdpr_printer.host.preflight import check_file

    plain = square_layers(tmp_path / "plain.gcode", layers=2)
    shaped = tmp_path / "shaped.gcode"
    shaped.write_text(plain.read_text().replace("G21\n", "G21\nSET_INPUT_SHAPER SHAPER_TYPE=mzv SHAPER_FREQ_X=20 "
                                                        "SHAPER_FREQ_Y=20 SHAPER_FREQ_Z=20\n", 1))
    zv = dataclasses.replace(MACHINE, input_shaper=InputShaperConfig("zv", (30.0,) * 6, (0.1,) * 6))
    none = unshaped(MACHINE)
    unshaped_s = plan_file(plain, none).print_time_s
    for machine, path in ((none, shaped), (zv, plain), (MACHINE, plain)):  # MACHINE: machine.cfg's own shaper
        planned, checked = plan_file(path, machine).print_time_s, check_file(machine, path).print_time_s
        assert planned >= unshaped_s + 0.02  # at least the tail at the end: ZV at 30 Hz 24 ms, MZV at 20 Hz 44 ms
        assert planned == pytest.approx(checked, abs=1e-9)


def test_check_follows_set_input_shaper_in_the_file(tmp_path):
    from test_print import MACHINE, square_layers

    from cdpr_printer.host.preflight import check_file

    plain = square_layers(tmp_path / "plain.gcode", layers=1)
    text = plain.read_text()
    shaped = tmp_path / "shaped.gcode"
    shaped.write_text(text.replace("G21\n", "G21\nSET_INPUT_SHAPER SHAPER_TYPE=zv SHAPER_FREQ_X=25 SHAPER_FREQ_Y=25 "
                                            "SHAPER_FREQ_Z=25\n", 1))
    a, b = check_file(unshaped(MACHINE), plain), check_file(unshaped(MACHINE), shaped)
    assert b.samples > a.samples and b.violations == []
    bad = tmp_path / "bad.gcode"
    bad.write_text(text.replace("G21\n", "G21\nSET_INPUT_SHAPER SHAPER_FREQ_X=-1\n", 1))
    with pytest.raises(GCodeError, match=r"bad.gcode:4: .*SHAPER_FREQ_X=-1 must be a frequency"):
        check_file(MACHINE, bad)


@pytest.mark.parametrize("kind", ["zv", "mzv", "ei"])
def test_after_a_reset_a_position_set_is_the_rest_the_next_move_starts_from(kind):
    """A new planner after a stop: the shaper forgets its history (`reset`) and is told where the platform rests
    (`set_position`); a move from there whose first sample is already one period into it is shaped as one block
    with a rest there before it. Without the position the first sample would be taken for the rest (a jump of
    one period's motion at the start)."""
    modes = FixedModes.of(FREQS, 0.1)
    whole = ramp_block(n_rest=20, n_move=120, n_after=40)
    whole.velocities[20], whole.e_velocity_m_s[20], whole.path_rate[20] = 0.0, 0.0, 0.0  # rows 0..20 rest
    rest, move = split(whole, [21])
    one, _ = shape([rest, move], kind, modes)
    for told in (True, False):
        got = []
        sh = InputShaper(got.append, PERIOD, kind, modes)
        sh(ramp_block())  # something before, then a stop
        sh.reset()
        if told:
            sh.set_position(rest.poses[-1], rest.e_m[-1])
        sh(move)
        n = len(got[-1])
        err = np.abs(got[-1].poses - one.poses[-n:]).max()
        if told:
            assert err <= 1e-15
        else:
            assert err > 1e-7  # the first sample taken for the rest: the stream is another one


def test_plan_samples_only_from_where_a_shaper_is_turned_on(tmp_path):
    """`plan` plans unsampled while no shaper is on; a SET_INPUT_SHAPER halfway turns the sampling on from that
    point of the plan, not from its start (it had made and shaped the first half's samples at the start pose)."""
    from test_print import MACHINE, square_layers

    from cdpr_printer.host.plan import plan_file

    first = square_layers(tmp_path / "first.gcode", layers=2).read_text()
    switch = "SET_INPUT_SHAPER SHAPER_TYPE=zv SHAPER_FREQ_X=30 SHAPER_FREQ_Y=30 SHAPER_FREQ_Z=30\n"
    path = tmp_path / "switch.gcode"
    path.write_text(first + switch + "G1 X10 Y10 F3000\nG1 X-10 Y-10 F3000\n")
    before = tmp_path / "before.gcode"
    before.write_text(first)
    none = unshaped(MACHINE)
    t_switch = plan_file(before, none).print_time_s  # where the plan stands when the shaper goes on
    report = plan_file(path, none)
    period = MACHINE.bus.period_s
    after = (report.print_time_s - t_switch) / period  # grid points from the switch to the end, tail included
    tail = duration_s("zv", 30.0, 0.5) / period + 2  # the shaper's tail is played by it, not sampled by the plan
    assert after - tail - 1 <= report.samples <= after + 1  # it had been the whole plan's, 2 489
