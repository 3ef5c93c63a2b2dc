"""Quintic corner blends: within tolerance, C2 joins, speed bounds, and what the planner makes of them."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from machines import make_motion, make_platform, make_volume, run_gcode

from cdpr_printer.motion import blending
from cdpr_printer.motion.trajectory import BLEND, platform_to_tip


def corner(theta, d, c=(0.0, 0.0, 0.0)):
    u_in = np.array([[1.0, 0.0, 0.0]])
    u_out = np.array([[math.cos(theta), math.sin(theta), 0.0]])
    return blending.control_points(np.array([c]), u_in, u_out, np.array([d])), u_in[0], u_out[0]


def distance_to_polyline(points, c, u_in, u_out):
    """Distance of points (N, 3) from the two half-lines meeting at corner c."""
    c = np.asarray(c)

    def to_ray(p, u, sign):
        t = np.clip(sign * ((p - c) @ u), 0.0, None)
        return np.linalg.norm(p - (c + sign * t[:, None] * u), axis=1)

    return np.minimum(to_ray(points, u_in, -1.0), to_ray(points, u_out, 1.0))


@pytest.mark.parametrize("deg", [5, 30, 60, 90, 120, 135])
def test_blend_stays_within_tolerance_of_the_corner(deg):
    tol = 5e-5
    theta = math.radians(deg)
    d = blending.blend_distance(tol, theta)
    ctrl, u_in, u_out = corner(theta, d)
    sigma = np.linspace(0, 1, 2001)[None, :]
    pts = blending.evaluate(ctrl, sigma)[0]
    dist = distance_to_polyline(pts, [0, 0, 0], u_in, u_out)
    assert dist.max() <= tol * (1 + 1e-9)
    assert np.linalg.norm(pts, axis=1).min() == pytest.approx(tol, rel=1e-6)  # the middle touches tol


def test_blend_joins_the_lines_with_matching_tangent_and_zero_curvature():
    ctrl, u_in, u_out = corner(math.radians(70), 1e-3)
    ends = np.array([[0.0, 1.0]])
    p = blending.evaluate(ctrl, ends)[0]
    d1 = blending.derivative(ctrl, ends, 1)[0]
    d2 = blending.derivative(ctrl, ends, 2)[0]
    assert np.allclose(p[0], -1e-3 * u_in) and np.allclose(p[1], 1e-3 * u_out)
    assert np.allclose(d1[0] / np.linalg.norm(d1[0]), u_in) and np.allclose(d1[1] / np.linalg.norm(d1[1]), u_out)
    assert np.allclose(d2, 0.0, atol=1e-12)


def test_derivatives_match_finite_differences():
    ctrl, _, _ = corner(math.radians(50), 2e-3)
    s = np.array([[0.3]])
    h = 1e-6
    fd1 = (blending.evaluate(ctrl, s + h) - blending.evaluate(ctrl, s - h)) / (2 * h)
    fd2 = (blending.derivative(ctrl, s + h) - blending.derivative(ctrl, s - h)) / (2 * h)
    fd3 = (blending.derivative(ctrl, s + h, 2) - blending.derivative(ctrl, s - h, 2)) / (2 * h)
    assert np.allclose(blending.derivative(ctrl, s, 1), fd1, rtol=1e-6)
    assert np.allclose(blending.derivative(ctrl, s, 2), fd2, rtol=1e-6)
    assert np.allclose(blending.derivative(ctrl, s, 3), fd3, rtol=1e-5)


def test_arc_length_table_matches_a_fine_polyline():
    ctrl, _, _ = corner(math.radians(100), 1e-3)
    _, table = blending.arc_length_table(ctrl)
    pts = blending.evaluate(ctrl, np.linspace(0, 1, 200001)[None, :])[0]
    assert table[0, -1] == pytest.approx(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum(), rel=1e-9)
    assert np.all(np.diff(table[0]) > 0)


def test_constant_speed_on_a_blend_keeps_acceleration_and_jerk_within_limits():
    accel, jerk = 3.0, 100.0
    for deg in (10, 45, 90, 130):
        ctrl, _, _ = corner(math.radians(deg), 4e-4)
        kappa, g = blending.geometry_bounds(ctrl)
        v = blending.max_speed(kappa, g, np.array([accel]), np.array([jerk]))[0]
        # Acceleration v²·dT/ds and jerk v·d(a)/ds by finite differences of the tangent along the curve.
        sigma = np.linspace(0.01, 0.99, 981)[None, :]
        h = 1e-5

        def accel_at(sig, ctrl=ctrl, v=v, h=h):
            tp = blending.derivative(ctrl, sig + h)[0]
            tm = blending.derivative(ctrl, sig - h)[0]
            tp /= np.linalg.norm(tp, axis=1)[:, None]
            tm /= np.linalg.norm(tm, axis=1)[:, None]
            speed = np.linalg.norm(blending.derivative(ctrl, sig)[0], axis=1)[:, None]
            return v * v * (tp - tm) / (2 * h * speed)

        a = accel_at(sigma)
        speed = np.linalg.norm(blending.derivative(ctrl, sigma)[0], axis=1)[:, None]
        j = v * (accel_at(sigma + 1e-4) - accel_at(sigma - 1e-4)) / (2e-4 * speed)
        assert np.linalg.norm(a, axis=1).max() <= accel * (1 + 1e-3)
        assert np.linalg.norm(j, axis=1).max() <= jerk * (1 + 1e-2)
        assert max(np.linalg.norm(a, axis=1).max() / accel, np.linalg.norm(j, axis=1).max() / jerk) > 0.9
        # The shape table the planner uses is at least as cautious as the direct bound.
        tk, tg = blending.shape_bounds(np.array([math.radians(deg)]), np.array([4e-4]))
        assert tk[0] >= kappa[0] / 1.02 * 0.99 and tg[0] >= g[0] / 1.02 * 0.99


def test_planner_blends_keep_speed_and_stay_within_tolerance():
    tol = 1e-4
    # A 24-gon of radius 20 mm at 60 mm/s: 15° corners, all blended.
    text = "G1 Z1 X20 Y0 F3600\n" + "".join(
        f"G1 X{20 * math.cos(k * math.pi / 12):.4f} Y{20 * math.sin(k * math.pi / 12):.4f} E{0.2 * k}\n"
        for k in range(1, 25))
    planner, b, _, _ = run_gcode(text, motion=make_motion(blend_tolerance_m=tol, lookahead_moves=8))
    assert planner.stats.blends >= 20
    tip = platform_to_tip(b.poses, make_platform().tool_offset_m)[:, :3] - make_volume().origin_m
    xy = tip[b.line_no >= 2][:, :2] * 1e3
    # Every sample is within tol of the polygon (inside the circumscribed circle, outside the inner one).
    r = np.hypot(xy[:, 0], xy[:, 1])
    inner = 20 * math.cos(math.pi / 24)
    assert r.max() <= 20.0 + 1e-9 and r[len(r) // 4:len(r) // 2].min() >= inner - tol * 1e3 - 1e-6
    # Well inside the polygon the speed never drops to the square-corner rule's 5 mm/s (it would be
    # 35 mm/s at 15° without blends): blends keep it at the 60 mm/s feed rate.
    inside = (b.line_no >= 5) & (b.line_no <= 22)
    assert b.path_rate[inside].min() > 0.055
    assert (b.kind[inside] == BLEND).any()  # the samples run through the blends, not only along the lines


def _arc_length_table_simple(ctrl, knots=blending.TABLE_POINTS):
    """The table as first written: 4-point Gauss-Legendre per knot interval of |`derivative`| (the Bernstein
    derivative of any six control points), every node computed, numpy's sums over the short axes."""
    sigma = np.linspace(0.0, 1.0, knots)
    x, w = np.polynomial.legendre.leggauss(4)
    h = sigma[1] - sigma[0]
    nodes = (sigma[:-1, None] + 0.5 * h * (x + 1.0)).ravel()
    m = ctrl.shape[0]
    d1 = blending.derivative(ctrl, np.broadcast_to(nodes, (m, nodes.size)).copy(), 1)  # (M, nodes, 3)
    speed = np.sqrt((d1 * d1).sum(axis=-1))
    pieces = (speed * np.tile(w * 0.5 * h, knots - 1)).reshape(m, knots - 1, 4).sum(axis=-1)
    s = np.zeros((m, knots))
    np.cumsum(pieces, axis=1, out=s[:, 1:])
    return sigma, s


