"""The hardware path: the master on the real clock (cycle thread, receive threads) against simulated drives in
a process of their own, reached over socketcand through the child's CAN hub (`SimulatedDrivesProcess`).

This VM stalls: Python misses a 4 ms deadline by up to ~50 ms a few % of the time when idle, and by more than
250 ms while other test runs share its 2 cores (load average 8 measured). That was why these tests failed
under load: the master's lateness limit (200 ms), the drives' heartbeat consumer time (250 ms) and the SDO
timeout (300 ms) were shorter than such a stall, so the bus stopped itself mid-test. Every bus here is
therefore tolerant of stalls of up to 2 s (`tolerant_bus`) and the tests assert on what a stall cannot
change (order, states, final positions, which node, what was sent after a stop), not on latency; they wait
for events with generous deadlines (tools/bench_bus.py measures the timing).
One drives' process is shared by the tests that inject nothing; a fault injection needs its own (its clock
counts from the child's start), and so does the host.
"""

from __future__ import annotations

import contextlib
import json
import struct
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest
import yaml
from test_drives import MOTOR, PERIOD, SERVO, make_bus

from cdpr_printer.bus.cia402 import Controlword, State, state_from_statusword
from cdpr_printer.bus.clock import RealClock
from cdpr_printer.bus.master import DriveBus
from cdpr_printer.bus.od import HEARTBEAT_EMCY
from cdpr_printer.cli.main import main
from cdpr_printer.config.loader import load_machine
from cdpr_printer.errors import DriveFault
from cdpr_printer.host.homing import pose_from_encoders
from cdpr_printer.launch import make_host
from cdpr_printer.motion.trajectory import tip_to_platform
from cdpr_printer.sim.faults import FAULT_EMCY_CODE
from cdpr_printer.sim.process import SimulatedDrivesProcess

ROOT = Path(__file__).resolve().parent.parent
N = 9
NODES = list(range(1, N + 1))
COUNTS_PER_RAD = 2**20 / (2 * np.pi)
START_RAD = np.linspace(0.5, 4.5, N)
SYNC_ID = 0x80
RPDO_IDS = {0x200 + n for n in NODES}
TPDO_IDS = {0x180 + n for n in NODES}
QUICK_STOP = int(Controlword.QUICK_STOP)
PROBE_ID = 0x7FF  # no CANopen object of this bus uses it (NMT error control ends at 0x77F)


def tolerant_bus(**kw):
    """make_bus with the supervision loosened for this VM's stalls (see the module docstring)."""
    return make_bus(**{"max_lateness_s": 2.0, "missed_tpdo_limit": 500, "heartbeat_timeout_s": 2.0,
                       "sdo_timeout_s": 2.0, "state_timeout_s": 5.0, **kw})


CFG = tolerant_bus()


def rest_to_rest(p0: np.ndarray, a: float = 0.5) -> np.ndarray:
    """p0 + a·(1 − cos 2t), t in (0, π/2] sampled every period: from rest at p0 to rest at p0 + 2a.
    Peak speed 2a rad/s at t = π/4."""
    t = np.arange(1, int(round(0.5 * np.pi / PERIOD)) + 1)[:, None] * PERIOD
    return p0[None, :] + a * (1.0 - np.cos(2.0 * t))


class Sniffer(can.Listener):
    """A third socketcand client on the hub: records every frame either side sends, with the hub's timestamps."""

    def __init__(self, port: int, channel: str):
        self.bus = can.Bus(interface="socketcand", channel=channel, host="127.0.0.1", port=port, tcp_tune=True)
        self._lock = threading.Lock()
        self._frames: list[can.Message] = []
        self._notifier = can.Notifier(self.bus, [self], 0.05)
        # the hub holds frames back from a new client for its grace time (50 ms, counted in the drives' process):
        # a probe client sends a frame nobody else uses until one comes through, and then the sniffer sees all
        probe = can.Bus(interface="socketcand", channel=channel, host="127.0.0.1", port=port, tcp_tune=True)
        try:
            def through():
                probe.send(can.Message(arbitration_id=PROBE_ID, data=b"", is_extended_id=False))
                return any(m.arbitration_id == PROBE_ID for m in self.frames())
            assert wait_for(through, 30.0, step_s=0.01), "the sniffer saw nothing through the hub"
        finally:
            probe.shutdown()

    def on_message_received(self, msg: can.Message) -> None:
        with self._lock:
            self._frames.append(msg)

    def frames(self) -> list[can.Message]:
        with self._lock:
            return list(self._frames)

    def close(self) -> None:
        self._notifier.stop(1.0)
        self.bus.shutdown()


