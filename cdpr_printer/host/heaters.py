"""Hotend and bed heaters: PID control, thermal-runaway protection, and a simulated thermal backend.

    heaters_for(machine) -> Heaters     the hotend and the bed on the backend `heaters.backend` names
    Heaters(configs, backends: {name: ThermalBackend}) ; Heater(cfg, backend) ; ThermalBackend (Protocol)

A `Heater` owns the control; a backend owns the physics or the hardware. `SimulatedThermal` is a first-
order model, C·dT/dt = P − h·(T − T_ambient); a real heater board implements `ThermalBackend` (read the
temperature, apply a power fraction) and gets a `heaters.backend` value. `Heaters.step` is one control
step; host/heater_loop.py calls it at a fixed rate from the host's start-up to its close (a thread on wall
time, the host's clock when virtual, so virtual-bus runs are deterministic). `Heaters.lock` guards every
heater's state between that loop and the host's thread.

Runaway protection (as Marlin's and Klipper's verify_heater): while heating towards a target the
temperature must rise by `runaway_gain` within every `runaway_period`; once at the target it must not fall
more than `runaway_hysteresis` below it; outside [min_temp, max_temp] is a fault at once. A fault turns
every heater off and raises `HeaterFault`, which the host turns into a coordinated stop. A heater in fault
stays off (power 0 at every step) until the host restarts.

`power` is the fraction applied now (M105 `@:`): a target of 0, `off()` and a fault give the backend 0 at once,
not at the next step.
"""

from __future__ import annotations

import threading
from typing import Protocol

import numpy as np

from cdpr_printer.config.machine import HeaterConfig, Machine
from cdpr_printer.errors import CdprError, ConfigError


class HeaterFault(CdprError):
    """A heater left its safe envelope; every heater has been switched off."""


class ThermalBackend(Protocol):
    """A heater's sensor and power stage: °C read, a power fraction 0..1 applied from now for dt_s (a heater
    board sets its output now; dt_s = 0 is "now, until told otherwise")."""

    def read_temperature(self) -> float: ...

    def apply(self, power_fraction: float, dt_s: float) -> None: ...


class SimulatedThermal:
    """First-order thermal model with heat loss; seeded sensor noise; `fail_heater()` for tests."""

    def __init__(self, cfg: HeaterConfig, seed: int = 0):
        self.cfg = cfg
        self.temperature_c = cfg.ambient_c
        self.rng = np.random.default_rng(seed)
        self.heater_ok = True

    def read_temperature(self) -> float:
        noise = self.rng.normal(0.0, self.cfg.sensor_noise_c) if self.cfg.sensor_noise_c else 0.0
        return self.temperature_c + noise

    def apply(self, power_fraction: float, dt_s: float) -> None:
        c = self.cfg
        p = c.max_power_w * power_fraction if self.heater_ok else 0.0
        # exact step of the linear model over dt
        tau = c.heat_capacity_j_k / c.loss_w_k
        t_inf = c.ambient_c + p / c.loss_w_k
        self.temperature_c = t_inf + (self.temperature_c - t_inf) * np.exp(-dt_s / tau)

    def fail_heater(self) -> None:
        """Simulate a heater cartridge that fell out of its block: power no longer heats."""
        self.heater_ok = False