# The blends' control points are rounded to doubles at corners within 0.3 m (a few 1e-17 m), so the curve is of
# the blend form (`blending.frames`) only to that: the collected sums of `arc_length_table` and
# `point_and_direction` agree with the general Bernstein sums within a femtometre (and a direction within a
# femtometre over the blend's size d).
FEMTOMETRE = 1e-15


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 40), st.integers(0, 2**32 - 1), st.sampled_from([blending.TABLE_POINTS, 2, 3, 4, 10, 66]))
def test_arc_length_table_equals_the_simple_form_to_rounding(m, seed, knots):
    """The closed-form speed over the first half of the intervals, mirrored, against every node of the
    general derivative; odd and even interval counts."""
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0.01, 2.3, m)
    u_in = rng.normal(size=(m, 3))
    u_in /= np.linalg.norm(u_in, axis=1)[:, None]
    u_out = rng.normal(size=(m, 3))
    u_out -= (u_out * u_in).sum(axis=1)[:, None] * u_in
    u_out /= np.linalg.norm(u_out, axis=1)[:, None]
    u_out = np.cos(theta)[:, None] * u_in + np.sin(theta)[:, None] * u_out
    ctrl = blending.control_points(rng.uniform(-0.3, 0.3, (m, 3)), u_in, u_out, rng.uniform(1e-6, 5e-3, m))
    sigma, table = blending.arc_length_table(ctrl, knots)
    simple_sigma, simple = _arc_length_table_simple(ctrl, knots)
    assert np.array_equal(sigma, simple_sigma)
    assert table[:, 0].tolist() == [0.0] * m and np.all(np.diff(table, axis=1) > 0)
    np.testing.assert_allclose(table, simple, rtol=1e-12, atol=FEMTOMETRE)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(1e-4, 2.4), st.floats(1e-7, 5e-3), st.floats(0.01, 50.0),
                          st.floats(0.1, 5e4)), min_size=1, max_size=30))
