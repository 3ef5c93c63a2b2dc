"""`cdpr-printer serve`: Marlin framing, and a real print host (printrun's printcore) printing through the pty."""

from __future__ import annotations

import math
import os
import re
import subprocess
import threading
import time
import types
from pathlib import Path

import pytest
import serial
from machines import machine_text, modified
from serve_process import start_serve

from cdpr_printer.errors import GCodeError, GCodeErrorKind
from cdpr_printer.frontends.serial import LineFramer, SerialServer
from cdpr_printer.gcode.parser import checksum, command_word

ROOT = Path(__file__).resolve().parent.parent
DISC = ROOT / "gcode" / "disc_short.gcode"


def numbered(n: int, command: str) -> str:
    body = f"N{n} {command}"
    return f"{body}*{checksum(body)}"


# --- framing ----------------------------------------------------------------------------------------


def test_a_numbered_line_with_its_checksum_is_accepted():
    f = LineFramer()
    framed = f.accept(numbered(1, "G1 X10 Y2"))
    assert (framed.command, framed.replies, framed.line_number) == ("G1 X10 Y2", [], 1)
    assert f.last_line == 1


def test_a_wrong_checksum_asks_for_a_resend_of_that_line():
    f = LineFramer()
    f.accept(numbered(1, "G90"))
    good = numbered(2, "G1 X1")
    body, cs = good.rsplit("*", 1)
    framed = f.accept(f"{body}*{(int(cs) + 1) % 256}")
    assert framed.command is None
    assert framed.replies == ["Error:checksum mismatch, Last Line: 1", "Resend: 2", "ok"]
    assert f.accept(good).command == "G1 X1"


def test_a_skipped_line_number_asks_for_the_missing_line():
    f = LineFramer()
    f.accept(numbered(1, "G90"))
    framed = f.accept(numbered(3, "G1 X1"))
    assert framed.replies[1:] == ["Resend: 2", "ok"]
    assert framed.replies[0].startswith("Error:Line Number is not Last Line Number+1")


def test_m110_sets_the_line_number_as_printcore_sends_it():
    f = LineFramer()
    f.accept(numbered(1, "G90"))
    assert f.accept(numbered(-1, "M110 N-1")).command == "M110 N-1"
    assert f.last_line == -1
    assert f.accept(numbered(0, "G91")).command == "G91"
    f.accept("M110 N41")
    assert f.last_line == 41 and f.accept(numbered(42, "G90")).replies == []


def test_a_line_number_needs_a_checksum_and_plain_lines_need_neither():
    f = LineFramer()
    assert f.accept("N1 G90").replies[1] == "Resend: 1"
    assert f.accept("G1 X1*12").replies[0].startswith("Error:No Line Number with checksum")
    assert f.accept("M105").command == "M105"
    assert f.accept("   ").command is None
    assert command_word("g01 x1") == "G1" and command_word("STATUS") == "STATUS"


# --- the protocol around a stand-in host ------------------------------------------------------------------


class SlowHost:
    """What SerialServer needs of a Host. `run_line` of G4 or M109 blocks until `release` is set (by the test,
    by request_stop or by break_heat_wait); every call is recorded in order."""

    def __init__(self):
        self.respond_fn = None
        self.heaters = types.SimpleNamespace(report=lambda: "T:25.0 /0.0 B:25.0 /0.0 @:0 B@:0")
        self.bus = None
        self.pose = None
        self.release = threading.Event()
        self.blocked = threading.Event()  # a G4 or M109 is running
        self.calls: list[str] = []

    def run_line(self, text, line_no):
        self.calls.append(text)
        if text.startswith(("G4", "M109")):
            self.blocked.set()
            assert self.release.wait(30), f"{text} was never released"

    def flush(self):
        pass

    def request_stop(self, reason):
        self.calls.append(f"request_stop {reason}")
        self.release.set()

    def coordinated_stop(self, reason):
        self.calls.append(f"coordinated_stop {reason}")

    def respond(self, message):
        self.respond_fn(message)


