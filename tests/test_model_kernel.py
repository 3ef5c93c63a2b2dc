"""The compiled inverse chain (model/kernel.py) against the numpy reference path of the same model.

The reference is `CableRobot.inverse_numpy` / `_evaluate_numpy`: cable-major numpy with a QR of Wᵀ for the
tension distribution, a different algorithm from the kernel's Cholesky of W Wᵀ, its per-piece winding search
and its fused fixed point. Poses range well past the feasible workspace, so that the projection onto the
tension polygon, the layer transitions and every limit kind are exercised.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from machines import make_machine

from cdpr_printer.model import kernel
from cdpr_printer.model.compiled_chain import CompiledChain
from cdpr_printer.model.robot import CableRobot

pytestmark = pytest.mark.skipif(not kernel.load(), reason="numba is not installed")  # loaded: inverse uses it

ROBOTS = {(name, kind): CableRobot(make_machine(name, winch_kind=kind))
          for name in ("init_x", "optim") for kind in ("layered", "spiral", "drum")}

FIELDS = ("l_robot_m", "l_winch_m", "length_m", "free_length_m", "tension_n", "motor_angle_rad", "radius_m",
          "torque_nm", "wound_m", "margin_n")


def poses_from(seed: int, n: int, reach: float, tilt: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p = np.empty((n, 6))
    p[:, :3] = rng.uniform(-reach, reach, (n, 3))
    p[:, 3:] = rng.uniform(-tilt, tilt, (n, 3))
    return p


def assert_same_inverse(a, b):
    for f in FIELDS:
        np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=1e-10, atol=1e-9, err_msg=f)
    np.testing.assert_array_equal(a.layer, b.layer)
    np.testing.assert_array_equal(a.feasible, b.feasible)
    np.testing.assert_array_equal(a.reason, b.reason)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31), key=st.sampled_from(sorted(ROBOTS)), elastic=st.booleans(),
       reach=st.sampled_from([0.1, 0.3, 0.48]), tilt=st.sampled_from([0.02, 0.2, 0.5]))
def test_compiled_inverse_equals_the_numpy_reference(seed, key, elastic, reach, tilt):
    robot = ROBOTS[key]
    p = poses_from(seed, 300, reach, tilt)
    assert_same_inverse(robot.inverse(p, elastic=elastic), robot.inverse_numpy(p, elastic=elastic))


def test_the_comparison_covers_projections_transitions_and_every_limit():
    """The poses of the test above reach what they must: optima outside the bounds (projected), poses with
    no distribution at all, cables on a layer's transition ramp, and a pose of each kind of failure."""
    robot = ROBOTS[("init_x", "layered")]
    p = poses_from(1, 20000, 0.48, 0.5)
    ref = robot.inverse_numpy(p)
    kinds = set(ref.reason)
    assert {"", "no tension distribution within limits"} <= kinds
    on_ramp = np.zeros(ref.radius_m.shape, dtype=bool)
    for i, prof in enumerate(robot.profiles):
        k = np.clip(np.searchsorted(prof.theta, ref.motor_angle_rad[:, i]) - 1, 0, len(prof.theta) - 2)
        on_ramp[:, i] = prof.radius[k + 1] != prof.radius[k]
    assert on_ramp.any()
    fast = robot.inverse(p)
    assert_same_inverse(fast, ref)
    t = robot.t_ref_n
    near = poses_from(2, 2000, 0.1, 0.02)
    projected = robot.inverse_numpy(near)
    assert np.any(np.abs(projected.tension_n - t).max(axis=1) > 1.0)  # some are pulled off t_ref


def test_given_tensions_inertia_and_extra_wrench_follow_the_reference():
    robot = ROBOTS[("optim", "layered")]
    p = poses_from(3, 500, 0.15, 0.1)
    rng = np.random.default_rng(4)
    tensions = rng.uniform(5.0, 120.0, (500, 8))  # some past the limits
    assert_same_inverse(robot.inverse(p, tensions_n=tensions), robot.inverse_numpy(p, tensions_n=tensions))
    accel = rng.normal(0.0, 3.0, (500, 6))
    extra = np.array([1.0, -2.0, 0.5, 0.01, 0.02, -0.01])
    assert_same_inverse(robot.inverse(p, accel=accel, extra_wrench=extra),
                        robot.inverse_numpy(p, accel=accel, extra_wrench=extra))


