"""Printing end to end on the simulated bus: summary vs plan, stop and resume, safety interlocks."""

import json
import re
from pathlib import Path

import numpy as np
import pytest

from cdpr_printer.cli.main import main
from cdpr_printer.config.loader import load_machine
from cdpr_printer.errors import CdprError, GCodeError
from cdpr_printer.host.heaters import HeaterFault
from cdpr_printer.host.homing import PreloadError
from cdpr_printer.host.host import Host, StopRequested
from cdpr_printer.host.state_files import machine_fingerprint, write_atomic
from cdpr_printer.launch import make_host
from cdpr_printer.sim.world import SIM_KIND, SIM_VERSION

ROOT = Path(__file__).resolve().parent.parent
MACHINE = load_machine(ROOT / "machine.cfg")


def square_layers(path: Path, layers: int = 4, side: float = 20.0, relative_e: bool = True, temp: int = 200) -> Path:
    """A small G-code file: heat, then `layers` square perimeters with extrusion and a retract per layer."""
    e_per_mm = 0.033
    lines = [f"M104 S{temp}", f"M109 S{temp}", "G21", "G90", "M83" if relative_e else "M82", "G92 E0",
             "G28", "G1 Z0.3 F3000"]
    e = 0.0
    for k in range(layers):
        z = 0.3 + 0.2 * k
        lines += [f";LAYER:{k}", f"G1 Z{z:.2f} F600", f"G1 X{-side / 2} Y{-side / 2} F6000", "G11" if k else "G4 P1"]
        for x, y in ((side / 2, -side / 2), (side / 2, side / 2), (-side / 2, side / 2), (-side / 2, -side / 2)):
            de = side * e_per_mm
            e += de
            lines.append(f"G1 X{x} Y{y} E{de if relative_e else e:.5f} F1800")
        lines.append("G10")
    lines += ["G1 Z20 F3000", "M104 S0", "M107"]
    path.write_text("\n".join(lines) + "\n")
    return path


def new_host(state_dir, **kw) -> Host:
    h = make_host(MACHINE, state_dir, **kw)
    h.start()
    return h


def stop_partway(h: Host, g: Path, share: float, reason: str = "Ctrl-C (test)") -> dict:
    """Print g on h and stop once share of the file is read, as Ctrl-C would; close h, return job.json."""
    size = g.stat().st_size
    h.progress_fn = lambda off, total, line, layer, t: off > share * size and h.request_stop(reason)
    with pytest.raises(StopRequested):
        h.run_file(g)
    assert h.bus.stopped
    h.close()
    return json.loads(h.job_file.read_text())


def test_home_calibration_round_trips_through_a_restart(tmp_path):
    h = new_host(tmp_path)
    assert (tmp_path / "home.json").exists()  # first start on the simulated bus calibrates on the fixture
    home = np.array(MACHINE.volume.home_pose)
    assert np.allclose(h.pose, home, atol=1e-7)
    h.run_line("G28")
    h.run_line("G1 X25 Y-10 Z40 F6000")
    h.flush()
    where = h.pose.copy()
    h.close()
    h2 = new_host(tmp_path)  # a restart: the pose comes from the absolute encoders and the stored offsets
    try:
        # the encoders carry the motors' holding error (~1e-5 rad) and their quantisation (6e-6 rad)
        assert np.allclose(h2.pose, where, atol=1e-5)
        assert not np.allclose(where, home, atol=1e-3)
        assert h2.enabled
    finally:
        h2.close()


def test_motion_refused_until_the_pose_is_known(tmp_path):
    h = make_host(MACHINE, tmp_path)
    # a world that has run before but lost its home calibration
    enc = np.zeros(9)
    enc[:8] = h.robot.inverse(MACHINE.volume.home_pose).motor_angle_rad[0] - h.world.encoder_zeros()[:8]
    write_atomic(tmp_path / "sim_world.json", SIM_KIND, SIM_VERSION,
                 {"machine_id": machine_fingerprint(MACHINE), "encoder_rad": enc.tolist()})
    h.start()
    try:
        with pytest.raises(CdprError, match="motion refused: the pose is not known"):
            h.run_line("G1 X10")
        h.home_calibrate()
        h.run_line("G1 X10 F3000")
        h.flush()
        assert h.pose[0] > 0.009
    finally:
        h.close()


