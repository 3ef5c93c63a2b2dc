"""The platform's modes across the workspace (model/modes.py): the analytic stiffness against the twin's own
finite differences, a point mass on symmetric cables by hand, participation on a constructed system, damping
against the twin's linearised closed loop, and the map's interpolation error against a bound from its spacing."""

from __future__ import annotations

import io
import math
import os
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from machines import held_twin, machine_dict, machine_text, make_machine

import cdpr_printer.model.mode_cache as mode_cache
import cdpr_printer.model.modes as modes
from cdpr_printer.config.loader import parse_machine
from cdpr_printer.config.machine import Platform
from cdpr_printer.model import kernel
from cdpr_printer.model.mode_cache import cache_key, default_cache_dir
from cdpr_printer.model.modes import (
    ModeMap,
    modal_analysis,
    platform_modes,
    pose_jacobian,
    printing_box,
    stiffness_matrix,
)
from cdpr_printer.model.robot import CableRobot
from cdpr_printer.pose import angular_velocity, rotation_matrices
from cdpr_printer.twin.body import Twin, rotation_vector
from cdpr_printer.twin.stability import closed_loop_modes

PLATFORMS = ("init_x", "optim")


@pytest.fixture(scope="module")
def machines():
    return {name: make_machine(name) for name in PLATFORMS}


def box_pose(machine, frac, tilt_rad=(0.0, 0.0, 0.0)) -> np.ndarray:
    """A platform pose in the printing box: frac (3,) in [0, 1]³ of the box, orientation tilt_rad."""
    lo, hi = printing_box(machine)
    return np.concatenate([lo + (hi - lo) * np.asarray(frac, dtype=float), tilt_rad])


unit = st.floats(0.0, 1.0)
tilt = st.floats(-0.1, 0.1)  # rad, ≈ ±6°


@settings(max_examples=20, deadline=None)
@given(platform=st.sampled_from(PLATFORMS), frac=st.tuples(unit, unit, unit), abc=st.tuples(tilt, tilt, tilt))
def test_the_analytic_stiffness_is_the_twins_finite_difference(machines, platform, frac, abc):
    """K = W diag(k) Wᵀ + the pulleys' and tensions' geometric term, against central differences of the twin's
    own cable wrench (`Twin.stiffness`) with the motors where the host's tensions put them, at random poses."""
    m = machines[platform]
    pose = box_pose(m, frac, abc)
    robot = CableRobot(m)
    inv = robot.inverse(pose[None, :])
    elastic, geometric = stiffness_matrix(robot, pose[None, :], inv.tension_n, inv.free_length_m)
    twin = Twin(m)
    twin.set_rest(pose, inv.tension_n[0])
    k_fd = twin.stiffness()
    scale = np.abs(k_fd).max()
    # the geometric term is ~1 % of K: a relative error of 1e-7 of the whole checks it to 1e-5 of itself
    assert np.abs(elastic[0] + geometric[0] - k_fd).max() < 1e-7 * scale
    assert np.abs(geometric[0]).max() > 1e-3 * scale  # (it is there to be checked)


@settings(max_examples=15, deadline=None)
@given(platform=st.sampled_from(PLATFORMS), frac=st.tuples(unit, unit, unit), abc=st.tuples(tilt, tilt, tilt))
def test_the_frequencies_are_the_twins_modal_frequencies(machines, platform, frac, abc):
    m = machines[platform]
    pose = box_pose(m, frac, abc)
    robot = CableRobot(m)
    twin = Twin(m)
    twin.set_rest(pose, robot.inverse(pose[None, :]).tension_n[0])
    assert platform_modes(robot, pose[None, :]).freq_hz[0] == pytest.approx(twin.modal_frequencies(), rel=1e-6)


