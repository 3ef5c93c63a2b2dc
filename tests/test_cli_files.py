"""Every command given a file or directory it cannot use ends with one line naming the path and what is wrong,
exit status 1, never a traceback (review §6.1)."""

from pathlib import Path

import pytest

from cdpr_printer.cli.main import main

ROOT = Path(__file__).resolve().parent.parent
CFG = str(ROOT / "machine.cfg")
UNREADABLE = "/proc/self/mem"  # opens, but reading its first byte fails (EIO), even for root


@pytest.fixture
def where(tmp_path):
    (tmp_path / "plain").write_text("not a directory\n")
    (tmp_path / "adir").mkdir()
    g = tmp_path / "part.gcode"
    g.write_text("G28\nG1 X5 F3000\n")
    return tmp_path


def _fails_with_one_line(argv, capsys, *expected) -> str:
    code = main([*argv, "--config", CFG])
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 1, err
    assert "Traceback" not in err
    assert lines and lines[-1].startswith("error: "), err
    for text in expected:
        assert text in lines[-1], (text, lines[-1])
    return lines[-1]


@pytest.mark.parametrize("command", ["plan", "check", "simulate", "print"])
@pytest.mark.parametrize("case", ["missing", "directory", "unreadable", "missing directory"])
def test_a_gcode_file_that_cannot_be_read(where, capsys, command, case):
    path = {"missing": where / "nope.gcode", "directory": where / "adir", "unreadable": Path(UNREADABLE),
            "missing directory": where / "nodir" / "part.gcode"}[case]
    extra = ["--state-dir", str(where / "st")] if command == "print" else []
    says = {"missing": "no such G-code file", "directory": "is a directory, not a G-code file",
            "unreadable": "cannot read the G-code file: Input/output error",
            "missing directory": f"no such G-code file (no directory {where / 'nodir'})"}[case]
    line = _fails_with_one_line([command, str(path), *extra], capsys, str(path), says)
    assert line == f"error: {path}: {says}"
    if command == "print":
        assert not (where / "st" / "home.json").exists()  # refused before the machine started


def test_print_no_check_checks_the_file_too(where, capsys):
    _fails_with_one_line(["print", str(where / "nope.gcode"), "--no-check", "--state-dir", str(where / "st")],
                         capsys, "nope.gcode: no such G-code file")


@pytest.mark.parametrize("command", ["print", "console", "serve"])
@pytest.mark.parametrize("case", ["cannot create", "under a file", "a file"])
def test_a_state_directory_that_cannot_be_used(where, capsys, command, case):
    state = {"cannot create": Path("/proc/nope"), "under a file": where / "plain" / "state",
             "a file": where / "plain"}[case]
    says = {"cannot create": "/proc/nope: cannot create the state directory: No such file or directory",
            "under a file": f"{state}: cannot create the state directory: {where / 'plain'} is not a directory",
            "a file": f"{state}: is not a directory, so it cannot be the state directory"}[case]
    argv = [command, *([str(where / "part.gcode")] if command == "print" else []), "--state-dir", str(state)]
    assert _fails_with_one_line(argv, capsys) == f"error: {says}"


@pytest.mark.parametrize("command", ["print", "console"])
def test_a_log_that_cannot_be_written(where, capsys, command):
    argv = [command, *([str(where / "part.gcode")] if command == "print" else []), "--state-dir", str(where / "st")]
    _fails_with_one_line([*argv, "--log", str(where / "plain" / "run.log")], capsys,
                         f"{where / 'plain'}: is not a directory")
    _fails_with_one_line([*argv, "--log", str(where / "adir")], capsys,
                         f"{where / 'adir'}: is a directory, not a file for the run log")


def test_serve_with_a_link_that_cannot_be_made(where, capsys):
    link = where / "plain" / "link"
    line = _fails_with_one_line(["serve", "--fast", "--link", str(link), "--state-dir", str(where / "st")], capsys)
    assert str(where / "plain") in line and "Traceback" not in line
    assert "cannot create the port's symlink" in line, line  # says what it was making, not only an OSError


@pytest.mark.parametrize("command", [["circle-test", "--duration", "0.5"], ["simulate", "PART"]])
def test_a_plot_directory_is_checked_before_the_run(where, capsys, command):
    argv = [str(where / "part.gcode") if a == "PART" else a for a in command]
    _fails_with_one_line([*argv, "--plot", str(where / "plain" / "plots")], capsys,
                         f"{where / 'plain' / 'plots'}: cannot create the plot directory: {where / 'plain'} is not a "
                         "directory")


def test_ik_with_a_missing_pose_file(where, capsys):
    _fails_with_one_line(["ik", "--poses", str(where / "poses.csv")], capsys, f"{where / 'poses.csv'}:",
                         "No such file or directory")


@pytest.mark.parametrize("step", [["pulley", "MISSING", "--cable", "3"],
                                  ["preload", "MISSING", "--pose", "0,0,0,0,0,0"],
                                  ["preload", "TORQUES", "--pose-json", "MISSING"]])
def test_calibrate_with_a_missing_measurement_file(where, capsys, step):
    (where / "t.csv").write_text("cable,angle_deg,torque_nm\n")
    argv = [str(where / "missing.csv") if a == "MISSING" else str(where / "t.csv") if a == "TORQUES" else a
            for a in step]
    _fails_with_one_line(["calibrate", *argv], capsys, str(where / "missing.csv"))


def test_a_missing_config_is_one_line(where, capsys):
    code = main(["plan", str(where / "part.gcode"), "--config", str(where / "none.cfg")])
    err = capsys.readouterr().err
    assert code == 1 and err.strip() == f"error: {where / 'none.cfg'}: cannot read the machine configuration: " \
                                        "No such file or directory"