def test_preload_outside_limits_blocks_motion_with_table_6_report(tmp_path):
    h = make_host(MACHINE, tmp_path)
    original = h.world.load_at_encoders

    def slack_cable(enc):
        load = original(enc)
        load[6] = 0.05  # cable 7 nearly slack: 0.8 N
        return load
    h.world.load_at_encoders = slack_cable
    with pytest.raises(PreloadError) as e:
        h.start()
    msg = str(e.value)
    assert "F_x (N)" in msg and "theoretical" in msg and "measured" in msg
    assert re.search(r"cable7: tension 0\.\d+ N outside \[5, 100\] N", msg)
    assert not h.enabled
    with pytest.raises(CdprError, match="motion refused"):
        h.run_line("G1 X10")
    h.close()


def test_cold_extrusion_is_refused_at_its_line(tmp_path):
    h = new_host(tmp_path)
    try:
        h.run_line("G28")
        h.flush()
        e0 = h.bus.feedback.position_rad[8]
        with pytest.raises(GCodeError, match="cold extrusion prevented") as e:
            h.run_line("G1 X10 E2 F1200", line_no=7)
            h.flush()
        assert e.value.line_no == 7
        assert abs(h.bus.feedback.position_rad[8] - e0) < 1e-6  # the extruder did not move
    finally:
        h.close()


def test_thermal_runaway_triggers_the_coordinated_stop(tmp_path):
    h = new_host(tmp_path)
    try:
        h.heaters["extruder"].backend.fail_heater()  # the cartridge fell out of the block
        with pytest.raises(HeaterFault, match="thermal runaway"):
            h.run_line("M109 S200")
        assert h.bus.stopped  # every drive quick-stopped
        assert all(x.target_c == 0 for x in h.heaters.by_name.values())
        with pytest.raises(CdprError):
            h.run_line("G1 X5")
    finally:
        h.close()


def _final(host):
    fb = host.bus.feedback.position_rad
    return host.pose.copy(), host.gcode.e_m, fb


@pytest.mark.parametrize("relative_e", [True, False])
def test_stop_mid_print_and_resume_gives_same_total_e_and_final_pose(tmp_path, relative_e):
    g = square_layers(tmp_path / "part.gcode", layers=3, relative_e=relative_e)
    ref = new_host(tmp_path / "ref")
    ref.run_file(g)
    ref_pose, ref_e, ref_enc = _final(ref)
    ref_filament = ref.stats.filament_m
    ref.close()

    job = stop_partway(new_host(tmp_path / "run"), g, 0.55)
    assert job["kind"] == "cdpr-printer job state" and job["line"] > 10
    stopped_e = job["e_m"]  # where the filament physically was (the interpreter reads ahead of it)

    h2 = new_host(tmp_path / "run")  # restart: pose from encoders, then resume
    h2.run_file(g, resume=h2.load_job())
    pose, e, _ = _final(h2)
    assert not (tmp_path / "run" / "job.json").exists()
    assert np.allclose(pose, ref_pose, atol=1e-9)
    assert e == pytest.approx(ref_e, abs=1e-12)
    assert e > stopped_e  # it did extrude after the resume
    h2.close()
    assert ref_filament > 0


def test_drive_fault_mid_print_stops_all_axes_and_saves_the_job(tmp_path):
    g = square_layers(tmp_path / "part.gcode", layers=2, temp=180)
    h = make_host(MACHINE, tmp_path / "s", sim_faults=["fault:3@40"])
    h.start()
    try:
        with pytest.raises(CdprError, match="node 3"):
            h.run_file(g)
        assert h.bus.stopped
        assert (tmp_path / "s" / "job.json").exists()
    finally:
        h.close()


