"""Marlin conformance of `cdpr-printer serve` on the raw pty (pyserial), one behaviour per test: what
OctoPrint and Pronterface rely on. OctoPrint takes every `!!` line and every `Error:` line but the
resend and unknown-command forms for a firmware fault (it sends M112 and disconnects), so a refusal must
come as `echo:`, and a halt must be said once."""

from __future__ import annotations

import re
import time
from pathlib import Path

import pytest
import serial
from machines import machine_text, modified
from test_serial_server import Server, numbered

from cdpr_printer.frontends.serial import BLOCK_BUFFER_SIZE
from cdpr_printer.host.host import Host

POSE = re.compile(r"echo:pose: X(\S+) Y(\S+) Z(\S+) ")
TEMPERATURES = re.compile(r"^T:[0-9.]+ /[0-9.]+ B:[0-9.]+ /[0-9.]+ @:[0-9]+ B@:[0-9]+$")


def fatal(lines: list[str]) -> list[str]:
    """The lines OctoPrint would take for a firmware fault (resend requests excepted)."""
    return [x for x in lines if x.startswith("!!") or (x.startswith("Error:") and "Last Line" not in x)]


class Port:
    """The print host's end of the pty: send a line, read what comes until its `ok`."""

    def __init__(self, link: Path):
        self.serial = serial.Serial(str(link), 115200, timeout=20)
        self.seen: list[str] = []
        self.ask("M110 N0")  # in step with the server: what came before (its `start`) is read and left
        self.seen.clear()

    def line(self) -> str:
        text = self.serial.readline().decode("latin-1").strip()  # as the server encodes
        assert text, f"nothing from the port; the last lines: {self.seen[-10:]}"
        self.seen.append(text)
        return text

    def ask(self, line: str) -> list[str]:
        self.serial.write((line + "\n").encode())
        return self.until_oks(1)

    def until_oks(self, count: int) -> list[str]:
        got = []
        while count:
            got.append(self.line())
            if got[-1] == "ok" or got[-1].startswith("ok "):
                count -= 1
        return got

    def pose_x(self) -> float:
        status = self.ask("STATUS")
        return float(next(POSE.match(x) for x in status if POSE.match(x)).group(1))

    def close(self) -> None:
        self.serial.close()


@pytest.fixture(scope="module")
def cfg(tmp_path_factory) -> Path:
    """The test machine; the minimum extrusion temperature above the room's, the nozzle cold."""

    def cold_nozzle(d):
        d["extruder"]["min_extrude_temp"] = 45

    path = tmp_path_factory.mktemp("machine") / "machine.cfg"
    path.write_text(machine_text(modified(cold_nozzle)))
    return path


@pytest.fixture
def port(cfg, tmp_path, request):
    server = Server(cfg, tmp_path, request.node.name[:20])
    p = Port(server.link)
    try:
        yield p
    finally:
        p.close()
        server.close()


def test_a_refused_command_is_an_echo_and_the_machine_keeps_running(port):
    assert port.ask("G91") == ["ok"]
    outside = port.ask("G1 X500 F3000")
    assert outside[0].startswith("echo:G1: target X500.000") and outside[1:] == ["ok"]
    assert port.ask("FOO") == ['echo:Unknown command: "FOO"', "ok"]
    assert port.ask("G1 X5 F3000") == ["ok"] and port.ask("M400") == ["ok"]
    assert "echo:state: ready" in port.ask("STATUS") and port.pose_x() == pytest.approx(5.0, abs=1e-3)
    # OctoPrint's Extrude button with a cold nozzle: refused when the stream reaches it, by M400 at the latest
    got = port.ask("G1 E5 F600") + port.ask("M400")
    assert any(x.startswith("echo:") and "cold extrusion prevented" in x for x in got), got
    assert "echo:state: ready" in port.ask("STATUS")
    assert fatal(port.seen) == []


