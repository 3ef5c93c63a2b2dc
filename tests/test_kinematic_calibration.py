"""The kinematic calibration (calibration/kinematic.py) on the twin's survey (twin/survey.py), and the
circle run on the calibrated model (`circle-test --calibrate`, `calibrate twin`)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from cdpr_printer.calibration.kinematic import fit_kinematics, model_angles
from cdpr_printer.config.loader import load_machine
from cdpr_printer.twin.circle import CircleSpec, circle_path, controller_machine, run_circle
from cdpr_printer.twin.mismatch import Mismatch, perturb
from cdpr_printer.twin.survey import run_survey, survey_poses

ROOT = Path(__file__).resolve().parent.parent
ISSUE_15 = dict(anchor_m=0.5e-3, pulley_m=1e-3, radius_m=0.05e-3, youngs_rel=0.05, mass_rel=0.03)


@pytest.fixture(scope="module")
def nominal():
    start = circle_path(np.zeros(1))[0][0]
    return controller_machine(load_machine(ROOT / "machine.cfg"), "optim", start)


def test_the_fit_predicts_the_true_twin_at_poses_it_never_saw(nominal):
    """Cross-validation against the twin's truth (perturb's parameters, which the fit never reads): at fresh
    poses and tensions, the calibrated model's motor angles match the true machine's to a few µm of cable,
    where machine.cfg's are off by about a millimetre; E·S, the mass and the disk radii are recovered."""
    truth = perturb(nominal, Mismatch(seed=7, **ISSUE_15))
    survey = run_survey(nominal, truth, tracker_noise_m=21e-6, seed=3)
    fit = fit_kinematics(nominal, survey.data)
    assert fit.n_poses >= 20 and fit.rms_m < 10e-6 < 1e-4 < fit.rms_before_m
    assert fit.machine.material.axial_stiffness_n / truth.material.axial_stiffness_n == pytest.approx(1, abs=5e-3)
    assert fit.mass_kg == pytest.approx(truth.platform.mass_kg, rel=3e-3)
    radii = np.array([c.winch.disk_radius_m for c in fit.machine.cables])
    assert np.abs(radii - [c.winch.disk_radius_m for c in truth.cables]).max() < 5e-6
    rng = np.random.default_rng(11)
    poses = np.column_stack([rng.uniform(-0.08, 0.08, (10, 2)), rng.uniform(-0.22, -0.08, 10),
                             rng.uniform(-0.03, 0.03, (10, 3))])
    tensions = rng.uniform(15.0, 35.0, (10, 8))
    from cdpr_printer.model.robot import CableRobot

    true_inv = CableRobot(truth).inverse(poses, elastic=True, tensions_n=tensions)
    torque = tensions * true_inv.radius_m
    for m, bound in ((fit.machine, 20e-6), (nominal, None)):
        th, r = model_angles(m, poses, torque, true_inv.motor_angle_rad)
        err = np.abs(th - true_inv.motor_angle_rad) * r
        if bound is None:
            assert err.max() > 3e-4  # machine.cfg: off by tenths of a millimetre
        else:
            assert err.max() < bound


def test_the_pose_set_is_fixed_and_feasible(nominal):
    a, ra = survey_poses(nominal)
    b, _ = survey_poses(nominal)
    assert np.array_equal(a, b) and len(a) >= 20 and set(ra) == {20.0, 40.0}
    assert np.degrees(np.abs(a[:, 3:])).max() <= 4.0


def test_circle_test_calibrate_meets_issue_15s_target_where_the_uncalibrated_run_does_not():
    """optim, preload 2, --dynamic, every error of issue 15, the tracker's noise in the survey and on the
    circle: after calibration the true error of point 1 is ≤ 20 µm RMS and ≤ 50 µm max (one seed here;
    tools/bench_accuracy.py runs five)."""
    m = load_machine(ROOT / "machine.cfg")
    spec = CircleSpec(platform="optim", preload=2, elastic=True, dynamic=True, tracker_noise_m=21e-6,
                      mismatch=Mismatch(seed=5, **ISSUE_15))
    plain = run_circle(m, spec).table()
    cal = run_circle(m, CircleSpec(**{**spec.__dict__, "calibrate": True})).table()
    c = cal["circular_true_um"]
    assert c["rms"] <= 20 and max(c["max"], -c["min"]) <= 50
    assert c["rms"] < plain["circular_true_um"]["rms"] / 3
    block = cal["calibration"]
    assert block["poses"] >= 20 and block["residual_rms_um"] < 10
    assert abs(block["errors_vs_twin"]["es_percent"]["after"]) < abs(block["errors_vs_twin"]["es_percent"]["before"])
    json.dumps(cal, allow_nan=False)
    # the circles ran through machine.cfg's shaper (the shipped one is compensated and limited), and say so
    sh, cfg = cal["shaper"], m.input_shaper
    assert (sh["type"], sh["compensate"]) == (cfg.kind, cfg.compensate)
    assert sh["max_rounding_um"] == (None if cfg.max_rounding_m is None else pytest.approx(cfg.max_rounding_m * 1e6))


