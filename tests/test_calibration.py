"""Calibration of §3.3: each fit, on synthetic measurements from a known truth plus seeded noise (21 µm
tracker, 0.2 mm draw-wire), recovers that truth within a stated tolerance; degenerate input (collinear,
too few, NaN, too short a sweep) is a clear error, not a wrong answer; the CSV readers and the
`calibrate` commands name the file and line of a bad row and write machine.cfg only when asked."""

from __future__ import annotations

import json
import os
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from machines import make_machine
from scipy.spatial.transform import Rotation
from test_cfg_writer import CFG

from cdpr_printer.calibration import frame as cal_frame
from cdpr_printer.calibration import platform_pose as cal_pose
from cdpr_printer.calibration import preload as cal_preload
from cdpr_printer.calibration import pulley as cal_pulley
from cdpr_printer.calibration import tables
from cdpr_printer.calibration import winding as cal_winding
from cdpr_printer.calibration.fitting import fit_circle, fit_plane, fit_rigid
from cdpr_printer.cli.calibrate import main
from cdpr_printer.config.loader import load_machine
from cdpr_printer.errors import CalibrationError, ConfigError
from cdpr_printer.model.robot import CableRobot
from cdpr_printer.model.winch import radius_profile
from cdpr_printer.pose import rotation_matrices

MM, DEG = 1e-3, np.pi / 180
TRACKER_M = 21e-6
SENSOR_M = 0.2e-3
# the six fixed frame points (Figure 1), robot frame, m
FRAME_POINTS = np.array([[500, 500, -520], [500, -500, -520], [-500, -500, -520], [-500, 500, -520],
                         [520, 0, 480], [-520, 30, 480]]) * MM


def _basis(n):
    n = n / np.linalg.norm(n)
    e1 = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    return n, e1, np.cross(n, e1)


def circle_points(centre, normal, radius, angles_deg, rng, noise=TRACKER_M):
    n, e1, e2 = _basis(np.asarray(normal, dtype=float))
    t = np.radians(angles_deg)[:, None]
    p = np.asarray(centre) + radius * (np.cos(t) * e1 + np.sin(t) * e2)
    return p + rng.normal(0.0, noise, p.shape)


def angle_between_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))


# --- rigid transform / frame registration ------------------------------------------------------------

def test_frame_registration_recovers_the_tracker_transform_within_tracker_noise():
    worst_t, worst_r = 0.0, 0.0
    for seed in range(20):
        rng = np.random.default_rng(seed)
        rot = Rotation.random(random_state=seed).as_matrix()
        t = rng.uniform(-2, 2, 3)
        # tracker coordinates of the points: robot = R·tracker + t
        tracker = (FRAME_POINTS - t) @ rot + rng.normal(0, TRACKER_M, FRAME_POINTS.shape)
        reg = cal_frame.register_frame([f"F{i}" for i in range(6)], tracker, FRAME_POINTS)
        corners = np.array(np.meshgrid([-0.5, 0.5], [-0.5, 0.5], [-0.5, 0.5])).reshape(3, -1).T
        true_tracker = (corners - t) @ rot
        worst_t = max(worst_t, np.max(np.linalg.norm(reg.transform.apply(true_tracker) - corners, axis=1)))
        worst_r = max(worst_r, np.degrees(Rotation.from_matrix(reg.transform.rotation @ rot.T).magnitude()))
        assert reg.fit.rms_m < 3 * TRACKER_M
    # robot-frame error at the cube's corners from 6 points with σ = 21 µm per axis: measured ≤ 57 µm
    assert worst_t < 80e-6
    assert worst_r < 0.005  # degrees; measured ~0.002°


def test_rigid_fit_is_exact_without_noise_and_never_a_reflection():
    rot = Rotation.from_euler("xyz", [10, -20, 170], degrees=True).as_matrix()
    fit = fit_rigid(FRAME_POINTS, FRAME_POINTS @ rot.T + [0.1, 0.2, 0.3])
    assert np.allclose(fit.transform.rotation, rot, atol=1e-12) and fit.rms_m < 1e-12
    mirrored = FRAME_POINTS * [1, 1, -1]
    fit = fit_rigid(FRAME_POINTS, mirrored)
    assert np.isclose(np.linalg.det(fit.transform.rotation), 1.0) and fit.rms_m > 0.1


