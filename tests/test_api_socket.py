"""The Klippy API socket without Moonraker: the framing, the JSON it may send, the print job on a real Host
(pause lifts and holds, resume returns to the paused pose), and the protocol over a raw Unix socket against
`serve --fast --api-socket` (pipelining, id reuse, several connections, queries answered while G-code runs,
Klipper's error shapes, restart dropping the connections)."""

from __future__ import annotations

import json
import math
import re
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from machines import machine_text, modified
from serve_process import start_serve

from cdpr_printer.config.loader import load_machine
from cdpr_printer.frontends.api_wire import ETX, Framer, encode, jsonable
from cdpr_printer.host import print_job as print_job_module
from cdpr_printer.host import ui_commands
from cdpr_printer.host.print_job import PAUSE_LIFT_M, PrintJob, filename_param
from cdpr_printer.launch import make_host

ROOT = Path(__file__).resolve().parent.parent
SHORT = Path(__file__).resolve().parent / "gcode" / "short_print.gcode"
WAIT_S = 120.0


# --- framing and encoding ------------------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(st.lists(st.dictionaries(st.text(max_size=5), st.integers() | st.text(max_size=8), max_size=4), min_size=1,
                max_size=6), st.lists(st.integers(min_value=1, max_value=40), min_size=1, max_size=30))
def test_etx_frames_come_back_whole_whatever_the_chunks(messages, cuts):
    stream = b"".join(encode(m) for m in messages)
    framer = Framer()
    got, pos, i = [], 0, 0
    while pos < len(stream):
        step = cuts[i % len(cuts)]
        got += framer.feed(stream[pos:pos + step])
        pos += step
        i += 1
    assert [json.loads(f) for f in got] == messages


def test_nan_and_infinity_never_reach_the_wire():
    msg = {"a": float("nan"), "b": [np.float64("inf"), np.int64(3), np.bool_(True)], "c": np.array([1.5, -np.inf])}
    data = encode(msg)
    assert data.endswith(ETX)
    assert json.loads(data[:-1]) == {"a": None, "b": [None, 3, True], "c": [1.5, None]}
    assert b"NaN" not in data and b"Infinity" not in data
    assert jsonable((1, 2)) == [1, 2]


@given(st.text(st.characters(blacklist_categories=("Cs", "Cc")), min_size=1, max_size=30).filter(
    lambda s: s.strip() == s and not s.startswith("/")))
def test_a_filename_quoted_as_moonraker_quotes_it_reads_back(name):
    # Moonraker's klippy_apis.start_print: FILENAME="<name with " escaped as \">"
    script_arg = 'FILENAME="{}"'.format(name.replace("\\", "\\\\").replace('"', '\\"'))
    assert filename_param(script_arg) == name


def test_filename_param_needs_a_filename():
    assert filename_param("") is None and filename_param("OTHER=1") is None
    assert filename_param("FILENAME=sub/dir/x.gcode") == "sub/dir/x.gcode"


# --- the print job on a real Host ----------------------------------------------------------------------


def quick_machine_cfg(path: Path, extra: str = "") -> Path:
    def quick_heaters(d):
        d["heaters"]["extruder"]["max_power"] = 400
        d["heaters"]["bed"]["max_power"] = 4000
        d["extruder"]["min_extrude_temp"] = 45

    path.write_text(machine_text(modified(quick_heaters)) + extra)
    return path


@pytest.fixture
def host_and_job(tmp_path):
    machine = load_machine(quick_machine_cfg(tmp_path / "machine.cfg"))
    host = make_host(machine, tmp_path / "state")
    host.start()
    gcodes = tmp_path / "gcodes"
    (gcodes / "sub").mkdir(parents=True)
    (gcodes / "sub" / "Short.gcode").write_bytes(SHORT.read_bytes())
    ui_commands.register(host)
    job = PrintJob(host, gcodes)
    try:
        yield host, job
    finally:
        host.close()


