"""The §4 circle experiment on the twin through the print host: the path, the host's targets, repeatability, the
value of elastic compensation, the CLI."""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import replace

import numpy as np
import pytest
from machines import make_machine

from cdpr_printer.cli import circle as circle_cli
from cdpr_printer.config.machine import InputShaperConfig
from cdpr_printer.errors import CdprError
from cdpr_printer.host.host import Host
from cdpr_printer.model.motion_limits import CableRobotLimits
from cdpr_printer.model.preload import preload_distribution
from cdpr_printer.model.robot import CableRobot
from cdpr_printer.motion.protocols import PathSamples
from cdpr_printer.twin.body import Twin
from cdpr_printer.twin.circle import (
    TABLE_5_PRELOAD_N,
    CircleSpec,
    circle_block,
    circle_path,
    controller_machine,
    details,
    format_table,
    quintic,
    run_circle,
)
from cdpr_printer.twin.mismatch import Mismatch
from cdpr_printer.twin.simulate import instant_heaters
from cdpr_printer.twin.world import TwinWorld


@pytest.fixture(scope="module")
def machine():
    return make_machine()


def test_the_angle_follows_a_quintic_with_zero_speed_at_0_and_360_degrees():
    s, ds, dds = quintic(np.array([0.0, 0.5, 1.0]))
    assert np.allclose(s, [0, 0.5, 1]) and np.allclose(ds[[0, 2]], 0) and np.allclose(dds, 0)
    t = np.linspace(0, 6.28, 1001)
    poses, acc = circle_path(t)
    assert np.allclose(poses[[0, -1], :3], [[0.1, 0, -0.2]] * 2)
    assert np.allclose(np.hypot(poses[:, 0], poses[:, 1]), 0.1) and np.allclose(poses[:, 2:], [-0.2, 0, 0, 0])
    # accelerations are the second derivative of the poses
    num = np.gradient(np.gradient(poses[:, :2], t, axis=0), t, axis=0)
    assert np.abs(num[5:-5] - acc[5:-5, :2]).max() < 1e-3
    mean_speed = np.sum(np.linalg.norm(np.diff(poses[:, :3], axis=0), axis=1)) / 6.28
    assert np.isclose(mean_speed, 0.1, rtol=1e-3)  # "at 0.1 m/s"


@pytest.fixture(scope="module")
def rigid_and_elastic(machine):
    return [run_circle(machine, CircleSpec(platform="optim", elastic=e)) for e in (False, True)]


def test_elastic_compensation_reduces_the_error(rigid_and_elastic):
    rigid, elastic = (r.table() for r in rigid_and_elastic)
    print()
    print(format_table(rigid_and_elastic))
    for key in ("circular_um", "height_um"):
        worst = [max(abs(t[key]["min"]), abs(t[key]["max"])) for t in (rigid, elastic)]
        assert worst[1] < 0.5 * worst[0]
        assert elastic[key]["rms"] < 0.5 * rigid[key]["rms"]
    assert sum(elastic["slack_events"]) == 0


def test_full_loop_through_the_host_meets_the_cabfab_goal_with_elastic_and_dynamic_compensation(machine):
    run = run_circle(machine, CircleSpec(platform="optim", elastic=True, dynamic=True))
    t = run.table()
    print()
    print(format_table([run]))
    assert t["samples"] == 1257  # 6.28 s at 200 Hz
    assert t["circular_um"]["rms"] <= 20 and max(abs(t["circular_um"]["min"]), t["circular_um"]["max"]) <= 50
    assert t["height_um"]["rms"] <= 20
    assert 3.5 < t["lag_ms"] < 4.5  # CSP interpolation: one 4 ms period behind the targets
    assert sum(t["slack_events"]) == 0 and min(t["tension_min_n"]) > 1.0


def test_the_circle_test_is_bit_for_bit_repeatable_for_a_seed(machine):
    # 2 s: a shorter circle asks the winches for more than the master's one-period jump limit
    spec = CircleSpec(platform="init_x", elastic=True, mismatch=Mismatch(seed=11, anchor_m=0.5e-3, radius_m=0.05e-3),
                      tracker_noise_m=21e-6, duration_s=2.0, hold_s=0.0)
    a, b = run_circle(machine, spec), run_circle(machine, spec)
    assert np.array_equal(a.measured_m, b.measured_m)
    assert a.table() == b.table()
    other = run_circle(machine, CircleSpec(**{**spec.__dict__, "mismatch": Mismatch(seed=12, anchor_m=0.5e-3)}))
    assert not np.array_equal(a.measured_m, other.measured_m)


def test_dynamic_compensation_needs_the_elastic_model(machine):
    with pytest.raises(ValueError, match="elastic"):
        run_circle(machine, CircleSpec(dynamic=True, elastic=False))