@pytest.mark.parametrize("points, message", [
    (np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2], [3, 3, 3.0]]), "collinear"),
    (np.array([[0, 0, 0], [1, 0, 0.0]]), "at least 3"),
    (np.array([[0, 0, 0], [1, 0, 0], [0, np.nan, 0]]), "point 3 is not finite"),
])
def test_rigid_fit_rejects_degenerate_points(points, message):
    with pytest.raises(CalibrationError, match=message):
        fit_rigid(points, points)


def test_rigid_fit_rejects_unequal_point_counts():
    with pytest.raises(CalibrationError, match="6 source points but 5 target"):
        fit_rigid(FRAME_POINTS, FRAME_POINTS[:5])


# --- plane and circle: pulley (Figure 17) and winch axis (Figure 18) -------------------------------

def test_pulley_centre_within_50_um_and_axis_within_0_2_deg():
    worst_c, worst_a = 0.0, 0.0
    for seed in range(30):
        rng = np.random.default_rng(100 + seed)
        centre = np.array([0.5, -0.5, 0.5]) + rng.normal(0, 0.005, 3)
        axis = np.array([0, 0, 1.0]) + rng.normal(0, 0.02, 3)
        pts = circle_points(centre, axis, 0.025, np.linspace(0, 300, 12) + rng.uniform(0, 360), rng)
        p = cal_pulley.calibrate_pulley(1, pts, axis_hint=[0, 0, 1], x_direction_hint=[-1, 1, 0])
        worst_c = max(worst_c, np.linalg.norm(p.position_m - centre))
        worst_a = max(worst_a, angle_between_deg(p.axis, axis))
        assert p.circle.rms_m < 3 * TRACKER_M
        assert abs(np.dot(p.x_direction, p.axis)) < 1e-12 and np.dot(p.x_direction, [-1, 1, 0]) > 0
    assert worst_c < 50e-6  # measured: 26 µm worst of 30 (1-σ ≈ 8 µm per axis)
    assert worst_a < 0.2  # measured: 0.06°


def test_pulley_axis_sign_follows_the_hint_and_the_adapter_offset_moves_P_along_it():
    rng = np.random.default_rng(5)
    pts = circle_points([0.5, 0.5, -0.5], [0, 0, 1], 0.02, np.arange(0, 360, 30), rng, noise=0.0)
    down = cal_pulley.calibrate_pulley(4, pts, axis_hint=[0, 0, -1], axis_offset_m=0.01)
    assert np.allclose(down.axis, [0, 0, -1], atol=1e-9)
    assert np.allclose(down.position_m, [0.5, 0.5, -0.51], atol=1e-9)
    assert down.config_updates() == {"cables[4].pulley.position": [500.0, 500.0, -510.0],
                                     "cables[4].pulley.axis": [0.0, 0.0, -1.0]}


def test_the_circle_fit_reports_an_honest_centre_uncertainty():
    errs, sig = [], []
    for seed in range(200):
        rng = np.random.default_rng(seed)
        c = fit_circle(circle_points([0, 0, 0], [0.1, 0.2, 1], 0.025, np.linspace(0, 300, 12), rng))
        errs.append(c.centre_m)
        sig.append(c.centre_sigma_m)
    ratio = np.std(errs, axis=0) / np.mean(sig, axis=0)
    assert np.all((ratio > 0.8) & (ratio < 1.25))


def test_winch_axis_from_four_disk_points():
    worst = 0.0
    for seed in range(20):
        rng = np.random.default_rng(200 + seed)
        centre = np.array([0.7, 0.6, 0.4])
        axis = np.array([1.0, -1.0, 0.0])
        pts = circle_points(centre, axis, 0.055, np.array([0, 90, 180, 270.0]) + 17, rng)
        w = cal_pulley.calibrate_winch_axis(0, pts, axis_hint=axis)
        worst = max(worst, np.linalg.norm(w.centre_m - centre))
        assert angle_between_deg(w.axis, axis) < 0.2
        assert angle_between_deg(w.zero_direction, pts[0] - centre) < 0.2
    assert worst < 50e-6  # measured: 37 µm worst of 20 (4 points, radius 55 mm)