def point_mass_machine():
    """All eight anchors and the CoG at the platform origin, frame pulleys of (almost) no radius at the cube's
    corners: at the centre each cable runs along a cube diagonal, u_i = ±(1, 1, 1)/√3."""
    d = machine_dict(pulley_radius=0.01)
    p = d["platforms"]["init_x"]
    p["anchors"] = [[0.0, 0.0, 0.0]] * 8
    p["cog"] = [0.0, 0.0, 0.0]
    p["tool_offset"] = [0.0, 0.0, 0.0]
    return parse_machine(machine_text(d), "point.cfg", "init_x")


def test_a_point_mass_on_eight_diagonal_cables_rings_at_the_hand_derived_frequency():
    """By hand: cables 1–4 run along the diagonals of one regular tetrahedron, 5–8 along the other, and four
    such diagonals give Σ u uᵀ = 4/3 I; a straight cable of length L under tension t adds t (I − u uᵀ)/L.
    So K = (4/3 (k_1 + k_5) + 16/3 t/L) I (the two sets' winches differ, so do their free lengths and k) and
    f = √(K/m)/2π thrice; the rotations have no lever and no stiffness. Equal tensions t balance at the
    centre (gravity is the distribution's business, not this)."""
    m = point_mass_machine()
    robot = CableRobot(m)
    pose = np.zeros((1, 6))
    t = np.full((1, 8), 30.0)
    free = robot.inverse(pose, tensions_n=t).free_length_m[0]
    assert np.ptp(free[:4]) < 1e-9 and np.ptp(free[4:]) < 1e-9
    k1, k5 = m.material.axial_stiffness_n / free[0], m.material.axial_stiffness_n / free[4]
    span = math.sqrt(3.0) * 0.5  # anchor to a corner of the 1 m cube
    k_el = 4.0 / 3.0 * (k1 + k5)
    k_hand = k_el + 16.0 / 3.0 * 30.0 / span
    f_hand = math.sqrt(k_hand / m.platform.mass_kg) / (2 * math.pi)
    pm = platform_modes(robot, pose, tensions_n=t)
    r_p = float(robot.r_p[0, 0])  # with the cable's radius: the tangent point is off the corner by about that
    assert pm.freq_hz[0, 3:] == pytest.approx(f_hand, rel=5 * r_p / span)
    assert np.all(pm.freq_hz[0, :3] < 1e-3 * f_hand)
    # locked damping, by hand: the loss acts on the elastic part only
    eta = m.twin.cable_loss_factor
    assert pm.locked_damping_ratio[0, 3:] == pytest.approx(0.5 * eta * k_el / k_hand, rel=1e-3)
    # the translations: each mode all x y z, no rotation; an acceleration along x excites x's whole mass
    assert np.abs(pm.shapes[0, 3:, 3:]).max() < 1e-6
    assert pm.participation[0, 3:, :3].sum(axis=0) == pytest.approx(m.platform.mass_kg, rel=1e-9)


def constructed_platform(cog=(0.0, 0.0, 0.0)) -> Platform:
    return Platform(name="test", mass_kg=2.0, cog_m=np.array(cog), inertia_kg_m2=np.diag([0.01, 0.02, 0.03]),
                    anchors_m=np.zeros((8, 3)), tool_offset_m=np.zeros(3))


