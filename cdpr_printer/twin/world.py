"""The platform twin as the world behind the bus: one bring-up of the twin's drives for `simulate` and
`circle-test`.

    TwinWorld(machine, twin: Twin, rest_pose (6,), tensions_n (8,))   implements host.world.World
        .drives: TwinDrives (SimulatedDrives co-stepped with the twin) on .clock (a VirtualClock)
        .theta_rest (8,) rad   the motor angles that hold the twin at rest at rest_pose with tensions_n
        .substeps              twin sub-steps per bus period

`machine` is the controller's (its bus, motor and servo); `twin` carries its own, possibly perturbed, copy.
The twin's cables load its motors (`TwinCascade`), so the model's load torques the host hands a world are not
needed here; the twin always starts on its fixture at the home pose and remembers nothing between runs.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from cdpr_printer.bus.clock import VirtualClock
from cdpr_printer.config.machine import Machine
from cdpr_printer.host.world import BusLink
from cdpr_printer.twin.body import Twin
from cdpr_printer.twin.coupling import TwinDrives


class TwinWorld:
    """The twin on its drives, at rest; see the module docstring."""

    def __init__(self, machine: Machine, twin: Twin, rest_pose, tensions_n):
        self.twin = twin
        self.clock = VirtualClock()
        self.theta_rest = twin.set_rest(np.asarray(rest_pose, dtype=float), tensions_n)
        self.drives = TwinDrives(machine.bus, machine.motor, machine.servo, self.clock, twin)
        self.drives.hold_at(self.theta_rest)
        self.substeps = self.drives.model.substeps

    def place(self, home_file: Path, respond: Callable[[str], None]) -> bool:
        return True  # on its fixture at the home pose, every run

    def link(self) -> BusLink:
        return BusLink(in_process=self.drives)

    def set_cable_load(self, torque_nm: np.ndarray, delay_s: float | None) -> None:
        pass  # the twin's own cables load the motors

    def save(self, encoder_rad: np.ndarray) -> None:
        pass  # nothing to remember: the next run starts on the fixture again

    def close(self) -> None:
        self.drives.close()