def test_a_halt_is_said_once_and_the_handshake_answers_while_halted(port):
    got = port.ask(numbered(1, "M112"))
    assert [x for x in got if x.startswith("!!")] == [
        "!! emergency stop (M112 from the print host): drives quick-stopped holding the cables, heaters off"]
    assert [x for x in got if x.startswith("Error:")] == [
        "Error:Printer halted: emergency stop (M112 from the print host): drives quick-stopped holding the "
        "cables, heaters off; ENABLE to recover"]
    halt_lines = len(port.seen)
    # OctoPrint's handshake and polling, as on a reconnect
    assert port.ask("M110 N0") == ["ok"]
    m115 = port.ask(numbered(1, "M115"))
    assert m115[0].startswith("FIRMWARE_NAME:cdpr-printer") and "Cap:EMERGENCY_PARSER:1" in m115
    assert re.fullmatch(r"ok T:\S+ /0\.0 B:\S+ /0\.0 @:0 B@:0", port.ask("M105")[-1])
    assert port.ask("M114")[0].startswith("X:")
    assert port.ask("M21") == ["echo:SD init fail", "ok"]
    assert port.ask("M27") == ["Not SD printing", "ok"]
    assert port.ask("M20") == ["Begin file list", "End file list", "ok"]
    for motion in ("G1 X1 F600", "G28", "M400"):
        refused = port.ask(motion)
        assert refused[0].startswith("echo:") and "ENABLE" in refused[0] and refused[1:] == ["ok"], refused
    # two temperature reports unasked: the port has been quiet for longer than the idle flush
    assert port.ask("M155 S1") == ["ok"]
    reports = 0
    while reports < 2:
        reports += bool(TEMPERATURES.match(port.line()))
    stop = port.ask("M155 S0")  # a last report may come before the ok
    assert stop[-1] == "ok" and all(TEMPERATURES.match(x) for x in stop[:-1]), stop
    assert fatal(port.seen[halt_lines:]) == []
    # ENABLE: the machine moves again, and the next halt is said again
    assert any(x.startswith("echo:motion enabled") for x in port.ask("ENABLE"))
    assert port.ask("G1 X1 F600") == ["ok"] and port.ask("M400") == ["ok"]
    assert len(fatal(port.ask("M112"))) == 2


def test_ok_comes_as_the_block_buffer_frees_never_in_a_burst(port):
    """One ok per line, and after each the platform has streamed all but the last BLOCK_BUFFER_SIZE moves."""
    assert port.ask(numbered(-1, "M110 N-1")) == ["ok"]
    assert port.ask(numbered(0, "G91")) == ["ok"]
    behind = []
    for i in range(1, 41):
        assert port.ask(numbered(i, "G1 X1 F3000")) == ["ok"]
        behind.append(i - port.pose_x())  # mm, 1 mm a move: moves accepted but not streamed yet
    assert max(behind) <= BLOCK_BUFFER_SIZE + 1e-6, behind
    assert port.ask("M400") == ["ok"] and port.pose_x() == pytest.approx(40.0, abs=1e-3)
    assert fatal(port.seen) == []


def test_m400_answers_when_the_motion_has_ended(port):
    assert port.ask("G90") == ["ok"]
    for x in (10, 20, 30):
        assert port.ask(f"G1 X{x} F6000") == ["ok"]
    assert port.ask("M400") == ["ok"]
    assert port.pose_x() == pytest.approx(30.0, abs=1e-6)  # at the last move's end before M400's ok


def test_m410_drops_the_queued_motion_without_a_halt(port):
    assert port.ask("G90") == ["ok"]
    assert port.ask("G1 X40 F60") == ["ok"]  # 40 s of motion
    port.serial.write(b"M400\nM410\n")  # M410 while M400 waits on the stream
    got = port.until_oks(2)
    assert any(x.startswith("echo:M410 quick stop") for x in got), got
    assert not any("emergency stop" in x for x in got), got  # a quick stop the host asked for, named as one
    assert fatal(port.seen) == []
    assert port.pose_x() < 39.0  # stopped well before the move's end
    refused = port.ask("G1 X1")
    assert refused[0].startswith("echo:") and "ENABLE" in refused[0]
    assert any(x.startswith("echo:motion enabled") for x in port.ask("ENABLE"))
    assert port.ask("G1 X1 F600") == ["ok"] and port.ask("M400") == ["ok"]
    assert port.pose_x() == pytest.approx(1.0, abs=1e-3)


