"""The smoothing-compensated shaper F = S·(2·D_d − S) (motion/input_shaper.py, `compensate`): its zeros, its
moments from the derivation F = e^(−2sd)·(1 − (G − 1)²), the streamed convolution against its closed form, the
rounding of a sinusoid against |G(iω) − 1|² (steady state, derived), the tail, and `check` refusing a
compensated stream that leaves the printing box."""

import dataclasses
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cdpr_printer.config.machine import InputShaperConfig
from cdpr_printer.motion.input_shaper import FixedModes, InputShaper, compensated, impulses
from cdpr_printer.motion.trajectory import SetpointBlock

sys.path.insert(0, str(Path(__file__).parent))
from test_input_shaper import FREQS, PERIOD, ramp_block, split, step_response  # noqa: E402


def centred(kind, freq_hz, zeta, delay_s):
    a, t = impulses(kind, freq_hz, zeta)
    return a, t + delay_s - float(np.dot(a, t))


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(["zv", "mzv", "ei"]), st.floats(5.0, 80.0), st.floats(0.0, 0.4), st.floats(0.0, 0.1))
def test_the_moments_of_f_are_those_of_one_minus_g_minus_one_squared(kind, freq_hz, zeta, extra_s):
    # S = e^(−sd)·G with G centred: F = e^(−2sd)·(1 − (G − 1)²), so Σ F = 1, centroid 2d, the central moments
    # 2 and 3 vanish and the fourth is −4!·(σ²/2)² = −6σ⁴ (σ² = S's variance)
    a, t = impulses(kind, freq_hz, zeta)
    d = float(np.dot(a, t)) + extra_s
    a, t = centred(kind, freq_hz, zeta, d)
    var = float(np.dot(a, (t - d) ** 2))
    fa, ft = compensated(a, t, d)
    assert fa.size == a.size + a.size * (a.size + 1) // 2
    scale = (ft.max() - ft.min()) or 1.0
    assert abs(fa.sum() - 1) < 1e-12
    assert abs(np.dot(fa, ft) - 2 * d) < 1e-12 * scale
    for k in (2, 3):
        assert abs(np.dot(fa, (ft - 2 * d) ** k)) < 1e-11 * scale ** k
    assert np.dot(fa, (ft - 2 * d) ** 4) == pytest.approx(-6 * var * var, rel=1e-9, abs=1e-14 * scale ** 4)
    assert np.abs(fa).sum() == pytest.approx(3.0, rel=1e-12)  # 2·ΣA + (ΣA)² with positive A


@settings(max_examples=40, deadline=None)
@given(st.sampled_from(["zv", "mzv"]), st.floats(5.0, 80.0), st.floats(0.0, 0.3))
def test_f_leaves_no_vibration_at_the_mode_like_s(kind, freq_hz, zeta):
    # the closed-form damped oscillator driven by the F-shaped step rests after F's last impulse
    a, t = centred(kind, freq_hz, zeta, 0.2)
    fa, ft = compensated(a, t, 0.2)
    tt = ft.max() + np.linspace(0.0, 2.0 / freq_hz, 301)
    x = sum(ai * step_response(tt - ti, freq_hz, zeta) for ai, ti in zip(fa, ft, strict=True))
    plain = step_response(tt - ft.max(), freq_hz, zeta)
    assert np.abs(x - 1).max() < 1e-9 * np.abs(plain - 1).max()
    off = sum(ai * step_response(tt - ti, 1.3 * freq_hz, zeta) for ai, ti in zip(fa, ft, strict=True))
    assert np.abs(off - 1).max() > 1e-4  # and does leave some off the mode: the check can fail


def test_a_sinusoid_is_rounded_by_g_minus_one_and_compensated_by_its_square():
    # steady state of x = R·cos ωt: S gives R·G(iω)·e^(−iωd)…, its error against x(t − d) is R·|G − 1|; F's
    # against x(t − 2d) is R·|1 − (G − 1)² − 1| = R·|G − 1|². The linear interpolation of fractional delays adds
    # at most Σ|taps|·R·ω²h²/8 (h the period).
    period, r, f_path = 0.001, 0.01, 1.5
    w = 2 * math.pi * f_path
    n = 4000
    t = np.arange(n) * period
    x = r * np.cos(w * t)
    block = ramp_block(n_rest=n, n_move=0, n_after=0)
    block.t_s = t
    block.poses[:, 0] = x
    block.velocities[:, 0] = -r * w * np.sin(w * t)
    block.velocities[-1] = 0.0
    block.poses[-1, 0] = x[-2]  # not needed at rest: the end is cut off below
    modes = FixedModes.of(15.0, 0.1)
    errs = {}
    for comp in (False, True):
        out = []
        sh = InputShaper(out.append, period, "mzv", modes, compensate=comp)
        sh(block)
        y = SetpointBlock.concatenate(out).poses[:n, 0]
        lag = sh.delay_s
        ref = r * np.cos(w * (t - lag))
        steady = (t > 1.0) & (t < t[-1] - 0.5)
        errs[comp] = np.abs(y - ref)[steady].max()
    a, tt = centred("mzv", 15.0, 0.1, 0.0)
    g = np.sum(a * np.exp(-1j * w * tt))
    interp = r * (w * period) ** 2 / 8
    assert errs[False] == pytest.approx(r * abs(g - 1), abs=interp)
    assert errs[True] == pytest.approx(r * abs(g - 1) ** 2, abs=3 * interp)
    assert errs[True] < errs[False] / 20