@pytest.mark.parametrize("margin_n", [None, 0.0, 8.0])
def test_compiled_evaluate_equals_the_numpy_reference(margin_n):
    robot = ROBOTS[("init_x", "layered")]
    p = poses_from(5, 3000, 0.4, 0.3)
    vel = np.random.default_rng(6).normal(0.0, 0.1, (3000, 6))
    fast = robot._evaluate_kernel(p, vel, margin_n)
    ref = robot._evaluate_numpy(p, vel, margin_n)
    for name, a, b in zip(("kind", "cable"), fast[:2], ref[:2], strict=True):
        np.testing.assert_array_equal(a, b, err_msg=name)
    for name, a, b in zip(("amount", "margin", "tension", "torque", "rates"), fast[2:], ref[2:], strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-9, err_msg=name)
    assert len(set(fast[0].tolist())) >= 2  # feasible and failing poses both compared


def test_single_poses_and_the_switch_to_the_numpy_path():
    robot = CableRobot(make_machine("init_x"))
    pose = np.array([0.01, -0.02, 0.03, 0.01, 0.0, -0.02])
    assert kernel.loaded()
    fast = robot._inverse_kernel(pose, True, None, None, None)
    robot.use_kernel = False
    slow = robot.inverse(pose)
    assert_same_inverse(fast, slow)
    assert fast.motor_angle_rad.shape == (1, 8)


def test_the_kernels_winch_and_motor_limits_follow_the_reference():
    """The first limit each pose breaks, its cable and its amount, found inside the kernel, against the
    reference's _classify, on a machine whose cables are cut short, winches small and motor weak enough that
    every kind of limit is met (unwound, capacity, torque) beside tension failures and feasible poses."""
    robot = CableRobot(make_machine("init_x"))
    robot.cut_length_m = robot.cut_length_m - 0.6
    robot.capacity_m = np.full(robot.n, 0.75)
    robot.torque_max_nm = 3.0
    robot.compiled = CompiledChain(robot)
    p = poses_from(7, 20000, 0.48, 0.5)
    for margin_n in (0.0, 5.0):
        fast = robot._evaluate_kernel(p, None, margin_n)
        ref = robot._evaluate_numpy(p, None, margin_n)
        assert set(ref[0].tolist()) == {0, 1, 2, 3, 4}
        np.testing.assert_array_equal(fast[0], ref[0], err_msg="kind")
        np.testing.assert_array_equal(fast[1], ref[1], err_msg="cable")
        np.testing.assert_allclose(fast[2], ref[2], rtol=1e-10, atol=1e-9, err_msg="amount")
    assert_same_inverse(robot.inverse(p), robot.inverse_numpy(p))


def unconstrained_optimum(robot, p, lo, hi):
    """The balancing tensions nearest to t_ref, t_ref − Wᵀ(W Wᵀ)⁻¹(W t_ref + w_ext), by numpy's lstsq."""
    w = robot.wrench_matrix(p)
    w_ext = robot.external_wrench(p)
    t_ref = np.broadcast_to(np.clip(robot.t_ref_n, lo, hi), (robot.n,))
    rhs = np.einsum("nij,j->ni", w, t_ref) + w_ext
    y = np.stack([np.linalg.lstsq(wi @ wi.T, ri, rcond=None)[0] for wi, ri in zip(w, rhs, strict=True)])
    return t_ref - np.einsum("nij,ni->nj", w, y)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), key=st.sampled_from(sorted(ROBOTS)), margin_n=st.floats(0.0, 47.0),
       reach=st.sampled_from([0.05, 0.2, 0.4]), tilt=st.sampled_from([0.02, 0.1, 0.3]))
