"""The §4 circle experiment on the twin: the path, repeatability, the value of elastic compensation, the CLI."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
from machines import make_machine

from cdpr_printer.cli import circle as circle_cli
from cdpr_printer.twin.circle import CircleSpec, circle_path, format_table, quintic, run_circle
from cdpr_printer.twin.mismatch import Mismatch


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
    return [run_circle(machine, CircleSpec(platform="optim", elastic=e, drives="direct")) for e in (False, True)]


def test_elastic_compensation_reduces_the_error(rigid_and_elastic):
    rigid, elastic = (r.table() for r in rigid_and_elastic)
    print()
    print(format_table(rigid_and_elastic))
    for key in ("circular_um", "height_um"):
        worst = [max(abs(t[key]["min"]), abs(t[key]["max"])) for t in (rigid, elastic)]
        assert worst[1] < 0.5 * worst[0]
        assert elastic[key]["rms"] < 0.5 * rigid[key]["rms"]
    assert sum(elastic["slack_events"]) == 0


def test_full_loop_through_drivebus_meets_the_cabfab_goal_with_elastic_and_dynamic_compensation(machine):
    run = run_circle(machine, CircleSpec(platform="optim", elastic=True, dynamic=True, drives="bus"))
    t = run.table()
    print()
    print(format_table([run]))
    assert t["samples"] == 1257  # 6.28 s at 200 Hz
    assert t["circular_um"]["rms"] <= 20 and max(abs(t["circular_um"]["min"]), t["circular_um"]["max"]) <= 50
    assert t["height_um"]["rms"] <= 20
    assert 3.5 < t["lag_ms"] < 4.5  # CSP interpolation: one 4 ms period behind the targets
    assert sum(t["slack_events"]) == 0 and min(t["tension_min_n"]) > 1.0


def test_the_circle_test_is_bit_for_bit_repeatable_for_a_seed(machine):
    spec = CircleSpec(platform="init_x", elastic=True, mismatch=Mismatch(seed=11, anchor_m=0.5e-3, radius_m=0.05e-3),
                      tracker_noise_m=21e-6, duration_s=0.6, hold_s=0.0, drives="direct")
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
    args = parser.parse_args(["circle-test", "--platform", "optim", "--elastic", "--direct", "--duration", "0.5",
                              "--json", "--plot", str(tmp_path)])
    assert circle_cli.run(args, machine) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["circular_um"]) == {"min", "max", "rms"} and set(out["height_um"]) == {"min", "max", "rms"}
    assert out["elastic"] and not out["dynamic"] and out["samples"] == 101
    assert sorted(p.name for p in tmp_path.iterdir()) == ["circle_optim_l1_elastic_errors.png",
                                                          "circle_optim_l1_elastic_fft.png"]
