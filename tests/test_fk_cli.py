"""`cdpr-printer fk`: an answer only when a pose fits the angles; otherwise exit 1 with the residual."""

import json
import re
from pathlib import Path

import numpy as np

from cdpr_printer.cli.main import main
from cdpr_printer.config.loader import load_machine
from cdpr_printer.model.robot import CableRobot

ROOT = Path(__file__).resolve().parent.parent
CFG = str(ROOT / "machine.cfg")


def home_angles_deg() -> list[float]:
    machine = load_machine(CFG)
    inv = CableRobot(machine).inverse(np.asarray(machine.volume.home_pose, dtype=float))
    return np.degrees(inv.motor_angle_rad[0]).tolist()


def test_fk_answers_the_pose_the_angles_came_from(capsys):
    assert main(["fk", *map(str, home_angles_deg()), "--json", "--config", CFG]) == 0
    out = json.loads(capsys.readouterr().out)
    assert abs(out["z_mm"] - (-50.0)) < 1e-3 and abs(out["x_mm"]) < 1e-3  # machine.cfg's home pose
    assert out["residual_rms_m"] < 1e-6


def test_fk_that_fits_no_pose_is_an_error_with_its_residual(capsys):
    angles = home_angles_deg()
    angles[7] -= 6000.0  # one winch 16 turns off: about 6 m of cable (60 mm disk), no pose has that
    assert main(["fk", *map(str, angles), "--config", CFG]) == 1
    captured = capsys.readouterr()
    assert captured.out == ""  # no pose printed as if it were an answer
    m = re.fullmatch(r"error: fk: no pose matches these motor angles: the best fit leaves an rms cable residual of "
                     r"([0-9.]+) mm \(tolerance 0\.1 mm\) at X.*\n", captured.err)
    assert m and float(m.group(1)) > 100.0
    # the same angles within a tolerance larger than that residual are an answer
    assert main(["fk", *map(str, angles), "--config", CFG, "--tolerance", "1e5"]) == 0
