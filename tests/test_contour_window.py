"""The contour error's search (twin/metrics.py `contour_errors`): it must reach back as far as the stream's
delay behind the plan. The reference is a brute-force nearest point over every segment of the path, on paths
that never come back near themselves (so the global nearest point is the local one the contour error means)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cdpr_printer.config.loader import parse_machine
from cdpr_printer.config.writer import update_text
from cdpr_printer.twin import simulate
from cdpr_printer.twin.metrics import CONTOUR_WINDOW, behind_samples, contour_errors
from cdpr_printer.twin.simulate import SimulateSpec, simulate_file

ROOT = Path(__file__).resolve().parent.parent
PERIOD = 0.004


def brute_force(points_m: np.ndarray, path_m: np.ndarray) -> np.ndarray:
    """(K,) distance of each point to its nearest point on any segment of the polyline path (M, 3)."""
    a, ab = path_m[:-1], np.diff(path_m, axis=0)
    den = np.einsum("ij,ij->i", ab, ab)
    den = np.where(den > 0, den, 1.0)
    out = np.empty(len(points_m))
    for k0 in range(0, len(points_m), 256):
        q = points_m[k0:k0 + 256, None, :] - a  # (k, M-1, 3)
        u = np.clip(np.einsum("kij,ij->ki", q, ab) / den, 0.0, 1.0)
        d = q - u[..., None] * ab
        out[k0:k0 + 256] = np.sqrt(np.einsum("kij,kij->ki", d, d).min(axis=1))
    return out


def window_distances(points_m, index, path_m, lo: int, hi: int) -> np.ndarray:
    """(K, hi − lo) distance of each point to the segment starting `o` samples from its index, o in [lo, hi)."""
    m = len(path_m)
    out = np.empty((len(points_m), hi - lo))
    for c, o in enumerate(range(lo, hi)):
        j = np.clip(index + o, 0, m - 2)
        a, ab = path_m[j], path_m[j + 1] - path_m[j]
        den = np.einsum("ij,ij->i", ab, ab)
        u = np.clip(np.einsum("ij,ij->i", points_m - a, ab) / np.where(den > 0, den, 1.0), 0.0, 1.0)
        out[:, c] = np.linalg.norm(points_m - a - u[:, None] * ab, axis=1)
    return out


@settings(max_examples=60, deadline=None)
@given(delay_s=st.floats(0.0, 0.3), speed=st.floats(0.01, 0.15), offset=st.floats(0.0, 2e-5),
       amplitude=st.floats(0.0, 1e-3), wavelength=st.floats(0.02, 0.1))
def test_with_the_delay_behind_the_search_finds_the_nearest_point_of_the_whole_path(delay_s, speed, offset,
                                                                                     amplitude, wavelength):
    # a wavy line (x rises at `speed`, y a sine; curvature radius ≥ 10 mm ≫ the offset) sampled every 4 ms, and
    # points that follow it delay_s late, `offset` off it along the normal
    t = np.arange(0.0, 1.2, PERIOD)

    def curve(tt):
        x = speed * tt
        k = 2 * np.pi / wavelength
        y, dy = amplitude * np.sin(k * x), amplitude * k * np.cos(k * x)
        n = np.stack([-dy, np.ones_like(dy), 0 * dy], axis=1) / np.hypot(1, dy)[:, None]
        return np.stack([x, y, 0 * x], axis=1), n

    path, _ = curve(t)
    on, normal = curve(t - delay_s)
    points = on + offset * normal
    index = np.arange(len(t))
    got = np.linalg.norm(contour_errors(points, index, path, behind=behind_samples(delay_s, PERIOD)), axis=1)
    want = brute_force(points, path)
    assert np.allclose(got, want, rtol=0, atol=1e-12)
    lag = int(round(delay_s / PERIOD))
    if lag > CONTOUR_WINDOW + 1:  # beyond the fixed window, its nearest point is its back edge: wrong by the rest
        old = np.linalg.norm(contour_errors(points, index, path), axis=1)
        late = index >= lag
        along_m = (lag - CONTOUR_WINDOW - 1) * PERIOD * speed
        assert np.all(old[late] > want[late] + 0.5 * along_m)


def test_behind_samples_rounds_the_delay_up():
    assert behind_samples(0.0, PERIOD) == 0 and behind_samples(0.1, PERIOD) == 25
    assert list(behind_samples(np.array([0.0776, 0.103, 0.004]), PERIOD)) == [20, 26, 1]
    with pytest.raises(ValueError, match="behind"):
        contour_errors(np.zeros((2, 3)), np.zeros(2, dtype=int), np.zeros((4, 3)), behind=-1)


def staircase_gcode(steps: int = 5, step_mm: float = 5.0) -> str:
    """Steps of step_mm in x then y at 30 mm/s, extruding: a path that never comes back near itself (from G28's
    park pose straight to the first step, not back down G28's vertical line)."""
    g = ["M104 S210", "M109 S210", "G28", "G90", "M83", "G1 X-12 Y-12 Z0.2 F6000"]
    x = y = -12.0
    for _ in range(steps):
        x += step_mm
        g.append(f"G1 X{x:g} Y{y:g} E0.17 F1800")
        y += step_mm
        g.append(f"G1 X{x:g} Y{y:g} E0.17 F1800")
    return "\n".join(g) + "\n"


def run_spied(tmp_path, monkeypatch, **shaper):
    """A staircase through the host on init_x with the MZV following the modes, uncompensated, its rounding
    limited to 3 µm and `shaper` on top (each key set here, not machine.cfg's); the run and the arguments
    `simulate` gave `contour_errors` for the contour error."""
    path = tmp_path / "stairs.gcode"
    path.write_text(staircase_gcode())
    upd = {"motion.max_jerk": "none", "input_shaper.type": "mzv", "input_shaper.frequency": "follow",
           "input_shaper.damping_ratio": "follow", "input_shaper.compensate": False,
           "input_shaper.max_rounding": 3, **shaper}
    m = parse_machine(update_text((ROOT / "machine.cfg").read_text(), upd, "m.cfg"), "m.cfg", "init_x")
    calls = []
    real = simulate.contour_errors

    def spy(*args, **kw):
        calls.append((args, kw))
        return real(*args, **kw)

    monkeypatch.setattr(simulate, "contour_errors", spy)
    run = simulate_file(m, path, SimulateSpec(dynamic=True))
    (points, index, plan), kw = calls[0]  # the first call is the contour error, against the planner's samples
    assert np.array_equal(run.contour_m, real(points, index, plan, **kw))
    return run, points, index, plan, np.asarray(kw["behind"])


def test_a_delay_within_the_old_window_keeps_its_errors_where_the_old_window_held_the_nearest_point(
        tmp_path, monkeypatch):
    # MZV following with the 3 µm limit: the stream runs d + 52 ms = 77.6 ms (20 samples) behind the plan
    run, points, index, plan, behind = run_spied(tmp_path, monkeypatch)
    assert set(behind.tolist()) == {20}
    old = window_distances(points, index, plan, -CONTOUR_WINDOW, CONTOUR_WINDOW)
    new = np.linalg.norm(run.contour_m, axis=1)
    inside = old.argmin(axis=1) > 0  # the old window's nearest segment was not its back edge
    assert inside.mean() > 0.95
    assert np.allclose(new[inside], old.min(axis=1)[inside], rtol=0, atol=1e-12)
    assert np.all(new <= old.min(axis=1) + 1e-12)
    assert np.allclose(new, brute_force(points, plan), rtol=0, atol=1e-12)


def test_a_delay_beyond_100_ms_is_searched_where_the_old_window_missed_the_nearest_point(tmp_path, monkeypatch):
    # compensated and limited: 2d + 52 ms = 103.2 ms, beyond the old ±25 samples
    run, points, index, plan, behind = run_spied(tmp_path, monkeypatch, **{"input_shaper.compensate": True})
    assert set(behind.tolist()) == {26}
    new = np.linalg.norm(run.contour_m, axis=1)
    want = brute_force(points, plan)
    assert np.allclose(new, want, rtol=0, atol=1e-12)
    old = np.linalg.norm(contour_errors(points, index, plan), axis=1)
    moving = np.linalg.norm(np.gradient(points, axis=0), axis=1) > 0.5 * 30e-3 * PERIOD  # above 15 mm/s
    wrong = old > want + 20e-6
    assert moving.sum() > 200 and wrong[moving].mean() > 0.5