def test_command_prints_table_7_json_and_writes_the_figures(machine, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    parser = argparse.ArgumentParser()
    circle_cli.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["circle-test", "--platform", "optim", "--elastic", "--duration", "2",
                              "--json", "--plot", str(tmp_path)])
    assert circle_cli.run(args, machine) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["circular_um"]) == {"min", "max", "rms"} and set(out["height_um"]) == {"min", "max", "rms"}
    assert out["elastic"] and not out["dynamic"] and out["samples"] == 401  # 2 s at 200 Hz
    assert sorted(p.name for p in tmp_path.iterdir()) == ["circle_optim_l1_elastic_errors.png",
                                                          "circle_optim_l1_elastic_fft.png"]


def test_the_host_streams_the_circle_from_its_own_home_calibration(machine, rigid_and_elastic):
    _, elastic = rigid_and_elastic
    # the poses the host streamed are the circle's at the control period (6.28 s + 0.2 s hold, both ends)
    period = machine.bus.period_s
    expected, _ = circle_path(np.arange(int(round(6.28 / period)) + int(round(0.2 / period)) + 1) * period)
    assert elastic.commanded_poses.shape == expected.shape
    assert np.allclose(elastic.commanded_poses, expected, rtol=0, atol=1e-12)
    # §3.2.2, q = θ_init + θ(x) − θ(x0): the first target is the encoder at rest. Calibrated with the default
    # 30 N reference instead of the measured preload it would be 0.8–2.1 mm of cable away (θ(x0) differs)
    assert np.abs(elastic.targets_rad[0] - elastic.position_rad[0]).max() < 1e-9
    # the host read the preload from the torques at rest: the twin's tensions there (preload_distribution of
    # Table 5), within what the controller's winding radius and the torque feedback resolve
    assert np.abs(elastic.measured_preload_n - elastic.preload_n).max() < 0.1  # 0.04 N seen


def test_play_refuses_without_the_drives_and_away_from_the_platform(machine, tmp_path):
    start = circle_path(np.zeros(1))[0][0]
    ctrl = controller_machine(machine, "optim", start)
    twin = Twin(ctrl)
    world = TwinWorld(ctrl, twin, start, preload_distribution(twin.robot, start, TABLE_5_PRELOAD_N["optim"][1]))
    host = Host(ctrl, tmp_path, world=world, heaters=instant_heaters(ctrl))
    block = circle_block(ctrl.bus.period_s, 6.28, 0.0)
    try:
        with pytest.raises(CdprError, match="not started"):
            host.play(block)
        host.start()
        assert host.enabled
        shifted = replace(block, poses=block.poses + np.array([1e-3, 0, 0, 0, 0, 0]))
        with pytest.raises(CdprError, match="away from the platform"):
            host.play(shifted)
    finally:
        host.close()


def test_the_planner_limits_take_a_per_cable_reference_tension(machine):
    # the circle sets the host robot's t_ref_n to the measured preload (8,); the planner's cache keys on it
    start = circle_path(np.zeros(1))[0][0]
    robot = CableRobot(controller_machine(machine, "optim", start))
    limits = CableRobotLimits.of(robot)
    poses = start[None, :] + np.outer(np.linspace(0, 0.02, 5), [1, 0, 0, 0, 0, 0])
    samples = PathSamples(poses=poses, rates=np.tile([1.0, 0, 0, 0, 0, 0], (5, 1)), move=np.zeros(5, dtype=int),
                          moves=1)
    scalar = limits.limit_moves(samples)
    robot.t_ref_n = preload_distribution(robot, start, TABLE_5_PRELOAD_N["optim"][1])
    per_cable = limits.limit_moves(samples)
    assert scalar.failure is None and per_cable.failure is None
    # the winch rates are geometric (no elastic stretch in r_e): the same speed cap either way
    assert per_cable.speed == pytest.approx(scalar.speed)


# --- the circle through the host's input shaper (issue 17) ------------------------------------------------------

ZV_FREQ_HZ, ZV_DAMPING = 20.0, 0.1


def _zv_by_hand(freq_hz: float, damping: float):
    """ZV's two impulses (Singer & Seering): amplitudes [1, K] / (1 + K) at [0, T_d / 2]."""
    k = math.exp(-damping * math.pi / math.sqrt(1 - damping**2))
    half_td = 0.5 / (freq_hz * math.sqrt(1 - damping**2))
    return k, half_td


@pytest.fixture(scope="module")
def unshaped_and_zv(machine):
    # 2 s: the faster circle makes the shaper's delay and rounding large against the twin's own error
    base = CircleSpec(platform="init_x", duration_s=2.0, hold_s=0.2)
    zv = InputShaperConfig("zv", (ZV_FREQ_HZ,) * 6, (ZV_DAMPING,) * 6)
    return run_circle(machine, base), run_circle(machine, replace(base, shaper=zv))


