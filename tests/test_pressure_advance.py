"""Pressure advance: E + K·Ė averaged over a trailing window that carries across the stream's chunks."""

import numpy as np
import pytest

from cdpr_printer.host.pressure_advance import PressureAdvance


def test_the_advance_is_the_trailing_window_average_across_chunks():
    # K = 0.1 s, a 12 ms window at 4 ms: 3 samples. Ė = 10, 10, 10, 0, 0, 20 mm/s... as m/s, the last sample
    # a retract-or-extrude-only one (printing False): advance terms 1, 1, 1, 0, 0, 0 mm
    pa = PressureAdvance(0.1, 0.012, 0.004)
    e = np.array([0.0, 1.0, 2.0, 3.0, 4.0, 5.0]) * 1e-3
    v = np.array([10.0, 10.0, 10.0, 0.0, 0.0, 20.0]) * 1e-3
    printing = np.array([True, True, True, True, True, False])
    # by hand: the mean of the last three advance terms, zeros before the start
    expected_mm = np.array([1 / 3, 2 / 3, 1.0, 2 / 3, 1 / 3, 0.0])
    first = pa.apply(e[:2], v[:2], printing[:2])
    rest = pa.apply(e[2:], v[2:], printing[2:])
    out = np.concatenate([first, rest])
    np.testing.assert_allclose((out - e) * 1e3, expected_mm, rtol=0, atol=1e-12)


def test_a_retract_while_the_nozzle_moves_gets_no_advance():
    """Ė < 0 with the nozzle moving (a wipe, or a retract that an input shaper spread into the travel beside
    it): no advance, so E never goes past the commanded retract (K·Ė there had added 1.4 mm at 35 mm/s);
    the extrusion before it keeps its advance, which the window then lets go of."""
    pa = PressureAdvance(0.04, 0.012, 0.004)
    v = np.array([20.0, 20.0, 20.0, -35.0, -35.0, -35.0, -35.0, 0.0]) * 1e-3
    e = np.concatenate([[0.0], np.cumsum(v[:-1] * 0.004)])
    out = pa.apply(e, v, np.ones(8, dtype=bool))
    adv = np.array([0.8, 0.8, 0.8, 0.0, 0.0, 0.0, 0.0, 0.0])  # mm: K·Ė where Ė > 0
    expected_mm = np.array([adv[max(0, k - 2):k + 1].sum() / 3 for k in range(8)])
    np.testing.assert_allclose((out - e) * 1e3, expected_mm, rtol=0, atol=1e-12)
    assert out[5:].min() >= e.min()


def test_one_chunk_or_many_give_the_same_stream():
    rng = np.random.default_rng(3)
    e, v = np.cumsum(rng.uniform(0, 1e-4, 200)), rng.uniform(-0.01, 0.02, 200)
    printing = rng.uniform(size=200) > 0.2
    whole = PressureAdvance(0.04, 0.04, 0.004).apply(e, v, printing)
    pa = PressureAdvance(0.04, 0.04, 0.004)
    cuts = [0, 1, 7, 8, 50, 133, 200]
    parts = np.concatenate([pa.apply(e[a:b], v[a:b], printing[a:b]) for a, b in zip(cuts, cuts[1:], strict=False)])
    np.testing.assert_allclose(parts, whole, rtol=0, atol=1e-15)


@pytest.mark.parametrize("smooth_s", [0.0, 0.004])
def test_without_k_or_with_a_one_sample_window(smooth_s):
    e, v, printing = np.array([0.0, 1e-3]), np.array([0.01, 0.02]), np.array([True, True])
    assert PressureAdvance(0.0, smooth_s, 0.004).apply(e, v, printing) is e
    # a window of one sample: E + K·Ė itself
    np.testing.assert_allclose(PressureAdvance(0.05, smooth_s, 0.004).apply(e, v, printing), e + 0.05 * v)