class HeatWaitHost(SlowHost):
    """A host whose heat wait M108 can break (the method the heater loop provides)."""

    def break_heat_wait(self):
        self.calls.append("break_heat_wait")
        self.release.set()


class Lines:
    """What the server wrote, with a wait for a condition on it (events, not time windows)."""

    def __init__(self):
        self.lines: list[str] = []
        self._cond = threading.Condition()

    def __call__(self, line: str) -> None:
        with self._cond:
            self.lines.append(line)
            self._cond.notify_all()

    def wait_for(self, predicate, timeout_s: float = 30.0) -> None:
        with self._cond:
            assert self._cond.wait_for(lambda: predicate(self.lines), timeout_s), self.lines


def test_busy_lines_carry_the_temperatures_and_m113_sets_their_interval():
    out = Lines()
    host = SlowHost()
    server = SerialServer(host, out)
    server.receive("M113")
    server.receive("M113 S1")
    server.receive("M113 S61")
    server.receive("G4 S30")
    out.wait_for(lambda lines: lines.count("echo:busy: processing") >= 2)
    host.release.set()
    server.close()
    lines = out.lines
    assert lines[:6] == ["echo:M113 S2", "ok", "echo:M113 S1", "ok", "echo:M113: S61 is outside 0..60 s", "ok"]
    rest = lines[6:]
    assert rest[-1] == "ok" and rest.count("ok") == 1  # the dwell's ok comes after its busy lines
    busy = [i for i, line in enumerate(rest) if line == "echo:busy: processing"]
    assert len(busy) >= 2 and all(rest[i + 1] == "T:25.0 /0.0 B:25.0 /0.0 @:0 B@:0" for i in busy)


def interrupted(host, first: str, second: str) -> Lines:
    """The server's output once both have their ok, when `second` arrives while `first` (a G4 or an M109, in
    which the host blocks) runs."""
    out = Lines()
    server = SerialServer(host, out)
    server.receive(numbered(1, first))
    assert host.blocked.wait(30)
    server.receive(numbered(2, second))
    out.wait_for(lambda lines: lines.count("ok") == 2)
    server.close()
    return out


def test_m112_acts_while_another_command_runs():
    host = SlowHost()
    out = interrupted(host, "G4 S30", "M112")
    assert host.calls[:2] == ["G4 S30", "request_stop M112 from the print host"]
    assert "coordinated_stop M112 from the print host" in host.calls
    lines = out.lines
    assert lines[0] == "ok" and lines[1].startswith("echo:stopped (M112 from the print host): every drive")
    assert lines[2].startswith("!! emergency stop (M112 from the print host)")
    assert lines[3].startswith("Error:Printer halted: emergency stop (M112 from the print host)")
    assert lines[4:] == ["ok"]


def test_m108_breaks_a_heat_wait_as_it_arrives_and_nothing_stops():
    host = HeatWaitHost()
    out = interrupted(host, "M109 S200", "M108")  # both ok: the wait ended without closing the server
    assert host.calls == ["M109 S200", "break_heat_wait"]  # no stop requested, M108 itself not run
    assert out.lines == ["ok", "ok"]


def test_m108_on_a_host_that_cannot_break_a_heat_wait_says_so_without_a_halt():
    out = Lines()
    host = SlowHost()
    server = SerialServer(host, out)
    server.receive("M108")
    server.close()
    assert host.calls == []
    assert out.lines[0].startswith("echo:M108: this host cannot break a heat wait") and out.lines[1:] == ["ok"]


def test_m410_stops_the_queue_as_it_arrives_and_is_no_halt():
    host = SlowHost()
    out = interrupted(host, "G4 S30", "M410")
    assert host.calls[:3] == ["G4 S30", "request_stop M410 quick stop from the print host",
                              "coordinated_stop M410 quick stop from the print host"]
    assert not [line for line in out.lines if line.startswith(("!!", "Error:"))], out.lines
    assert any(line.startswith("echo:M410 quick stop") for line in out.lines)
    assert out.lines.count("ok") == 2