class Heater:
    """PID-controlled heater with runaway protection. Temperatures in °C, times in s."""

    def __init__(self, cfg: HeaterConfig, backend: ThermalBackend | None = None):
        self.cfg = cfg
        self.backend = backend if backend is not None else SimulatedThermal(cfg)
        self.target_c = 0.0
        self.power = 0.0
        self._integral = 0.0
        self._last_temp = self.backend.read_temperature()
        self.temperature_c = self._last_temp
        self._watch_start_s = None
        self._watch_temp = None
        self._reached = False
        self.fault: str | None = None

    @property
    def name(self) -> str:
        return self.cfg.name

    def set_target(self, target_c: float, now_s: float) -> None:
        c = self.cfg
        if target_c != 0 and not (c.ambient_c - 50 <= target_c <= c.max_temp_c):
            raise HeaterFault(f"{self.name}: target {target_c:g} °C is outside 0 or up to max_temp {c.max_temp_c:g} °C")
        if target_c == 0:
            self.off()  # always allowed, in fault too
            return
        if self.fault:
            raise HeaterFault(f"{self.name}: heater is in fault ({self.fault}); restart to clear it")
        self.target_c = float(target_c)
        self._reached = abs(self.temperature_c - target_c) <= c.tolerance_c
        self._watch_start_s, self._watch_temp = now_s, self.temperature_c

    def off(self) -> None:
        """Target 0 and power 0, applied now."""
        self.target_c = 0.0
        self.power = 0.0
        self._integral = 0.0
        self.backend.apply(0.0, 0.0)

    def at_target(self) -> bool:
        return self.target_c <= 0 or abs(self.temperature_c - self.target_c) <= self.cfg.tolerance_c

    def step(self, dt_s: float, now_s: float) -> None:
        """Read, protect, control, apply — once per host tick."""
        c = self.cfg
        t = self.backend.read_temperature()
        self.temperature_c = t
        if self.fault is None:
            self._protect(t, now_s)
        if self.target_c > 0 and self.fault is None:
            err = self.target_c - t
            deriv = -(t - self._last_temp) / dt_s if dt_s > 0 else 0.0
            unclamped = c.kp * err + c.ki * (self._integral + err * dt_s) + c.kd * deriv
            out = unclamped / c.max_power_w
            if 0.0 < out < 1.0 or (out >= 1.0 and err < 0) or (out <= 0.0 and err > 0):
                self._integral += err * dt_s  # anti-windup: integrate only when not pushing a limit further
            self.power = float(np.clip(out, 0.0, 1.0))
        else:
            self.power = 0.0
        self._last_temp = t
        self.backend.apply(self.power, dt_s)

    def _protect(self, t: float, now_s: float) -> None:
        c = self.cfg
        if t > c.max_temp_c or t < c.min_temp_c:
            self._trip(f"temperature {t:.1f} °C outside [{c.min_temp_c:g}, {c.max_temp_c:g}] °C")
        if self.target_c <= 0:
            return
        if not self._reached:
            if t >= self.target_c - c.tolerance_c:
                self._reached = True
                return
            if t >= self._watch_temp + c.runaway_gain_c:
                self._watch_start_s, self._watch_temp = now_s, t
            elif now_s - self._watch_start_s > c.runaway_period_s:
                self._trip(f"thermal runaway: heating but only {t - self._watch_temp:+.1f} °C in "
                           f"{c.runaway_period_s:g} s (need +{c.runaway_gain_c:g} °C)")
        elif t < self.target_c - c.runaway_hysteresis_c:
            self._trip(f"thermal runaway: {t:.1f} °C fell more than {c.runaway_hysteresis_c:g} °C below the "
                       f"target {self.target_c:g} °C")

    def _trip(self, why: str) -> None:
        self.fault = why
        self.off()
        raise HeaterFault(f"{self.name}: {why}; heaters off")

    def status(self) -> dict:
        return {"temperature_c": self.temperature_c, "target_c": self.target_c, "power": self.power,
                "fault": self.fault}


class Fan:
    """A part-cooling fan: speed 0..1 (M106 S0..255, M107)."""

    def __init__(self) -> None:
        self.speed = 0.0

    def set(self, speed: float) -> None:
        self.speed = float(np.clip(speed, 0.0, 1.0))


class Heaters:
    """The hotend and the bed; a fault in one switches every heater off."""

    def __init__(self, configs: dict, backends: dict | None = None):
        backends = backends or {}
        self.by_name = {name: Heater(cfg, backends.get(name)) for name, cfg in configs.items()}
        self.fan = Fan()
        # the control loop's thread and the host's: hold it to read or change a heater's state
        self.lock = threading.RLock()

    def __getitem__(self, name: str) -> Heater:
        return self.by_name[name]

    def step(self, dt_s: float, now_s: float) -> None:
        """One control step of every heater; a fault in any switches every heater off and raises."""
        with self.lock:
            try:
                for h in self.by_name.values():
                    h.step(dt_s, now_s)
            except HeaterFault:
                self.all_off()
                raise

    def all_off(self) -> None:
        with self.lock:
            for h in self.by_name.values():
                h.off()
            self.fan.set(0.0)

    def report(self) -> str:
        """M105 form: `T:210.0 /210.0 B:60.0 /60.0 @:53 B@:13`, the power applied now × 127 (Marlin's scale)."""
        e, b = self.by_name["extruder"], self.by_name["bed"]
        with self.lock:
            return (f"T:{e.temperature_c:.1f} /{e.target_c:.1f} B:{b.temperature_c:.1f} /{b.target_c:.1f} "
                    f"@:{int(round(e.power * 127))} B@:{int(round(b.power * 127))}")


def heaters_for(machine: Machine) -> Heaters:
    """The heaters of `machine` on the backend its `heaters.backend` names."""
    if machine.heater_backend == "simulated":
        return Heaters(machine.heaters, {name: SimulatedThermal(cfg) for name, cfg in machine.heaters.items()})
    raise ConfigError(f"{machine.source}: heaters.backend {machine.heater_backend!r} has no implementation")