def test_a_print_that_streams_nothing_reports_null_extremes_never_infinity(tmp_path, capsys):
    (tmp_path / "empty.gcode").write_text("; a slicer's header and nothing else\n")

    def no_constants(name):
        raise AssertionError(f"{name} in the --json output")

    code = main(["print", str(tmp_path / "empty.gcode"), "--no-check", "--config", str(ROOT / "machine.cfg"),
                 "--state-dir", str(tmp_path / "st"), "--json", "--quiet"])
    out = capsys.readouterr()
    assert code == 0, out.err
    summary = json.loads(out.out, parse_constant=no_constants)  # strict JSON: no NaN, no Infinity
    assert summary["tension_min_n"] is None and summary["tension_max_n"] is None
    assert summary["tension_margin_min_n"] is None and summary["filament_mm"] == 0.0


def test_bundled_file_prints_end_to_end_and_summary_matches_the_plan(tmp_path, capsys):
    gfile = ROOT / "gcode" / "disc_short.gcode"
    assert main(["plan", str(gfile), "--config", str(ROOT / "machine.cfg"), "--json"]) == 0
    plan = json.loads(capsys.readouterr().out)
    code = main(["print", str(gfile), "--config", str(ROOT / "machine.cfg"), "--state-dir", str(tmp_path),
                 "--json", "--quiet"])
    out = capsys.readouterr()
    assert code == 0, out.err
    summary = json.loads(out.out)
    # the streamed trajectory is the plan; heating waits hold the drives on the same timeline
    assert summary["motion_time_s"] == pytest.approx(plan["print_time_s"], abs=0.05)
    assert 30 < summary["heating_wait_s"] < 200
    assert summary["print_time_s"] == pytest.approx(summary["motion_time_s"] + summary["heating_wait_s"], abs=1.0)
    assert summary["filament_mm"] == pytest.approx(plan["filament_m"] * 1e3, rel=1e-6)
    assert 5 <= summary["tension_min_n"] and summary["tension_max_n"] <= 100
    assert summary["following_error_max_um"] < 50
    # on the virtual clock every cycle is on time; one per period of the whole job, plus start-up
    assert summary["bus_overruns"] == 0 and summary["bus_max_lateness_ms"] == 0
    assert summary["print_time_s"] / 0.004 < summary["bus_cycles"] < summary["print_time_s"] / 0.004 + 2000
    log = Path(summary["log"]).read_text()
    head = log.splitlines()[:6]
    assert head[0].startswith("# cdpr-printer ") and "resolved machine configuration" in log.split("\n# command")[1]
    assert '"mass_kg"' in log and "pre-flight check passed" in log


def test_simulator_starts_afresh_when_another_platform_was_calibrated(tmp_path):
    h = new_host(tmp_path)
    h.close()
    optim = make_host(load_machine(ROOT / "machine.cfg", platform="optim"), tmp_path)
    try:
        optim.start()  # the home file says init_x: on the simulator the platform is re-mounted and calibrated
        assert optim.enabled and np.allclose(optim.pose, MACHINE.volume.home_pose, atol=1e-6)
    finally:
        optim.close()