def wait_for(predicate, timeout_s: float, step_s: float = 0.02):
    """Poll predicate() until it returns something truthy or timeout; returns its last value."""
    end = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value or time.monotonic() > end:
            return value
        time.sleep(step_s)


@contextlib.contextmanager
def running_bus(proc: SimulatedDrivesProcess, cfg=CFG, start_rad=START_RAD):
    """Place the winches, open the master on the real clock through the hub and enable every drive."""
    proc.initial_position_rad = start_rad
    bus = DriveBus.open(cfg, RealClock(), None, motor=MOTOR, bus_factory=proc.bus_factory)
    try:
        bus.start()
        yield bus
    finally:
        bus.close()


@pytest.fixture(scope="module")
def proc():
    p = SimulatedDrivesProcess(CFG, MOTOR, SERVO)
    try:
        yield p
    finally:
        p.close()


@pytest.fixture
def bus(proc):
    with running_bus(proc) as b:
        yield b


def hold(bus: DriveBus, seconds: float, where=None):
    where = bus.feedback.position_rad if where is None else where
    return bus.stream(np.tile(where, (int(round(seconds / PERIOD)), 1)))


def cw_and_target(msg: can.Message) -> tuple[int, int]:
    """RPDO1 as drives.py packs it: controlword u16, target position i32, little-endian."""
    return struct.unpack_from("<Hi", msg.data)


# ------------------------------------------------------------------------------------------------------------


def test_enable_through_the_process_brings_9_nodes_to_operation_enabled_at_their_positions(proc, bus):
    assert bus.threaded  # the real clock: the cycle loop runs in its own thread
    fb = bus.feedback
    states = [state_from_statusword(int(sw)) for sw in fb.statusword]
    assert states == [State.OPERATION_ENABLED] * N
    # absolute encoders: the master reads where the winches were placed before start (quantisation only)
    np.testing.assert_allclose(fb.position_rad, START_RAD, atol=3 / COUNTS_PER_RAD)
    np.testing.assert_allclose(proc.position_rad, START_RAD, atol=3 / COUNTS_PER_RAD)
    stats = proc.stats()
    assert stats["states"] == [s.value for s in states]
    assert stats["emcy"] == [] or all(code == HEARTBEAT_EMCY for _, code, _ in stats["emcy"])  # earlier masters'
    assert stats["sync_count"] >= 3  # shutdown, switch on, enable operation went by SYNC


def test_rest_to_rest_motion_tracks_within_what_the_cascade_predicts(proc, bus):
    p0 = bus.feedback.position_rad
    a = 0.5
    block = rest_to_rest(p0, a)
    res = bus.stream(block)
    k = block.shape[0]
    assert len(res.cycle) == k and res.position_rad.shape == (k, N)
    assert np.all(np.diff(res.cycle) == 1)  # one row per cycle, none skipped, back to back
    np.testing.assert_array_equal(res.target_rad, block)
    # The drive interpolates linearly towards each target over one period (CSP, velocity feed-forward from
    # the interpolator), so the feedback of SYNC k+1 is where target k was reached. In process on the virtual
    # clock tests/test_drives.py bounds |pos[1:] - target[:-1]| by 5e-3 rad at a peak speed of π rad/s, i.e.
    # 1.6e-3 s × speed; the cascade with feed-forward actually tracks to the encoder's quantisation
    # (~3e-6 rad measured). Here the peak speed is 2a = 1 rad/s, so a comparable bound is 1e-3 rad: ~300× the
    # cascade's error, but a quarter of the 4e-3 rad a drive lagging by one whole period would show.
    peak_speed = 2 * a
    bound = 1e-3
    assert bound < 0.5 * peak_speed * PERIOD
    fresh = res.fresh()[1:]  # a late TPDO's position belongs to an earlier cycle: not judged
    assert fresh.mean() > 0.5  # most of them came in time, so the bound was really checked
    err = np.abs(res.position_rad[1:] - res.target_rad[:-1])
    assert err[fresh].max() < bound
    # the same feedback compared one period further back would fail: the check sees a lag of one period
    lag = np.abs(res.position_rad[2:] - res.target_rad[:-2])[fresh[1:]]
    assert lag.max() > bound
    hold(bus, 0.2, block[-1])
    np.testing.assert_allclose(proc.position_rad, block[-1], atol=1e-4)
    np.testing.assert_allclose(bus.feedback.position_rad, block[-1], atol=1e-4)