class FaultWhileIdleHost(SlowHost):
    """A host on which a stop is asked from another thread while no command runs (the heater loop's fault)."""

    def __init__(self):
        super().__init__()
        self.reason = None
        self.checks = 0  # how often the server looked

    @property
    def stop_reason(self):
        self.checks += 1
        return self.reason


def test_a_stop_asked_while_idle_is_made_and_announced_once():
    out = Lines()
    host = FaultWhileIdleHost()
    server = SerialServer(host, out, idle_flush_s=0.01)
    host.reason = "extruder: thermal runaway"
    out.wait_for(lambda lines: any(x.startswith("Error:Printer halted") for x in lines))
    checks = host.checks
    server.receive("M105")
    out.wait_for(lambda lines: lines[-1].startswith("ok T:"))
    deadline = time.monotonic() + 30
    while host.checks < checks + 3:  # the server has been idle again, more than once (an event count)
        assert time.monotonic() < deadline, host.checks
        time.sleep(0.005)
    server.close()
    assert "coordinated_stop extruder: thermal runaway" in host.calls
    assert [x for x in out.lines if x.startswith(("!!", "Error:"))] == [
        "!! emergency stop (extruder: thermal runaway): drives quick-stopped holding the cables, heaters off",
        "Error:Printer halted: emergency stop (extruder: thermal runaway): drives quick-stopped holding the "
        "cables, heaters off; ENABLE to recover"]


def test_refusals_are_answered_from_the_errors_fields_not_their_text():
    out: list[str] = []
    host = SlowHost()
    host.gcode = types.SimpleNamespace(motion_failed=False)
    errors = iter([GCodeError("whatever the message says", 1, command="FOO", kind=GCodeErrorKind.UNKNOWN_COMMAND),
                   GCodeError("unknown command BAR, says a host command", 2, command="BAR")])

    def refuse(text, line_no):
        raise next(errors)

    host.run_line = refuse
    server = SerialServer(host, out.append)
    server.receive("FOO")
    server.receive("BAR")
    server.close()
    # an `echo:` and the ok: print hosts take `!!` and `Error:` for a firmware fault and disconnect
    assert out == ['echo:Unknown command: "FOO"', "ok", "echo:unknown command BAR, says a host command", "ok"]


def test_m112_with_a_corrupted_checksum_still_stops_and_asks_for_the_resend():
    out = Lines()
    host = SlowHost()
    server = SerialServer(host, out)
    server.receive(numbered(1, "G4 S30"))
    assert host.blocked.wait(30)
    good = numbered(2, "M112")
    bad = good[:-1] + ("0" if not good.endswith("0") else "1")
    server.receive(bad)
    out.wait_for(lambda lines: "ok" in lines and "Resend: 2" in lines)
    server.close()
    assert "request_stop M112 from the print host" in host.calls  # the dwell was released by the stop
    assert "coordinated_stop M112 from the print host" in host.calls
    assert "Resend: 2" in out.lines


# --- the server as a subprocess -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def cfg(tmp_path_factory) -> Path:
    """A test machine with strong heaters and a low minimum extrusion temperature: M109 waits are short."""

    def quick_heaters(d):
        d["heaters"]["extruder"]["max_power"] = 400
        d["heaters"]["bed"]["max_power"] = 4000
        d["extruder"]["min_extrude_temp"] = 45

    path = tmp_path_factory.mktemp("machine") / "machine.cfg"
    path.write_text(machine_text(modified(quick_heaters)))
    return path