def test_participation_picks_the_mode_that_carries_most_of_an_axis():
    """A constructed system: modes A (10 Hz) and B (40 Hz) share x and b, mass-normalised shapes
    (cos θ, sin θ) and (−sin θ, cos θ) in M^{1/2} coordinates, θ = 30°, the other axes alone. By hand:
    x's effective mass is m cos²θ = 0.75 m in A and 0.25 m in B, b's is I_yy sin²θ in A and I_yy cos²θ in B:
    x picks A, b picks B, although A is lower for both."""
    plat = constructed_platform()
    th = math.radians(30.0)
    v = np.eye(6)
    v[[0, 4], 0] = math.cos(th), math.sin(th)  # mode A
    v[[0, 4], 4] = -math.sin(th), math.cos(th)  # mode B
    omega2 = (2 * math.pi * np.array([10.0, 20.0, 25.0, 30.0, 40.0, 50.0])) ** 2
    m_half = np.diag(np.sqrt([2.0, 2.0, 2.0, 0.01, 0.02, 0.03]))
    k = m_half @ v @ np.diag(omega2) @ v.T @ m_half
    freq, _shapes, part, _phi = modal_analysis(plat, np.zeros((1, 6)), k[None])
    assert freq[0] == pytest.approx([10.0, 20.0, 25.0, 30.0, 40.0, 50.0])
    assert part[0, 0, 0] == pytest.approx(0.75 * 2.0) and part[0, 4, 0] == pytest.approx(0.25 * 2.0)
    assert part[0, 0, 4] == pytest.approx(0.25 * 0.02) and part[0, 4, 4] == pytest.approx(0.75 * 0.02)
    pick = np.argmax(part[0], axis=0)
    assert pick[0] == 0 and pick[4] == 4 and list(pick[[1, 2, 3, 5]]) == [1, 2, 3, 5]


def test_an_offset_cog_gives_roll_the_parallel_axis_mass():
    """Σ_n Γ²_n,a (all modes' effective mass for an acceleration in roll about the platform origin) is the
    roll inertia about the origin, I_xx + m h² for a CoG h above it (parallel axes), whatever K is."""
    h = 0.031
    plat = constructed_platform(cog=(0.0, 0.0, h))
    rng = np.random.default_rng(3)
    a = rng.normal(size=(6, 6))
    _f, _s, part, _phi = modal_analysis(plat, np.zeros((1, 6)), (a @ a.T + 6 * np.eye(6))[None])
    total = part[0].sum(axis=0)
    assert total[3] == pytest.approx(0.01 + 2.0 * h * h, rel=1e-9)
    assert total[4] == pytest.approx(0.02 + 2.0 * h * h, rel=1e-9)
    assert total[5] == pytest.approx(0.03, rel=1e-9) and total[:3] == pytest.approx([2.0, 2.0, 2.0], rel=1e-9)


@pytest.mark.parametrize("platform", PLATFORMS)
def test_damping_and_frequencies_follow_the_twins_closed_loop(machines, platform):
    """The twin's linearised loop (platform, ropes with their loss branches, Table 3's cascade, CSP hold)
    rings at the locked frequencies within 1 % and with the damping the series rope–servo model gives,
    within 0.2 % of ζ (the servo takes ≈ 1 % from the modes below 29 Hz: η/2 would be 2 %)."""
    m = machines[platform]
    robot = CableRobot(m)
    for frac in ((0.5, 0.5, 0.5), (1.0, 0.0, 0.0)):
        pose = box_pose(m, frac)
        pm = platform_modes(robot, pose[None, :])
        closed = np.array(closed_loop_modes(m, pose).modes(max_hz=100.0))
        closed = closed[closed[:, 1] < 0.1]  # the platform's; the servo's own poles are damped ≈ 0.7
        assert len(closed) == 6
        assert closed[:, 0] == pytest.approx(pm.freq_hz[0], rel=0.01)
        assert np.abs(closed[:, 1] - pm.damping_ratio[0]).max() < 0.002, (closed[:, 1], pm.damping_ratio[0])
        assert pm.damping_ratio[0, 0] < 0.015 < pm.locked_damping_ratio[0, 0]


@pytest.fixture(scope="module")
def coarse_maps(machines):
    return {name: ModeMap.build(m, grid=(7, 6, 7)) for name, m in machines.items()}


