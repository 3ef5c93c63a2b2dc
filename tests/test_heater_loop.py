"""The heaters' own control loop: under control at every moment, whatever the motion does.

Expected values come from the first-order plant C·dT/dt = P − h·(T − T_amb) solved by hand: at full power
T(t) = T_inf − (T_inf − T_amb)·e^(−t/τ) with τ = C/h and T_inf = T_amb + P_max/h, so the shortest time to a
temperature T is τ·ln((T_inf − T_amb)/(T_inf − T)); holding T takes the power h·(T − T_amb). The PID is
saturated (P_max) while kp·error, less the derivative term, exceeds P_max.
"""

from __future__ import annotations

import math
import threading
from dataclasses import replace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cdpr_printer.bus.clock import VirtualClock
from cdpr_printer.config.machine import HeaterConfig
from cdpr_printer.host.heater_loop import HEATER_PERIOD_S, VirtualHeaterLoop, WallHeaterLoop
from cdpr_printer.host.heaters import HeaterFault, Heaters

# a hotend and a bed as machine.cfg describes them (τ 64.3 s and 187.5 s, T_inf 382 °C and 181 °C)
HOTEND = HeaterConfig(name="extruder", max_power_w=50.0, heat_capacity_j_k=9.0, loss_w_k=0.14, ambient_c=25.0,
                      kp=4.0, ki=0.2, kd=3.0, min_temp_c=0.0, max_temp_c=280.0, tolerance_c=2.0,
                      wait_timeout_s=600.0, runaway_period_s=40.0, runaway_gain_c=5.0, runaway_hysteresis_c=10.0,
                      sensor_noise_c=0.0)
BED = HeaterConfig(name="bed", max_power_w=250.0, heat_capacity_j_k=300.0, loss_w_k=1.6, ambient_c=25.0,
                   kp=20.0, ki=1.0, kd=60.0, min_temp_c=0.0, max_temp_c=120.0, tolerance_c=2.0,
                   wait_timeout_s=900.0, runaway_period_s=90.0, runaway_gain_c=2.0, runaway_hysteresis_c=8.0,
                   sensor_noise_c=0.0)
P = HEATER_PERIOD_S


def faster(cfg: HeaterConfig, s: float) -> HeaterConfig:
    """The same heater with time running s times faster (C/s, ki·s, kd/s, periods/s): the same curves in
    t/s, so that a wall-time test takes seconds."""
    return replace(cfg, heat_capacity_j_k=cfg.heat_capacity_j_k / s, ki=cfg.ki * s, kd=cfg.kd / s,
                   runaway_period_s=cfg.runaway_period_s / s, wait_timeout_s=cfg.wait_timeout_s / s)


def full_power_c(cfg: HeaterConfig, t_s: float) -> float:
    tau = cfg.heat_capacity_j_k / cfg.loss_w_k
    t_inf = cfg.ambient_c + cfg.max_power_w / cfg.loss_w_k
    return t_inf - (t_inf - cfg.ambient_c) * math.exp(-t_s / tau)


def shortest_time_s(cfg: HeaterConfig, temp_c: float) -> float:
    tau = cfg.heat_capacity_j_k / cfg.loss_w_k
    t_inf = cfg.ambient_c + cfg.max_power_w / cfg.loss_w_k
    return tau * math.log((t_inf - cfg.ambient_c) / (t_inf - temp_c))


def holding_power(cfg: HeaterConfig, temp_c: float) -> float:
    return cfg.loss_w_k * (temp_c - cfg.ambient_c) / cfg.max_power_w


def virtual(configs=None):
    clock = VirtualClock()
    heaters = Heaters(configs or {"extruder": HOTEND, "bed": BED})
    return clock, heaters, VirtualHeaterLoop(heaters, clock)