def test_queued_blocks_come_back_by_tag_in_order(proc, bus):
    p0 = bus.feedback.position_rad
    motion = rest_to_rest(p0, -0.3)
    parts = np.split(motion, [100, 250])
    tags = ["accelerate", "cruise", "decelerate"]
    for part, tag in zip(parts, tags, strict=True):
        bus.submit(part, tag)
    bus.drain()
    done = bus.take_completed()
    assert [tag for tag, _ in done] == tags
    assert [len(r.cycle) for _, r in done] == [len(p) for p in parts]
    for (_, r), part in zip(done, parts, strict=True):
        np.testing.assert_array_equal(r.target_rad, part)
    cycles = np.concatenate([r.cycle for _, r in done])
    assert np.all(np.diff(cycles) == 1)  # queued back to back: no gap between the blocks
    assert bus.take_completed() == []
    hold(bus, 0.2, motion[-1])
    np.testing.assert_allclose(proc.position_rad, motion[-1], atol=1e-4)


def test_master_heartbeat_and_the_drives_fault_when_it_stops(proc):
    master_hb = 0x700 + CFG.master_node_id
    sniffer = Sniffer(proc.port, CFG.channels[0].channel)
    try:
        with running_bus(proc) as bus:
            hold(bus, 0.1)
            t_a = time.time()
            time.sleep(1.0)  # the cycle loop keeps running (repeating the last targets) with nothing queued
            t_b = time.time()
            before = proc.stats()
            assert before["states"] == [State.OPERATION_ENABLED.value] * N
            bus.close()
        beats = [m for m in sniffer.frames() if m.arbitration_id == master_hb]
        assert beats and all(m.data == b"\x05" and not m.is_extended_id for m in beats)  # operational
        window = [m.timestamp for m in beats if t_a <= m.timestamp < t_b]
        expected = (t_b - t_a) / CFG.heartbeat_period_s
        # a stall of this VM delays beats (fewer in the window) and may bunch them, but a producer that works
        # beats at about its period most of the time: bounds on what a stall cannot change (the median of the
        # gaps is robust to a few late ones; no beat comes more often than configured, bar a catch-up pair)
        assert len(window) >= 0.3 * expected and len(window) <= expected + 3
        assert np.median(np.diff(window)) == pytest.approx(CFG.heartbeat_period_s, rel=0.3)
        # the master gone, every drive notices it within its consumer time (0x1016) and faults
        n_before = len(before["emcy"])

        def all_faulted():
            st = proc.stats()
            lost = {node for node, code, _ in st["emcy"][n_before:] if code == HEARTBEAT_EMCY}
            return st if lost == set(NODES) and st["states"] == [State.FAULT.value] * N else None

        st = wait_for(all_faulted, CFG.heartbeat_timeout_s + 1.5)
        assert st, f"not every drive faulted on the lost master heartbeat: {proc.stats()}"
        new = st["emcy"][n_before:]
        assert sorted(node for node, _, _ in new) == NODES  # each once
        assert all(code == HEARTBEAT_EMCY for _, code, _ in new)
        # and the master sends nothing any more (frames it sent before close() may still have been in transit
        # when that returned, so look at what comes after the drives have noticed the silence)
        seen = len(sniffer.frames())
        time.sleep(0.3)
        late = [m for m in sniffer.frames()[seen:]
                if m.arbitration_id in RPDO_IDS or m.arbitration_id in (SYNC_ID, master_hb, 0x000)]
        assert late == []
    finally:
        sniffer.close()