def test_pause_lifts_and_holds_and_resume_returns_to_the_paused_pose(host_and_job):
    host, job = host_and_job
    job.start("sub/short.gcode")  # found whatever the case, as Klipper does
    assert job.print_stats()["state"] == "printing" and job.filename == "sub/Short.gcode"
    # into the perimeters: past the heating and the first travel, extrusion going on
    while job.file_position < 0.4 * job.file_size:
        job.step()
    host.flush()  # what PAUSE does first: the moves read so far run to their end
    before = host.pose.copy()
    e_before = host.stats.filament_m
    job.pause()
    assert job.print_stats()["state"] == "paused" and job.pause_resume() == {"is_paused": True}
    assert job.virtual_sdcard()["is_active"] is False
    paused_pose = host.pose.copy()
    # lifted: only z changed, by the lift (a translation moves the platform as the tip); filament retracted
    assert paused_pose[2] - before[2] == pytest.approx(PAUSE_LIFT_M, abs=1e-9)
    assert np.allclose(paused_pose[[0, 1, 3, 4, 5]], before[[0, 1, 3, 4, 5]], atol=1e-9)
    assert host.stats.filament_m < e_before
    assert host.bus.stopped is False and host.enabled  # the winches hold: nothing is switched off
    position = job.file_position
    job.pause()  # already paused: nothing moves
    assert np.array_equal(host.pose, paused_pose) and job.file_position == position
    hotend = host.heaters["extruder"]
    hot_c = hotend.temperature_c
    hotend.temperature_c = host.machine.extruder.min_extrude_temp_c - 1  # cooled down during the pause
    with pytest.raises(Exception, match="RESUME refused, nothing moved"):
        job.resume()
    assert np.array_equal(host.pose, paused_pose) and job.is_paused
    hotend.temperature_c = hot_c
    job.resume()
    back = host.pose.copy()
    assert job.print_stats()["state"] == "printing" and job.pause_resume() == {"is_paused": False}
    # the platform is back where the file left it, the retraction recovered
    assert np.allclose(back, before, atol=1e-9)
    assert host.stats.filament_m == pytest.approx(e_before, abs=1e-12)
    while job.active:
        job.step()
    stats = job.print_stats()
    assert stats["state"] == "complete"
    assert job.virtual_sdcard()["progress"] == 1.0 and job.virtual_sdcard()["file_path"] is None
    assert stats["print_duration"] <= stats["total_duration"]
    # filament from the drives' stream: the file's own sum of E (relative extrusion) is the reference
    e_sum = sum(float(m.group(1)) for m in re.finditer(r"^G1 [^;\n]*E(-?[0-9.]+)", SHORT.read_text(), re.M))
    assert stats["filament_used"] == pytest.approx(e_sum, abs=0.05)


def test_start_refuses_a_busy_card_a_missing_file_and_a_file_that_fails_the_check(host_and_job):
    host, job = host_and_job
    with pytest.raises(Exception, match="Unable to open file"):
        job.start("nope.gcode")
    with pytest.raises(Exception, match="outside the G-code directory"):
        job.start("../machine.cfg")
    bad = job.gcode_dir / "far.gcode"
    bad.write_text("G28\nG1 X400 Y0 Z10 F3000\n")
    with pytest.raises(Exception, match="pre-flight check failed"):
        job.start("far.gcode")
    stats = job.print_stats()
    assert stats["state"] == "error" and "pre-flight" in stats["message"] and stats["filename"] == "far.gcode"
    job.reset_file()
    job.start("sub/Short.gcode")
    while host.heaters["bed"].target_c == 0:  # into the file's heating
        job.step()
    with pytest.raises(Exception, match="SD busy"):
        job.start("sub/Short.gcode")
    with pytest.raises(Exception, match="SD busy"):
        job.reset_file()
    job.cancel()
    assert job.print_stats()["state"] == "cancelled"
    assert job.virtual_sdcard() == {"file_path": None, "progress": 0.0, "is_active": False, "file_position": 0,
                                    "file_size": 0}
    assert all(h.target_c == 0 for h in host.heaters.by_name.values())