def test_m400_makes_heater_changes_read_with_the_moves_take_effect(tmp_path):
    h = new_host(tmp_path)
    try:
        h.run_line("G28")
        h.run_line("G1 X10 F3000", line_no=2)
        h.run_line("M104 S150", line_no=3)  # queued behind the move, as Klipper does
        assert h.heaters["extruder"].target_c == 0.0
        h.run_line("M400", line_no=4)
        assert h.heaters["extruder"].target_c == 150.0
        assert h.pose[0] == pytest.approx(0.01, abs=1e-6)
    finally:
        h.close()


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.pop("pose"), r"pose is missing"),
    (lambda d: d.update(pose=[0.0] * 5), r"pose has 5 values"),
    (lambda d: d["gcode_state"].pop("feed_mm_s"), r"gcode_state\.feed_mm_s is missing"),
    (lambda d: d.update(line="12"), r"line = '12' is not an integer"),
])
def test_a_damaged_job_state_is_refused_naming_the_key(tmp_path, edit, message):
    from cdpr_printer.errors import ConfigError
    from cdpr_printer.host.job import JOB_KIND, JOB_VERSION, load_job

    g = square_layers(tmp_path / "part.gcode", layers=2)
    h = new_host(tmp_path / "run")
    try:
        h.progress_fn = lambda off, total, line, layer, t: line > 12 and h.request_stop("test")
        with pytest.raises(StopRequested):
            h.run_file(g)
    finally:
        h.close()
    path = tmp_path / "run" / "job.json"
    data = json.loads(path.read_text())
    assert load_job(path).line == data["line"]  # the saved one reads back
    edit(data)
    write_atomic(path, JOB_KIND, JOB_VERSION, {k: v for k, v in data.items() if k not in ("kind", "version")})
    with pytest.raises(ConfigError, match=message):
        load_job(path)


# --- the simulated machine cannot be bricked (issue 13 item 4) ---------------------------------------------


def test_home_calibrate_with_the_platform_away_from_its_fixture_is_refused_and_stores_nothing(tmp_path):
    said = []
    h = new_host(tmp_path, respond=said.append)
    try:
        h.run_line("G28")
        h.run_line("G1 X30 Y10 Z20 F6000")
        h.flush()
        stored = (tmp_path / "home.json").read_bytes()
        # the pose from the encoders and a calibration whose preload check passed: 30 mm, 10 mm, 30 mm away
        with pytest.raises(CdprError, match=r"HOME_CALIBRATE refused, nothing stored: the platform is 43\.59 mm"):
            h.run_line("HOME_CALIBRATE")
        assert (tmp_path / "home.json").read_bytes() == stored
        with pytest.raises(CdprError, match=r"move it onto its fixture first \(G1 X0 Y0 Z50 A0 B0 C0\)"):
            h.run_line("HOME_CALIBRATE")
        h.run_line("G1 X0 Y0 Z50 F6000")  # what the message says: motion still works, to the home pose
        h.flush()
        assert np.allclose(h.pose, MACHINE.volume.home_pose, atol=1e-9)
        said.clear()
        h.run_line("HOME_CALIBRATE")  # on the fixture: accepted
        assert said == [f"home calibration stored in {tmp_path / 'home.json'}"] and h.enabled
    finally:
        h.close()


def test_home_calibrate_without_a_calibration_checks_the_preload_at_the_home_pose(tmp_path):
    h = new_host(tmp_path)
    h.run_line("G28")
    h.run_line("G1 X30 Y10 Z20 F6000")
    h.flush()
    h.close()
    (tmp_path / "home.json").unlink()  # the calibration is lost; the platform is still at X30 Y10 Z-80
    h = make_host(MACHINE, tmp_path)
    h.start()
    try:
        assert h.offsets is None
        # the torques hold the platform at X30 Y10 Z-80: at the home pose they would not balance its weight
        with pytest.raises(PreloadError, match=r"(?s)HOME_CALIBRATE refused, nothing stored.*force sum differs"):
            h.home_calibrate()
        assert not (tmp_path / "home.json").exists()
        with pytest.raises(CdprError, match="the pose is not known"):
            h.run_line("G1 X0")
    finally:
        h.close()


def _brick(state_dir: Path) -> None:
    """What c88ba4c let happen: offsets stored with the platform 40 mm off its fixture."""
    from cdpr_printer.host.homing import save_home

    h = new_host(state_dir)
    h.run_line("G28")
    h.run_line("G1 X40 F6000")
    h.flush()
    save_home(h.home_file, h.robot, h.bus.feedback.position_rad)
    h.close()


