"""The host's heaters under control at every moment: idle preheats, runaway while idle, power 0 on target 0,
a fault or a stop, M108 breaking a heat wait; on the virtual clock and on wall time (realtime).

Expected temperatures and times from the first-order plant solved by hand (tests/test_heater_loop.py)."""

from __future__ import annotations

import threading
from dataclasses import replace
from pathlib import Path

import pytest
from test_heater_loop import FAST, faster, full_power_c, shortest_time_s

from cdpr_printer.config.loader import load_machine
from cdpr_printer.errors import CdprError, GCodeError
from cdpr_printer.host.heater_loop import HEATER_PERIOD_S as P
from cdpr_printer.host.heater_loop import VirtualHeaterLoop, WallHeaterLoop
from cdpr_printer.host.heaters import HeaterFault, Heaters, SimulatedThermal
from cdpr_printer.host.host import Host, StopRequested
from cdpr_printer.launch import make_host
from cdpr_printer.model.robot import CableRobot
from cdpr_printer.sim.world import SimWorld

ROOT = Path(__file__).resolve().parent.parent
MACHINE = load_machine(ROOT / "machine.cfg")
HOT = MACHINE.heaters["extruder"]


@pytest.fixture
def host(tmp_path):
    said: list[str] = []
    h = make_host(MACHINE, tmp_path, respond=said.append)
    h.said = said
    h.start()
    yield h
    h.close()


def test_on_the_virtual_clock_the_loop_follows_the_hosts_clock(host):
    assert isinstance(host.heat_loop, VirtualHeaterLoop) and host.heat_loop.clock is host.clock


def test_an_idle_preheat_heats_through_a_dwell_on_the_full_power_curve(host):
    h = host.heaters["extruder"]
    host.run_line("M104 S200")
    host.flush()  # no motion queued: the target is set now
    t_first = host.heat_loop.now() + P  # the first step after the target
    host.run_line("G4 S20")
    host.flush()
    assert host.temperatures().endswith("@:127 B@:0")
    assert h.temperature_c == pytest.approx(full_power_c(HOT, host.heat_loop.now() - t_first), abs=1e-6)


def test_m109_with_no_motion_waits_no_shorter_than_full_power_allows(host):
    t0 = host.clock.now()
    host.run_line("M109 S100")
    assert host.heaters["extruder"].at_target()
    assert host.clock.now() - t0 >= shortest_time_s(HOT, 98.0)


def test_runaway_is_caught_while_the_host_idles_in_a_dwell(host):
    h = host.heaters["extruder"]
    h.cfg = replace(h.cfg, runaway_period_s=5.0)
    h.backend.fail_heater()
    host.run_line("M104 S200")
    host.flush()
    t_set = host.clock.now()
    with pytest.raises(HeaterFault, match="thermal runaway: heating but only"):
        host.run_line("G4 S120")
        host.flush()
    # caught within one step and one chunk of the runaway period, not at the end of the dwell
    assert host.clock.now() - t_set < 5.0 + P + 2 * host.chunk * host.period_s
    assert host.bus.stopped
    assert all(x.target_c == 0 and x.power == 0 for x in host.heaters.by_name.values())


def test_power_is_0_at_once_after_m104_s0(host):
    host.run_line("M104 S200")
    host.run_line("M140 S60")
    host.run_line("G4 S5")
    host.flush()
    assert host.temperatures().endswith("@:127 B@:127")
    now = host.clock.now()
    host.run_line("M104 S0")
    host.flush()
    assert host.clock.now() == now  # no step in between
    assert host.heaters.report().endswith("@:0 B@:127")
    assert host.heaters["extruder"].target_c == 0.0


@pytest.mark.parametrize("stop", ["request_stop", "coordinated_stop", "M112"])
def test_power_is_0_at_once_after_a_stop(host, stop):
    host.run_line("M104 S200")
    host.run_line("M140 S60")
    host.run_line("G4 S5")
    host.flush()
    assert host.heaters["extruder"].power == 1.0
    if stop == "M112":
        with pytest.raises(GCodeError, match="emergency stop"):
            host.run_line("M112")
    else:
        getattr(host, stop)("test")
    assert host.heaters.report().endswith("/0.0 @:0 B@:0")
    assert all(x.target_c == 0 and x.power == 0 for x in host.heaters.by_name.values())


class BreaksAt:
    """The hotend's thermal model, with the print host's M108 arriving when it passes `temp_c`."""

    def __init__(self, host: Host, temp_c: float):
        self.model = host.heaters["extruder"].backend
        self.host, self.temp_c, self.broke = host, temp_c, None

    def read_temperature(self) -> float:
        t = self.model.read_temperature()
        if t > self.temp_c and self.broke is None:
            self.broke = self.host.break_heat_wait()
        return t

    def apply(self, power_fraction: float, dt_s: float) -> None:
        self.model.apply(power_fraction, dt_s)


def test_m108_breaks_a_running_m109_and_keeps_the_target(host):
    h = host.heaters["extruder"]
    h.backend = BreaksAt(host, 100.0)
    host.run_line("M109 S200")
    assert h.backend.broke is True
    assert 100.0 < h.temperature_c < 110.0 and h.target_c == 200.0 and h.power == 1.0
    assert any(m.startswith("M108: the wait for the extruder ended at 10") and "200 °C is kept" in m
               for m in host.said)
    assert not host.heat_waiting.is_set()
    assert not host.break_heat_wait()  # no wait runs now: nothing to break