def test_set_print_stats_info_and_the_ui_commands(host_and_job):
    host, job = host_and_job
    host.run_line("SET_PRINT_STATS_INFO TOTAL_LAYER=10 CURRENT_LAYER=3")
    assert job.print_stats()["info"] == {"total_layer": 10, "current_layer": 3}
    host.run_line("SET_HEATER_TEMPERATURE HEATER=heater_bed TARGET=55")
    host.flush()
    assert host.heaters["bed"].target_c == 55
    host.run_line("TURN_OFF_HEATERS")
    assert host.heaters["bed"].target_c == 0
    host.run_line("SET_FAN_SPEED FAN=fan SPEED=0.5")
    host.flush()
    assert host.heaters.fan.speed == 0.5
    with pytest.raises(Exception, match="FAN='nofan'"):
        host.run_line("SET_FAN_SPEED FAN=nofan SPEED=0.5")
    # the UIs' jog: saved state, a relative move, the state back (absolute again)
    host.run_line("G90")
    before = host.gcode.state.position_mm.copy()
    for line in ("SAVE_GCODE_STATE NAME=_ui_movement", "G91", "G1 X10 F6000", "RESTORE_GCODE_STATE NAME=_ui_movement"):
        host.run_line(line)
    host.flush()
    assert host.gcode.state.absolute_coord is True
    assert host.gcode.state.position_mm[0] == pytest.approx(before[0] + 10)
    # SET_GCODE_OFFSET with MOVE=1: the G-code position stays, the nozzle follows the offset
    g_before = host.gcode.state.position_mm - host.gcode.state.offset_mm
    host.run_line("SET_GCODE_OFFSET Z_ADJUST=0.2 MOVE=1")
    host.flush()
    st_ = host.gcode.state
    assert np.allclose(st_.position_mm - st_.offset_mm, g_before)
    assert st_.position_mm[2] == pytest.approx(before[2] + 0.2) and host.homing_origin_mm[2] == pytest.approx(0.2)


def test_every_api_command_is_documented_with_its_help_text():
    docs = (ROOT / "docs" / "moonraker.md").read_text()
    for name, text in {**print_job_module.HELP, **ui_commands.HELP}.items():
        assert f"| `{name}` | {text} |" in docs, name


# --- the protocol over the socket ----------------------------------------------------------------------


def until(condition, what: str):
    """Wait for condition() to return something true (the event), at most WAIT_S; returns it."""
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        got = condition()
        if got:
            return got
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


class Client:
    """A raw Klippy API client: ETX-framed JSON on the Unix socket; messages kept in order of arrival."""

    def __init__(self, path: Path):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.connect(str(path))
        self.framer = Framer()
        self.received: list[dict] = []
        self.closed = threading.Event()
        self._cv = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        while True:
            try:
                data = self.sock.recv(65536)
            except OSError:
                data = b""
            if not data:
                self.closed.set()
                with self._cv:
                    self._cv.notify_all()
                return
            for f in self.framer.feed(data):
                with self._cv:
                    self.received.append(json.loads(f))
                    self._cv.notify_all()

    def send(self, *requests: dict) -> None:
        self.sock.sendall(b"".join(encode(r) for r in requests))  # pipelined: one write, no waiting

    def wait(self, match, what: str, since: int = 0) -> dict:
        deadline = time.monotonic() + WAIT_S
        with self._cv:
            while True:
                for m in self.received[since:]:
                    if match(m):
                        return m
                if self.closed.is_set():
                    raise AssertionError(f"connection closed before {what}")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"timed out waiting for {what}")
                self._cv.wait(left)

    def reply(self, req_id) -> dict:
        return self.wait(lambda m: m.get("id") == req_id and ("result" in m or "error" in m), f"reply {req_id}")

    def call(self, req_id, method: str, params: dict | None = None) -> dict:
        n = len(self.received)
        self.send({"id": req_id, "method": method, "params": params or {}})
        return self.wait(lambda m: m.get("id") == req_id, f"reply to {method}", since=n)

    def close(self) -> None:
        self.sock.close()


class Serve:
    """`serve --fast --api-socket` in a subprocess, with the short print in its G-code directory (machine.cfg's
    gcode_dir, relative to the file)."""

    def __init__(self, tmp: Path, *extra: str):
        cfg = quick_machine_cfg(tmp / "machine.cfg", "\ngcode_dir: gcodes\n")
        (tmp / "gcodes").mkdir()
        (tmp / "gcodes" / "short.gcode").write_bytes(SHORT.read_bytes())
        self.sock = tmp / "klippy.sock"
        self.link = tmp / "printer"
        self.state = tmp / "state"
        self.proc, self.log = start_serve(["--fast", "--link", str(self.link), "--api-socket", str(self.sock),
                                           "--config", str(cfg), "--state-dir", str(self.state), *extra])

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(30)
        assert self.proc.returncode == 0, "".join(self.log)
        assert not self.sock.exists(), "serve left its socket behind"


@pytest.fixture(scope="module")
def serve(tmp_path_factory):
    s = Serve(tmp_path_factory.mktemp("api"))
    try:
        yield s
    finally:
        s.close()


@pytest.fixture(scope="module")
def server(serve):
    return serve.sock