def test_sim_reset_recovers_a_simulated_machine_calibrated_off_its_fixture(tmp_path):
    _brick(tmp_path)
    h = make_host(MACHINE, tmp_path)
    try:
        with pytest.raises(CdprError):  # every start fails the preload check (or finds no pose)
            h.start()
        assert not h.enabled
        h.run_line("SIM_RESET")
        assert h.enabled and np.allclose(h.pose, MACHINE.volume.home_pose, atol=1e-7)
        h.run_line("G28")
        h.run_line("G1 X10 F6000")
        h.flush()
        assert h.pose[0] == pytest.approx(0.010, abs=1e-6)
    finally:
        h.close()
    h = new_host(tmp_path)  # and the next start agrees
    try:
        assert h.enabled and h.pose[0] == pytest.approx(0.010, abs=1e-5)
    finally:
        h.close()


def test_the_sim_reset_command_line_recovers_it_too(tmp_path, capsys):
    _brick(tmp_path)
    assert main(["sim-reset", "--state-dir", str(tmp_path), "--config", str(ROOT / "machine.cfg")]) == 0
    out = capsys.readouterr().out
    assert "sim_world.json" in out and "home.json" in out
    h = new_host(tmp_path)
    try:
        assert h.enabled and np.allclose(h.pose, MACHINE.volume.home_pose, atol=1e-7)
    finally:
        h.close()


def test_sim_reset_is_refused_on_a_real_bus(tmp_path, capsys):
    text = (ROOT / "machine.cfg").read_text()
    assert "simulated: true" in text
    cfg = tmp_path / "machine.cfg"
    cfg.write_text(text.replace("simulated: true", "simulated: false", 1))
    (tmp_path / "home.json").write_text("{}")
    assert main(["sim-reset", "--state-dir", str(tmp_path), "--config", str(cfg)]) == 1
    assert "bus.simulated is false" in capsys.readouterr().err
    assert (tmp_path / "home.json").exists()


# --- output a person reads (issue 13 item 5) -----------------------------------------------------------------


def _run_in_a_pty(argv: list[str], cwd: Path, columns: int = 80, rows: int = 24) -> tuple[int, str]:
    """Run argv with stdin, stdout and stderr on a pseudo-terminal of columns × rows; (exit code, output)."""
    import fcntl
    import os
    import pty
    import select
    import struct
    import subprocess
    import sys
    import termios

    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", rows, columns, 0, 0))
    env = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES")}
    proc = subprocess.Popen([sys.executable, "-m", "cdpr_printer", *argv], stdin=slave, stdout=slave, stderr=slave,
                            cwd=cwd, env=env, close_fds=True)
    os.close(slave)
    out = b""
    try:
        while True:
            ready, _, _ = select.select([master], [], [], 300)
            if not ready:
                break
            try:
                data = os.read(master, 65536)
            except OSError:  # the child closed its side
                break
            if not data:
                break
            out += data
        rc = proc.wait(60)
    finally:
        os.close(master)
        if proc.poll() is None:
            proc.kill()
    return rc, out.decode("utf-8", "replace")


def test_the_progress_line_fits_80_columns_shows_heating_and_messages_get_their_own_lines(tmp_path):
    lines = ["M104 S200", "M109 S200", "G21", "G90", "M83", "G28", "G1 Z0.3 F3000"]
    for k in range(3):
        lines += [f";LAYER:{k}", "G1 X-10 Y-10 F6000", f"M118 layer {k} started"]
        lines += [f"G1 X{x} Y{y} E0.6 F1200" for x, y in ((10, -10), (10, 10), (-10, 10), (-10, -10))]
    (tmp_path / "part.gcode").write_text("\n".join(lines + ["M104 S0"]) + "\n")
    rc, out = _run_in_a_pty(["print", "part.gcode", "--state-dir", "st", "--config", str(ROOT / "machine.cfg")],
                            tmp_path)
    assert rc == 0, out
    plain = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", out)
    segments = [s for s in re.split(r"[\r\n]", plain) if s.strip()]
    too_wide = [s for s in segments if len(s) > 80]
    assert not too_wide, too_wide
    bars = [s for s in segments if "%|" in s]
    assert bars and all(s.endswith("|") for s in bars)
    heating = [s for s in bars if s.startswith("heating E ")]
    assert heating and re.match(r"heating E \d+/200°C \d+:\d\d", heating[0])
    assert any(re.match(r"line \d+ layer 2 ", s) for s in bars)
    # a message is a whole line of its own: never glued onto the bar, and the bar never onto it
    for k in range(3):
        assert f"layer {k} started" in segments
        assert not [s for s in segments if f"layer {k} started" in s and s != f"layer {k} started"]
    assert any(s.startswith("printed part.gcode") for s in segments)


