"""The exact tension distribution (eqs. 26–27): the Cholesky route to the unconstrained optimum against QR."""

import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st
from machines import make_machine

from cdpr_printer.model import tension
from cdpr_printer.model.robot import CableRobot

ROBOTS = {name: CableRobot(make_machine(name)) for name in ("init_x", "optim")}


def exact_by_qr(w, w_ext, t_min, t_max, t_ref):
    """tension.exact as it was with one QR per pose for every pose: the reference."""
    t_p, h = tension._decompose(w, w_ext)
    lam = np.einsum("nij,ni->nj", h, t_ref - t_p)
    t = t_p + np.einsum("nij,nj->ni", h, lam)
    ok = np.all((t >= t_min - 1e-9) & (t <= t_max + 1e-9), axis=1)
    feasible = ok.copy()
    limiting = np.zeros(t.shape, dtype=bool)
    bad = np.flatnonzero(~ok)
    if bad.size:
        t[bad], feasible[bad], limiting[bad] = tension._project_onto_polygon(t_p[bad], h[bad], lam[bad], t_min, t_max)
    margin = np.minimum(t - t_min, t_max - t).min(axis=1)
    limiting |= feasible[:, None] & ((t <= t_min + 1e-6) | (t >= t_max - 1e-6))
    return tension.TensionResult(t, feasible, margin, limiting)


def wrenches(seed, n, cond_log10, rank_drop):
    """n matrices W (6 × 8) with singular values spread over 10^cond_log10 (the smallest set to 0 with
    rank_drop: W Wᵀ singular), rows scaled like a CDPR's (forces ~1, moments ~0.1 m), and wrenches w_ext."""
    rng = np.random.default_rng(seed)
    u = np.linalg.qr(rng.normal(size=(n, 6, 6)))[0]
    v = np.linalg.qr(rng.normal(size=(n, 8, 8)))[0][:, :6, :]
    sv = np.logspace(0.0, -cond_log10, 6)
    if rank_drop:
        sv[-1] = 0.0
    w = np.einsum("nij,j,njk->nik", u, sv, v)
    w[:, 3:] *= 0.1
    w_ext = rng.normal(0.0, 20.0, (n, 6)) * np.array([1, 1, 1, 0.1, 0.1, 0.1])
    return w, w_ext


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31), cond_log10=st.floats(0.0, 9.0), rank_drop=st.booleans(),
       per_cable=st.booleans())
@example(seed=0, cond_log10=0.015625, rank_drop=True, per_cable=False)  # R1 with an exactly zero pivot
def test_the_cholesky_optimum_equals_the_qr_one_or_hands_the_pose_to_qr(seed, cond_log10, rank_drop, per_cable):
    """Where W Wᵀ factors safely, the optimum matches the QR projection to 1e-12 relative; where it does not
    (ill-conditioned or singular W), the pose is flagged, and `exact` then gives the QR answer bit for bit."""
    w, w_ext = wrenches(seed, 64, cond_log10, rank_drop)
    t_ref = np.linspace(20.0, 40.0, 8) if per_cable else 30.0
    t, solved = tension._nearest_balanced(np.ascontiguousarray(w.transpose(1, 2, 0)), w_ext, t_ref)
    ref = exact_by_qr(w, w_ext, -np.inf, np.inf, t_ref).tension_n  # unbounded: the optimum itself
    cond = np.linalg.cond(w)
    if rank_drop:
        assert not solved.any()
    assert not solved[cond > 1e4].any()
    scale = np.abs(ref).max(axis=1) + 1.0
    err = np.abs(t - ref).max(axis=1) / scale
    assert (err[solved] <= 1e-12).all()
    # within bounds that cut through the optimum: exact equals the QR reference on every pose
    lo, hi = np.percentile(ref[np.isfinite(ref)], [10, 90]) if np.isfinite(ref).all() else (0.0, 60.0)
    got, want = tension.exact(w, w_ext, lo, hi, t_ref), exact_by_qr(w, w_ext, lo, hi, t_ref)
    np.testing.assert_array_equal(got.feasible, want.feasible)
    np.testing.assert_array_equal(got.limiting, want.limiting)
    same = ~solved
    np.testing.assert_array_equal(got.tension_n[same], want.tension_n[same])  # the QR path, bit for bit
    np.testing.assert_array_less(np.abs(got.tension_n - want.tension_n).max(axis=1), 1e-12 * scale + 1e-300)