def test_pipelined_requests_are_answered_by_id_and_ids_may_repeat(server):
    c = Client(server)
    try:
        c.send({"id": 1, "method": "info", "params": {"client_info": {"program": "Moonraker", "version": "0.11.0"}}},
               {"id": 2, "method": "list_endpoints", "params": {}},
               {"id": 3, "method": "objects/query", "params": {"objects": {"webhooks": None, "toolhead": ["nope"]}}},
               {"method": "info", "params": {}})  # no id: a notification, no answer
        info = c.reply(1)["result"]
        assert info["state"] == "ready" and "klipper_path" in info and "python_path" in info
        assert {"gcode/script", "objects/subscribe", "emergency_stop"} <= set(c.reply(2)["result"]["endpoints"])
        status = c.reply(3)["result"]["status"]
        assert status["webhooks"] == {"state": "ready", "state_message": "Printer is ready"}
        assert status["toolhead"] == {"nope": None}
        again = c.call(1, "objects/query", {"objects": {"nothing_here": None}})
        assert again["result"]["status"] == {"nothing_here": {}}
        bad = c.call(4, "objects/query", {"objects": {"toolhead": "position"}})
        assert bad["error"] == {"error": "WebRequestError", "message": "Invalid argument"}
        unknown = c.call(5, "no/such/endpoint")
        assert unknown["error"]["message"] == "No registered callback for path 'no/such/endpoint'"
    finally:
        c.close()


def test_queries_are_answered_while_gcode_runs_and_errors_keep_klippers_shape(server):
    c = Client(server)
    try:
        c.call(1, "gcode/subscribe_output", {"response_template": {"method": "process_gcode_response"}})
        n = len(c.received)
        c.send({"id": 10, "method": "gcode/script", "params": {"script": "G4 P20000"}},
               {"id": 11, "method": "objects/query", "params": {"objects": {"idle_timeout": ["state"]}}})
        c.reply(10)
        order = [m.get("id") for m in c.received[n:] if m.get("id") in (10, 11)]
        assert order == [11, 10]  # the query did not wait for the 20 s dwell
        assert c.reply(11)["result"]["status"]["idle_timeout"]["state"] == "Printing"
        c.call(12, "gcode/script", {"script": "FOO_BAR"})
        assert c.reply(12)["result"] == {}  # Klipper: an unknown command is info, not an error
        c.wait(lambda m: m.get("params", {}).get("response") == '// Unknown command:"FOO_BAR"', "the unknown info")
        err = c.call(13, "gcode/script", {"script": "G90\nG1 X9999\nM117 not reached"})
        assert err["error"]["error"] == "WebRequestError" and "box" in err["error"]["message"]
        c.wait(lambda m: str(m.get("params", {}).get("response", "")).startswith("!! "), "the !! line")
        assert c.call(14, "objects/query", {"objects": {"display_status": ["message"]}})["result"]["status"] == \
            {"display_status": {"message": None}}
    finally:
        c.close()


def test_subscriptions_are_per_connection_and_send_only_what_changed(server):
    a, b = Client(server), Client(server)
    try:
        tmpl = {"method": "process_status_update"}
        first = a.call(1, "objects/subscribe", {"objects": {"gcode_move": ["speed_factor"], "fan": None},
                                                "response_template": tmpl})
        assert first["result"]["status"]["gcode_move"] == {"speed_factor": 1.0}
        b.call(1, "objects/subscribe", {"objects": {"toolhead": ["max_accel"]}, "response_template": tmpl})
        n_b = len(b.received)
        a.call(2, "gcode/script", {"script": "M220 S150"})
        upd = a.wait(lambda m: m.get("method") == "process_status_update", "a's update")
        assert set(upd["params"]) == {"eventtime", "status"}
        assert upd["params"]["status"] == {"gcode_move": {"speed_factor": 1.5}}
        b.call(2, "gcode/script", {"script": "SET_VELOCITY_LIMIT ACCEL=1234"})
        upd_b = b.wait(lambda m: m.get("method") == "process_status_update", "b's update")
        assert upd_b["params"]["status"]["toolhead"]["max_accel"] == pytest.approx(1234.0)
        assert all("gcode_move" not in m.get("params", {}).get("status", {}) for m in b.received[n_b:])
        a.call(3, "gcode/script", {"script": "M220 S100"})
    finally:
        a.close()
        b.close()