def test_the_hand_derivation_matches_the_numbers_it_is_built_on():
    # τ = 9/0.14 = 64.29 s, T_inf = 25 + 50/0.14 = 382.1 °C: 198 °C is τ·ln(357.1/184.1) = 42.6 s away at full power
    assert shortest_time_s(HOTEND, 198.0) == pytest.approx(42.6, abs=0.05)
    assert full_power_c(HOTEND, 19.9) == pytest.approx(120.1, abs=0.05)
    assert holding_power(HOTEND, 200.0) == pytest.approx(0.49)


def test_idle_virtual_time_heats_on_the_full_power_curve_then_holds_at_the_holding_power():
    clock, heaters, loop = virtual()
    h = heaters["extruder"]
    h.set_target(200.0, loop.now())
    clock.advance(20.0)
    loop.sync()
    # the step at t reads what the power applied since the first step (t = P) has done: 20 − P s of it
    assert h.temperature_c == pytest.approx(full_power_c(HOTEND, 20.0 - P), abs=1e-9)
    assert heaters.report().endswith("@:127 B@:0")  # error 80 K: kp·80 = 320 W ≫ 50 W, saturated
    reached = None
    while reached is None:
        clock.advance(P)
        loop.sync()
        if h.at_target():
            reached = loop.now()
    assert shortest_time_s(HOTEND, 198.0) <= reached <= 2 * shortest_time_s(HOTEND, 198.0)
    clock.advance(600.0)
    loop.sync()
    assert h.temperature_c == pytest.approx(200.0, abs=0.05)
    assert h.power == pytest.approx(holding_power(HOTEND, 200.0), abs=0.005)
    assert " @:62 " in heaters.report() + " "  # 0.49 × 127


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(min_value=0.0, max_value=3.0), min_size=1, max_size=40))
def test_the_heaters_follow_virtual_time_exactly_whenever_they_are_synced(gaps_s):
    """A sync after every chunk, once at the end or anything between: the same temperatures and powers."""
    end_s = sum(gaps_s)
    clock_a, heaters_a, loop_a = virtual()
    clock_b, heaters_b, loop_b = virtual()
    for heaters, loop in ((heaters_a, loop_a), (heaters_b, loop_b)):
        heaters["extruder"].set_target(210.0, loop.now())
        heaters["bed"].set_target(60.0, loop.now())
    for gap in gaps_s:
        clock_a.advance(gap)
        loop_a.sync()
    clock_b.advance(end_s)
    loop_b.sync()
    assert loop_a.steps == loop_b.steps == int(math.floor((end_s + 1e-9) / P))
    for name in ("extruder", "bed"):
        a, b = heaters_a[name], heaters_b[name]
        assert (a.temperature_c, a.power) == (b.temperature_c, b.power)


def test_runaway_is_caught_while_idle_one_step_after_its_period():
    clock, heaters, loop = virtual()
    h = heaters["extruder"]
    h.backend.fail_heater()
    heaters["bed"].set_target(60.0, 0.0)
    h.set_target(200.0, loop.now())
    clock.advance(39.95)
    loop.sync()  # 40 s without the +5 °C is not yet a fault
    assert h.fault is None and h.power == 1.0
    clock.advance(1.0)
    with pytest.raises(HeaterFault, match="thermal runaway: heating but only"):
        loop.sync()
    assert loop.now() == pytest.approx(40.0 + P)  # the first step after 40 s
    assert all(x.target_c == 0 and x.power == 0 for x in heaters.by_name.values())
    clock.advance(10.0)
    loop.sync()  # a heater in fault stays off, and is not reported again at every step
    assert h.power == 0 and h.fault.startswith("thermal runaway")


class RecordingThermal:
    """A backend that records what it is told: the power applied now, and for how long."""

    def __init__(self, cfg: HeaterConfig):
        self.temperature_c = cfg.ambient_c
        self.applied: list[tuple[float, float]] = []

    def read_temperature(self) -> float:
        return self.temperature_c

    def apply(self, power_fraction: float, dt_s: float) -> None:
        self.applied.append((power_fraction, dt_s))