class Server:
    """`cdpr-printer serve --fast` (or on wall time) in a subprocess, with its link in tmp_path."""

    def __init__(self, cfg: Path, tmp_path: Path, name: str, fast: bool = True):
        self.link = tmp_path / f"{name}-printer"
        self.proc, self.log = start_serve([*(["--fast"] if fast else []), "--link", str(self.link),
                                           "--config", str(cfg), "--state-dir", str(tmp_path / f"{name}-state")])

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise
        assert self.proc.returncode == 0, "".join(self.log)
        assert not self.link.exists(), "serve left its symlink behind"


def test_the_port_answers_m105_m115_and_resends_over_the_raw_pty(cfg, tmp_path):
    server = Server(cfg, tmp_path, "raw")
    try:
        assert os.path.realpath(server.link).startswith("/dev/pts/")
        port = serial.Serial(str(server.link), 115200, timeout=5)
        port.reset_input_buffer()

        def ask(line: str, until: str) -> list[str]:
            port.write((line + "\n").encode())
            got = []
            while True:
                text = port.readline().decode().strip()
                assert text, f"no answer to {line!r}; got {got}"
                got.append(text)
                if text.startswith(until):
                    return got

        assert re.fullmatch(r"ok T:25\.0 /0\.0 B:25\.0 /0\.0 @:0 B@:0", ask("M105", "ok")[-1])
        m115 = ask("M115", "ok")
        assert m115[0].startswith("FIRMWARE_NAME:cdpr-printer ") and "PROTOCOL_VERSION:1.0" in m115[0]
        assert "MACHINE_TYPE:cable-robot EXTRUDER_COUNT:1" in m115[0] and "Cap:BUSY_PROTOCOL:1" in m115
        ask(numbered(-1, "M110 N-1"), "ok")
        assert ask(numbered(0, "G91"), "ok") == ["ok"]
        bad = numbered(1, "G1 X5 F600")[:-1] + "0"
        assert ask(bad, "ok") == ["Error:checksum mismatch, Last Line: 0", "Resend: 1", "ok"]
        assert ask(numbered(2, "G1 X5"), "ok")[1] == "Resend: 1"
        assert ask(numbered(1, "G1 X5 F600"), "ok") == ["ok"]
        assert ask("FOO", "ok") == ['echo:Unknown command: "FOO"', "ok"]
        assert ask("G1 X500", "ok")[0].startswith("echo:G1: target X505.000")  # relative: X5 was queued
        ask("M400", "ok")
        status = ask("STATUS", "ok")
        assert "echo:pose: X5.000 Y0.000 Z-50.000 A0.000 B0.000 C0.000 (platform, mm and deg)" in status
        port.close()
    finally:
        server.close()


# --- a print host prints through the port ----------------------------------------------------------------


@pytest.fixture(scope="module")
def printrun():
    reason = "printrun is not installed (pip install --no-deps printrun): no print host to test with"
    pytest.importorskip("printrun.printcore", reason=reason)
    pytest.importorskip("printrun.gcoder", reason=reason)
    from printrun import gcoder, printcore

    return printcore, gcoder

STATUS_POSE = re.compile(r"echo:gcode: X:(\S+) Y:(\S+) Z:(\S+) E:(\S+) A:(\S+) B:(\S+) C:(\S+)")
STATUS_FILAMENT = re.compile(r"echo:filament: (\S+) mm fed")


def short_print() -> list[str]:
    """A few dozen moves around a circle with heating: a print in seconds."""
    lines = ["; a short test print", "G28", "M140 S40", "M104 S50", "M109 S50", "G21", "G90", "M83", "G92 E0",
             "G1 Z0.3 F3000"]
    for i in range(41):
        a = 2 * math.pi * i / 40
        lines.append(f"G1 X{25 * math.cos(a):.3f} Y{25 * math.sin(a):.3f} E0.04 F2400")
    lines += ["G1 E-0.5 F2100", "G1 Z5 F3000", "G1 X0 Y0 A2 F3000", "M104 S0", "M140 S0"]
    return lines