def test_m108_with_no_wait_running_does_not_cut_the_next_wait_short(host):
    host.run_line("M108")
    host.run_line("M109 S60")
    assert host.heaters["extruder"].at_target()
    assert not any(m.startswith("M108") for m in host.said)


# --- wall time: console and serve (realtime), the heater loop in its own thread -------------------------

@pytest.fixture
def wall_host(tmp_path):
    """A realtime host with its heaters FAST times faster (hotend τ 6.4 s), as console and serve run."""
    robot = CableRobot(MACHINE)
    world = SimWorld(MACHINE, robot, tmp_path)
    cfgs = {n: faster(c, FAST) for n, c in MACHINE.heaters.items()}
    said: list[str] = []
    h = Host(MACHINE, tmp_path, world=world, robot=robot, realtime=True, respond=said.append,
             heaters=Heaters(cfgs, {n: SimulatedThermal(c) for n, c in cfgs.items()}))
    h.said, h.cfgs = said, cfgs
    h.start()
    yield h
    h.close()


def test_on_wall_time_an_idle_preheat_reaches_its_target_and_a_stop_of_the_drives_turns_it_off(wall_host):
    host = wall_host
    assert isinstance(host.heat_loop, WallHeaterLoop)
    h = host.heaters["extruder"]
    host.run_line("M104 S200")
    host.flush()
    t_set = host.heat_loop.now()
    assert host.heat_loop.wait_until(h.at_target, 120.0)  # nothing moves, nothing waits: the loop heats
    assert host.heat_loop.now() - t_set >= shortest_time_s(host.cfgs["extruder"], 198.0)
    assert host.heat_loop.wait_until(lambda: h.power > 0, 30.0)
    host.bus.quick_stop_all("a drive fault (test)")  # the host is idle and has not seen it
    assert host.heat_loop.wait_until(lambda: h.target_c == 0 and h.power == 0, 30.0)
    assert h.fault is None


def test_on_wall_time_m108_from_another_thread_ends_an_m109(wall_host):
    host = wall_host
    errors: list[BaseException] = []

    def wait():
        try:
            host.run_line("M109 S200")
        except BaseException as e:  # reported below
            errors.append(e)

    worker = threading.Thread(target=wait)
    worker.start()
    assert host.heat_waiting.wait(60.0)
    assert host.break_heat_wait()
    worker.join(60.0)
    assert not worker.is_alive() and not errors
    h = host.heaters["extruder"]
    assert h.target_c == 200.0 and not h.at_target()
    assert any(m.startswith("M108: the wait for the extruder ended") for m in host.said)


def test_close_switches_the_heaters_off_and_ends_the_loop(tmp_path):
    robot = CableRobot(MACHINE)
    host = Host(MACHINE, tmp_path, world=SimWorld(MACHINE, robot, tmp_path), robot=robot, realtime=True)
    host.start()
    host.run_line("M140 S60")
    host.flush()
    bed = host.heaters["bed"]
    assert host.heat_loop.wait_until(lambda: bed.power > 0, 30.0)
    threads = [t for t in threading.enumerate() if t.name == "heater loop"]
    host.close()
    assert bed.target_c == 0 and bed.power == 0
    assert threads and not any(t.is_alive() for t in threads)


def test_a_heater_change_queued_with_moves_that_a_stop_cancels_never_heats(host):
    host.run_line("G28")
    host.run_line("G1 X10 F3000")
    host.run_line("M104 S200")  # takes effect when the stream reaches it
    host.run_line("G1 X20 F3000")
    host.request_stop("test")
    with pytest.raises(StopRequested):
        host.flush()
    host.coordinated_stop("test")
    host.reenable()
    host.run_line("G4 S1")
    host.flush()
    h = host.heaters["extruder"]
    assert h.target_c == 0 and h.power == 0 and h.temperature_c == pytest.approx(HOT.ambient_c)


def test_a_stop_mid_job_saves_the_targets_and_the_fan_set_before_it_switched_them_off(host, tmp_path):
    job = tmp_path / "job.gcode"
    job.write_text("M140 S60\nM106 S128\nG28\nG1 X10 F600\nG1 X-10 F600\nG1 X10 F600\n")
    host.progress_fn = lambda off, size, line, layer, t: line >= 4 and host.request_stop("test")
    with pytest.raises(StopRequested):
        host.run_file(job)
    assert host.heaters["bed"].target_c == 0 and host.heaters.fan.speed == 0  # off at the stop
    state = host.load_job()
    assert state.temperatures_c == {"extruder": 0.0, "bed": 60.0}
    assert state.fan == pytest.approx(128 / 255)


def test_an_unknown_heater_name_is_refused_not_taken_for_the_extruder(host):
    with pytest.raises(CdprError, match="unknown heater 'chamber'"):
        host.set_temperature("chamber", 60.0, wait=False)
    with pytest.raises(CdprError, match="unknown heater 'hotend2'"):
        host.wait_temperature("hotend2", 50.0, None)
    assert host.heaters["extruder"].target_c == 0.0 and host.heaters["bed"].target_c == 0.0
    host.set_temperature("heater_bed", 60.0, wait=False)  # Klipper's name, and the host's own
    assert host.heaters["bed"].target_c == 60.0
