"""`cdpr-printer simulate`: a short G-code print through the planner, the drives and the platform twin."""

from __future__ import annotations

import json

import numpy as np
import pytest
from machines import machine_text, make_machine, modified

from cdpr_printer.cli import main as cli
from cdpr_printer.config.loader import parse_machine
from cdpr_printer.twin.body import TwinParams
from cdpr_printer.twin.metrics import contour_errors
from cdpr_printer.twin.mismatch import Mismatch
from cdpr_printer.twin.simulate import SimulateSpec, simulate_file
from cdpr_printer.twin.simulate_report import format_report

# Bounds for the nominal twin (its machine = the controller's), init_x platform, elastic + dynamic targets.
# Measured on this file through the host (docs/simulate.md): distance to the path 19.5 / 16.3 µm RMS, 59 / 43 µm
# max in layers 1 / 2 — what is left is the platform's 15–20 Hz modes rung by the jerk-limited stops at the
# square's corners. Bounds: 1.5–1.7 times that (they were set at 2–3 times the figures with the shorter 80 mm
# nozzle stalk), still far below what a real regression gives (the elastic-only targets: 174 µm RMS, 432 µm max
# while printing). The error at the same time stamp is dominated by the one-period (4 ms) CSP delay: 120 µm at
# the 30 mm/s print speed, up to √2 times that where the commanded point turns a corner while the tip is still on
# the edge before (measured 167 µm max, extruding).
CONTOUR_RMS_UM = 30.0
CONTOUR_MAX_UM = 100.0
SAME_TIME_MAX_UM = 4e-3 * 30e3 * 2.0


def square_layers(n_layers: int = 2, side_mm: float = 10.0, markers: bool = True) -> str:
    """A small square perimeter per layer, 0.2 mm layers, as a slicer would write it."""
    h = side_mm / 2
    out = ["M104 S210", "M140 S60", "G28", "M190 S60", "M109 S210", "G90", "M83", "G1 Z5 F3000"]
    for k in range(n_layers):
        z = 0.2 * (k + 1)
        if markers:
            out.append(";LAYER_CHANGE")
        out += [f"G1 Z{z:.2f} F3000", f"G1 X{-h} Y{-h} F6000", "G1 E0.8 F2100"]
        for x, y in ((h, -h), (h, h), (-h, h), (-h, -h)):
            out.append(f"G1 X{x} Y{y} E{side_mm * 0.033:.4f} F1800")
        out.append("G1 E-0.8 F2100")
    out.append("G1 Z10 F3000")
    return "\n".join(out) + "\n"


@pytest.fixture(scope="module")
def machine():
    return make_machine("init_x")


@pytest.fixture(scope="module")
def gcode_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("sim") / "square.gcode"
    p.write_text(square_layers())
    return p


@pytest.fixture(scope="module")
def nominal(machine, gcode_file):
    return simulate_file(machine, gcode_file, SimulateSpec(dynamic=True))


def test_a_two_layer_square_gives_a_row_per_layer_with_small_finite_errors(nominal):
    s = nominal.summary()
    print()
    print(format_report(nominal))
    rows = {r["layer"]: r for r in s["layers"]}
    assert set(rows) == {"start", "1", "2"}
    for label in ("1", "2"):
        r = rows[label]
        assert r["samples"] > 100 and r["extruding_samples"] > 50
        values = [v for k, v in r.items() if k.endswith("_um")]
        assert np.all(np.isfinite(values))
        assert r["contour_3d_rms_um"] < CONTOUR_RMS_UM and r["contour_3d_max_um"] < CONTOUR_MAX_UM
    assert s["extruding"]["error_3d_max_um"] < SAME_TIME_MAX_UM
    assert rows["1"]["z_mm"] == pytest.approx(0.2, abs=1e-6) and rows["2"]["z_mm"] == pytest.approx(0.4, abs=1e-6)
    assert s["stopped_by"] is None and s["print_time_s"] == pytest.approx(s["planned_time_s"], abs=0.01)
    assert "heating not simulated" in format_report(nominal)


def test_tensions_stay_within_the_limits_without_slack(nominal):
    s = nominal.summary()
    assert s["tension_within_limits"] and s["slack_events"] == 0
    assert s["following_error_max_um"] < 50.0
    assert all(r["statically_stable"] for r in s["layers"])
    assert all(r["closed_loop_stable"] for r in s["layers"])
    assert "unstable" not in format_report(nominal)


def test_the_same_time_error_is_the_csp_delay_along_the_path(nominal):
    assert 3.5 < nominal.lag_s() * 1e3 < 4.5  # one 4 ms period, as in the circle test


