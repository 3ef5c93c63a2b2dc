"""A `Host` on the hardware path: `bus.simulated: false`, the CAN channel opened by name through python-can's
`virtual` interface, and simulated drives that meet it only on that channel (a test bench's drives).

The host builds no world: it opens `can.Bus(interface="virtual", channel=...)` exactly as it would open
`socketcan`, runs its cycle thread on the real clock, and knows nothing of the drives but their frames. The
drives here are `SimulatedDrives` on the wall clock behind their own `virtual` Bus on the same channel, fed
by a python-can Notifier and stepped at each SYNC (as `sim/process.py` does in its child). Their load is
what a test bench sets by hand: the model's torques at the home pose. Supervision is loosened for this
VM's stalls, more than in test_sim_process.py as the bench's thread shares the interpreter with the master;
the tests assert on what a stall cannot change, and wait for the bench's motors to come to rest.
"""

from __future__ import annotations

import queue
import re
import threading
import time
import uuid

import can
import numpy as np
import pytest
from machines import machine_dict, machine_text

from cdpr_printer.bus.cia402 import State
from cdpr_printer.bus.clock import RealClock
from cdpr_printer.config.loader import parse_machine
from cdpr_printer.errors import CdprError, GCodeError
from cdpr_printer.host.homing import pose_from_encoders
from cdpr_printer.host.host import Host
from cdpr_printer.model.robot import CableRobot
from cdpr_printer.motion.trajectory import tip_to_platform
from cdpr_printer.sim.drives import SimulatedDrives


class BenchDrives:
    """SimulatedDrives on a python-can `virtual` channel, run by a thread of their own on the wall clock."""

    def __init__(self, machine, start_rad: np.ndarray, load_nm: np.ndarray):
        self.sim = SimulatedDrives(machine.bus, machine.motor, machine.servo, RealClock(),
                                   bus_factory=lambda ch: can.Bus(interface="virtual", channel=ch.channel))
        self.sim.initial_position_rad = start_rad
        self.sim.set_cable_load(load_nm)
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.notifiers = [can.Notifier(bus, [self._Enqueue(name, self.q)], 0.05) for name, bus in self.sim.buses()]
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.thread = threading.Thread(target=self._run, name="bench-drives", daemon=True)
        self.thread.start()

    class _Enqueue(can.Listener):
        def __init__(self, name, q):
            self.name, self.q = name, q

        def on_message_received(self, msg):
            self.q.put((self.name, msg))

    def _run(self) -> None:
        while not self._stop.is_set():
            frames = []
            try:
                frames.append(self.q.get(timeout=0.002))
                while True:
                    frames.append(self.q.get_nowait())
            except queue.Empty:
                pass
            with self._lock:
                self.sim.process(frames)  # a SYNC among them steps the motors; heartbeats on time

    def states(self) -> list:
        with self._lock:
            return list(self.sim.cia_state)

    def position_rad(self) -> np.ndarray:
        with self._lock:
            return self.sim.position_rad.copy()

    def at_rest(self, encoder_rad: np.ndarray) -> bool:
        """The motors stand still where the master's encoders say (the bench has run every cycle sent)."""
        with self._lock:
            still = np.abs(self.sim.velocity_rad_s).max() < 1e-6
            return bool(still and np.abs(self.sim.position_rad - encoder_rad).max() < 1e-5)

    def close(self) -> None:
        self._stop.set()
        self.thread.join(5)
        for n in self.notifiers:
            n.stop(0.5)
        self.sim.close()