def test_injected_drive_fault_quick_stops_every_axis_in_one_cycle_and_nothing_follows():
    # after the stop the master's heartbeat goes on, so the drives keep holding in QUICK STOP ACTIVE
    # well beyond their consumer time (they would fault with 0x8130 on a lost master)
    cfg = tolerant_bus()
    fault_at_s = 8.0  # on the child's clock, which starts after t_spawn: room for a slow start on a loaded VM
    with contextlib.ExitStack() as stack:
        t_spawn = time.monotonic()
        proc = SimulatedDrivesProcess(cfg, MOTOR, SERVO, faults=[f"fault:3@{fault_at_s}"])
        stack.callback(proc.close)
        sniffer = Sniffer(proc.port, cfg.channels[0].channel)
        stack.callback(sniffer.close)
        bus = stack.enter_context(running_bus(proc, cfg))
        left_s = fault_at_s - (time.monotonic() - t_spawn)  # at least this long until the fault
        assert left_s > 0.3, "the start-up took more than 7.7 s: the injected fault came before streaming"
        # the child's clock starts when its interpreter has started (seconds after t_spawn on a loaded VM), so
        # hold until the fault comes, with a deadline, rather than for a time computed here
        deadline = time.monotonic() + fault_at_s + 60.0
        with pytest.raises(DriveFault) as err:
            while time.monotonic() < deadline:
                hold(bus, 0.5, START_RAD)
        e = err.value
        assert e.node == 3 and e.code == FAULT_EMCY_CODE == 0x2310
        assert "node 3 (cable3)" in str(e) and "EMCY 0x2310" in str(e)
        assert bus.stopped and bus.fault is e

        def stopped_states():
            states = proc.stats()["states"]
            return states if states[2] == State.FAULT.value and all(
                s == State.QUICK_STOP_ACTIVE.value for k, s in enumerate(states) if k != 2) else None

        assert wait_for(stopped_states, 10.0), f"not every other drive in QUICK STOP ACTIVE: {proc.stats()}"
        time.sleep(max(0.3, 2 * cfg.heartbeat_timeout_s))  # anything the master would still send
        frames = sniffer.frames()
        stats = proc.stats()
        assert stopped_states(), f"the drives did not keep holding after the stop: {stats}"
        assert all(c != 0x8130 for _, c, _ in stats["emcy"])  # no drive lost the master's heartbeat
        assert stats["states"][2] == State.FAULT.value
        assert (3, FAULT_EMCY_CODE) in [(n, c) for n, c, _ in stats["emcy"]]
        with pytest.raises(DriveFault):
            bus.stream(np.tile(START_RAD, (3, 1)))
        held = proc.position_rad
    # the last SYNC the master sent closes the quick-stop cycle: its RPDOs all carry QUICK STOP
    rpdo_or_sync = [k for k, m in enumerate(frames) if m.arbitration_id in RPDO_IDS or m.arbitration_id == SYNC_ID]
    qs = [k for k in rpdo_or_sync if frames[k].arbitration_id in RPDO_IDS and cw_and_target(frames[k])[0] == QUICK_STOP]
    assert qs, "no quick-stop RPDO was sent"
    stop_sync = next(k for k in rpdo_or_sync if k > qs[0] and frames[k].arbitration_id == SYNC_ID)
    prev_sync = max(k for k in rpdo_or_sync if k < qs[0] and frames[k].arbitration_id == SYNC_ID)
    cycle = [frames[k] for k in rpdo_or_sync if prev_sync < k < stop_sync]
    assert sorted(m.arbitration_id for m in cycle) == sorted(RPDO_IDS)  # every axis, once, in the same cycle
    assert all(cw_and_target(m)[0] == QUICK_STOP for m in cycle)
    assert not [k for k in rpdo_or_sync if k > stop_sync], "the master sent RPDOs or a SYNC after the quick stop"
    for m in cycle:  # the stop holds the last target (no jump)
        before = [f for f in frames[:prev_sync] if f.arbitration_id == m.arbitration_id]
        assert before and cw_and_target(before[-1]) == (int(Controlword.ENABLE_OPERATION), cw_and_target(m)[1])
    # the drives' last answers (to the quick-stop SYNC): node 3 in FAULT, all others in QUICK STOP ACTIVE
    last_tpdo = {m.arbitration_id - 0x180: m for m in frames[stop_sync + 1:] if m.arbitration_id in TPDO_IDS}
    assert sorted(last_tpdo) == NODES
    states = {n: state_from_statusword(struct.unpack_from("<H", m.data)[0]) for n, m in last_tpdo.items()}
    assert states == {n: State.FAULT if n == 3 else State.QUICK_STOP_ACTIVE for n in NODES}
    # the other axes held where they were (no cable went slack)
    np.testing.assert_allclose(np.delete(held, 2), np.delete(START_RAD, 2), atol=2e-3)


