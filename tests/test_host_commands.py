"""The host's own commands on the simulated bus: SET_PRELOAD and TENSION (host/host.py), on a machine whose
cables are named c1..c8 (not `cable*`), with expectations from the machine's data, not from the code."""

from __future__ import annotations

import re

import numpy as np
import pytest
from machines import machine_dict, make_machine

from cdpr_printer.errors import GCodeError
from cdpr_printer.launch import make_host

G = 9.80665  # m/s², standard gravity
MASS_KG = machine_dict()["platforms"]["init_x"]["mass"]
LIMITS = machine_dict()["tension"]  # min 5, max 100, margin 5, reference 30 N


def tension_report(text: str) -> tuple[dict, np.ndarray]:
    """TENSION's answer: the tensions by cable name, and the measured [Fx Fy Fz Mx My Mz] row."""
    lines = text.splitlines()
    tensions = {name: float(t) for name, t in re.findall(r"(\w+): (-?[0-9.]+)", lines[1])}
    measured = next(line for line in lines if line.strip().startswith("measured"))
    return tensions, np.array([float(v) for v in measured.split()[1:]])


@pytest.fixture
def host(tmp_path):
    said: list[str] = []
    h = make_host(make_machine(), tmp_path, respond=said.append)
    h.said = said
    h.start()
    try:
        yield h
    finally:
        h.close()


def test_tension_reports_every_cable_by_its_name_and_the_platform_weight_balanced(host):
    host.said.clear()
    host.run_line("TENSION")
    (text,) = host.said
    tensions, measured = tension_report(text)
    assert list(tensions) == [f"c{i}" for i in range(1, 9)]
    assert all(LIMITS["min"] <= t <= LIMITS["max"] for t in tensions.values())
    # at rest the cables carry the platform's weight: Fz = m g, no net horizontal force
    assert measured[2] == pytest.approx(MASS_KG * G, abs=0.1)
    assert np.abs(measured[:2]).max() < 0.1
    assert text.endswith("preload OK")


def test_set_preload_raises_every_tension_to_the_new_level_and_the_platform_stays(host):
    host.run_line("G28")
    host.flush()
    pose = host.pose.copy()
    before, _ = tension_report(host.tension_report())
    assert np.mean(list(before.values())) == pytest.approx(LIMITS["reference"], abs=3.0)
    host.said.clear()
    host.run_line("SET_PRELOAD LEVEL=60")
    assert host.said[-1].startswith("preload reference 60 N: tensions [")
    host.hold(0.5)  # at rest before reading the torques
    after, measured = tension_report(host.tension_report())
    # the distribution nearest to the reference that balances the weight: the mean moves with the level
    assert np.mean(list(after.values())) == pytest.approx(60.0, abs=3.0)
    assert all(after[n] > before[n] + 20.0 for n in before)
    assert measured[2] == pytest.approx(MASS_KG * G, abs=0.1)  # still carrying the same weight
    # more tension stretches the cables more: the winches took in cable so that the platform did not move
    np.testing.assert_allclose(host.pose, pose, atol=1e-9)
    host.establish_pose()  # the encoders agree
    np.testing.assert_allclose(host.pose, pose, atol=2e-5)
    host.run_line("G1 X10 F3000")  # and motion goes on at the new level
    host.flush()
    assert host.pose[0] == pytest.approx(pose[0] + 0.010, abs=1e-6)


@pytest.mark.parametrize("line, message", [
    ("SET_PRELOAD LEVEL=200", r"LEVEL=200 N is outside \[10, 95\] N"),  # min + margin, max − margin
    ("SET_PRELOAD LEVEL=9.9", r"LEVEL=9.9 N is outside \[10, 95\] N"),
    ("SET_PRELOAD", r"needs LEVEL=<tension in N>"),
    ("SET_PRELOAD LEVEL=abc", r"LEVEL='abc' is not a number"),
])
def test_set_preload_refuses_a_level_outside_the_limits_and_nothing_moves(host, line, message):
    enc = host.bus.feedback.position_rad.copy()
    ref = host.robot.t_ref_n
    with pytest.raises(GCodeError, match=message):
        host.run_line(line)
    host.hold(0.2)
    np.testing.assert_allclose(host.bus.feedback.position_rad, enc, atol=1e-5)
    assert host.robot.t_ref_n == ref