def wait_until(predicate, timeout_s: float = 30.0) -> None:
    """Poll until predicate() holds (an event, with a generous deadline for a loaded VM)."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "the bench's drives did not get there"
        time.sleep(0.01)


@pytest.fixture
def machine():
    d = machine_dict()
    # the bench's thread shares the GIL with the master's threads: a stall of either side up to 2 s is tolerated
    d["bus"].update(simulated=False, max_lateness=500, missed_tpdo_limit=500, heartbeat_timeout=2000)
    d["bus"]["channels"][0]["channel"] = f"bench-{uuid.uuid4().hex[:8]}"  # python-can virtual: per process
    return parse_machine(machine_text(d), "bench.cfg")


def test_a_host_with_no_world_opens_the_configured_virtual_channel_and_prints_through_it(machine, tmp_path):
    assert not machine.bus.simulated and machine.bus.channels[0].interface == "virtual"
    robot = CableRobot(machine)
    home = np.asarray(machine.volume.home_pose, dtype=float)
    inv = robot.inverse(home)
    zeros = np.random.default_rng(7).uniform(-np.pi, np.pi, len(machine.bus.axes))  # the encoders' own zeros
    start = -zeros.copy()
    start[: robot.n] += inv.motor_angle_rad[0]
    drives = BenchDrives(machine, start, inv.torque_nm[0])
    host = Host(machine, tmp_path, robot=robot)
    try:
        assert host.world is None and not host.simulated and isinstance(host.clock, RealClock)
        host.start()  # a real machine without a calibration: it says so and refuses motion
        assert host.bus.threaded and host.offsets is None
        assert drives.states() == [State.OPERATION_ENABLED] * len(machine.bus.axes)
        with pytest.raises(CdprError, match="the pose is not known"):
            host.run_line("G1 X10")
        with pytest.raises(GCodeError, match="unknown command SIM_RESET"):  # only on the simulated bus
            host.run_line("SIM_RESET")
        host.run_line("HOME_CALIBRATE")  # on the fixture; the bench's torques balance it there
        assert host.enabled and host.preload.ok
        # the bench's own record of where its fixture is: the motors' true angles when calibrated (the host holds
        # what its encoders read at enable, which under load may be a few mrad from where they were placed)
        wait_until(lambda: drives.at_rest(host.bus.feedback.position_rad))
        zeros[: robot.n] = inv.motor_angle_rad[0] - drives.position_rad()[: robot.n]
        names = [c.name for c in machine.cables]
        assert names[0] == "c1"  # not `cable*`: the tensions must still come back per cable, by their names
        report = host.tension_report()
        got = dict(re.findall(r"(c\d): ([0-9.]+)", report.splitlines()[1]))
        assert list(got) == names
        # the torque feedback's resolution is 1 ‰ of 6 N·m: a few tenths of a newton of tension
        np.testing.assert_allclose([float(got[n]) for n in names], inv.tension_n[0], atol=0.3)
        gcode = tmp_path / "travel.gcode"
        gcode.write_text("G21\nG90\nG1 X10 Y-5 Z60 F6000\nG1 X-8 Y6 Z62 F3000\n")
        stats = host.run_file(gcode)
        assert not host.bus.stopped and stats.samples > 0
        assert stats.machine_time_s >= stats.motion_time_s - 0.05  # it ran on wall time
        tip = np.zeros(6)
        tip[:3] = machine.volume.origin_m + np.array([-8.0, 6.0, 62.0]) * 1e-3
        commanded = tip_to_platform(tip[None, :], machine.platform.tool_offset_m)[0]
        # the bench's thread may be behind the master after a stall (late answers are tolerated): wait until
        # it has run every cycle sent and its motors stand still
        wait_until(lambda: drives.at_rest(host.bus.feedback.position_rad))
        # where the bench's motors really are, through the model and the encoders' zeros, not the host's belief
        true_pose, _ = robot.forward(drives.position_rad()[: robot.n] + zeros[: robot.n], guess=commanded)
        np.testing.assert_allclose(true_pose, commanded, atol=2e-5)
        host.hold(0.2)
        measured, _ = pose_from_encoders(robot, host.bus.feedback.position_rad, host.offsets, host.pose)
        np.testing.assert_allclose(measured, commanded, atol=2e-5)
    finally:
        host.close()
        drives.close()