def test_the_input_shaper_object_reports_klippers_fields_for_six_axes_and_follows_set_input_shaper(server):
    c = Client(server)
    axes = "xyzabc"
    try:
        tmpl = {"method": "process_status_update"}
        first = c.call(1, "objects/subscribe", {"objects": {"input_shaper": None}, "response_template": tmpl})
        st0 = first["result"]["status"]["input_shaper"]
        # machine.cfg's start-up values: type none, 40 Hz and 0.1 on every axis, nothing delayed
        assert {st0[f"shaper_type_{a}"] for a in axes} == {"none"} and st0["delay"] == 0.0
        assert [st0[f"shaper_freq_{a}"] for a in axes] == [40.0] * 6
        assert [st0[f"damping_ratio_{a}"] for a in axes] == [0.1] * 6
        assert st0["follow_freq"] is False and st0["follow_damping"] is False and st0["compensate"] is False
        n = len(c.received)
        c.call(2, "gcode/script", {"script": "SET_INPUT_SHAPER SHAPER_TYPE=zv SHAPER_FREQ_X=30 DAMPING_RATIO_B=0.2"})
        upd = c.wait(lambda m: m.get("method") == "process_status_update"
                     and "input_shaper" in m["params"]["status"], "the shaper's update", since=n)["params"]["status"]
        assert upd["input_shaper"]["shaper_type_x"] == "zv"
        st1 = c.call(3, "objects/query", {"objects": {"input_shaper": None}})["result"]["status"]["input_shaper"]
        assert {st1[f"shaper_type_{a}"] for a in axes} == {"zv"} and st1["shaper_type"] == "zv"
        assert [st1[f"shaper_freq_{a}"] for a in axes] == [30.0] + [40.0] * 5
        assert [st1[f"damping_ratio_{a}"] for a in axes] == [0.1] * 4 + [0.2, 0.1]
        # every axis is delayed by the largest centroid: ZV's K/(1+K)·T_d/2, longest at x's 30 Hz, ζ = 0.1
        # (at b, 40 Hz with ζ = 0.2: 0.3396·12.76 ms = 4.33 ms against x's 0.4217·16.75 ms = 7.06 ms)
        k = math.exp(-0.1 * math.pi / math.sqrt(1 - 0.01))
        assert st1["delay"] == pytest.approx(k / (1 + k) * 0.5 / (30 * math.sqrt(1 - 0.01)), rel=1e-9)
        c.call(4, "gcode/script", {"script": "SET_INPUT_SHAPER SHAPER_TYPE=mzv FOLLOW=1 COMPENSATE=1"})
        st2 = c.call(5, "objects/query", {"objects": {"input_shaper": None}})["result"]["status"]["input_shaper"]
        assert st2["follow_freq"] is True and st2["follow_damping"] is True and st2["compensate"] is True
        # the modes at the pose (the twin finds 9–48 Hz over the box), not the fixed values, and above the floor
        freqs = [st2[f"shaper_freq_{a}"] for a in axes]
        assert all(5.0 <= f <= 60.0 for f in freqs) and 30.0 not in freqs and len(set(freqs)) > 1
        refused = c.call(6, "gcode/script", {"script": "SET_INPUT_SHAPER SHAPER_TYPE=bogus"})
        assert "SHAPER_TYPE='bogus'" in refused["error"]["message"]
        st3 = c.call(7, "objects/query", {"objects": {"input_shaper": None}})["result"]["status"]["input_shaper"]
        assert st3 == st2  # a refused command changes nothing
    finally:
        c.call(8, "gcode/script", {"script": "SET_INPUT_SHAPER SHAPER_TYPE=none FOLLOW=0 COMPENSATE=0 "
                                              "SHAPER_FREQ_X=40 DAMPING_RATIO_B=0.1"})
        c.close()