def curvature_bound(robot, lo_corner, step):
    """(6 modes,) Σ_i h_i²/8 · max |∂²f/∂x_i²| over one cell (trilinear interpolation's error bound), the second
    derivatives from the exact model's second differences (step h_i/2) on the 9 lines of the cell along each
    axis; per sorted mode, and the exact axis modes at the cell's 27 points."""
    g = np.stack(np.meshgrid(*[lo_corner[i] + step[i] * np.array([0.0, 0.5, 1.0]) for i in range(3)],
                             indexing="ij"), axis=-1).reshape(-1, 3)
    poses = np.zeros((27, 6))
    poses[:, :3] = g
    pm = platform_modes(robot, poses)
    f = pm.freq_hz.reshape(3, 3, 3, 6)
    bound = np.zeros(6)
    for i in range(3):
        fi = np.moveaxis(f, i, 0)
        d2 = np.abs(fi[0] - 2 * fi[1] + fi[2]) / (0.5 * step[i]) ** 2
        bound += step[i] ** 2 / 8.0 * d2.max(axis=(0, 1))
    return 2.0 * bound + 1e-6, pm.axis_mode  # 2: the curvature varies inside the cell


@settings(max_examples=25, deadline=None)
@given(platform=st.sampled_from(PLATFORMS), frac=st.tuples(unit, unit, unit))
def test_the_interpolation_error_stays_below_the_bound_of_the_grid_spacing(machines, coarse_maps, platform, frac):
    """Between the nodes of a 50 × 60 × 50 mm grid the interpolated frequencies (the six sorted modes, and each axis's
    mode where the exact model picks the same mode at all of the cell's points) are within the trilinear
    bound Σ h²/8 · |f''| of the exact model. The bound is 0.1–4 % of the frequency (largest where two modes
    pass close); the error measured at 80 random poses is at most 0.44 of it, 0.18 in the median."""
    m = machines[platform]
    mm = coarse_maps[platform]
    pose = box_pose(m, frac)
    cell = np.minimum(((pose[:3] - mm._lo) / mm._step).astype(int), np.array(mm.shape) - 2)
    bound, picks = curvature_bound(mm.robot, mm._lo + cell * mm._step, mm._step)
    exact = platform_modes(mm.robot, pose[None, :])
    sorted_err = np.abs(mm.interpolate(pose[None, :])[0, :6] - exact.freq_hz[0])
    assert np.all(sorted_err <= bound), (sorted_err, bound)
    assert np.all(bound < 0.05 * exact.freq_hz[0])  # a useful map at 50 mm
    f_map, z_map = mm.axis_modes(pose[None, :])
    f_exact, z_exact = exact.per_axis()
    steady = np.all(picks == picks[0], axis=0)  # axes whose mode does not change inside this cell
    mode = exact.axis_mode[0]
    assert np.all(np.abs(f_map[0] - f_exact[0])[steady] <= bound[mode][steady])
    assert np.all(np.abs(z_map[0] - z_exact[0])[steady] < 5e-4)


def test_at_the_nodes_the_map_is_the_exact_model(machines, coarse_maps):
    for name, mm in coarse_maps.items():
        lo, hi = printing_box(machines[name])
        nodes = np.stack(np.meshgrid(*mm.axes_m, indexing="ij"), axis=-1).reshape(-1, 3)[::7]
        poses = np.zeros((len(nodes), 6))
        poses[:, :3] = nodes
        f_exact, z_exact = platform_modes(mm.robot, poses).per_axis()
        f_map, z_map = mm.axis_modes(poses)
        assert f_map == pytest.approx(f_exact, abs=1e-9) and z_map == pytest.approx(z_exact, abs=1e-12)
        assert mm.axes_m[0][0] == lo[0] and mm.axes_m[2][-1] == hi[2]
        freq, zeta, shapes = mm.modes_at(poses[3])
        assert freq == pytest.approx(np.sort(freq)) and shapes.shape == (6, 6) and zeta.shape == (6,)


def test_outside_the_box_the_map_holds_its_edge_value(coarse_maps):
    mm = coarse_maps["optim"]
    edge = np.array([[mm.axes_m[0][-1], 0.0, mm.axes_m[2][0], 0.0, 0.0, 0.0]])
    out = edge + np.array([[0.2, 0.0, -0.3, 0.0, 0.0, 0.0]])
    assert mm.axis_modes(out)[0] == pytest.approx(mm.axis_modes(edge)[0])