@pytest.mark.parametrize("points, message", [
    (np.column_stack([np.linspace(0, 0.1, 6), np.zeros(6), np.zeros(6)]), "collinear"),
    (circle_points([0, 0, 0], [0, 0, 1], 0.02, np.array([0, 120, 240.0]), np.random.default_rng(0)),
     "at least 4"),
    (np.vstack([circle_points([0, 0, 0], [0, 0, 1], 0.02, np.arange(0, 360, 45.0), np.random.default_rng(0)),
                [[np.nan, 0, 0]]]), "not finite"),
    (circle_points([0, 0, 0], [0, 0, 1], 0.02, np.linspace(0, 5, 8), np.random.default_rng(0), noise=0.0),
     "cover only"),
])
def test_circle_fit_rejects_degenerate_points(points, message):
    with pytest.raises(CalibrationError, match=message):
        cal_pulley.calibrate_pulley(0, points, axis_hint=[0, 0, 1])


def test_a_plane_needs_three_points_off_a_line():
    pl = fit_plane(np.array([[0, 0, 1], [1, 0, 1], [0, 1, 1.0]]))
    assert np.allclose(np.abs(pl.normal), [0, 0, 1]) and pl.rms_m < 1e-15
    with pytest.raises(CalibrationError, match="collinear"):
        fit_plane(np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]]))


# --- winding pattern (§3.3.2) ------------------------------------------------------------------------

PHASES = [(0, 500), (500, 1000), (1000, 1500)]  # degrees, every 5° (the sensor's 750 mm stroke)


def draw_wire(winch, rng, noise_m=0.1e-3, resolution_m=SENSOR_M):
    """Samples of the three phases: reading = offset − W(θ), quantised to the resolution."""
    th = np.concatenate([np.arange(a, b + 1, 5.0) for a, b in PHASES]) * DEG
    phase = np.repeat([str(k + 1) for k in range(len(PHASES))], [len(np.arange(a, b + 1, 5)) for a, b in PHASES])
    offsets = {"1": 0.7, "2": 0.45, "3": 0.1}
    y = np.array([offsets[p] for p in phase]) - radius_profile(winch).wound_length(th)
    if noise_m:
        y = y + rng.normal(0, noise_m, y.shape)
    if resolution_m:
        y = np.round(y / resolution_m) * resolution_m
    return th, y, phase


def shifted(winch, deg):
    return replace(winch, theta_start_rad=winch.theta_start_rad + deg * DEG,
                   theta_end_rad=winch.theta_end_rad + deg * DEG)


def test_winding_fit_recovers_table_4_exactly_without_noise():
    m = make_machine()
    for i, c in enumerate(m.cables):
        th, y, ph = draw_wire(c.winch, None, noise_m=0.0, resolution_m=0.0)
        fit = cal_winding.fit_winding(i, shifted(c.winch, 37.0), th, y, ph)  # start far off: the scan finds it
        assert abs(fit.winch.theta_start_rad - c.winch.theta_start_rad) < 1e-3 * DEG
        assert abs(fit.winch.theta_end_rad - c.winch.theta_end_rad) < 1e-3 * DEG
        assert np.sqrt(np.mean(fit.layer_residual_m**2)) < 1e-9