def test_a_resumed_print_says_so_in_its_summary(tmp_path, capsys):
    g = square_layers(tmp_path / "part.gcode", layers=3)
    line = stop_partway(new_host(tmp_path / "run"), g, 0.5, "test")["line"]
    args = ["print", str(g), "--config", str(ROOT / "machine.cfg"), "--state-dir", str(tmp_path / "run"), "--quiet",
            "--resume"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"printed {g} (resumed at line {line}; the figures are of this run)\n")
    # the job is finished: a second resume has nothing to resume
    assert not (tmp_path / "run" / "job.json").exists()


def test_the_json_summary_names_the_line_it_resumed_at(tmp_path, capsys):
    g = square_layers(tmp_path / "part.gcode", layers=2)
    h = new_host(tmp_path / "run")
    h.progress_fn = lambda off, total, line, layer, t: line > 12 and h.request_stop("test")
    with pytest.raises(StopRequested):
        h.run_file(g)
    h.close()
    line = json.loads((tmp_path / "run" / "job.json").read_text())["line"]
    base = ["print", str(g), "--config", str(ROOT / "machine.cfg"), "--quiet", "--json"]
    assert main(base + ["--state-dir", str(tmp_path / "run"), "--resume"]) == 0
    resumed = json.loads(capsys.readouterr().out)
    assert resumed["resumed"] is True and resumed["resumed_at_line"] == line > 12
    assert main(base + ["--state-dir", str(tmp_path / "fresh")]) == 0
    whole = json.loads(capsys.readouterr().out)
    assert whole["resumed"] is False and whole["resumed_at_line"] is None
    assert resumed["filament_mm"] < whole["filament_mm"]  # the resumed run printed only the rest


def test_the_model_in_batches_of_chunks_streams_what_chunk_by_chunk_evaluation_does(tmp_path, monkeypatch):
    """host/stream.py evaluates the model for up to MODEL_CHUNKS chunks of a block at once: the targets,
    the loads and the drives' feedback are those of one model call per chunk, bit for bit."""
    from cdpr_printer.host import stream

    g = square_layers(tmp_path / "part.gcode", layers=2)
    runs, calls = {}, {}
    for batch in (1, stream.MODEL_CHUNKS):
        monkeypatch.setattr(stream, "MODEL_CHUNKS", batch)
        h = new_host(tmp_path / f"state{batch}")
        seen = []
        h.chunk_observer = lambda chunk, res, _seen=seen: _seen.append(
            (chunk.targets.copy(), chunk.inverse.torque_nm.copy(), res.position_rad.copy()))
        inverse, calls[batch] = h.robot.inverse, 0

        def counted(*args, _inverse=inverse, _batch=batch, **kw):
            calls[_batch] += 1
            return _inverse(*args, **kw)
        h.robot.inverse = counted
        h.run_file(g)
        h.close()
        runs[batch] = [np.concatenate([s[k] for s in seen]) for k in range(3)]
    one, many = runs[1], runs[stream.MODEL_CHUNKS]
    assert calls[stream.MODEL_CHUNKS] < calls[1] / 2  # the batches did span several chunks
    assert len(one[0]) > 2 * stream.MODEL_CHUNKS * 50  # more than two batches of rows
    for a, b in zip(one, many, strict=True):
        assert np.array_equal(a, b)
