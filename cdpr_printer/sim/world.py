"""The simulated machine behind the bus for `print`, `console` and `serve` (`bus.simulated: true`).

    SimWorld(machine, robot, state_dir, *, faults=())       implements host.world.World
        .drives      SimulatedDrives on a VirtualClock, or SimulatedDrivesProcess (`bus.sim_process`, real clock)
        .clock, .place(home_file, respond) -> fresh, .link(), .set_cable_load(torque_nm, delay_s),
        .save(encoder_rad), .reset(home_file), .close()
        .encoder_zeros() -> (n_axes,) rad   the encoders' arbitrary zeros (fixed seed, like real ones)
    SIM_KIND, SIM_VERSION, sim_file(state_dir) -> Path      `sim_world.json`
    reset_state(state_dir) -> [Path]   SIM_RESET / `sim-reset`: remove sim_world.json and home.json

Without a platform twin the simulated motors carry the tensions the model predicts: the host hands the
model's load torque (t · r_e) for every setpoint row it queues, and at start the world places the load of
the pose its encoders stand at. The world remembers where its encoders were (`sim_world.json` in the state
directory), so a restart finds the platform where it was left; a first start puts it on its fixture at the
home pose.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from cdpr_printer.bus.clock import RealClock, VirtualClock
from cdpr_printer.config.machine import Machine
from cdpr_printer.host.homing import load_home
from cdpr_printer.host.runlog import LOG
from cdpr_printer.host.state_files import (
    MACHINE_KEY,
    Fields,
    StateMismatch,
    check_machine,
    machine_fingerprint,
    read_checked,
    write_atomic,
)
from cdpr_printer.host.world import BusLink
from cdpr_printer.model.robot import CableRobot
from cdpr_printer.sim.drives import SimulatedDrives
from cdpr_printer.sim.process import SimulatedDrivesProcess

SIM_KIND = "cdpr-printer simulated world"
SIM_VERSION = 2  # 2: machine_id, the fingerprint of the machine it belongs to
ENCODER_SEED = 20240917  # fixed: the simulated encoders' zeros are the same at every start, as real ones


def sim_file(state_dir: str | Path) -> Path:
    return Path(state_dir) / "sim_world.json"


def reset_state(state_dir: str | Path, home_file: Path | None = None) -> list[Path]:
    """Forget the simulated world of `state_dir` and its home calibration (the files removed): the next
    start puts the platform on its fixture at the home pose and calibrates there, as a first start."""
    files = [sim_file(state_dir), Path(home_file) if home_file is not None else Path(state_dir) / "home.json"]
    removed = [f for f in files if f.exists()]
    for f in removed:
        f.unlink()
    LOG.info("simulated world reset in %s: removed %s", state_dir, ", ".join(f.name for f in removed) or "nothing")
    return removed


class SimWorld:
    """Simulated drives, their encoders' zeros and the model's loads on them; see the module docstring."""

    def __init__(self, machine: Machine, robot: CableRobot, state_dir: str | Path, *, faults=()):
        self.machine = machine
        self.robot = robot
        self.file = sim_file(state_dir)
        self.n_cables = robot.n
        if machine.bus.sim_process:
            # drives in their own process take the hardware path: wall time, a cycle thread
            self.clock = RealClock()
            self.drives = SimulatedDrivesProcess(machine.bus, machine.motor, machine.servo, faults=faults)
        else:
            self.clock = VirtualClock()
            self.drives = SimulatedDrives(machine.bus, machine.motor, machine.servo, self.clock, faults=faults)

    def encoder_zeros(self) -> np.ndarray:
        """The simulated encoders' arbitrary zeros: encoder = model angle − this (fixed, like real ones)."""
        return np.random.default_rng(ENCODER_SEED).uniform(-np.pi, np.pi, len(self.machine.bus.axes))

    def link(self) -> BusLink:
        if isinstance(self.drives, SimulatedDrivesProcess):
            return BusLink(bus_factory=self.drives.bus_factory)
        return BusLink(in_process=self.drives)

    def place(self, home_file: Path, respond: Callable[[str], None]) -> bool:
        """The encoders where the last run left them (or at the home pose); True on a first start.

        A home calibration or world file written for another machine.cfg (cables, axes, platform) puts the
        simulated platform back on its fixture, said aloud; a file that does not read as one (keys, types,
        one value per axis) is refused by name: ConfigError, nothing is used or deleted."""
        try:
            if home_file.exists():
                load_home(home_file, self.robot)
            enc = self._read_encoders() if self.file.exists() else None
        except StateMismatch as e:
            # another machine.cfg (platform, cables) ran in this state directory: on the simulator the
            # platform goes back on its fixture and is calibrated again
            LOG.info("simulated bus: %s; starting the simulated world afresh", e)
            respond(f"simulated bus: {e}; the simulated platform is back on its fixture")
            for f in (home_file, self.file):
                f.unlink(missing_ok=True)
            enc = None
        fresh = enc is None and not home_file.exists()
        if enc is None:
            home = np.asarray(self.machine.volume.home_pose, dtype=float)
            enc = np.zeros(len(self.machine.bus.axes))
            enc[: self.n_cables] = self.robot.inverse(home).motor_angle_rad[0]
            enc -= self.encoder_zeros()
        self.drives.initial_position_rad = enc
        self.set_cable_load(self.load_at_encoders(enc), None)
        return fresh

    def _read_encoders(self) -> np.ndarray:
        """`sim_world.json`'s encoder angles, one per drive axis, checked against this machine."""
        f = Fields(self.file, read_checked(self.file, SIM_KIND, SIM_VERSION))
        check_machine(self.file, f.string(MACHINE_KEY), self.machine, "the simulated world",
                      "the simulated platform goes back on its fixture")
        return np.array(f.vector("encoder_rad", len(self.machine.bus.axes), "drive axis"))

    def load_at_encoders(self, enc: np.ndarray) -> np.ndarray:
        """(m,) N·m: the model's load torque at the pose these encoder angles (n_axes,) put the platform in."""
        off = self.encoder_zeros()[: self.n_cables]
        pose, _ = self.robot.forward(enc[: self.n_cables] + off, guess=self.machine.volume.home_pose)
        inv = self.robot.inverse(pose)
        return inv.torque_nm[0]

    def set_cable_load(self, torque_nm: np.ndarray, delay_s: float | None) -> None:
        """The simulated winches' load torque, (m,) or one row (K, m) per setpoint about to be queued: it
        starts when those setpoints reach the drives (on the real clock up to buffer_time later)."""
        self.drives.set_cable_load(torque_nm, delay_s)

    def reset(self, home_file: Path) -> None:
        """SIM_RESET: forget where the platform was and its calibration; the next `place` is a first start."""
        reset_state(self.file.parent, Path(home_file))

    def save(self, encoder_rad: np.ndarray) -> None:
        write_atomic(self.file, SIM_KIND, SIM_VERSION, {MACHINE_KEY: machine_fingerprint(self.machine),
                                                        "encoder_rad": np.asarray(encoder_rad).tolist()})

    def close(self) -> None:
        self.drives.close()