def test_winding_fit_with_sensor_noise_recovers_theta_start_within_4_deg():
    m = make_machine()
    rng = np.random.default_rng(42)
    worst = 0.0
    for i, c in enumerate(m.cables):
        th, y, ph = draw_wire(c.winch, rng)
        fit = cal_winding.fit_winding(i, shifted(c.winch, -150.0), th, y, ph)
        d = fit.to_json()
        err = abs(fit.winch.theta_start_rad - c.winch.theta_start_rad) / DEG
        worst = max(worst, err)
        assert err < 3.5 * d["sigma"]["theta_start_deg"]
        assert d["after"]["rms_mm"] < 0.2 and d["within_resolution"]  # Figure 20: of the sensor's order
        assert d["before"]["rms_mm"] > 10 * d["after"]["rms_mm"]  # Figure 19: eq. 33 drifts by layers
        assert fit.sign == -1
    assert worst < 4.0  # measured: 2.7° worst of 8 (1-σ ≈ 1.5°: 5° steps, 0.1 mm noise, 0.2 mm resolution)


def test_winding_fit_picks_the_right_turn_for_a_transition_past_360_deg():
    m = make_machine()
    w = m.cables[4].winch  # Table 4: θ_start 385.11°, first overlap after a full turn
    th, y, ph = draw_wire(w, np.random.default_rng(3))
    for start in (-360.0, 360.0, 180.0):
        fit = cal_winding.fit_winding(4, shifted(w, start), th, y, ph)
        assert abs(fit.winch.theta_start_rad / DEG - 385.11) < 4.0


def test_winding_fit_with_free_radius_recovers_the_layer_0_radius():
    m = make_machine()
    truth = replace(m.cables[2].winch, disk_radius_m=m.cables[2].winch.disk_radius_m + 0.05 * MM)
    th, y, ph = draw_wire(truth, np.random.default_rng(9), noise_m=0.05e-3)
    fit = cal_winding.fit_winding(2, m.cables[2].winch, th, y, ph, fit_radius=True)
    assert abs(fit.winch.r_init_m - truth.r_init_m) < 5e-6  # measured: 1.5 µm (1-σ 3 µm)
    assert abs(fit.winch.theta_start_rad - truth.theta_start_rad) < 4 * DEG
    updates = fit.config_updates()
    assert set(updates) == {"cables[2].winch.theta_start", "cables[2].winch.theta_end", "cables[2].winch.disk_radius"}


def test_winding_fit_rejects_what_cannot_show_a_transition():
    w = make_machine().cables[0].winch
    th, y, ph = draw_wire(w, None, noise_m=0.0)
    short = th < 300 * DEG
    with pytest.raises(CalibrationError, match="at least 360° is needed"):
        cal_winding.fit_winding(0, w, th[short], y[short], ph[short])
    with pytest.raises(CalibrationError, match="at least 20"):
        cal_winding.fit_winding(0, w, th[:10], y[:10])
    y2 = y.copy()
    y2[5] = np.nan
    with pytest.raises(CalibrationError, match="NaN"):
        cal_winding.fit_winding(0, w, th, y2, ph)
    ph2 = ph.copy()
    ph2[0] = "x"
    with pytest.raises(CalibrationError, match="phase 'x' has only 1"):
        cal_winding.fit_winding(0, w, th, y, ph2)
    with pytest.raises(CalibrationError, match="layered"):
        cal_winding.fit_winding(0, replace(w, kind="drum"), th, y, ph)


# --- preload and Table 6 (§3.3.3) --------------------------------------------------------------------

def test_preload_tensions_and_equilibrium_from_torques_at_rest():
    m = make_machine()
    robot = CableRobot(m)
    pose = np.array([0.01, -0.02, -0.1, 1 * DEG, -2 * DEG, 3 * DEG])
    t = robot.tensions(pose[None, :]).tension_n
    inv = robot.inverse(pose[None, :], tensions_n=t)
    torque = inv.tension_n[0] * inv.radius_m[0]
    rep = cal_preload.measure_preload(m, inv.motor_angle_rad[0], torque, pose)
    assert np.allclose(rep.tension_n, t[0], rtol=1e-9)
    assert np.allclose(rep.theoretical_n[:3], [0, 0, m.platform.weight_n])
    assert np.max(np.abs(rep.discrepancy_n)) < 1e-6
    d = cal_preload.preload_json(rep)
    assert list(d["table_6"]["cables"]) == ["Fx_N", "Fy_N", "Fz_N", "Mx_Nm", "My_Nm", "Mz_Nm"]