def test_host_prints_travel_moves_through_the_process(tmp_path, capsys):
    d = yaml.safe_load((ROOT / "machine.cfg").read_text())
    # tolerant supervision for this VM (see the module docstring); the heartbeat timeout too, as a stall
    # longer than 150 ms on either side would otherwise fault a drive or the master
    d["bus"].update(sim_process=True, max_lateness=2000, missed_tpdo_limit=500, heartbeat_timeout=2000)
    cfg_path = tmp_path / "machine.cfg"
    cfg_path.write_text(yaml.safe_dump(d, sort_keys=False))
    machine = load_machine(cfg_path)
    assert machine.bus.sim_process and machine.bus.missed_tpdo_limit == 500
    gcode = tmp_path / "travel.gcode"
    final_mm = (-8.0, 6.0, 12.0)
    gcode.write_text("G21\nG90\nG28\nG1 X10 Y-5 Z20 F6000\nG1 X-8 Y6 F6000\n"
                     f"G1 X{final_mm[0]} Y{final_mm[1]} Z{final_mm[2]} F3000\n")
    assert main(["plan", str(gcode), "--config", str(cfg_path), "--json"]) == 0
    plan = json.loads(capsys.readouterr().out)
    assert plan["moves"] == 4 and plan["filament_m"] == 0.0

    host = make_host(machine, tmp_path / "state")
    try:
        assert isinstance(host.world.drives, SimulatedDrivesProcess) and isinstance(host.clock, RealClock)
        host.start()
        assert host.enabled and host.bus.threaded
        stats = host.run_file(gcode)
        assert not host.bus.stopped
        # the streamed trajectory is the plan, every sample accounted
        assert stats.motion_time_s == pytest.approx(plan["print_time_s"], abs=0.05)
        assert stats.samples == round(stats.motion_time_s / machine.bus.period_s)
        assert stats.filament_m == 0.0
        assert 5 <= stats.tension_min_n and stats.tension_max_n <= 100
        assert stats.following_error_max_m < 50e-6
        assert stats.machine_time_s >= stats.motion_time_s - 0.05  # it ran on wall time
        # the platform is where the G-code left it, from the absolute encoders and the home offsets
        tip = np.zeros(6)
        tip[:3] = machine.volume.origin_m + np.array(final_mm) * 1e-3
        commanded = tip_to_platform(tip[None, :], machine.platform.tool_offset_m)[0]
        np.testing.assert_allclose(host.pose, commanded, atol=1e-9)
        host.hold(0.1)
        measured, _ = pose_from_encoders(host.robot, host.bus.feedback.position_rad, host.offsets, host.pose)
        np.testing.assert_allclose(measured, commanded, atol=1e-5)
        assert host.world.drives.stats()["states"] == [State.OPERATION_ENABLED.value] * N
    finally:
        host.close()