def test_the_compiled_projection_onto_the_tension_polygon_equals_tension_exact(seed, key, margin_n, reach, tilt):
    """Where the optimum leaves [t_min + margin, t_max − margin] (the bounds shrunk up to an empty polygon):
    the kernel's projection gives tension.exact's tensions within 1e-9 N, its verdict and its limiting cable."""
    robot = ROBOTS[key]
    p = poses_from(seed, 200, reach, tilt)
    out = robot.compiled.chain(p, None, True, margin_n)
    ref = robot.tensions(p, margin_n=margin_n)
    np.testing.assert_allclose(out["tension"], ref.tension_n, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(out["kind"] == 1, ~ref.feasible)
    off = np.flatnonzero(~ref.feasible)
    flagged = ref.limiting[off]
    np.testing.assert_array_equal(out["cable"][off], np.where(flagged.any(axis=1), np.argmax(flagged, axis=1), -1))
    np.testing.assert_allclose(out["margin"], ref.margin_n, rtol=0, atol=1e-9)


def test_the_projection_tests_reach_projected_optima_and_empty_polygons():
    """The poses and margins above include optima projected onto the polygon and polygons with no point at
    all, and the projected tensions balance the wrench (W t = −w_ext, checked with numpy)."""
    robot = ROBOTS[("init_x", "layered")]
    p = poses_from(11, 4000, 0.4, 0.3)
    seen = set()
    for margin_n in (0.0, 20.0, 44.0):
        lo, hi = robot.t_min_n + margin_n, robot.t_max_n - margin_n
        opt = unconstrained_optimum(robot, p, lo, hi)
        outside = np.any((opt < lo - 1e-9) | (opt > hi + 1e-9), axis=1)
        out = robot.compiled.chain(p, None, True, margin_n)
        found = outside & (out["kind"] != 1)
        seen |= {"projected"} if found.any() else set()
        seen |= {"empty"} if (out["kind"] == 1).any() else set()
        t = out["tension"][found]
        assert np.all((t >= lo - 1e-9) & (t <= hi + 1e-9))
        residual = np.einsum("nij,nj->ni", robot.wrench_matrix(p[found]), t) + robot.external_wrench(p[found])
        assert np.abs(residual).max(initial=0.0) < 1e-9
        # no point of the polygon is nearer t_ref: the projection is at least as near as the optimum's clip
        t_ref = np.clip(robot.t_ref_n, lo, hi)
        assert np.all(np.linalg.norm(t - t_ref, axis=1) >= np.linalg.norm(opt[found] - t_ref, axis=1) - 1e-9)
    assert seen == {"projected", "empty"}


def test_a_result_kept_is_never_overwritten_and_a_dropped_ones_memory_is_reused():
    """The compiled chain reuses the output arrays of its last large call (compiled_chain._outputs) only where
    nothing holds them: a kept result, or a view of one of its fields, keeps its values through later calls."""
    robot = CableRobot(make_machine("init_x"))
    p1, p2 = poses_from(12, 5000, 0.1, 0.05), poses_from(13, 5000, 0.1, 0.05)
    first = robot.inverse(p1)
    kept = first.motor_angle_rad.copy()
    again = robot.inverse(p2)  # `first` is held: new arrays
    np.testing.assert_array_equal(first.motor_angle_rad, kept)
    assert not np.shares_memory(first.motor_angle_rad, again.motor_angle_rad)
    column = again.tension_n[:, 3]  # a view of one field holds its base
    tensions = column.copy()
    del again
    third = robot.inverse(p1)
    np.testing.assert_array_equal(column, tensions)
    assert not np.shares_memory(third.tension_n, column)
    assert_same_inverse(third, robot.inverse_numpy(p1))
    address = third.motor_angle_rad.ctypes.data
    del column, third
    fourth = robot.inverse(p2)  # nothing holds the last call's arrays: they are filled again
    assert fourth.motor_angle_rad.ctypes.data == address
    assert_same_inverse(fourth, robot.inverse_numpy(p2))


@pytest.mark.parametrize("margin_n", [0.0, 30.0])
def test_the_qr_fallback_for_poses_the_kernel_cannot_factor_gives_the_kernels_answer(margin_n):
    """Poses whose W Wᵀ the kernel's Cholesky rejects go to tension.exact and the kernel at given tensions
    (CompiledChain._solve_by_qr). Given poses the kernel did solve, that path must say the same."""
    robot = ROBOTS[("optim", "layered")]
    cc = robot.compiled
    p = poses_from(14, 3000, 0.4, 0.3)
    ref = {k: v.copy() for k, v in cc.chain(p, None, True, margin_n).items() if isinstance(v, np.ndarray)}
    out = {k: v.copy() for k, v in ref.items()}
    bad = np.arange(0, len(p), 3)
    for k in out:
        if out[k].shape[0] == len(p):
            out[k][bad] = -7
    lo, hi = robot.t_min_n + margin_n, robot.t_max_n - margin_n
    cc._solve_by_qr(out, p[bad], bad, None, True, lo, hi, np.clip(robot.t_ref_n, lo, hi), False)
    assert {1, 0} <= set(ref["kind"][bad].tolist())
    for k in ("kind", "cable", "layer", "status"):
        np.testing.assert_array_equal(out[k], ref[k], err_msg=k)
    for k in ("tension", "theta", "radius", "wound", "torque", "free", "margin", "amount"):
        np.testing.assert_allclose(out[k], ref[k], rtol=1e-10, atol=1e-9, err_msg=k)