def test_preload_discrepancy_is_cables_minus_weight_as_in_table_6():
    """Table 6, Init X level 1: the cables sum to Fz 27.94 N against a 25.49 N weight (+2.45 N)."""
    m = make_machine()
    robot = CableRobot(m)
    pose = np.zeros(6)
    w = robot.wrench_matrix(pose[None, :])[0]
    wanted = np.array([-0.04, 1.35, 27.94, -0.04, 0.12, -0.01])
    t = robot.tensions(pose[None, :]).tension_n[0] + np.linalg.pinv(w) @ (wanted + robot.external_wrench(
        pose[None, :])[0])
    angles = np.full(8, 400 * DEG)
    radius = np.array([radius_profile(c.winch).radius_at(400 * DEG) for c in m.cables])
    rep = cal_preload.measure_preload(m, angles, t * radius, pose)
    assert np.allclose(rep.wrench_n, wanted, atol=1e-9)
    assert np.isclose(rep.theoretical_n[2], 25.49, atol=0.005)
    assert np.isclose(rep.discrepancy_n[2], 27.94 - 25.49, atol=0.005)


def test_preload_rejects_pushing_cables_and_missing_ones():
    m = make_machine()
    with pytest.raises(CalibrationError, match="c3 has a negative torque"):
        cal_preload.measure_preload(m, np.zeros(8), [1, 1, -1, 1, 1, 1, 1, 1], np.zeros(6))
    with pytest.raises(CalibrationError, match="each of the 8 cables"):
        cal_preload.measure_preload(m, np.zeros(7), np.ones(7), np.zeros(6))


# --- platform pose (§4.1) ----------------------------------------------------------------------------

@pytest.mark.parametrize("platform, anchors", [("optim", [2, 3, 4]), ("init_x", [2, 3, 4, 6, 7, 8])])
def test_platform_pose_from_tracker_points(platform, anchors):
    m = make_machine(platform)
    worst_p, worst_a = 0.0, 0.0
    for seed in range(20):
        rng = np.random.default_rng(300 + seed)
        pose = np.concatenate([rng.uniform(-0.1, 0.1, 3), rng.uniform(-3, 3, 3) * DEG])
        rot = rotation_matrices(pose[None, :])[0]
        local = m.platform.anchors_m[np.array(anchors) - 1]
        meas = local @ rot.T + pose[:3] + rng.normal(0, TRACKER_M, local.shape)
        res = cal_pose.fit_platform_pose([str(a) for a in anchors], local, meas)
        worst_p = max(worst_p, np.linalg.norm(res.pose[:3] - pose[:3]))
        worst_a = max(worst_a, np.max(np.abs(res.pose[3:] - pose[3:])) / DEG)
    assert worst_p < 60e-6  # measured: optim 40 µm from 3 points, init_x 25 µm from 6
    assert worst_a < 0.08  # degrees; measured: optim 0.043°, init_x 0.027°


def test_platform_pose_needs_three_points_off_a_line():
    m = make_machine("optim")
    local = m.platform.anchors_m[[1, 2]]
    with pytest.raises(CalibrationError, match="at least 3"):
        cal_pose.fit_platform_pose(["2", "3"], local, local)
    line = np.array([[0, 0, 0], [0.1, 0, 0], [0.2, 0, 0.0]])
    with pytest.raises(CalibrationError, match="collinear"):
        cal_pose.fit_platform_pose(["a", "b", "c"], line, line)


# --- CSV readers -------------------------------------------------------------------------------------