def test_estimated_speeds_equal_the_scalar_estimate_bit_for_bit(corners):
    theta, d, accel, jerk = (np.array(c) for c in zip(*corners, strict=True))
    one_by_one = [blending.estimated_speed(*c) for c in corners]
    assert blending.estimated_speeds(theta, d, accel, jerk).tolist() == one_by_one


def _random_blends(rng, m):
    u_in = rng.normal(size=(m, 3))
    u_in /= np.linalg.norm(u_in, axis=1)[:, None]
    u_out = rng.normal(size=(m, 3))
    u_out /= np.linalg.norm(u_out, axis=1)[:, None]
    return blending.control_points(rng.uniform(-0.3, 0.3, (m, 3)), u_in, u_out, rng.uniform(1e-6, 5e-3, m))


@settings(max_examples=120, deadline=None)
@given(st.integers(1, 30), st.integers(1, 400), st.integers(0, 2**32 - 1),
       st.sampled_from([blending.TABLE_POINTS, 2, 3, 5, 9, 17, 4, 10, 24, 66]), st.booleans())
def test_sigma_at_rows_equals_sigma_at_of_the_gathered_rows_bit_for_bit(m, n, seed, knots, zero_row):
    """The binary search over the raveled tables finds the knot the row-wise count finds, ties (s on a knot,
    at 0 and at the end) and s past the end included; the reference is `sigma_at` of rows gathered whole.
    Knot counts 2^n + 1 (65 among them) take the interior-knot search, the others the general one; a row of
    zeros (a table of a blend of no length) is all ties."""
    rng = np.random.default_rng(seed)
    _, table = blending.arc_length_table(_random_blends(rng, m), knots)
    if zero_row:
        table[rng.integers(0, m)] = 0.0
    rows = np.sort(rng.integers(0, m, n))
    total = table[rows, -1]
    s = rng.uniform(0.0, 1.05, n) * total
    on_knot = rng.random(n) < 0.3
    s[on_knot] = table[rows[on_knot], rng.integers(0, table.shape[1], int(on_knot.sum()))]
    expected = blending.sigma_at(table[rows], s)
    got = blending.sigma_at_rows(table.ravel(), table.shape[1], rows, s)
    assert got.tobytes() == expected.tobytes()


@settings(max_examples=300, deadline=None)
@given(st.integers(1, 300), st.integers(0, 2**32 - 1))
def test_point_and_direction_equal_evaluate_and_derivative_to_rounding(n, seed):
    rng = np.random.default_rng(seed)
    ctrl = _random_blends(rng, n)
    sigma = rng.uniform(0.0, 1.0, n)
    sigma[rng.random(n) < 0.2] = rng.choice([0.0, 1.0, 0.5])
    point, direction = blending.point_and_direction(blending.frames(ctrl), sigma)
    np.testing.assert_allclose(point, blending.evaluate(ctrl, sigma), rtol=0.0, atol=FEMTOMETRE)
    tangent = blending.derivative(ctrl, sigma, 1)
    size = np.linalg.norm(ctrl[:, 2] - ctrl[:, 0], axis=1)  # d
    speed = np.linalg.norm(tangent, axis=1)
    err = np.abs(direction - tangent / speed[:, None]).max(axis=1)
    # |p'| is of the order of 5·d, but near a reversal its two terms cancel in the middle of the blend, and the
    # direction of either form is then only as good as the rounding over |p'| (the planner blends up to 135°)
    assert np.all(err <= (FEMTOMETRE / size + 1e-15) * np.maximum(1.0, 5.0 * size / speed))
