"""`cdpr-printer console` driven through a pipe on the simulated bus: jog, status, refusals, ESTOP mid-move."""

from __future__ import annotations

import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from machines import machine_text

from cdpr_printer.host import commands as console_commands

DOCS = Path(__file__).resolve().parent.parent / "docs" / "console.md"
BANNER = "cdpr-printer console"
POSE = re.compile(r"^pose: X(-?[0-9.]+) Y(-?[0-9.]+) Z(-?[0-9.]+) A(-?[0-9.]+) B(-?[0-9.]+) C(-?[0-9.]+)")
# the commands the issue asks of the console; the rest of HELP is G-code (docs/gcode.md)
CONSOLE_COMMANDS = ["HELP", "STATUS", "JOG", "HOME_CALIBRATE", "G28", "ENABLE", "DISABLE", "TENSION",
                    "SET_PRELOAD", "SIM_RESET", "ESTOP", "M112", "QUIT", "M115"]


class ConsoleProcess:
    """A console subprocess on a pipe; its output lines are collected with their arrival time."""

    def __init__(self, cfg: Path, state_dir: Path, fast: bool):
        cmd = [sys.executable, "-m", "cdpr_printer", "console", "--config", str(cfg), "--state-dir", str(state_dir)]
        if fast:
            cmd.append("--fast")
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, bufsize=1)
        self.lines: list[tuple[float, str]] = []
        self.t0 = time.monotonic()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append((time.monotonic(), line.rstrip("\n")))

    def wait_for(self, predicate, timeout_s: float = 30.0, start: int = 0) -> tuple[float, str]:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            for t, line in self.lines[start:]:
                if predicate(line):
                    return t, line
            time.sleep(0.02)
        raise AssertionError(f"no such line within {timeout_s} s; got:\n" + "\n".join(self.text()))

    def send(self, text: str) -> float:
        self.proc.stdin.write(text + "\n")
        self.proc.stdin.flush()
        return time.monotonic()

    def close(self, timeout_s: float = 30.0) -> int:
        try:
            self.proc.stdin.close()
        except BrokenPipeError:
            pass
        rc = self.proc.wait(timeout_s)
        self._reader.join(5)
        return rc

    def text(self) -> list[str]:
        return [line for _, line in self.lines]


def pose_of(line: str) -> list[float]:
    return [float(v) for v in POSE.match(line).groups()]