def test_build_names_what_it_accepts(machines):
    with pytest.raises(ValueError, match="preload"):
        ModeMap.build(machines["optim"], tensions="dynamic")
    with pytest.raises(ValueError, match="at least 2"):
        ModeMap.build(machines["optim"], grid=(7, 1, 7))


def kick_response(machine, pose, axis: int, rate: float, duration_s: float = 1.6):
    """The twin at rest at `pose` with its drives holding (Table 3 cascade, DirectDrives), kicked with a pose
    rate `rate` (m/s or rad/s) along `axis`: that pose coordinate's deviation every bus period, and the period."""
    twin, drv, hold = held_twin(machine, pose)
    p0 = twin.pose.copy()
    rates = np.zeros(6)
    rates[axis] = rate
    w = angular_velocity(p0[None, :], rates[None, :])[0]
    twin.w_b = twin.w_b + twin.R.T @ w
    twin.v = twin.v + rates[:3] + np.cross(w, twin.R @ twin.cog_b)
    out = []
    for _ in range(int(round(duration_s / drv.period_s))):
        drv.cycle(hold)
        out.append(twin.pose[axis] - p0[axis])
    return np.array(out), drv.period_s


def damped_components(y, dt_s, order: int = 12):
    """Matrix pencil: the damped sinusoids in y (T,): (freq_hz, ζ, amplitude) of each above 5 Hz, strongest first."""
    y = y - y.mean()
    n = len(y)
    rows = n // 3
    hankel = np.lib.stride_tricks.sliding_window_view(y, rows + 1)
    v = np.linalg.svd(hankel, full_matrices=False)[2][:order].conj().T
    s = np.log(np.linalg.eigvals(np.linalg.pinv(v[:-1]) @ v[1:]).astype(complex)) / dt_s
    s = s[s.imag > 2 * math.pi * 5.0]
    t = np.arange(n) * dt_s
    basis = np.concatenate([np.exp(np.outer(t, s)), np.exp(np.outer(t, s.conj()))], axis=1)
    amp = np.abs(np.linalg.lstsq(basis, y, rcond=None)[0][:len(s)])
    order_ = np.argsort(-amp)
    return [(float(s[i].imag / (2 * math.pi)), float(-s[i].real / abs(s[i])), float(amp[i])) for i in order_]


def test_a_kicked_platform_rings_at_the_maps_frequency_and_damping(machines):
    """The nonlinear twin with its drives, kicked along x: init_x rings at the one mode the map gives for x;
    optim's x splits between its two lowest modes (12 and 15 Hz, the two largest shares of `all_modes`). The
    components' frequency and damping, read from the pose by a matrix pencil, are the map's within 1 % and
    0.2 % of ζ: the closed-loop modes, not the locked ζ = η/2 = 2 %."""
    for name, n_modes in (("init_x", 1), ("optim", 2)):
        m = machines[name]
        mm = ModeMap.build(m)
        pose = box_pose(m, (0.5, 0.5, 0.5))
        y, dt = kick_response(m, pose, 0, 2e-3)
        rings = damped_components(y, dt)[:n_modes]
        freq, zeta, share = mm.all_modes(pose[None, :])
        strongest = np.argsort(-share[0, :, 0])[:n_modes]
        for (f, z, _a), k in zip(sorted(rings), sorted(strongest), strict=True):
            assert f == pytest.approx(freq[0, k], rel=0.01)
            assert abs(z - zeta[0, k]) < 0.002
        if n_modes == 1:
            assert mm.axis_modes(pose[None, :])[0][0, 0] == pytest.approx(rings[0][0], rel=0.01)