def test_m115_m113_and_m155_as_marlin(port):
    m115 = port.ask("M115")
    assert {"Cap:AUTOREPORT_TEMP:1", "Cap:EMERGENCY_PARSER:1", "Cap:BUSY_PROTOCOL:1"} <= set(m115)
    assert port.ask("M113") == ["echo:M113 S2", "ok"]
    assert port.ask("M113 S5") == ["echo:M113 S5", "ok"]
    assert port.ask("M113 S99") == ["echo:M113: S99 is outside 0..60 s", "ok"]
    assert port.ask("M155 S1") == ["ok"]
    reports = 0
    while reports < 3:
        reports += bool(TEMPERATURES.match(port.line()))
    assert fatal(port.seen) == []


@pytest.fixture(scope="module")
def weak_heater_cfg(tmp_path_factory) -> Path:
    """A hotend too weak to reach 200 °C (1 W settles 7 K above the room), with a wait timeout and a runaway
    period of 10 h: M109 S200 keeps waiting, without a fault, until M108 breaks it."""

    def weak(d):
        d["heaters"]["extruder"].update(max_power=1, wait_timeout=36000, runaway_period=36000)

    path = tmp_path_factory.mktemp("weak") / "machine.cfg"
    path.write_text(machine_text(modified(weak)))
    return path


@pytest.mark.skipif(not hasattr(Host, "break_heat_wait"), reason="needs Host.break_heat_wait (the heater loop)")
def test_m108_breaks_a_heat_wait_and_keeps_the_target(weak_heater_cfg, tmp_path):
    server = Server(weak_heater_cfg, tmp_path, "m108")
    port = Port(server.link)
    try:
        assert port.ask("M113 S1") == ["echo:M113 S1", "ok"]
        port.serial.write(b"M109 S200\n")
        while port.line() != "echo:busy: processing":  # the wait is running
            pass
        port.serial.write(b"M108\n")
        port.until_oks(2)
        assert fatal(port.seen) == []  # no heater fault: the wait ended on M108, not on a timeout
        assert re.fullmatch(r"ok T:\S+ /200\.0 B:.*", port.ask("M105")[-1])
    finally:
        port.close()
        server.close()


REPORT = re.compile(r"^(?:ok )?T:([0-9.]+) /([0-9.]+) B:[0-9.]+ /[0-9.]+ @:([0-9]+) B@:[0-9]+$")


def report(lines: list[str]) -> tuple[str, str, str]:
    """(temperature, target, power) of an M105 answer."""
    found = [m for m in map(REPORT.match, lines) if m]
    assert found, lines
    return found[0].groups()


def test_a_preheat_on_wall_time_heats_while_nothing_moves(cfg, tmp_path):
    """OctoPrint's temperature tab: M104 with no motion at all. The heaters have their own loop on wall time,
    so the nozzle warms while the port is idle, and M104 S0 takes the power to 0 at once (issue 18 item 1)."""
    server = Server(cfg, tmp_path, "preheat", fast=False)
    port = Port(server.link)
    try:
        assert port.ask("M104 S200") == ["ok"]
        give_up = time.monotonic() + 120.0  # a bound on a stuck loop, not a window: the event is the rise
        while time.monotonic() < give_up:
            t_c, target_c, power = report(port.ask("M105"))
            if float(t_c) > 26.0:
                break
        else:
            raise AssertionError(f"the nozzle did not warm while idle: {port.seen[-3:]}")
        assert float(target_c) == 200.0 and int(power) == 127  # far below the target: full power
        assert port.ask("M104 S0") == ["ok"]
        t_c, target_c, power = report(port.ask("M105"))
        assert float(target_c) == 0.0 and int(power) == 0
    finally:
        port.close()
        server.close()