def test_a_calibration_error_makes_the_print_less_accurate(machine, gcode_file, nominal):
    run = simulate_file(machine, gcode_file, SimulateSpec(dynamic=True, mismatch=Mismatch(2, 5e-4)))
    mis, nom = run.summary(), nominal.summary()
    # 0.5 mm on every platform anchor (seed 2): measured 20.3 against 14.1 µm RMS over the run with the
    # 200 mm nozzle stalk (the platform's dynamics take a larger share of the nominal error there)
    assert mis["overall"]["contour_3d_rms_um"] > 1.2 * nom["overall"]["contour_3d_rms_um"]
    assert mis["overall"]["error_3d_rms_um"] > nom["overall"]["error_3d_rms_um"]
    # the horizontal error of the vertical moves before the first layer is the calibration error alone:
    # 11.5 against 1.4 µm RMS (the 200 mm stalk turns small platform rotations into tip motion)
    start_mis, start_nom = mis["layers"][0], nom["layers"][0]
    assert start_mis["error_horizontal_rms_um"] > 5 * start_nom["error_horizontal_rms_um"]
    assert mis["slack_events"] == 0


def test_layers_and_max_time_stop_the_print_early(machine, gcode_file):
    one = simulate_file(machine, gcode_file, SimulateSpec(layers=1))
    assert one.stopped_by == "layers" and [r["layer"] for r in one.layers()] == ["start", "1"]
    short = simulate_file(machine, gcode_file, SimulateSpec(max_time_s=1.0))
    assert short.stopped_by == "max-time" and short.print_time_s == pytest.approx(1.0, abs=0.005)
    assert short.time_s[-1] <= 1.0 + 1e-9


def test_without_markers_the_layers_come_from_the_z_of_the_extruding_moves(machine, tmp_path):
    p = tmp_path / "plain.gcode"
    p.write_text(square_layers(markers=False))
    run = simulate_file(machine, p, SimulateSpec())
    assert [r["layer"] for r in run.layers()] == ["start", "Z0.200", "Z0.400"]


def test_contour_error_ignores_a_delay_along_a_straight_path():
    t = np.linspace(0, 1, 200)
    path = np.stack([t, 0 * t, 0 * t], axis=1)
    delayed = np.stack([t - 0.02, 0 * t + 1e-5, 0 * t], axis=1)
    e = contour_errors(delayed, np.arange(200), path)
    assert np.allclose(e[10:], [0, 1e-5, 0])


def test_the_cli_runs_through_drivebus_with_json_and_plots(gcode_file, tmp_path, capsys):
    from machines import machine_text

    cfg = tmp_path / "machine.cfg"
    cfg.write_text(machine_text())
    pytest.importorskip("matplotlib")
    rc = cli.main(["simulate", str(gcode_file), "--config", str(cfg), "--platform", "init_x", "--dynamic",
                   "--layers", "1", "--json", "--plot", str(tmp_path / "plots")])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["drives"] == "bus" and out["stopped_by"] == "layers" and out["slack_events"] == 0
    assert [r["layer"] for r in out["layers"]] == ["start", "1"]
    assert out["layers"][1]["contour_3d_rms_um"] < CONTOUR_RMS_UM
    written = sorted(p.name for p in (tmp_path / "plots").iterdir())
    assert written == ["simulate_square_layers.png", "simulate_square_path.png", "simulate_square_time.png"]


def optim_machine(servo: dict | None = None):
    d = modified(lambda d: d["servo"].update(servo or {}))
    return parse_machine(machine_text(d), "test.cfg", "optim")


def test_the_report_warns_when_the_closed_loop_is_unstable_in_a_layer(gcode_file):
    """optim (the test machine's old inertia) with Table 3's gains and the old stiffness-proportional cable
    damping: its 9.5 Hz roll mode grows at ≈ 0.23 /s at every printing pose (docs/twin.md). Too slow to show
    in a 2 s layer, so the report must say it. (With the rope's loss factor, the default, it decays.)"""
    run = simulate_file(optim_machine(), gcode_file, SimulateSpec(dynamic=True, layers=1,
                                                                   params=TwinParams(damping_model="stiffness")))
    row = {r["layer"]: r for r in run.layers()}["1"]
    assert row["statically_stable"] and row["closed_loop_stable"] is False
    assert row["closed_loop_growth_per_s"] > 0.1 and 9.0 < row["closed_loop_hz"] < 10.0
    assert "the closed loop (servo + cables + platform) is unstable" in format_report(run)


def test_with_the_proposed_velocity_loop_gains_an_optim_print_is_stable_and_accurate(gcode_file):
    run = simulate_file(optim_machine({"kv": 0.96, "tv": 0.5}), gcode_file,
                        SimulateSpec(dynamic=True))
    s = run.summary()
    print()
    print(format_report(run))
    assert all(r["closed_loop_stable"] for r in s["layers"]) and "unstable" not in format_report(run)
    assert s["slack_events"] == 0 and s["tension_within_limits"]
    for r in s["layers"][1:]:
        assert r["contour_3d_rms_um"] < CONTOUR_RMS_UM and r["contour_3d_max_um"] < CONTOUR_MAX_UM


