"""Heaters: PID on the simulated thermal model, waits, runaway protection, the M105 report."""

from dataclasses import replace
from pathlib import Path

import pytest

from cdpr_printer.config.loader import load_machine
from cdpr_printer.host.heaters import Heater, HeaterFault, Heaters

CFG = load_machine(Path(__file__).resolve().parent.parent / "machine.cfg").heaters


def run(h: Heater, seconds: float, t0: float = 0.0, dt: float = 0.25) -> float:
    t = t0
    while t < t0 + seconds:
        h.step(dt, t)
        t += dt
    return t


@pytest.mark.parametrize("name, target", [("extruder", 210.0), ("bed", 60.0)])
def test_heats_to_target_and_holds_it(name, target):
    h = Heater(CFG[name])
    h.set_target(target, 0.0)
    t = run(h, 150)
    assert h.at_target() and abs(h.temperature_c - target) < 0.5
    worst = 0.0
    for _ in range(600):
        t = run(h, 0.5, t)
        worst = max(worst, abs(h.temperature_c - target))
    assert worst < 0.5


def test_holding_recovers_from_a_hot_start_and_a_cooling_fan_without_tripping():
    h = Heater(CFG["extruder"])
    h.backend.temperature_c = 215.0  # left hot by a previous job
    h.set_target(210.0, 0.0)
    t = run(h, 120)
    h.backend.cfg = replace(CFG["extruder"], loss_w_k=CFG["extruder"].loss_w_k * 1.3)  # part fan on
    run(h, 120, t)
    assert abs(h.temperature_c - 210.0) < 1.0 and h.fault is None


def test_a_heater_that_does_not_heat_is_a_runaway():
    h = Heater(CFG["extruder"])
    h.backend.fail_heater()
    h.set_target(200.0, 0.0)
    with pytest.raises(HeaterFault, match="thermal runaway: heating but only"):
        run(h, 100)
    assert h.target_c == 0 and h.power == 0


def test_falling_away_while_holding_is_a_runaway():
    h = Heater(CFG["extruder"])
    h.set_target(200.0, 0.0)
    t = run(h, 150)
    h.backend.fail_heater()
    with pytest.raises(HeaterFault, match="fell more than 10 °C below"):
        run(h, 200, t)


def test_over_temperature_is_an_immediate_fault_and_switches_every_heater_off():
    hs = Heaters(CFG)
    hs["bed"].set_target(60, 0.0)
    hs["extruder"].backend.temperature_c = 300.0  # sensor reads above max_temp 280 °C
    with pytest.raises(HeaterFault, match="outside"):
        hs.step(0.25, 0.25)
    assert all(h.target_c == 0 for h in hs.by_name.values())


def test_target_outside_limits_is_refused():
    h = Heater(CFG["bed"])
    with pytest.raises(HeaterFault, match="max_temp"):
        h.set_target(150, 0.0)


def test_m105_report_form():
    hs = Heaters(CFG)
    hs["extruder"].set_target(200, 0.0)
    hs.step(0.25, 0.25)
    text = hs.report()
    assert text.startswith("T:25.") and " /200.0 B:25.0 /0.0 " in text and "@:" in text


def test_the_backend_comes_from_machine_cfg(tmp_path):
    from cdpr_printer.config.loader import parse_machine
    from cdpr_printer.errors import ConfigError
    from cdpr_printer.host.heaters import SimulatedThermal, heaters_for

    text = (Path(__file__).resolve().parent.parent / "machine.cfg").read_text()
    assert "\nheaters:" in text
    machine = parse_machine(text.replace("\nheaters:", "\nheaters:\n  backend: simulated"), "m.cfg")
    assert machine.heater_backend == "simulated"
    assert all(isinstance(h.backend, SimulatedThermal) for h in heaters_for(machine).by_name.values())
    with pytest.raises(ConfigError, match=r"heaters\.backend: expected one of simulated, got .*board"):
        parse_machine(text.replace("\nheaters:", "\nheaters:\n  backend: board"), "m.cfg")
