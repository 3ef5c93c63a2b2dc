"""Arcs: exact end points, chord error within the tolerance, full circles, R-form signs, planes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cdpr_printer.errors import GCodeError
from cdpr_printer.gcode.arcs import centre_from_radius, segment_arc, sweep_angle


def chord_error(start, points, centre, radius, plane=(0, 1)):
    """Largest distance of the chords' midpoints from the circle (the chord error of each chord)."""
    p, q = plane
    pts = np.vstack([start, points])
    mids = 0.5 * (pts[1:] + pts[:-1])
    return np.max(radius - np.hypot(mids[:, p] - centre[p], mids[:, q] - centre[q]))


@settings(max_examples=200, deadline=None)
@given(st.floats(0.5, 200.0), st.floats(-math.pi, math.pi), st.floats(-math.pi, math.pi), st.booleans(),
       st.floats(1e-4, 0.1))
def test_end_point_is_exact_and_chord_error_within_tolerance(radius, a0, a1, clockwise, tol):
    centre = np.array([3.0, -2.0, 0.0])
    start = centre + radius * np.array([math.cos(a0), math.sin(a0), 0.0])
    end = centre + radius * np.array([math.cos(a1), math.sin(a1), 0.0])
    end[2] = 1.5
    points = segment_arc(start, end, centre, clockwise, tol)
    assert np.array_equal(points[-1], end)
    flat = np.array(points)
    flat[:, 2] = 0.0
    assert chord_error(start, flat, centre, radius) <= tol * (1 + 1e-9)
    assert np.allclose(np.hypot(points[:, 0] - 3.0, points[:, 1] + 2.0), radius)
    # Chords are not a fixed length: a looser tolerance gives fewer of them.
    assert len(segment_arc(start, end, centre, clockwise, tol * 4)) <= len(points)


def test_direction_of_travel():
    start, end, centre = np.array([10.0, 0, 0]), np.array([0.0, 10, 0]), np.zeros(3)
    assert sweep_angle(start, end, centre, clockwise=False) == pytest.approx(math.pi / 2)
    assert sweep_angle(start, end, centre, clockwise=True) == pytest.approx(-3 * math.pi / 2)
    ccw = segment_arc(start, end, centre, False, 1e-3)
    assert np.all(ccw[:, 0] >= -1e-9) and np.all(ccw[:, 1] >= -1e-9)  # stays in the first quadrant


def test_full_circle_when_end_equals_start():
    start = np.array([5.0, 0.0, 0.0])
    points = segment_arc(start, start, np.zeros(3), True, 1e-3)
    assert np.array_equal(points[-1], start)
    angles = np.unwrap(np.arctan2(points[:, 1], points[:, 0]))
    assert angles[-1] - 0.0 == pytest.approx(-2 * math.pi)
    step = 2 * math.acos(1 - 1e-3 / 5.0)
    assert len(points) == math.ceil(2 * math.pi / step)


@pytest.mark.parametrize("clockwise", [True, False])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_r_form_takes_the_short_arc_for_positive_r_and_the_long_for_negative(clockwise, sign):
    start, end = np.array([0.0, 0.0, 0.0]), np.array([10.0, 0.0, 0.0])
    centre = centre_from_radius(start, end, sign * 10.0, clockwise)
    assert math.hypot(*(centre - start)[:2]) == pytest.approx(10.0)
    assert math.hypot(*(centre - end)[:2]) == pytest.approx(10.0)
    sweep = sweep_angle(start, end, centre, clockwise)
    assert (abs(sweep) < math.pi) == (sign > 0)
    assert (sweep < 0) == clockwise


def test_r_form_clockwise_short_arc_bulges_up():
    # G2 from (0,0) to (10,0), R5: a clockwise half circle over the top.
    centre = centre_from_radius(np.zeros(3), np.array([10.0, 0, 0]), 5.0, True)
    points = segment_arc(np.zeros(3), np.array([10.0, 0, 0]), centre, True, 1e-3)
    assert points[:, 1].max() == pytest.approx(5.0, abs=1e-3)


def test_r_form_errors():
    with pytest.raises(GCodeError, match="full circle"):
        centre_from_radius(np.zeros(3), np.zeros(3), 5.0, True)
    with pytest.raises(GCodeError, match="smaller than half"):
        centre_from_radius(np.zeros(3), np.array([30.0, 0, 0]), 5.0, True)


@pytest.mark.parametrize("plane", [17, 18, 19])
def test_planes_and_helical_axis(plane):
    from cdpr_printer.gcode.arcs import PLANES

    p, q, h = PLANES[plane]
    start, end, centre = np.zeros(3), np.zeros(3), np.zeros(3)
    start[p] = 4.0
    end[q] = 4.0
    end[h] = 2.0
    points = segment_arc(start, end, centre, False, 1e-4, plane)
    assert np.array_equal(points[-1], end)
    assert np.allclose(np.hypot(points[:, p], points[:, q]), 4.0)
    assert np.all(np.diff(np.concatenate([[0.0], points[:, h]])) > 0)  # helical axis rises linearly