def test_a_target_of_0_gives_the_backend_power_0_at_once_not_at_the_next_step():
    backend = RecordingThermal(HOTEND)
    clock = VirtualClock()
    heaters = Heaters({"extruder": HOTEND, "bed": BED}, {"extruder": backend})
    loop = VirtualHeaterLoop(heaters, clock)
    heaters["extruder"].set_target(200.0, loop.now())
    clock.advance(1.0)
    loop.sync()
    assert backend.applied[-1] == (1.0, P)
    heaters["extruder"].set_target(0.0, loop.now())
    assert backend.applied[-1] == (0.0, 0.0) and heaters["extruder"].power == 0.0
    assert heaters.report().endswith("@:0 B@:0")


def test_a_stop_of_the_drives_switches_every_heater_off_at_the_next_step():
    stopped = threading.Event()
    clock = VirtualClock()
    heaters = Heaters({"extruder": HOTEND, "bed": BED})
    loop = VirtualHeaterLoop(heaters, clock, stopped=stopped.is_set)
    heaters["extruder"].set_target(200.0, 0.0)
    heaters["bed"].set_target(60.0, 0.0)
    clock.advance(1.0)
    loop.sync()
    assert heaters["extruder"].power == 1.0
    stopped.set()
    clock.advance(P)
    loop.sync()
    assert all(h.target_c == 0 and h.power == 0 for h in heaters.by_name.values())
    heaters["bed"].set_target(60.0, loop.now())  # the stop was seen once: heating again is a new decision
    clock.advance(P)
    loop.sync()
    assert heaters["bed"].power > 0


# --- on wall time: a thread, and tests that wait for its steps, not for a time window ---------------------

FAST = 10.0  # the wall-time tests run the plant 10 times faster (hotend τ 6.4 s)


def test_on_wall_time_an_idle_preheat_reaches_its_target():
    cfg = faster(HOTEND, FAST)
    heaters = Heaters({"extruder": cfg, "bed": faster(BED, FAST)})
    loop = WallHeaterLoop(heaters)
    loop.start()
    try:
        h = heaters["extruder"]
        with heaters.lock:
            t_set = loop.now()
            h.set_target(200.0, t_set)
        assert loop.wait_until(lambda: h.power == 1.0, 30.0)
        assert loop.wait_until(h.at_target, 120.0)
        # the loop's time: never faster than full power
        assert loop.now() - t_set >= shortest_time_s(cfg, 198.0)
        assert h.fault is None
    finally:
        loop.close()
    assert h.target_c == 0 and h.power == 0


def test_on_wall_time_runaway_is_caught_while_idle_and_raised_once_in_the_hosts_thread():
    cfg = faster(HOTEND, FAST)  # runaway period 4 s
    heaters = Heaters({"extruder": cfg, "bed": faster(BED, FAST)})
    faults: list[str] = []
    tripped = threading.Event()
    loop = WallHeaterLoop(heaters, on_fault=lambda msg: (faults.append(msg), tripped.set()))
    heaters["extruder"].backend.fail_heater()
    loop.start()
    try:
        with heaters.lock:
            heaters["extruder"].set_target(200.0, loop.now())
            heaters["bed"].set_target(60.0, loop.now())
        assert tripped.wait(60.0)
        assert len(faults) == 1 and "thermal runaway" in faults[0]
        assert all(h.target_c == 0 and h.power == 0 for h in heaters.by_name.values())
        with pytest.raises(HeaterFault, match="thermal runaway"):
            loop.sync()
        n = loop.steps
        assert loop.wait_until(lambda: loop.steps >= n + 3, 30.0)
        loop.sync()  # raised once, and the faulted heater stays off without a new report
        assert len(faults) == 1 and heaters["extruder"].power == 0
    finally:
        loop.close()
