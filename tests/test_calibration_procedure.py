"""The paper's §3.3 steps chained on the mismatched twin (twin/procedure.py): each step recovers its injected
error within what the tracker's noise and the number of points allow, and the chain reads measurements only.

Bounds (hand derivation, σ_p = 21 µm / √100: each tracker point is the mean of 100 samples): a fitted point
from N points scatters by σ_p / √N per coordinate, a circle's centre by σ_p √(2 / N) in its plane, its
normal by σ_p / (ρ √(N / 2)) for a circle of radius ρ, its radius by σ_p / √N; the frame registration adds
about σ_p per coordinate at any point inside the frame (six points). Each bound is 4 σ on the 3-D norm."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cdpr_printer.config.loader import load_machine
from cdpr_printer.model.robot import CableRobot
from cdpr_printer.model.winch import layer_index
from cdpr_printer.twin.circle import circle_path, controller_machine
from cdpr_printer.twin.mismatch import Mismatch, perturb
from cdpr_printer.twin.procedure import (
    ADAPTER_OFFSET_M,
    MEASUREMENTS,
    PULLEY_STOPS,
    WINCH_ANGLES_DEG,
    VirtualMachine,
    calibrate_chained,
    frame_points_nominal,
    run_procedure,
)
from cdpr_printer.twin.survey import SAMPLES_PER_POINT

ROOT = Path(__file__).resolve().parent.parent
NOISE_M = 21e-6
SIGMA_P = NOISE_M / np.sqrt(SAMPLES_PER_POINT)
EVERY_ERROR = dict(anchor_m=0.5e-3, pulley_m=1e-3, radius_m=0.05e-3, youngs_rel=0.05, mass_rel=0.03,
                   pulley_tilt_rad=2e-3, layer_angle_rad=np.radians(8.0))


class MeasurementsOnly:
    """What a real machine gives: the measurement methods, nothing else (no truth to read)."""

    def __init__(self, vm: VirtualMachine):
        self._methods = {n: getattr(vm, n) for n in MEASUREMENTS}
        self.called = set()

    def __getattr__(self, name):
        if name.startswith("_") or name not in self.__dict__.get("_methods", {}):
            raise AttributeError(f"the calibration asked for {name!r}, which a real machine does not offer")
        self.called.add(name)
        return self._methods[name]


@pytest.fixture(scope="module")
def nominal():
    start = circle_path(np.zeros(1))[0][0]
    return controller_machine(load_machine(ROOT / "machine.cfg"), "optim", start)


@pytest.fixture(scope="module")
def chained(nominal):
    truth = perturb(nominal, Mismatch(seed=4, **EVERY_ERROR))
    vm = VirtualMachine(truth, frame_points_nominal(nominal), tracker_noise_m=NOISE_M, seed=4)
    proxy = MeasurementsOnly(vm)
    return truth, vm, proxy, run_procedure(nominal, proxy)


def test_the_chain_reads_measurements_only(chained):
    _truth, _vm, proxy, proc = chained
    assert proxy.called == set(MEASUREMENTS) - {"survey"}  # every step measured; the survey is the fit's
    with pytest.raises(AttributeError):
        proxy._truth  # noqa: B018


def test_frame_registration_within_the_tracker_noise(chained, nominal):
    _truth, vm, _proxy, proc = chained
    pts = frame_points_nominal(nominal)
    # the fitted tracker → robot applied to where the tracker truly sees the points (noise-free)
    noise_free = VirtualMachine(vm._truth, pts, seed=4)
    err = np.linalg.norm(proc.frame.transform.apply(noise_free.frame_points()) - pts, axis=1)
    assert err.max() < 4 * np.sqrt(3) * SIGMA_P
    assert proc.frame.fit.rms_m > 0.3 * SIGMA_P  # the noise is there: the fit is not handed the truth


def test_pulley_circles_recover_the_pulley_points_and_tilted_axes(chained, nominal):
    truth, _vm, _proxy, proc = chained
    true_p = np.array([c.pulley.position_m for c in truth.cables])
    fit_p = np.array([p.position_m for p in proc.pulleys])
    nominal_p = np.array([c.pulley.position_m for c in nominal.cables])
    assert np.linalg.norm(nominal_p - true_p, axis=1).min() == pytest.approx(1e-3)  # the injected 1 mm
    bound = 4 * SIGMA_P * np.sqrt(2 / PULLEY_STOPS + 1)
    assert np.linalg.norm(fit_p - true_p, axis=1).max() < bound
    true_axis = np.array([c.pulley.rotation[2] for c in truth.cables])
    tilt_before = np.arccos(np.sum(true_axis * [c.pulley.rotation[2] for c in nominal.cables], axis=1))
    tilt_after = np.arccos(np.clip(np.sum(true_axis * [p.axis for p in proc.pulleys], axis=1), -1, 1))
    np.testing.assert_allclose(tilt_before, 2e-3, rtol=1e-6)
    rho = np.hypot(nominal.cables[0].pulley.radius_m, ADAPTER_OFFSET_M)
    assert tilt_after.max() < 4 * SIGMA_P / (rho * np.sqrt(PULLEY_STOPS / 2))
    np.testing.assert_allclose([c.pulley.rotation[2] for c in proc.machine.cables],
                               [p.axis for p in proc.pulleys])  # the chained machine carries them


def test_winch_axes_recover_the_disk_radii(chained, nominal):
    truth, _vm, _proxy, proc = chained
    t = np.array([c.winch.disk_radius_m for c in truth.cables])
    before = np.array([c.winch.disk_radius_m for c in nominal.cables]) - t
    after = np.array([c.winch.disk_radius_m for c in proc.machine.cables]) - t
    np.testing.assert_allclose(np.abs(before), 50e-6)
    assert np.abs(after).max() < 4 * SIGMA_P / np.sqrt(len(WINCH_ANGLES_DEG))


def test_winding_pattern_recovers_the_layer_angles_within_the_draw_wire_resolution(chained, nominal):
    """σ(θ_start) by hand: a transition δ later leaves pitch · δ less cable wound for every layer passed,
    so the phase-demeaned reading moves by pitch · δ · (m − m̄) against the sensor's 0.2 mm / √12 (≈ 0.7°,
    which the fit's own σ agrees with). The fit scatters about twice that (24 cables over seeds 4–6: 2.0 σ
    RMS, up to 4.5 σ; twin/procedure.py), hence 6 σ."""
    truth, _vm, _proxy, proc = chained
    for i, f in enumerate(proc.winding):
        w = truth.cables[i].winch
        m = layer_index(w, f.angle_rad).astype(float)
        for ph in np.unique(f.phase):
            m[f.phase == ph] -= m[f.phase == ph].mean()
        sigma = 0.2e-3 / np.sqrt(12) / (w.layer_pitch_m * np.linalg.norm(m))
        assert abs(f.winch.theta_start_rad - w.theta_start_rad) < 6 * sigma
        assert abs(nominal.cables[i].winch.theta_start_rad - w.theta_start_rad) > 10 * sigma  # 8° was injected
        assert proc.machine.cables[i].winch.theta_start_rad == f.winch.theta_start_rad  # far off: adopted


def test_platform_pose_and_preload_give_the_pose_and_the_mass(chained, nominal):
    truth, vm, _proxy, proc = chained
    pose = vm._twin.pose  # where the twin rests after the last preload level
    assert np.linalg.norm(proc.pose.pose[:3] - pose[:3]) < 4 * SIGMA_P * np.sqrt(1 / 4 + 1) * np.sqrt(3)
    # mass: each torque is quantised to 1/1000 of the rated torque, σ_t = rated / 1000 / r_e / √12 per
    # cable; Σ t u_z over 8 cables and 3 levels
    r_e = CableRobot(proc.machine).inverse(nominal.volume.home_pose[None, :]).radius_m[0]
    sigma_fz = nominal.motor.torque_max_nm / 1000 / r_e.min() / np.sqrt(12) * np.sqrt(8 / 3)
    assert abs(truth.platform.mass_kg / nominal.platform.mass_kg - 1) == pytest.approx(0.03)
    assert abs(proc.mass_kg - truth.platform.mass_kg) < 4 * sigma_fz / 9.81 + 1e-3 * truth.platform.mass_kg


def test_a_layer_angle_within_the_draw_wires_noise_keeps_machine_cfgs(nominal):
    """Without a layer error the fit's θ_start scatters by ≈ 1.4° about the truth: machine.cfg's (the CAD's)
    is kept unless the fit is 6 σ off, as here on every cable."""
    truth = perturb(nominal, Mismatch(seed=4, pulley_m=1e-3))
    vm = VirtualMachine(truth, frame_points_nominal(nominal), tracker_noise_m=NOISE_M, seed=4)
    proc = run_procedure(nominal, MeasurementsOnly(vm))
    kept = [c.winch.theta_start_rad == c0.winch.theta_start_rad
            for c, c0 in zip(proc.machine.cables, nominal.cables, strict=True)]
    assert all(kept)
    assert any(f.winch.theta_start_rad != c.winch.theta_start_rad for f, c in zip(proc.winding, nominal.cables,
                                                                                    strict=True))


def test_the_kinematic_fit_from_the_chain_keeps_the_steps_pulleys_and_reports_each_step(nominal):
    truth = perturb(nominal, Mismatch(seed=5, **EVERY_ERROR))
    fit, steps, _proc = calibrate_chained(nominal, truth, tracker_noise_m=NOISE_M, seed=5)
    assert set(steps) == {"frame", "pulleys", "winch_axes", "winding", "platform_pose", "preload"}
    p = steps["pulleys"]["position_um"]
    assert p["before_max"] > 900 and p["after_max"] < 10 and p["after_kinematic_max"] < 15
    assert fit.rms_m < 10e-6 < 1e-4 < fit.rms_before_m
    assert abs(steps["preload"]["mass_percent"]["after_kinematic"]) < 0.3
    es = fit.machine.material.axial_stiffness_n / truth.material.axial_stiffness_n
    assert es == pytest.approx(1, abs=5e-3)


def test_the_new_error_options_leave_the_other_errors_as_they_were(nominal):
    old = perturb(nominal, Mismatch(seed=3, anchor_m=0.5e-3, pulley_m=1e-3, radius_m=0.05e-3))
    new = perturb(nominal, Mismatch(seed=3, anchor_m=0.5e-3, pulley_m=1e-3, radius_m=0.05e-3,
                                    pulley_tilt_rad=1e-3, layer_angle_rad=0.01))
    np.testing.assert_array_equal(old.platform.anchors_m, new.platform.anchors_m)
    for a, b, c in zip(old.cables, new.cables, nominal.cables, strict=True):
        np.testing.assert_array_equal(a.pulley.position_m, b.pulley.position_m)
        assert a.winch.disk_radius_m == b.winch.disk_radius_m
        np.testing.assert_allclose(b.pulley.rotation @ b.pulley.rotation.T, np.eye(3), atol=1e-12)
        assert np.arccos(b.pulley.rotation[2] @ c.pulley.rotation[2]) == pytest.approx(1e-3, rel=1e-6)
        assert abs(b.winch.theta_start_rad - c.winch.theta_start_rad) == pytest.approx(0.01)
        assert b.winch.theta_end_rad - b.winch.theta_start_rad == pytest.approx(
            c.winch.theta_end_rad - c.winch.theta_start_rad)


def test_calibrate_twin_writes_the_steps_axes_and_layer_angles(tmp_path, capsys):
    """`calibrate twin` with the steps: the written machine.cfg reloads with the pulley axes the circles
    measured (the truth's within the circle bound) and the layer angles the winding step adopted; the JSON
    reports each step. (Without the steps this twin cannot be surveyed: 8° of layer angle is ≈ 8 mm of
    cable, which leaves cables slack at the survey's poses.)"""
    import json
    import shutil

    from cdpr_printer.cli.main import main

    cfg = tmp_path / "machine.cfg"
    shutil.copy(ROOT / "machine.cfg", cfg)
    out, rep = tmp_path / "calibrated.cfg", tmp_path / "report.json"
    assert main(["calibrate", "--config", str(cfg), "--platform", "optim", "twin", "--out", str(out), "--mismatch",
                 "6", "--pulley-error", "1", "--tilt-error", "0.2", "--layer-error", "8", "--tracker-noise",
                 "--json", str(rep)]) == 0
    nominal = load_machine(cfg, "optim")
    truth = perturb(nominal, Mismatch(seed=6, anchor_m=0.5e-3, pulley_m=1e-3, pulley_tilt_rad=np.radians(0.2),
                                      layer_angle_rad=np.radians(8.0)))
    fitted = load_machine(out, "optim")
    rho = np.hypot(nominal.cables[0].pulley.radius_m, 0.04)
    for f, t, n in zip(fitted.cables, truth.cables, nominal.cables, strict=True):
        # machine.cfg keeps 6 decimals of the axis: 1 µrad
        assert np.arccos(min(1.0, f.pulley.rotation[2] @ t.pulley.rotation[2])) < 4 * SIGMA_P / (
            rho * np.sqrt(PULLEY_STOPS / 2)) + 2e-6
        if f.winch.theta_start_rad != n.winch.theta_start_rad:  # adopted: nearer the truth than machine.cfg's
            assert abs(f.winch.theta_start_rad - t.winch.theta_start_rad) < np.radians(4.5)
    steps = json.loads(rep.read_text())["steps"]
    assert steps["pulleys"]["axis_urad"]["before_max"] == pytest.approx(np.radians(0.2) * 1e6, rel=1e-3)
    # 8° is ≈ 11 σ of the fit's own σ: kept only where the fit's scatter (2 σ RMS) took it under 6 σ
    assert sum(steps["winding"]["adopted"]) >= 6