def test_all_modes_shares_sum_to_one_and_agree_with_axis_modes(coarse_maps, machines):
    mm = coarse_maps["optim"]
    rng = np.random.default_rng(7)
    poses = np.array([box_pose(machines["optim"], f) for f in rng.random((50, 3))])
    freq, zeta, share = mm.all_modes(poses)
    assert share.sum(axis=1) == pytest.approx(np.ones((50, 6)), abs=1e-9)
    pick = np.argmax(share, axis=1)
    f_axis, z_axis = mm.axis_modes(poses)
    assert f_axis == pytest.approx(np.take_along_axis(freq, pick, axis=1))
    assert z_axis == pytest.approx(np.take_along_axis(zeta, pick, axis=1))


@settings(max_examples=20, deadline=None)
@given(abc=st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-1.0, 1.0)))
def test_the_pose_jacobian_is_the_derivative_of_cog_and_rotation(abc):
    """T = ∂[c, φ]/∂p against central differences of the CoG position p[:3] + R(p) cog and of the rotation
    vector of R(p + δ) R(p)ᵀ (`twin.body.rotation_vector`), at tilted poses where E is not the identity."""
    plat = constructed_platform(cog=(0.01, -0.02, 0.031))
    pose = np.array([0.1, -0.05, 0.02, *abc])
    rot = rotation_matrices(pose[None, :])[0]
    eps = 1e-6
    fd = np.empty((6, 6))
    for j in range(6):
        cols = []
        for sgn in (1.0, -1.0):
            q = pose.copy()
            q[j] += sgn * eps
            r = rotation_matrices(q[None, :])[0]
            cols.append(np.concatenate([q[:3] + r @ plat.cog_m, rotation_vector(r @ rot.T)]))
        fd[:, j] = (cols[0] - cols[1]) / (2 * eps)
    assert pose_jacobian(plat, pose[None, :])[0] == pytest.approx(fd, abs=1e-8)


def test_a_preload_level_is_the_twins_modes_at_that_level(machines):
    """ModeMap.build(preload_n=…) (a SET_PRELOAD level) uses the distribution about that reference: its exact
    modes are the twin's at rest with the tensions a robot at that level streams, and they differ from 30 N's
    (the tensions' geometric stiffness moves the rotational modes)."""
    m = machines["init_x"]
    pose = box_pose(m, (0.3, 0.6, 0.4))
    robot = CableRobot(m)
    robot.t_ref_n = 60.0
    t60 = robot.inverse(pose[None, :]).tension_n[0]
    twin = Twin(m)
    twin.set_rest(pose, t60)
    high = ModeMap.build(m, grid=2, preload_n=60.0).modes_at(pose)[0]
    assert high == pytest.approx(twin.modal_frequencies(), rel=1e-6)
    assert np.abs(high - ModeMap.build(m, grid=2).modes_at(pose)[0]).max() > 0.05


@settings(max_examples=20, deadline=None)
@given(platform=st.sampled_from(PLATFORMS), frac=st.tuples(st.floats(-0.3, 1.3), st.floats(-0.3, 1.3),
                                                           st.floats(-0.3, 1.3)))
def test_lowest_freq_hz_bounds_every_interpolated_mode_and_is_a_nodes_exact_lowest(machines, coarse_maps, platform,
                                                                                   frac):
    # the input shaper sizes its common delay by it: no frequency a query gives (inside the box or clamped
    # outside it) may fall below it, and it is the lowest mode of the exact model at one of the nodes
    mm = coarse_maps[platform]
    pose = box_pose(machines[platform], frac)
    f_axes, _ = mm.axis_modes(pose[None, :])
    f_all, _, _ = mm.all_modes(pose[None, :])
    assert f_axes.min() >= mm.lowest_freq_hz - 1e-12 and f_all.min() >= mm.lowest_freq_hz - 1e-12
    nodes = np.stack(np.meshgrid(*mm.axes_m, indexing="ij"), axis=-1).reshape(-1, 3)
    poses = np.zeros((len(nodes), 6))
    poses[:, :3] = nodes
    assert platform_modes(mm.robot, poses).freq_hz[:, 0].min() == pytest.approx(mm.lowest_freq_hz, abs=1e-9)


