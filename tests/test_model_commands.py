"""`cdpr-printer ik` and `fk`: the model at the command line's edge (mm and degrees in, mm and degrees out),
the pose CSV, and the exit status. The test converts units itself and compares with the model's API."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from machines import CORNERS, INIT_X, machine_text, make_machine

from cdpr_printer.cli.main import main
from cdpr_printer.model.robot import CableRobot

POSE_MM_DEG = [10.0, -20.0, 30.0, 2.0, -1.5, 3.0]


@pytest.fixture(scope="module")
def cfg(tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "machine.cfg"
    path.write_text(machine_text())
    return str(path)


@pytest.fixture(scope="module")
def robot():
    return CableRobot(make_machine())


def si(pose_mm_deg) -> np.ndarray:
    p = np.asarray(pose_mm_deg, dtype=float).copy()
    p[:3] /= 1000.0
    p[3:] = np.radians(p[3:])
    return p


def run_json(capsys, argv) -> tuple[int, object]:
    code = main(argv)
    out = capsys.readouterr().out
    return code, json.loads(out) if out.strip() else None


def test_ik_takes_mm_and_degrees_and_gives_the_models_lengths_and_angles(cfg, robot, capsys):
    code, data = run_json(capsys, ["ik", *map(str, POSE_MM_DEG), "--json", "--config", cfg])
    assert code == 0 and data["feasible"]
    assert [data["pose"][k] for k in ("x_mm", "y_mm", "z_mm", "a_deg", "b_deg", "c_deg")] == pytest.approx(POSE_MM_DEG)
    inv = robot.inverse(si(POSE_MM_DEG))
    cables = data["cables"]
    assert [c["name"] for c in cables] == [f"c{i}" for i in range(1, 9)]
    np.testing.assert_allclose([c["length_m"] for c in cables], inv.length_m[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose([c["motor_angle_rad"] for c in cables], inv.motor_angle_rad[0], rtol=0, atol=1e-12)
    # by hand, without rotation: each cable is a little longer than the straight line from its pulley to its
    # anchor (it leaves the 15 mm pulley at a tangent and wraps part of it)
    code, flat = run_json(capsys, ["ik", "10", "-20", "30", "--json", "--rigid", "--config", cfg])
    straight = np.linalg.norm(np.array(CORNERS) / 1e3 - (np.array([10, -20, 30]) + np.array(INIT_X)) / 1e3, axis=1)
    extra_mm = (np.array([c["l_robot_m"] for c in flat["cables"]]) - straight) * 1e3
    assert np.all((extra_mm > 0) & (extra_mm < np.pi * 15.0))


def test_fk_of_the_angles_ik_gives_returns_the_pose_in_mm_and_degrees(cfg, capsys):
    _, data = run_json(capsys, ["ik", *map(str, POSE_MM_DEG), "--json", "--config", cfg])
    angles_deg = [np.degrees(c["motor_angle_rad"]) for c in data["cables"]]
    code, pose = run_json(capsys, ["fk", *map(str, angles_deg), "--json", "--config", cfg])
    assert code == 0
    got = [pose[k] for k in ("x_mm", "y_mm", "z_mm", "a_deg", "b_deg", "c_deg")]
    np.testing.assert_allclose(got, POSE_MM_DEG, atol=1e-6)
    assert pose["residual_rms_m"] < 1e-9
    # and with a start pose given in mm and degrees
    code, pose = run_json(capsys, ["fk", *map(str, angles_deg), "--guess", "0", "0", "0", "0", "0", "0", "--json",
                                   "--config", cfg])
    np.testing.assert_allclose([pose[k] for k in ("x_mm", "y_mm", "z_mm")], POSE_MM_DEG[:3], atol=1e-6)
    assert main(["fk", *map(str, angles_deg), "--config", cfg]) == 0
    assert capsys.readouterr().out.startswith("pose X10.000 Y-20.000 Z30.000 A2.000 B-1.500 C3.000")


def test_ik_reads_poses_from_a_csv(cfg, robot, tmp_path, capsys):
    csv = tmp_path / "poses.csv"
    csv.write_text("x,y,z,a,b,c\n0,0,0,0,0,0\n" + ",".join(map(str, POSE_MM_DEG)) + "\n")
    code, rows = run_json(capsys, ["ik", "--poses", str(csv), "--json", "--config", cfg])
    assert code == 0 and len(rows) == 2
    inv = robot.inverse(np.stack([si([0] * 6), si(POSE_MM_DEG)]))
    for k in range(2):
        np.testing.assert_allclose([c["free_length_m"] for c in rows[k]["cables"]], inv.free_length_m[k], atol=1e-12)
    # upper-case, padded headers are accepted
    csv.write_text(" X , Y , Z , A , B , C \n1,2,3,0,0,0\n")
    code, rows = run_json(capsys, ["ik", "--poses", str(csv), "--json", "--config", cfg])
    assert code == 0 and rows[0]["pose"]["z_mm"] == 3.0


@pytest.mark.parametrize("text, message", [
    ("x,y,z,a,b\n0,0,0,0,0\n", r"poses\.csv:1: missing column\(s\) c"),
    ("x,y,z,a,b,c\n0,0,0,0,0,0\n1,2,three,0,0,0\n", r"poses\.csv:3: expected numbers in x,y,z,a,b,c"),
])
def test_a_bad_pose_csv_is_one_line_naming_the_file_and_line(cfg, tmp_path, capsys, text, message):
    csv = tmp_path / "poses.csv"
    csv.write_text(text)
    assert main(["ik", "--poses", str(csv), "--config", cfg]) == 1
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1
    assert re.search(message, err)


def test_ik_of_a_pose_outside_the_workspace_says_why_and_exits_1(cfg, capsys):
    code, data = run_json(capsys, ["ik", "0", "0", "0", "60", "0", "0", "--json", "--config", cfg])
    assert code == 1 and data["feasible"] is False and data["reason"]
    assert main(["ik", "1", "2", "--config", cfg]) == 1
    assert "expected X Y Z [A B C] (3 or 6 numbers), got 2" in capsys.readouterr().err