def test_calibrate_twin_writes_a_config_that_loads_and_refuses_an_implausible_pulley(tmp_path, capsys):
    from cdpr_printer.cli.main import main

    cfg = tmp_path / "machine.cfg"
    shutil.copy(ROOT / "machine.cfg", cfg)
    out = tmp_path / "calibrated.cfg"
    args = ["calibrate", "--config", str(cfg), "--platform", "optim", "twin", "--out", str(out), "--mismatch", "2",
            "--pulley-error", "1", "--e-error", "5"]
    assert main(args) == 0
    fitted, nominal = load_machine(out, "optim"), load_machine(cfg, "optim")
    moved = max(np.linalg.norm(a.pulley.position_m - b.pulley.position_m)
                for a, b in zip(fitted.cables, nominal.cables, strict=True))
    assert 1e-4 < moved < 5e-3


@pytest.mark.parametrize("offset_mm, ok", [(1.0, True), (30.0, False)])
def test_a_pulley_calibration_moving_a_pulley_beyond_20_mm_needs_force(tmp_path, capsys, offset_mm, ok):
    """Issue 13: points of another machine (or another frame) would move a pulley far; writing that needs --force."""
    from cdpr_printer.cli.main import main

    cfg = tmp_path / "machine.cfg"
    shutil.copy(ROOT / "machine.cfg", cfg)
    pul = load_machine(cfg).cables[2].pulley
    rot = pul.rotation
    centre = (pul.position_m + offset_mm * 1e-3 * rot[0]) * 1e3
    ang = np.radians(np.arange(0, 120, 15))
    pts = centre + 20.0 * (np.cos(ang)[:, None] * rot[0] + np.sin(ang)[:, None] * rot[1])
    csv = tmp_path / "p.csv"
    csv.write_text("x_mm,y_mm,z_mm\n" + "".join(f"{x:.4f},{y:.4f},{z:.4f}\n" for x, y, z in pts))
    before = cfg.read_text()
    args = ["calibrate", "--config", str(cfg), "pulley", str(csv), "--cable", "3", "--write-config"]
    assert main(args) == (0 if ok else 1)
    if ok:
        assert cfg.read_text() != before
    else:
        assert "--force" in capsys.readouterr().err and cfg.read_text() == before
        assert main([*args, "--force"]) == 0 and cfg.read_text() != before


def test_the_worked_example_matches_the_shipped_machine_cfg(tmp_path, capsys):
    """Issue 13: docs/calibration.md's pulley example, against a copy of the shipped machine.cfg, moves every
    pulley by the 1–3 mm of its synthetic truth (it moved them by 1.4–1.7 m before), and writes."""
    from cdpr_printer.cli.main import main

    cfg = tmp_path / "machine.cfg"
    shutil.copy(ROOT / "machine.cfg", cfg)
    ex = ROOT / "tools" / "examples"
    frame = tmp_path / "frame.json"
    assert main(["calibrate", "--config", str(cfg), "frame", str(ex / "frame_tracker.csv"),
                 str(ex / "frame_nominal.csv"), "--json", str(frame)]) == 0
    old = load_machine(cfg)
    assert main(["calibrate", "--config", str(cfg), "pulley", str(ex / "pulley_tracker.csv"), "--transform",
                 str(frame), "--write-config"]) == 0
    new = load_machine(cfg)
    moved = [np.linalg.norm(a.pulley.position_m - b.pulley.position_m) for a, b in zip(new.cables, old.cables,
                                                                                        strict=True)]
    assert 0.9e-3 < min(moved) and max(moved) < 3.1e-3


def test_simulate_calibrate_prints_on_the_calibrated_model():
    """`simulate --calibrate`: the same survey and fit as circle-test's, then the print on the fitted model
    against the mismatched twin; the first seconds of the bundled disc follow the path far closer."""
    from cdpr_printer.twin.simulate import SimulateSpec, simulate_file

    m = load_machine(ROOT / "machine.cfg", "optim")
    spec = SimulateSpec(dynamic=True, mismatch=Mismatch(seed=4, **ISSUE_15), max_time_s=3.0)
    runs = [simulate_file(m, ROOT / "gcode" / "disc_short.gcode", SimulateSpec(**{**spec.__dict__, "calibrate": c}))
            for c in (False, True)]
    plain, cal = (r.summary() for r in runs)
    assert plain["calibration"] is None and cal["calibration"]["poses"] >= 20
    assert cal["overall"]["contour_3d_rms_um"] < plain["overall"]["contour_3d_rms_um"] / 3
    assert cal["slack_events"] == 0