# --- the cache ---------------------------------------------------------------------------------------------


def same_map(a, b):
    """Two maps hold the same nodes and the same cell picks, bit for bit."""
    assert a.shape == b.shape and all(np.array_equal(x, y) for x, y in zip(a.axes_m, b.axes_m, strict=True))
    assert np.array_equal(a._table, b._table)
    assert np.array_equal(a._cell_modes, b._cell_modes) and np.array_equal(a._cell_decided, b._cell_decided)


def test_a_cached_map_is_the_built_map_and_the_next_call_reads_it(machines, tmp_path, monkeypatch):
    m = machines["optim"]
    built = ModeMap.build(m, grid=(5, 4, 5))
    first = ModeMap.cached(m, grid=(5, 4, 5), cache_dir=tmp_path)
    same_map(first, built)
    assert [p.name for p in tmp_path.iterdir()] == [f"{cache_key(m, 'preload', (5, 4, 5), None)}.npz"]

    def no_model(*_a, **_k):
        raise AssertionError("the map was built, not read")

    monkeypatch.setattr(modes, "platform_modes", no_model)
    again = ModeMap.cached(m, grid=(5, 4, 5), cache_dir=tmp_path)
    same_map(again, built)
    poses = np.array([box_pose(m, f) for f in np.random.default_rng(5).random((40, 3))])
    assert np.array_equal(np.stack(again.axis_modes(poses)), np.stack(built.axis_modes(poses)))
    with pytest.raises(AssertionError, match="built"):  # (the patch is what stands between them)
        ModeMap.cached(m, grid=(5, 4, 6), cache_dir=tmp_path)
    monkeypatch.undo()
    assert np.array_equal(again.modes_at(poses[0])[0], built.modes_at(poses[0])[0])  # the same robot behind it


def test_the_cache_key_follows_every_input_and_is_the_same_in_another_process(tmp_path, monkeypatch):
    """A map is only read back for the very inputs it was built from: another value anywhere in the machine
    (here the rope's stiffness or the preload), another grid, another platform, the compiled inverse loaded
    or not change the key; the same machine.cfg loaded again, here or in a fresh process (another hash seed,
    the compiled inverse not loaded, as in a fresh `check`), gives the same key."""
    monkeypatch.setattr(kernel, "loaded", lambda: False)  # as in the fresh process (earlier tests may load it)
    cfg = tmp_path / "machine.cfg"
    cfg.write_text(machine_text())
    m = parse_machine(cfg.read_text(), str(cfg), "init_x")
    key = cache_key(m, "preload", (13, 13, 13), None)
    assert cache_key(parse_machine(cfg.read_text(), "elsewhere.cfg", "init_x"), "preload", (13, 13, 13), None) == key
    stiffer = replace(m, material=replace(m.material, youngs_modulus_pa=m.material.youngs_modulus_pa * (1 + 1e-12)))
    others = {cache_key(stiffer, "preload", (13, 13, 13), None), cache_key(m, "preload", (13, 13, 12), None),
              cache_key(m, "preload", (13, 13, 13), 30.0), cache_key(m, "preload", (13, 13, 13), np.full(8, 30.0)),
              cache_key(m.with_platform("optim"), "preload", (13, 13, 13), None)}
    with monkeypatch.context() as jit:
        jit.setattr(kernel, "loaded", lambda: True)
        others.add(cache_key(m, "preload", (13, 13, 13), None))
    assert len(others) == 6 and key not in others
    script = ("import sys; from cdpr_printer.config.loader import parse_machine; "
              "from cdpr_printer.model.mode_cache import cache_key; "
              "print(cache_key(parse_machine(open(sys.argv[1]).read(), sys.argv[1], 'init_x'), 'preload', "
              "(13, 13, 13), None))")
    env = {**os.environ, "PYTHONHASHSEED": "12345", "PYTHONPATH": os.pathsep.join(sys.path)}
    out = subprocess.run([sys.executable, "-c", script, str(cfg)], capture_output=True, text=True, check=True, env=env)
    assert out.stdout.strip() == key