@pytest.fixture(scope="module")
def cfg(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("machine") / "machine.cfg"
    path.write_text(machine_text())
    return path


@pytest.fixture(scope="module")
def session(cfg, tmp_path_factory) -> list[str]:
    """One scripted session on virtual time; each test below reads what it needs from its output."""
    con = ConsoleProcess(cfg, tmp_path_factory.mktemp("state"), fast=True)
    for text in ["HELP", "STATUS", "JOG X=+10 F=1200", "STATUS", "JOG A=+40", "STATUS", "JOG X=+400",
                 "JOG Q=1", "G1 X1000", "G1 A40", "M115", "JOG Y=-5 Z=+5", "STATUS", "QUIT"]:
        con.send(text)
    assert con.close() == 0
    return con.text()


def test_help_lists_every_console_command_with_the_text_in_docs(session):
    docs = DOCS.read_text()
    helps = dict(line.split(": ", 1) for line in session if re.match(r"^[A-Z][A-Z0-9_]*: ", line))
    for name in CONSOLE_COMMANDS:
        assert name in helps, f"HELP does not list {name}"
        assert f"| `{name}` | {helps[name]} |" in docs, f"docs/console.md does not give {name}'s help text"
    for name, text in console_commands.HELP.items():
        assert helps[name] == text


def test_status_reports_pose_cables_drives_and_temperatures(session):
    start = session.index("state: ready")
    block = session[start:start + 16]
    assert POSE.match(block[1])
    header = block[4].split()
    assert header[:3] == ["cable", "length", "mm"] and "tension" in header and header[-1] == "layer"
    cables = [line.split() for line in block[5:13]]
    assert [c[0] for c in cables] == [f"c{i}" for i in range(1, 9)]
    assert all(len(c) == 6 and 5.0 < float(c[3]) < 100.0 for c in cables)  # tension within the limits
    assert block[13] == "drives: all 9 OPERATION ENABLED"
    assert block[14].startswith("temperatures: T:25.0 /0.0 B:25.0 /0.0")


def test_jog_moves_the_tip_relative_to_where_it_is(session):
    poses = [pose_of(line) for line in session if POSE.match(line)]
    assert poses[0][:3] == [0.0, 0.0, -50.0]
    assert poses[1][:3] == pytest.approx([10.0, 0.0, -50.0], abs=1e-3)
    assert poses[3][:3] == pytest.approx([10.0, -5.0, -45.0], abs=1e-3)


def test_a_jog_out_of_the_workspace_is_refused_with_the_reason_and_nothing_moves(session):
    refused = [line for line in session if line.startswith("error: JOG A=+40 refused")]
    assert len(refused) == 1
    assert re.search(r"at [0-9]+ % of the way the pose X", refused[0]) and "is not feasible" in refused[0]
    assert re.search(r"limiting cable: c[1-8]\)", refused[0])
    poses = [pose_of(line) for line in session if POSE.match(line)]
    assert poses[2] == poses[1]
    assert any(line.startswith("error: JOG X=+400 refused") and "printing box on X" in line for line in session)
    assert any(line.startswith("error: JOG: unknown parameter Q") for line in session)


def test_a_move_the_planner_refuses_is_dropped_and_the_next_jog_starts_where_the_platform_is(session):
    refused = [line for line in session if line.startswith("error: pose ")]
    assert len(refused) == 1 and "is not feasible" in refused[0]
    tilt = float(re.search(r" A([0-9.]+) ", refused[0]).group(1))
    assert 0.0 < tilt <= 40.0  # the first pose on the way to A40 that the model refuses
    # had the refused G1 A40 stayed queued (or in the G-code position), this jog would start tilted by 40 deg
    last = [pose_of(line) for line in session if POSE.match(line)][-1]
    assert last == pytest.approx([10.0, -5.0, -45.0, 0.0, 0.0, 0.0], abs=1e-3)


def test_errors_are_printed_and_the_console_goes_on(session):
    g1 = next(i for i, line in enumerate(session) if line.startswith("error: G1: target X1000"))
    assert any(line.startswith("FIRMWARE_NAME:cdpr-printer") for line in session[g1:])
    assert "Cap:EMERGENCY_PARSER:1" in session


def test_estop_mid_move_stops_at_once_and_enable_recovers(cfg, tmp_path):
    con = ConsoleProcess(cfg, tmp_path / "state", fast=False)  # wall time: the jog takes 12 s
    try:
        con.wait_for(lambda line: line.startswith(BANNER))
        # the event that the long jog is starting: the M118 the worker runs right before it (no sleep)
        con.send("JOG X=+2 F=1200")
        con.send("M118 long jog next")
        con.send("JOG X=+60 F=300")
        n = len(con.lines)
        con.wait_for(lambda line: line.endswith("long jog next"))
        con.send("ESTOP")
        con.wait_for(lambda line: line.startswith("stopped (ESTOP"), start=n)
        n = len(con.lines)
        con.send("STATUS")
        con.wait_for(lambda line: line.startswith("temperatures:"), start=n)
        after = con.text()[n:]
        assert after[0].startswith("state: STOPPED") and "ENABLE to recover" in after[0]
        x = pose_of(after[1])[0]
        # the prompt took ESTOP while the 12 s jog streamed: it stopped short of X62, where it would have ended
        # had ESTOP waited for it (and not before the first jog's X2)
        assert 2.0 - 1e-3 <= x < 61.0, f"the platform should have stopped on the way, at X{x}"
        assert "drives: all 9 QUICK STOP ACTIVE" in after
        n = len(con.lines)
        con.send("JOG X=+1")
        con.wait_for(lambda line: line.startswith("error: the drives are stopped"), start=n)
        con.send("ENABLE")
        con.wait_for(lambda line: line.startswith("motion enabled at"), start=n)
        con.send("JOG X=+2 F=1200")
        n = len(con.lines)
        con.send("STATUS")
        con.wait_for(lambda line: line.startswith("temperatures:"), start=n)
        after = con.text()[n:]
        assert after[0] == "state: ready"
        assert pose_of(after[1])[0] == pytest.approx(x + 2.0, abs=0.01)
        con.send("QUIT")
        assert con.close() == 0
    finally:
        if con.proc.poll() is None:
            con.proc.kill()