def test_a_print_starts_at_once_and_an_emergency_stop_then_restart_drops_and_recovers(server):
    c = Client(server)
    try:
        c.call(1, "gcode/subscribe_output", {"response_template": {"method": "process_gcode_response"}})
        started = c.call(2, "gcode/script", {"script": 'SDCARD_PRINT_FILE FILENAME="short.gcode"'})
        assert started["result"] == {}
        c.wait(lambda m: str(m.get("params", {}).get("response", "")).startswith("File opened:short.gcode Size:"
                                                                                  f"{SHORT.stat().st_size}"), "opened")
        ps = c.call(3, "objects/query", {"objects": {"print_stats": ["state", "filename"]}})["result"]["status"]
        assert ps["print_stats"] == {"state": "printing", "filename": "short.gcode"}
        busy = c.call(4, "gcode/script", {"script": 'SDCARD_PRINT_FILE FILENAME="short.gcode"'})
        assert busy["error"]["message"] == "SD busy"
        assert c.call(5, "emergency_stop")["result"] == {}
        assert c.call(6, "objects/query", {"objects": {"webhooks": ["state"]}})["result"]["status"] == \
            {"webhooks": {"state": "shutdown"}}
        refused = c.call(7, "gcode/script", {"script": "G28"})
        assert "FIRMWARE_RESTART" in refused["error"]["message"]

        def stopped_job():
            st_ = c.call(8, "objects/query", {"objects": {"print_stats": ["state"], "cable_robot": ["stopped"]}})
            return st_["result"]["status"]

        s = until(lambda: (s := stopped_job())["print_stats"]["state"] == "error" and s, "the print's end in error")
        assert s["cable_robot"]["stopped"] is not None
        c.send({"id": 9, "method": "gcode/script", "params": {"script": "FIRMWARE_RESTART"}})
        c.closed.wait(WAIT_S)
        assert c.closed.is_set()  # Klipper drops every connection on a restart
    finally:
        c.close()
    d = Client(server)
    try:
        info = until(lambda: (i := d.call(1, "info")["result"])["state"] != "startup" and i, "the end of startup")
        assert info["state"] == "ready"
        robot = d.call(2, "objects/query", {"objects": {"cable_robot": ["enabled", "stopped"]}})["result"]["status"]
        assert robot["cable_robot"] == {"enabled": True, "stopped": None}
        assert d.call(3, "gcode/script", {"script": "G28"})["result"] == {}
    finally:
        d.close()


def test_the_serial_port_answers_while_a_print_runs_through_the_api(serve):
    import serial

    c = Client(serve.sock)
    port = serial.Serial(str(serve.link), 115200, timeout=WAIT_S)
    try:
        c.call(1, "gcode/script", {"script": "SDCARD_RESET_FILE"})
        assert c.call(2, "gcode/script", {"script": 'SDCARD_PRINT_FILE FILENAME="short.gcode"'})["result"] == {}
        port.reset_input_buffer()
        port.write(b"M105\n")
        line = port.readline().decode()
        while not line.startswith("ok"):
            line = port.readline().decode()
        assert line.startswith("ok T:")
        ps = c.call(3, "objects/query", {"objects": {"print_stats": ["state"]}})["result"]["status"]["print_stats"]
        assert ps["state"] == "printing"  # the pty's command ran between two lines of the print
        assert c.call(4, "pause_resume/cancel")["result"] == {}
        ps = c.call(5, "objects/query", {"objects": {"print_stats": ["state"]}})["result"]["status"]["print_stats"]
        assert ps["state"] == "cancelled"
    finally:
        port.close()
        c.close()


def test_a_drive_fault_during_a_print_ends_the_job_in_error_and_shuts_down(tmp_path):
    # virtual time runs only while the drives stream: 5 s into the machine's time is inside the print
    s = Serve(tmp_path, "--sim-fault", "fault:3@5")
    c = Client(s.sock)
    try:
        assert c.call(1, "gcode/script", {"script": 'SDCARD_PRINT_FILE FILENAME="short.gcode"'})["result"] == {}

        def status():
            return c.call(2, "objects/query", {"objects": {"print_stats": ["state", "message"], "webhooks": None,
                                                           "cable_robot": ["stopped"]}})["result"]["status"]

        st_ = until(lambda: (x := status())["print_stats"]["state"] == "error" and x, "the print's end in error")
        assert st_["print_stats"]["message"].startswith("node 3 (c3): EMCY")  # the injected drive, named
        assert st_["webhooks"]["state"] == "shutdown" and st_["cable_robot"]["stopped"] is not None
        assert (s.state / "job.json").exists()  # the coordinated stop saved the job for print --resume
    finally:
        c.close()
        s.close()


def test_m112_in_a_script_shuts_down_and_restart_brings_the_host_back(serve):
    c = Client(serve.sock)
    try:
        err = c.call(1, "gcode/script", {"script": "M112"})
        assert "emergency stop" in err["error"]["message"]
        assert c.call(2, "objects/query", {"objects": {"webhooks": ["state"]}})["result"]["status"] == \
            {"webhooks": {"state": "shutdown"}}
        c.send({"id": 3, "method": "gcode/script", "params": {"script": "RESTART"}})
        c.closed.wait(WAIT_S)
        assert c.closed.is_set()
    finally:
        c.close()
    d = Client(serve.sock)
    try:
        info = until(lambda: (i := d.call(1, "info")["result"])["state"] != "startup" and i, "the end of startup")
        assert info["state"] == "ready"
    finally:
        d.close()