def print_with_printcore(printrun, server: Server, lines: list[str], corrupt_line: int | None = None,
                         timeout_s: float = 120.0) -> tuple[list[str], list[float], float]:
    """Stream lines with printcore (line numbers, checksums); with corrupt_line, that line's first sending
    carries a wrong checksum. Returns what the port sent, the final G-code position and the filament fed."""
    printcore, gcoder = printrun
    received: list[str] = []
    core = printcore.printcore()
    core.recvcb = lambda line: received.append(line.strip())
    core.connect(str(server.link), 115200)
    try:
        end = time.monotonic() + 20
        while not core.online:
            assert time.monotonic() < end, "printcore did not get online: " + " | ".join(received)
            time.sleep(0.01)
        if corrupt_line is not None:
            write = core.printer.write
            prefix = f"N{corrupt_line} ".encode()
            corrupted = []

            def corrupting_write(data: bytes):
                if not corrupted and data.startswith(prefix):
                    body, cs = data.rstrip(b"\n").rsplit(b"*", 1)
                    data = body + b"*" + str((int(cs) + 1) % 256).encode() + b"\n"
                    corrupted.append(data)
                return write(data)

            core.printer.write = corrupting_write
        assert core.startprint(gcoder.LightGCode(lines))
        end = time.monotonic() + timeout_s
        while core.printing:
            assert time.monotonic() < end, "the print did not finish in time"
            time.sleep(0.05)
        core.send_now("M400")
        core.send_now("STATUS")
        end = time.monotonic() + 30
        while not any(line.startswith("echo:temperatures:") for line in received):
            assert time.monotonic() < end, "no STATUS after the print: " + " | ".join(received[-20:])
            time.sleep(0.02)
    finally:
        core.disconnect()
    pose = [float(v) for v in next(STATUS_POSE.match(x) for x in received if STATUS_POSE.match(x)).groups()]
    filament = float(next(STATUS_FILAMENT.match(x) for x in received if STATUS_FILAMENT.match(x)).group(1))
    return received, pose, filament


def test_printcore_prints_a_short_file_and_a_corrupted_line_is_resent(printrun, cfg, tmp_path):
    lines = short_print()
    clean = Server(cfg, tmp_path, "clean")
    try:
        got, pose, filament = print_with_printcore(printrun, clean, lines)
    finally:
        clean.close()
    assert not [x for x in got if x.startswith(("!!", "Error:", "Resend:"))], got
    assert pose == pytest.approx([0.0, 0.0, 5.0, 41 * 0.04 - 0.5, 2.0, 0.0, 0.0], abs=1e-6)
    assert filament == pytest.approx(41 * 0.04 - 0.5, abs=1e-6)
    assert "echo:state: ready" in got and "echo:drives: all 9 OPERATION ENABLED" in got

    corrupted = Server(cfg, tmp_path, "corrupted")
    try:
        got2, pose2, filament2 = print_with_printcore(printrun, corrupted, lines, corrupt_line=20)
    finally:
        corrupted.close()
    assert "Resend: 20" in got2 and any(x.startswith("Error:checksum mismatch, Last Line: 19") for x in got2)
    assert not [x for x in got2 if x.startswith("!!")], got2
    assert pose2 == pose and filament2 == filament


def test_printcore_prints_the_bundled_disc_on_the_simulated_bus(printrun, cfg, tmp_path):
    lines = DISC.read_text().splitlines()
    server = Server(cfg, tmp_path, "disc")
    try:
        got, pose, filament = print_with_printcore(printrun, server, lines, timeout_s=240)
    finally:
        server.close()
    assert not [x for x in got if x.startswith(("!!", "Error:"))], got[-20:]
    last_move = next(line for line in reversed(lines) if line.startswith("G1") and "X" in line)
    x, y = (float(re.search(rf"{a}(-?[0-9.]+)", last_move).group(1)) for a in "XY")
    assert pose[:2] == pytest.approx([x, y], abs=1e-6)
    assert filament == pytest.approx(230.6, abs=0.1)  # what `print` reports for this file
    assert "echo:state: ready" in got