def _streamed_targets(monkeypatch):
    """Record what every Host streams: (host, [(chunk targets (K, 9), block t_s (K,))]) per host started."""
    from cdpr_printer.bus.master import DriveBus
    from cdpr_printer.host.host import Host
    from cdpr_printer.host.stream import StreamChunk

    runs = []
    start, submit = Host.start, DriveBus.submit

    def recording_start(self):
        runs.append((self, []))
        start(self)

    def recording_submit(self, block_rad, tag=None):
        if isinstance(tag, StreamChunk):  # a chunk of the print, not a hold
            runs[-1][1].append((np.array(block_rad), tag.block.t_s[tag.start:tag.stop].copy()))
        submit(self, block_rad, tag)

    monkeypatch.setattr(Host, "start", recording_start)
    monkeypatch.setattr(DriveBus, "submit", recording_submit)
    return runs


def test_simulate_streams_the_targets_print_streams_for_a_bundled_file(tmp_path, monkeypatch):
    """The same planner, model, pressure advance and chunking: the cable and extruder targets submitted to
    the bus, taken relative to each run's home calibration (its encoders have their own zeros), agree for
    the first 5 s of disc_short (homing, the heating waits, the retract and the first skirt)."""
    from pathlib import Path

    from cdpr_printer.config.loader import load_machine
    from cdpr_printer.host.host import StopRequested
    from cdpr_printer.launch import make_host

    root = Path(__file__).resolve().parent.parent
    gfile = root / "gcode" / "disc_short.gcode"
    machine = load_machine(root / "machine.cfg")
    runs = _streamed_targets(monkeypatch)
    host = make_host(machine, tmp_path / "print")
    try:
        host.start()
        host.progress_fn = lambda off, size, line, layer, t: t > 5.5 and host.request_stop("enough (test)")
        with pytest.raises(StopRequested):
            host.run_file(gfile)
    finally:
        host.close()
    simulate_file(machine, gfile, SimulateSpec(max_time_s=5.0))
    assert len(runs) == 2

    def relative(run):
        h, chunks = run
        targets = np.concatenate([c for c, _ in chunks])
        t = np.concatenate([t for _, t in chunks])
        out = targets.copy()
        out[:, :8] += h.offsets  # the model's winch angles
        out[:, 8] -= h.e_motor_offset  # filament motor angle from the start of the print
        return out, t

    (printed, t_print), (simulated, t_sim) = relative(runs[0]), relative(runs[1])
    n = int(round(5.0 / machine.bus.period_s))
    assert len(printed) > n and len(simulated) > n
    np.testing.assert_array_equal(t_print[:n], t_sim[:n])  # the same samples, in the same order
    # it retracted (`G1 E-.8`: no advance on a retract) and extruded: the extruder targets were compared too.
    # machine.cfg's compensated shaper carries E a little past the retract (F's negative impulses: 0.09 %;
    # unshaped or uncompensated the least E is the retract to 1e-6)
    retract_rad = -0.8e-3 / machine.extruder.rotation_distance_m * 2 * np.pi
    assert 1.01 * retract_rad < simulated[:n, 8].min() <= retract_rad * (1 - 1e-6)
    assert simulated[:n, 8].max() > 0.5
    # the encoders read the start pose to ~1e-6 rad (holding error, quantisation): the first targets differ
    # by that much at most, and the plan from there is the same
    np.testing.assert_allclose(simulated[:n], printed[:n], rtol=0, atol=2e-5)


def test_ctrl_c_ends_the_run_with_the_report_of_what_ran_and_progress_came_first(tmp_path):
    """A real SIGINT to a `simulate` process once its progress line shows: exit 130, the partial report."""
    import signal
    import subprocess
    import sys
    import threading

    cfg = tmp_path / "machine.cfg"
    cfg.write_text(machine_text())
    g = tmp_path / "long.gcode"
    g.write_text(square_layers(n_layers=40))
    proc = subprocess.Popen([sys.executable, "-m", "cdpr_printer", "simulate", str(g), "--config", str(cfg)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    progress = threading.Event()
    err_lines: list[str] = []

    def read_err():
        for line in proc.stderr:
            err_lines.append(line)
            words = line.split()  # "  3.1 % line 12 layer 1 0:04": print time 4 s
            if words[1:3] == ["%", "line"] and words[-1] not in ("0:00", "0:01"):
                progress.set()  # something has run

    reader = threading.Thread(target=read_err, daemon=True)
    reader.start()
    try:
        assert progress.wait(400), "no progress line past 0:01 on stderr: " + "".join(err_lines)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:
            proc.kill()
    reader.join(10)
    assert proc.returncode == 130, "".join(err_lines)
    head = out.splitlines()[0]
    assert "stopped by Ctrl-C after" in head and "the report covers what ran" in head
    t = float(head.split("stopped by Ctrl-C after ")[1].split(" s")[0])
    assert t >= 1.5  # at least what the progress line showed (0:02 or later) had run
    assert any(line.split()[:1] == ["all"] for line in out.splitlines())  # the table and its totals row
    layer_rows = [line for line in out.splitlines() if line.split()[:1] and line.split()[0].isdigit()]
    assert len(layer_rows) < 40  # a part of the 40 layers ran
    assert "Traceback" not in "".join(err_lines)