def corruptions(good: bytes, key: str, counts: tuple) -> dict:
    """Broken cache files: {what: bytes}."""
    flipped = bytearray(good)
    flipped[len(good) // 2] ^= 0x40  # inside the table's stored bytes: its CRC-32 no longer matches
    out = {"empty": b"", "truncated": good[: len(good) // 2], "not a zip": b"PK\x03\x04" + b"x" * 500,
           "a flipped bit": bytes(flipped)}
    cells = (counts[0] - 1) * (counts[1] - 1) * (counts[2] - 1)
    for what, arrays in {
        "another key": dict(key="0" * 64, table=np.zeros(counts + (48,))),
        "a wrong shape": dict(key=key, table=np.zeros(counts[:2] + (48,))),
        "a NaN": dict(key=key, table=np.full(counts + (48,), np.nan)),
        "a missing array": dict(key=key, table=np.zeros(counts + (48,))),
        "ints": dict(key=key, table=np.zeros(counts + (48,), dtype=np.int64)),
    }.items():
        if what not in ("a missing array",):
            arrays |= dict(cell_modes=np.zeros((cells, 8, 12)), cell_decided=np.zeros(cells, dtype=bool))
        buf = io.BytesIO()
        np.savez(buf, **{k: np.asarray(v) for k, v in arrays.items()})
        out[what] = buf.getvalue()
    return out


def test_a_broken_or_foreign_cache_file_is_built_anew_and_replaced(machines, tmp_path):
    m = machines["init_x"]
    counts = (4, 3, 4)
    built = ModeMap.build(m, grid=counts)
    ModeMap.cached(m, grid=counts, cache_dir=tmp_path)
    (path,) = tmp_path.iterdir()
    good = path.read_bytes()
    key = path.stem
    for what, data in corruptions(good, key, counts).items():
        path.write_bytes(data)
        same_map(ModeMap.cached(m, grid=counts, cache_dir=tmp_path), built)
        assert path.read_bytes() == good, what  # replaced by the whole map
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]  # no temporary file left behind


def test_a_cache_that_cannot_be_written_still_gives_the_map(machines, tmp_path):
    m = machines["init_x"]
    blocked = tmp_path / "a file"
    blocked.write_text("not a directory")
    same_map(ModeMap.cached(m, grid=3, cache_dir=blocked / "maps"), ModeMap.build(m, grid=3))
    assert blocked.read_text() == "not a directory"


def test_the_cache_keeps_its_most_recent_maps_only(machines, tmp_path, monkeypatch):
    monkeypatch.setattr(mode_cache, "CACHE_ENTRIES", 3)
    m = machines["init_x"]
    grids = [(2, 2, n) for n in range(2, 7)]
    for i, g in enumerate(grids):
        ModeMap.cached(m, grid=g, cache_dir=tmp_path)
        os.utime(tmp_path / f"{cache_key(m, 'preload', g, None)}.npz", (1e9 + i, 1e9 + i))  # written in this order
    kept = {p.stem for p in tmp_path.iterdir()}
    assert kept == {cache_key(m, "preload", g, None) for g in grids[-3:]}


def test_where_the_cache_is(monkeypatch, tmp_path):
    monkeypatch.delenv("CDPR_PRINTER_NO_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_cache_dir() == tmp_path / "cdpr-printer" / "mode-maps"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_cache_dir() == tmp_path / "home" / ".cache" / "cdpr-printer" / "mode-maps"
    monkeypatch.setenv("CDPR_PRINTER_NO_CACHE", "1")
    assert default_cache_dir() is None
