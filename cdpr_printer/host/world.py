"""What the host asks of a simulated machine (the world behind the bus), and the one place the bus is opened.

    World (Protocol)                       a simulated machine; a real one has none (Host(world=None))
        .clock -> Clock                    the time the drives run on (virtual in-process, real otherwise)
        .place(home_file, respond) -> bool before the bus opens: the platform where it was left; True when it
                                           stands on its fixture at the home pose (the host then calibrates)
        .link() -> BusLink                 how the master reaches the simulated drives
        .set_cable_load(torque_nm (m,) or (K, m), delay_s)   the load the model predicts per setpoint row
                                           (a world with its own physics, the twin, ignores it)
        .save(encoder_rad (n,))            remember where the drives stand (the next start finds them there)
        .close()
    BusLink(in_process=None, bus_factory=None)
    open_drive_bus(machine, clock, link, max_speed_rad_s (n,)) -> DriveBus   opened, not started

`Host` and `circle-test` open the master only through `open_drive_bus`, so a change of how the master
reaches its drives (a transport) is made here once.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from cdpr_printer.bus.clock import Clock
from cdpr_printer.bus.master import DriveBus
from cdpr_printer.config.machine import Machine


@dataclass(frozen=True)
class BusLink:
    """in_process: drives stepped by the master's cycle loop on the virtual clock (SimulatedDrives);
    bus_factory(channel) -> can.BusABC: drives elsewhere (another process); neither: the configured interface."""

    in_process: object | None = None
    bus_factory: Callable | None = None


class World(Protocol):
    clock: Clock

    def place(self, home_file: Path, respond: Callable[[str], None]) -> bool: ...

    def link(self) -> BusLink: ...

    def set_cable_load(self, torque_nm: np.ndarray, delay_s: float | None) -> None: ...

    def save(self, encoder_rad: np.ndarray) -> None: ...

    def close(self) -> None: ...


def axis_speed_limits(machine: Machine) -> np.ndarray:
    """(n_axes,) rad/s the master allows per axis: the winch motors' limit, and the extruder's own doubled
    for the pressure-advance term (the extruder is the axis after the cables)."""
    ext = machine.extruder
    speed = np.full(len(machine.bus.axes), machine.motor.speed_max_rad_s)
    speed[machine.n_cables] = 2.0 * ext.max_velocity_m_s * ext.motor_rad_per_m
    return speed


def open_drive_bus(machine: Machine, clock: Clock, link: BusLink, max_speed_rad_s=None) -> DriveBus:
    """The master of `machine.bus`, reaching its drives through `link`; opened, not started."""
    return DriveBus.open(machine.bus, clock, link.in_process, motor=machine.motor, max_speed_rad_s=max_speed_rad_s,
                         bus_factory=link.bus_factory)