def _csv(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


@pytest.mark.parametrize("text, message", [
    ("point,x_m,y_mm,z_mm\nA,1,2,3\n", r"pts.csv:1: column 'x_m' is in m; this tool expects 'x_mm'"),
    ("point,x_mm,y_mm\nA,1,2\n", r"pts.csv:1: required column 'z_mm' is missing"),
    ("point,x_mm,y_mm,z_mm,colour\nA,1,2,3,red\n", r"pts.csv:1: unknown column 'colour'"),
    ("# tracker export\npoint,x_mm,y_mm,z_mm\nA,1,2,3\n\nB,1,two,3\n", r"pts.csv:5: column y_mm: expected a number"),
    ("point,x_mm,y_mm,z_mm\nA,1,2,nan\n", r"pts.csv:2: column z_mm: the value is not finite"),
    ("point,x_mm,y_mm,z_mm\nA,1,2\n", r"pts.csv:2: expected 4 values"),
    ("point,x_mm,y_mm,z_mm\nA,1,2,3\nA,1,2,3\n", r"pts.csv:3: point 'A' already measured on line 2"),
    ("point,x_mm,y_mm,z_mm\n", r"no data rows"),
])
def test_csv_errors_name_the_file_and_line(tmp_path, text, message):
    with pytest.raises(ConfigError, match=message):
        tables.read_points(_csv(tmp_path, "pts.csv", text), require_names=True)


def test_csv_header_is_case_insensitive_and_converts_units(tmp_path):
    t = tables.read_preload(_csv(tmp_path, "t.csv", "Cable,Angle_deg,Torque_Nm\n1,90,0.5\n"))
    assert t.numbers["angle_deg"][0] == 90 and t.numbers["torque_nm"][0] == 0.5 and t.texts["cable"] == ["1"]


# --- the commands ------------------------------------------------------------------------------------

def _write_points(path, names, pts_m, cable=None):
    head = ("cable," if cable is not None else "") + ("point," if names is not None else "") + "x_mm,y_mm,z_mm\n"
    rows = []
    for i, p in enumerate(pts_m):
        cells = ([str(cable)] if cable is not None else []) + ([names[i]] if names is not None else [])
        rows.append(",".join(cells + [f"{v / MM:.5f}" for v in p]))
    path.write_text(head + "\n".join(rows) + "\n", encoding="utf-8")
    return path


def test_commands_from_tracker_csv_to_machine_cfg(tmp_path, capsys):
    cfg = _csv(tmp_path, "machine.cfg", CFG)
    rng = np.random.default_rng(11)
    rot = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    t = np.array([1.2, -0.4, 0.1])
    to_tracker = lambda p: (p - t) @ rot  # noqa: E731 - inverse of robot = R·tracker + t
    names = [f"F{i}" for i in range(6)]
    _write_points(tmp_path / "nominal.csv", names, FRAME_POINTS)
    _write_points(tmp_path / "frame.csv", names, to_tracker(FRAME_POINTS) + rng.normal(0, TRACKER_M, (6, 3)))
    assert main(["frame", str(tmp_path / "frame.csv"), str(tmp_path / "nominal.csv"),
                 "--json", str(tmp_path / "frame.json")]) == 0
    assert "frame registration from 6 points" in capsys.readouterr().out

    centre = np.array([-0.5012, -0.4995, 0.5021])
    pts = circle_points(centre, [0.01, 0, 1], 0.025, np.arange(0, 300, 25.0), rng)
    _write_points(tmp_path / "pulley3.csv", None, to_tracker(pts), cable=3)
    assert main(["pulley", str(tmp_path / "pulley3.csv"), "--transform", str(tmp_path / "frame.json"),
                 "--config", str(cfg), "--write-config", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["cables"][0]["cable"] == 3
    m = load_machine(cfg)
    assert np.linalg.norm(m.cables[2].pulley.position_m - centre) < 50e-6
    assert (tmp_path / "machine.cfg.bak").read_text(encoding="utf-8") == CFG
    assert "x_direction: [1, 1, 0], radius: 15}" in cfg.read_text(encoding="utf-8")  # the rest of the line kept

    w = m.cables[5].winch
    th, y, ph = draw_wire(w, rng)
    rows = "\n".join(f"6,{p},{a / DEG:.1f},{v / MM:.1f}" for a, v, p in zip(th, y, ph, strict=True))
    _csv(tmp_path, "winding.csv", "cable,phase,angle_deg,length_mm\n" + rows + "\n")
    assert main(["winding", str(tmp_path / "winding.csv"), "--config", str(cfg), "--write-config"]) == 0
    assert "θ_start" in capsys.readouterr().out
    assert abs(load_machine(cfg).cables[5].winch.theta_start_rad - w.theta_start_rad) < 4 * DEG
    assert (tmp_path / "machine.cfg.bak.1").exists()

    plat = load_machine(cfg, "optim").platform
    pose = np.array([0.02, 0.01, -0.1, 0.5 * DEG, -0.3 * DEG, 1.0 * DEG])
    local = plat.anchors_m[[1, 2, 3]]
    meas = local @ rotation_matrices(pose[None, :])[0].T + pose[:3]
    _write_points(tmp_path / "platform.csv", ["CB2", "CB3", "CB4"], meas)
    assert main(["platform-pose", str(tmp_path / "platform.csv"), "--config", str(cfg), "--platform", "optim",
                 "--json", str(tmp_path / "pose.json")]) == 0
    capsys.readouterr()
    got = json.loads((tmp_path / "pose.json").read_text(encoding="utf-8"))["pose"]
    assert np.allclose(got, [20, 10, -100, 0.5, -0.3, 1.0], atol=1e-6)

    m = load_machine(cfg, "optim")
    robot = CableRobot(m)
    tr = robot.tensions(pose[None, :]).tension_n
    inv = robot.inverse(pose[None, :], tensions_n=tr)
    rows = "\n".join(f"{c.name},{a / DEG:.6f},{q:.8f}" for c, a, q in
                     zip(m.cables, inv.motor_angle_rad[0], inv.tension_n[0] * inv.radius_m[0], strict=True))
    _csv(tmp_path, "torques.csv", "cable,angle_deg,torque_nm\n" + rows + "\n")
    assert main(["preload", str(tmp_path / "torques.csv"), "--config", str(cfg), "--platform", "optim",
                 "--pose-json", str(tmp_path / "pose.json"), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert abs(rep["table_6"]["discrepancy"]["Fz_N"]) < 1e-3
    assert np.isclose(rep["table_6"]["theoretical"]["Fz_N"], m.platform.weight_n, atol=1e-4)


def test_a_bad_row_is_an_error_message_and_exit_code_1(tmp_path, capsys):
    cfg = _csv(tmp_path, "machine.cfg", CFG)
    bad = _csv(tmp_path, "p.csv", "cable,x_mm,y_mm,z_mm\n1,1,2,3\n1,1,2,oops\n")
    assert main(["pulley", str(bad), "--config", str(cfg), "--write-config"]) == 1
    assert "p.csv:3: column z_mm: expected a number" in capsys.readouterr().err
    assert cfg.read_text(encoding="utf-8") == CFG and not (tmp_path / "machine.cfg.bak").exists()


def test_winding_plots_figures_19_and_20_or_says_how_to_get_matplotlib(tmp_path, capsys, monkeypatch):
    cfg = _csv(tmp_path, "machine.cfg", CFG)
    w = load_machine(cfg).cables[5].winch
    th, y, ph = draw_wire(w, np.random.default_rng(3))
    rows = "\n".join(f"6,{p},{a / DEG:.1f},{v / MM:.1f}" for a, v, p in zip(th, y, ph, strict=True))
    _csv(tmp_path, "winding.csv", "cable,phase,angle_deg,length_mm\n" + rows + "\n")
    argv = ["winding", str(tmp_path / "winding.csv"), "--config", str(cfg),
            "--plot", str(tmp_path / "plots"), "--json"]
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        have_matplotlib = False
    else:
        have_matplotlib = True
    if have_matplotlib:
        assert main(argv) == 0
        out = json.loads(capsys.readouterr().out)
        assert [Path(p).name for p in out["cables"][0]["plots"]] == ["winding_cable6_fig19.png",
                                                                     "winding_cable6_fig20.png"]
        assert all((tmp_path / "plots" / n).stat().st_size > 10_000 for n in os.listdir(tmp_path / "plots"))
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # as if it were not installed
    before = cfg.read_text(encoding="utf-8")
    assert main(argv + ["--write-config"]) == 1
    assert "plots need matplotlib" in capsys.readouterr().err
    assert cfg.read_text(encoding="utf-8") == before  # nothing written