@settings(max_examples=20, deadline=None)
@given(st.sampled_from(["zv", "mzv", "ei"]), st.lists(st.integers(1, 220), max_size=5))
def test_a_compensated_ramp_streamed_in_any_blocks_is_the_closed_form_and_ends_exact(kind, cuts):
    block = ramp_block()
    out = []
    sh = InputShaper(out.append, PERIOD, kind, FixedModes.of(FREQS, 0.1), compensate=True)
    for b in split(block, cuts):
        sh(b)
    out = SetpointBlock.concatenate(out)
    shapers = [impulses(kind, f, 0.1) for f in FREQS]
    d = max(float(np.dot(a, t)) for a, t in shapers)
    assert sh.delay_s == pytest.approx(2 * d)
    t_out = np.arange(len(out)) * PERIOD
    for j in range(6):
        a, t = shapers[j]
        t = t + d - float(np.dot(a, t))
        # 2·S(x)(t − d) − S(S(x))(t), each evaluated on the exact piecewise-linear input (kinks on the grid)
        once = sum(2 * ai * np.interp(t_out - ti - d, block.t_s, block.poses[:, j])
                   for ai, ti in zip(a, t, strict=True))
        twice = sum(ai * aj * np.interp(t_out - ti - tj, block.t_s, block.poses[:, j])
                    for ai, ti in zip(a, t, strict=True) for aj, tj in zip(a, t, strict=True))
        assert np.abs(out.poses[:, j] - (once - twice)).max() < 1e-12
    assert np.array_equal(out.poses[-1], block.poses[-1]) and not out.velocities[-1].any()
    assert abs(out.e_m[-1] - block.e_m[-1]) < 1e-15
    assert len(out) - len(block) == math.ceil((2 * max(t[-1] - float(np.dot(a, t)) for a, t in shapers) + 2 * d)
                                              / PERIOD - 1e-9) + 1


def test_a_compensated_stop_overshoots_and_check_refuses_a_stream_past_the_box(tmp_path):
    # a fast travel that stops on the box's +x face: the plain shaper (a convex mix) stays inside, the
    # compensated one overshoots the stop (its negative impulses) and `check`, which verifies the shaped stream,
    # reports the box
    from test_print import MACHINE

    from cdpr_printer.host.preflight import check_file

    vol = MACHINE.volume
    x_face_mm = (vol.box_max_m[0] - 0.5 * (vol.box_min_m[0] + vol.box_max_m[0])) * 1e3
    gcode = tmp_path / "to_face.gcode"
    gcode.write_text(f"G28\nG90\nG1 Z20 F3000\nG1 X{x_face_mm - 60:g} Y0 F6000\nG1 X{x_face_mm:g} F9000\n")
    shaper = InputShaperConfig("mzv", (15.0,) * 6, (0.1,) * 6)
    plain = check_file(dataclasses.replace(MACHINE, input_shaper=shaper), gcode)
    comp = check_file(dataclasses.replace(MACHINE, input_shaper=dataclasses.replace(shaper, compensate=True)), gcode)
    assert [v.kind for v in plain.violations] == []
    assert "box" in [v.kind for v in comp.violations]


def test_compensate_in_machine_cfg_and_set_input_shaper(tmp_path):
    from test_input_shaper import ROOT, _host

    from cdpr_printer.config.loader import parse_machine
    from cdpr_printer.errors import ConfigError, GCodeError

    text = (ROOT / "machine.cfg").read_text()
    assert parse_machine(text, "machine.cfg").input_shaper.compensate is True  # the shipped default
    off = text.replace("\n  compensate: true", "\n  compensate: false")
    assert parse_machine(off, "machine.cfg").input_shaper.compensate is False
    line = text[:text.index("\n  compensate: true")].count("\n") + 2
    with pytest.raises(ConfigError, match=rf"^machine.cfg:{line}: input_shaper.compensate: .*'often'"):
        parse_machine(text.replace("\n  compensate: true", "\n  compensate: often"), "machine.cfg")
    h = _host(tmp_path, "mzv")
    said = []
    h.respond_fn = said.append
    try:
        d = h.shaper.delay_s
        assert not h.shaper.compensate and d > 0
        h.run_line("SET_INPUT_SHAPER COMPENSATE=1")
        assert h.shaper.compensate and h.shaper.delay_s == pytest.approx(2 * d)
        assert said[-1].endswith("; smoothing compensated")
        h.run_line("SET_INPUT_SHAPER SHAPER_FREQ_X=35")  # stays compensated until changed
        assert h.shaper.compensate
        with pytest.raises(GCodeError, match="COMPENSATE=2 must be 0 or 1"):
            h.run_line("SET_INPUT_SHAPER COMPENSATE=2")
        assert h.shaper.compensate
        h.run_line("G28")
        h.run_line("G1 X10 Y5 F6000")
        h.flush()
        assert np.allclose(h._tip_of(h.pose), h.planner.position, atol=1e-12)  # F's tail ends on the pose
        h.run_line("SET_INPUT_SHAPER COMPENSATE=0")
        assert not h.shaper.compensate and h.shaper.delay_s == pytest.approx(d)
    finally:
        h.close()