def test_circle_test_streams_the_circle_through_the_configured_shaper_and_ends_on_its_pose(machine, unshaped_and_zv):
    plain, shaped = unshaped_and_zv
    period = machine.bus.period_s
    k, half_td = _zv_by_hand(ZV_FREQ_HZ, ZV_DAMPING)
    # the streamed poses are the circle convolved with ZV's impulses, here from the closed form of the path;
    # the shaper interpolates linearly between samples for its fractional impulse time: at most h²/8 · |x''|
    t = np.arange(len(shaped.commanded_poses)) * period
    x0, acc = circle_path(t, 2.0)
    x1, _ = circle_path(np.maximum(t - half_td, 0.0), 2.0)
    expected = (x0 + k * x1) / (1 + k)
    bound = period**2 / 8 * np.linalg.norm(acc[:, :2], axis=1).max()
    assert np.abs(shaped.commanded_poses - expected).max() <= bound + 1e-12
    assert np.abs(plain.commanded_poses - x0[: len(plain.commanded_poses)]).max() < 1e-12  # type none: unshaped
    # it ends on the circle's last pose, at rest, after a tail at least as long as the shaper
    assert np.abs(shaped.commanded_poses[-1] - circle_path(np.array([2.0]), 2.0)[0][0]).max() < 1e-12
    assert np.ptp(shaped.commanded_poses[-2:], axis=0).max() == 0.0
    assert len(shaped.commanded_poses) - len(plain.commanded_poses) >= math.ceil(half_td / period)
    assert shaped.table()["shaper"]["type"] == "zv" and plain.table()["shaper"]["type"] == "none"
    assert shaped.table()["shaper"]["compensate"] is False and shaped.table()["shaper"]["max_rounding_um"] is None
    assert "input shaper zv 20 Hz: every axis delayed" in details(shaped) and "compensated" not in details(shaped)


def test_a_shaped_circle_is_late_by_the_shapers_centroid_and_rounder_by_its_averaging(unshaped_and_zv):
    plain, shaped = unshaped_and_zv
    k, half_td = _zv_by_hand(ZV_FREQ_HZ, ZV_DAMPING)
    centroid_s = k / (1 + k) * half_td  # Σ A_i t_i
    assert shaped.table()["shaper"]["delay_ms"] == pytest.approx(centroid_s * 1e3, rel=1e-9)
    # the errors are taken against the unshaped circle: the twin's point 1 is late by the centroid more
    assert shaped.lag_s - plain.lag_s == pytest.approx(centroid_s, abs=0.3e-3)  # 10.60 ms; 10.55 ms seen
    # averaging a point turning at ω over the impulses shrinks the radius to r |1 + K e^{-iωT_d/2}| / (1 + K):
    # at the quintic's top speed, ω = 1.875 · 2π / 2 s, 267 µm
    omega = 1.875 * 2 * math.pi / 2.0
    shrink_m = 0.1 * (abs(1 + k * np.exp(-1j * omega * half_td)) / (1 + k) - 1)
    assert shaped.shaped_radial_m.min() == pytest.approx(shrink_m, rel=0.02)
    # and the twin's radial error grows by what the shaped command leaves the circle (one CSP period later)
    n = min(len(plain.time_s), len(shaped.time_s))
    assert np.allclose(plain.time_s[:n], shaped.time_s[:n])
    on = shaped.on_circle[:n]
    added = (shaped.radial_m[:n] - plain.radial_m[:n])[on]
    period = shaped.period_s
    commanded = np.interp(shaped.time_s[:n][on] - period, np.arange(len(shaped.shaped_radial_m)) * period,
                          shaped.shaped_radial_m)
    rms = np.sqrt(np.mean(commanded**2))
    assert rms > 100e-6  # 139 µm: the comparison below is not between two small numbers
    assert np.sqrt(np.mean((added - commanded) ** 2)) < 0.15 * rms  # 16 µm seen: the twin's own response


def test_circle_test_takes_a_shaper_type_frequency_and_follow(machine, capsys):
    parser = argparse.ArgumentParser()
    circle_cli.add_parser(parser.add_subparsers(dest="command"))

    def spec(*argv):
        return circle_cli.spec_from_args(parser.parse_args(["circle-test", *argv]), machine)

    assert spec().shaper is None  # machine.cfg's, as a print
    assert spec("--shaper", "mzv", "--shaper-freq", "15").shaper == InputShaperConfig("mzv", (15.0,) * 6,
                                                                                       machine.input_shaper.damping)
    assert spec("--shaper", "ei", "--follow").shaper == InputShaperConfig("ei", None, None)
    assert "mzv 15 Hz" in spec("--shaper", "mzv", "--shaper-freq", "15").label
    with pytest.raises(CdprError, match="need a shaper"):
        spec("--follow")  # machine.cfg's type is none
    with pytest.raises(CdprError, match="exclude"):
        spec("--shaper", "zv", "--follow", "--shaper-freq", "20")
    for bad in ("2", "x", "nan"):
        with pytest.raises(SystemExit):
            spec("--shaper", "zv", "--shaper-freq", bad)
        assert "--shaper-freq" in capsys.readouterr().err