def test_a_singular_wrench_matrix_is_infeasible_not_an_error():
    """A wrench matrix with a zero row (no cable acts on one direction) and one of rank 5 (two equal rows),
    each asked to balance a wrench along that direction: no tensions do, so the pose is infeasible (the QR's
    zero pivot used to raise LinAlgError), and the regular poses beside them come out as they do alone."""
    w, w_ext = wrenches(3, 4, 1.0, False)
    w[0, 5] = 0.0
    w[1, 5] = w[1, 4]
    w_ext[:2, 4], w_ext[:2, 5] = 0.0, 1.0
    for solve in (lambda w, e: tension.exact(w, e, 5.0, 60.0), lambda w, e: exact_by_qr(w, e, 5.0, 60.0, 32.5)):
        got, alone = solve(w, w_ext), solve(w[2:], w_ext[2:])
        assert not got.feasible[:2].any()
        np.testing.assert_array_equal(got.feasible[2:], alone.feasible)
        np.testing.assert_array_equal(got.tension_n[2:], alone.tension_n)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), key=st.sampled_from(sorted(ROBOTS)), margin_n=st.floats(0.0, 47.0),
       reach=st.sampled_from([0.05, 0.2, 0.4]), tilt=st.sampled_from([0.02, 0.1, 0.3]))
def test_the_robots_tensions_equal_the_qr_distribution(seed, key, margin_n, reach, tilt):
    """At the robots' poses, over the workspace and past it, with bounds shrunk up to an empty polygon: the
    same tensions (within 1e-9 N), verdicts, limiting cables and margins as one QR per pose."""
    robot = ROBOTS[key]
    rng = np.random.default_rng(seed)
    p = np.column_stack([rng.uniform(-reach, reach, (300, 3)), rng.uniform(-tilt, tilt, (300, 3))])
    got = robot.tensions(p, margin_n=margin_n)
    lo, hi = robot.t_min_n + margin_n, robot.t_max_n - margin_n
    w, w_ext, t_ref = robot.wrench_matrix(p), robot.external_wrench(p), np.clip(robot.t_ref_n, lo, hi)
    want = exact_by_qr(w, w_ext, lo, hi, t_ref)
    assert tension._nearest_balanced(np.ascontiguousarray(w.transpose(1, 2, 0)), w_ext, t_ref)[1].all()
    np.testing.assert_array_equal(got.feasible, want.feasible)
    np.testing.assert_array_equal(got.limiting, want.limiting)
    np.testing.assert_allclose(got.tension_n, want.tension_n, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.margin_n, want.margin_n, rtol=0, atol=1e-9)


def test_the_robot_comparison_covers_interior_projected_and_infeasible_optima():
    robot = ROBOTS["optim"]
    rng = np.random.default_rng(3)
    p = np.column_stack([rng.uniform(-0.4, 0.4, (300, 3)), rng.uniform(-0.3, 0.3, (300, 3))])
    lo, hi = robot.t_min_n + 5.0, robot.t_max_n - 5.0
    w, w_ext = robot.wrench_matrix(p), robot.external_wrench(p)
    t_opt, _ = tension._nearest_balanced(np.ascontiguousarray(w.transpose(1, 2, 0)), w_ext, robot.t_ref_n)
    inside = np.all((t_opt >= lo) & (t_opt <= hi), axis=1)
    got = robot.tensions(p, margin_n=5.0)
    assert inside.sum() > 10 and (~inside & got.feasible).sum() > 10 and (~got.feasible).sum() > 10
