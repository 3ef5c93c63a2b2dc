"""The CiA-402 master against simulated drives on the virtual bus: on a virtual clock (no sleeps), and at the
end on the real clock, where the cycle loop runs in its own thread."""

from __future__ import annotations

import gc
import struct
import time
from dataclasses import replace

import can
import numpy as np
import pytest

from cdpr_printer.bus.cia402 import State
from cdpr_printer.bus.clock import RealClock, VirtualClock
from cdpr_printer.bus.master import DriveBus
from cdpr_printer.bus.od import interpolation_period
from cdpr_printer.config.machine import Bus, BusChannel, DriveAxis, Motor, Servo
from cdpr_printer.errors import ConfigError, DriveFault
from cdpr_printer.sim.cascade import CascadeInput
from cdpr_printer.sim.drives import SimulatedDrives

MOTOR = Motor(torque_max_nm=6.0, speed_max_rad_s=100 * 2 * np.pi / 60, peak_torque_nm=18.0,
              current_at_torque_max_a=5.6, rotor_inertia_kg_m2=4.4e-4)
SERVO = Servo(kp_per_s=33.33, kv_a_per_rad_s=0.480, tv_s=1e-3, ki_v_per_a=40.6, ti_s=0.8e-3)
AXES = tuple(f"cable{k}" for k in range(1, 9)) + ("extruder",)
PERIOD = 0.004


def make_bus(n_axes: int = 9, **kw) -> Bus:
    channel = BusChannel(name="can0", interface="virtual", channel="can0", bitrate=1_000_000, fd=False,
                         data_bitrate=0)
    axes = tuple(DriveAxis(axis=AXES[k], node_id=k + 1, channel="can0", counts_per_rev=2**20,
                           direction=-1 if k % 2 else 1) for k in range(n_axes))
    bus = Bus(period_s=PERIOD, channels=(channel,), axes=axes, load_ceiling=0.8,
              velocity_feedforward="interpolator", following_error_window_rad=0.05, heartbeat_period_s=0.1,
              heartbeat_timeout_s=0.25, sdo_timeout_s=0.3, state_timeout_s=1.0, simulated=True,
              sim_process=False)
    return replace(bus, **kw)


class Rig:
    """Simulated drives, a master and a sniffer on the same virtual channel."""

    def __init__(self, bus_cfg=None, faults=(), start=True, load_nm=0.5):
        self.cfg = bus_cfg or make_bus()
        self.clock = VirtualClock()
        self.sim = SimulatedDrives(self.cfg, MOTOR, SERVO, self.clock, faults=faults)
        self.start_rad = np.linspace(0.5, 4.5, self.sim.n)
        self.sim.initial_position_rad = self.start_rad
        self.sim.load_torque_nm = np.full(self.sim.n, load_nm)
        self.sniffer = can.Bus(interface="virtual", channel=self.sim.channel_id("can0"))
        self.master = DriveBus.open(self.cfg, self.clock, self.sim, motor=MOTOR)
        if start:
            self.master.start()

    def frames(self) -> list[can.Message]:
        out = []
        while (msg := self.sniffer.recv(0)) is not None:
            out.append(msg)
        return out

    def hold(self, seconds: float):
        k = int(round(seconds / PERIOD))
        return self.master.stream(np.tile(self.master.feedback.position_rad, (k, 1)))

    def close(self):
        self.master.close()
        self.sim.close()
        self.sniffer.shutdown()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def test_enable_sequence_brings_9_nodes_to_operation_enabled_at_their_positions(rig):
    assert [rig.sim.state_of(n) for n in range(1, 10)] == [State.OPERATION_ENABLED] * 9
    fb = rig.master.feedback
    assert np.all(fb.statusword & 0x6F == 0x27)
    counts_per_rad = 2**20 / (2 * np.pi)
    np.testing.assert_allclose(fb.position_rad, rig.start_rad, atol=1.0 / counts_per_rad)
    # the configuration reached the drives by SDO and PDO mapping
    assert rig.sim.mode == [8] * 9
    assert all(rig.sim.nodes[i].sdo[0x60C2][1].raw == 4 and rig.sim.nodes[i].sdo[0x60C2][2].raw == -3
               for i in range(9))
    assert sorted(rig.sim._rpdo_slots) == [0x200 + n for n in range(1, 10)]
    assert rig.sim.nodes[0].sdo[0x1017].raw == 100
    assert rig.master.cycle_count <= 4  # shutdown, switch on, enable operation (+ the first sample)


def test_axis_direction_flips_the_counts_on_the_wire(rig):
    rig.frames()
    rig.master.cycle(rig.master.feedback.position_rad)
    rpdo = {m.arbitration_id: struct.unpack("<Hi", m.data)
            for m in rig.frames() if 0x200 < m.arbitration_id < 0x20A}
    counts_per_rad = 2**20 / (2 * np.pi)
    assert rpdo[0x201] == (0x0F, round(rig.start_rad[0] * counts_per_rad))
    assert rpdo[0x202] == (0x0F, -round(rig.start_rad[1] * counts_per_rad))  # direction -1


def test_steady_load_comes_back_as_the_torque_feedback(rig):
    rig.hold(0.5)
    fb = rig.master.feedback
    np.testing.assert_allclose(fb.torque_nm, 0.5, atol=0.007)  # 1 ‰ of 6 N·m resolution


def _record_load(sim):
    """The load torque each motor step applies, per step (in the master's axis coordinates)."""
    steps, model_step = [], sim.model.step

    def step(u, powered):
        steps.append(sim.direction * u[:, CascadeInput.LOAD_TORQUE])
        return model_step(u, powered)

    sim.model.step = step
    return steps


def test_load_rows_meet_the_setpoints_they_belong_to(rig):
    steps = _record_load(rig.sim)
    k = 12
    rng = np.random.default_rng(5)
    first, second = rng.uniform(0.1, 0.9, (k, 9)), rng.uniform(0.1, 0.9, (k, 9))
    # as the host does: each chunk's loads start when its setpoints reach the drives, here the second
    # chunk queued behind the first (k periods further on)
    rig.sim.set_cable_load(first, delay_s=rig.master.queued_s + PERIOD)
    rig.sim.set_cable_load(second, delay_s=rig.master.queued_s + (k + 1) * PERIOD)
    assert np.array_equal(rig.sim.load_torque_nm, np.full(9, 0.5))  # nothing before its setpoints
    rig.hold(2 * k * PERIOD)
    got = np.array(steps[-2 * k:])
    assert np.allclose(got[:k], first) and np.allclose(got[k:], second)
    rig.hold(5 * PERIOD)
    assert np.allclose(steps[-1], second[-1])  # the last row stays
    rig.sim.set_cable_load(np.full(9, 0.2))  # no delay: at once, replacing any plan
    assert np.array_equal(rig.sim.load_torque_nm, np.full(9, 0.2))


def test_injected_fault_stops_every_axis_in_the_same_cycle_and_nothing_follows():
    r = Rig(faults=["fault:3@0.2"])
    try:
        r.frames()
        with pytest.raises(DriveFault) as err:
            r.hold(1.0)
        e = err.value
        assert e.node == 3 and e.code == 0x2310
        assert "node 3 (cable3)" in str(e) and "EMCY 0x2310" in str(e)
        assert 0.2 <= e.time_s <= 0.2 + 2 * PERIOD
        frames = r.frames()
        last_sync = max(k for k, m in enumerate(frames) if m.arbitration_id == 0x80)
        prev_sync = max(k for k, m in enumerate(frames[:last_sync]) if m.arbitration_id == 0x80)
        last_rpdos = [m for m in frames[prev_sync + 1:last_sync] if 0x200 < m.arbitration_id < 0x280]
        assert sorted(m.arbitration_id for m in last_rpdos) == [0x200 + n for n in range(1, 10)]
        assert all(struct.unpack_from("<H", m.data)[0] == 0x02 for m in last_rpdos)  # quick stop, all
        assert not any(0x200 < m.arbitration_id < 0x280 or m.arbitration_id == 0x80
                       for m in frames[last_sync + 1:])
        states = [r.sim.state_of(n) for n in range(1, 10)]
        assert states[2] is State.FAULT
        assert states[:2] + states[3:] == [State.QUICK_STOP_ACTIVE] * 8
        with pytest.raises(DriveFault):
            r.master.cycle(r.master.feedback.position_rad)
        assert not [m for m in r.frames() if m.arbitration_id == 0x80 or 0x200 < m.arbitration_id < 0x280]
        # the other axes held where they were (no cable went slack)
        held = r.sim.position_rad
        np.testing.assert_allclose(np.delete(held, 2), np.delete(r.start_rad, 2), atol=2e-3)
    finally:
        r.close()


def after_each_sync(frames: list[can.Message]) -> list[list[can.Message]]:
    """The sniffed frames cut at every SYNC: item k holds what followed the k-th SYNC up to the next one
    (the drives' answers to it, then the master's RPDOs of the next cycle)."""
    cuts = [k for k, m in enumerate(frames) if m.arbitration_id == 0x80]
    return [frames[a + 1:b] for a, b in zip(cuts, cuts[1:] + [len(frames)], strict=True)]


def rpdo_controlwords(frames: list[can.Message]) -> set[int]:
    return {struct.unpack_from("<H", m.data)[0] for m in frames if 0x200 < m.arbitration_id < 0x280}


@pytest.mark.parametrize("fault, heard", [
    ("fault:3@0.2", lambda m: m.arbitration_id == 0x83),  # its EMCY
    ("late-tpdo:7@0.1", None),  # the first SYNC node 7 leaves unanswered
])
def test_the_stop_goes_out_in_the_cycle_right_after_the_fault_is_seen(fault, heard):
    """Read off the wire, not the master: the first SYNC whose answers show the fault is followed by
    quick-stop RPDOs to all 9 axes and one last SYNC; every cycle before went on enabled (0x0F)."""
    r = Rig(faults=[fault])
    try:
        r.frames()
        with pytest.raises(DriveFault):
            r.hold(1.0)
        cycles = after_each_sync(r.frames())
        if heard is None:
            seen = next(k for k, f in enumerate(cycles) if not any(m.arbitration_id == 0x187 for m in f))
        else:
            seen = next(k for k, f in enumerate(cycles) if any(heard(m) for m in f))
        assert seen >= 20  # the fault falls due in the middle of the hold
        assert all(rpdo_controlwords(f) == {0x0F} for f in cycles[:seen])
        stop = [m for m in cycles[seen] if 0x200 < m.arbitration_id < 0x280]
        assert sorted(m.arbitration_id for m in stop) == [0x200 + n for n in range(1, 10)]
        assert rpdo_controlwords(stop) == {0x02}  # quick stop, every axis, in that very cycle
        assert len(cycles) == seen + 2 and rpdo_controlwords(cycles[-1]) == set()  # its SYNC, then nothing
    finally:
        r.close()


def test_heartbeat_loss_is_detected_within_the_consumer_time():
    r = Rig(faults=["heartbeat:5@0.3"])
    try:
        with pytest.raises(DriveFault) as err:
            r.hold(2.0)
        e = err.value
        assert e.node == 5 and "heartbeat lost" in str(e)
        cfg = r.cfg
        # last heartbeat before 0.3 s was sent at most one heartbeat period earlier
        assert 0.3 - cfg.heartbeat_period_s + cfg.heartbeat_timeout_s <= e.time_s
        assert e.time_s <= 0.3 + cfg.heartbeat_timeout_s + PERIOD
    finally:
        r.close()


def test_late_tpdo_is_a_fault_naming_the_node():
    r = Rig(faults=["late-tpdo:7@0.1"])
    try:
        with pytest.raises(DriveFault) as err:
            r.hold(0.5)
        assert err.value.node == 7 and "no TPDO" in str(err.value)
        assert err.value.time_s == pytest.approx(0.1, abs=2 * PERIOD)
    finally:
        r.close()


def test_sdo_abort_at_start_up_names_node_object_and_code():
    r = Rig(faults=["sdo-abort:4@0"], start=False)
    try:
        with pytest.raises(DriveFault) as err:
            r.master.start()
        e = err.value
        assert e.node == 4 and e.code == 0x08000020
        assert "node 4 (cable4)" in str(e) and "0x6060:00" in str(e) and "0x08000020" in str(e)
    finally:
        r.close()


def test_target_jump_is_refused_and_never_sent(rig):
    rig.frames()
    target = rig.master.feedback.position_rad.copy()
    target[0] += 0.2  # 50 rad/s for one period, Table 2 allows 10.5 rad/s
    with pytest.raises(DriveFault) as err:
        rig.master.cycle(target)
    assert err.value.node == 1 and "target jump" in str(err.value)
    sent = [struct.unpack("<Hi", m.data) for m in rig.frames() if m.arbitration_id == 0x201]
    assert sent and all(cw == 0x02 for cw, _ in sent)


def test_following_error_beyond_the_window_stops_all(rig):
    rig.sim.load_torque_nm = np.array([0, 0, 0, 0, 0, 0, 40.0, 0, 0])  # beyond peak torque: axis 7 sags
    with pytest.raises(DriveFault) as err:
        rig.hold(1.0)
    # the drive's own following-error monitor (0x6065 written from the same window) trips first
    assert err.value.node == 7 and err.value.code == 0x8611
    assert "following error" in str(err.value)


def test_quick_stop_all_holds_every_axis(rig):
    rig.hold(0.05)
    fault = rig.master.quick_stop_all("operator pressed stop")
    assert "operator pressed stop" in str(fault) and fault.node is None
    rig.sim.process()
    assert [rig.sim.state_of(n) for n in range(1, 10)] == [State.QUICK_STOP_ACTIVE] * 9
    with pytest.raises(DriveFault):
        rig.master.stream(np.zeros((3, 9)))


def test_runs_on_the_virtual_clock_are_deterministic():
    results = []
    for _ in range(2):
        r = Rig()
        t = np.arange(1, 301)[:, None] * PERIOD
        res = r.master.stream(r.start_rad + 0.3 * np.sin(2 * np.pi * t))
        results.append((res.position_rad, res.torque_nm, r.clock.now()))
        r.close()
    np.testing.assert_array_equal(results[0][0], results[1][0])
    np.testing.assert_array_equal(results[0][1], results[1][1])
    assert results[0][2] == results[1][2]


def test_velocity_feedforward_over_pdo_maps_rpdo2_and_tracks():
    r = Rig(make_bus(velocity_feedforward="pdo"))
    try:
        assert 0x302 in r.sim._rpdo_slots  # RPDO2 of node 2 carries 0x60B1
        t = np.arange(1, 501)[:, None] * PERIOD
        res = r.master.stream(r.start_rad + 0.5 * (1 - np.cos(2 * np.pi * t)))
        err = res.target_rad[:-1] - res.position_rad[1:]
        assert np.abs(err).max() < 5e-3
    finally:
        r.close()


def test_open_refuses_an_overloaded_bus():
    with pytest.raises(ConfigError, match="fastest feasible period"):
        DriveBus.open(make_bus(period_s=0.002), VirtualClock(), None, motor=MOTOR)


def test_interpolation_period_encoding():
    assert interpolation_period(0.004) == (4, -3)
    assert interpolation_period(0.0025) == (25, -4)
    assert interpolation_period(0.001) == (1, -3)


def test_master_heartbeat_is_produced_and_every_drive_consumes_it(rig):
    cfg = rig.cfg
    for node in rig.master.nodes:
        value = node.sdo[0x1016][1].raw
        assert value >> 16 == cfg.master_node_id and value & 0xFFFF == round(cfg.heartbeat_timeout_s * 1e3)
    rig.frames()
    rig.hold(1.0)
    beats = [m for m in rig.frames() if m.arbitration_id == 0x700 + cfg.master_node_id]
    assert all(m.data == b"\x05" for m in beats)  # operational
    assert len(beats) == pytest.approx(1.0 / cfg.heartbeat_period_s, abs=1)


def test_drives_fault_when_the_master_falls_silent(rig):
    rig.hold(0.2)
    t_last = rig.clock.now()
    # the master stops (a host that hangs): the drives' own clock goes on without its heartbeat
    while rig.clock.now() < t_last + rig.cfg.heartbeat_timeout_s + 0.05:
        rig.clock.advance(0.001)
        rig.sim.process()
    states = [rig.sim.state_of(n) for n in range(1, 10)]
    assert states == [State.FAULT] * 9
    emcy = [(node, code) for node, code, _ in rig.sim.emcy_sent]
    assert sorted(emcy) == [(n, 0x8130) for n in range(1, 10)]
    # silent for less than the consumer time is fine
    r = Rig()
    try:
        r.hold(0.2)
        t0 = r.clock.now()
        while r.clock.now() < t0 + r.cfg.heartbeat_timeout_s - 0.01:
            r.clock.advance(0.001)
            r.sim.process()
        assert [r.sim.state_of(n) for n in range(1, 10)] == [State.OPERATION_ENABLED] * 9
    finally:
        r.close()


def test_missed_tpdo_limit_tolerates_that_many_late_answers():
    # late-tpdo holds a node's TPDOs back by one cycle each: one SYNC behind, for the rest of the run
    r = Rig(make_bus(missed_tpdo_limit=1), faults=["late-tpdo:7@0.1"])
    try:
        t = np.arange(1, 151)[:, None] * PERIOD
        res = r.master.stream(r.start_rad + 0.2 * (1 - np.cos(2 * np.pi * t)))
        fresh = res.fresh()
        assert len(res.cycle) == 150 and not r.master.stopped
        assert fresh.all()  # the virtual clock records the answer of each SYNC itself
    finally:
        r.close()


def wait_until(predicate, timeout_s: float = 30.0, what: str = "the condition"):
    """Poll predicate() until it is truthy (an event, with a deadline generous for a loaded 2-core VM)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        assert time.monotonic() < deadline, f"{what} did not happen within {timeout_s:g} s"
        time.sleep(0.005)


class ThreadedRig(Rig):
    """The in-process simulated drives on the real clock: the cycle loop runs in its own thread.

    The supervision is loosened so that a stall of this VM (GC, another process; the README measured 102 ms)
    cannot stop the bus mid-test: these tests are about order and states, not lateness (tools/bench_bus.py
    measures that). With max_lateness 200 ms, heartbeat consumer time 250 ms and SDO timeout 300 ms, as
    before, one such stall (seen while other test runs share the 2 cores) failed whichever test ran."""

    def __init__(self, bus_cfg=None, faults=()):
        self.cfg = bus_cfg or make_bus(max_lateness_s=2.0, missed_tpdo_limit=500, heartbeat_timeout_s=1.0,
                                       sdo_timeout_s=2.0, state_timeout_s=5.0)
        self.clock = RealClock()
        self.sim = SimulatedDrives(self.cfg, MOTOR, SERVO, self.clock, faults=faults)
        self.start_rad = np.linspace(0.5, 4.5, self.sim.n)
        self.sim.initial_position_rad = self.start_rad
        self.sim.load_torque_nm = np.full(self.sim.n, 0.5)
        self.sniffer = can.Bus(interface="virtual", channel=self.sim.channel_id("can0"))
        self.master = DriveBus.open(self.cfg, self.clock, self.sim, motor=MOTOR)
        self.master.start()


def rest_to_rest(start, k, amplitude=0.3):
    s = np.linspace(0, np.pi, k + 1)[1:, None]
    return start + amplitude * 0.5 * (1 - np.cos(s))


def test_real_clock_cycle_loop_runs_queued_blocks_in_order_while_the_caller_goes_on():
    r = ThreadedRig()
    try:
        assert r.master.threaded
        block = rest_to_rest(r.start_rad, 750)  # 3 s of motion
        parts = np.split(block, [40, 400])
        n_start = r.master.cycle_count
        for tag, part in zip("abc", parts, strict=True):
            r.master.submit(part, tag)
        # submit does not wait for the drives: the blocks have not all run when it returns (it would take a
        # stall of the test's thread of most of 3 s to see them done)
        assert r.master.cycle_count - n_start < len(block)
        r.master.drain()
        done = r.master.take_completed()
        assert [tag for tag, _ in done] == ["a", "b", "c"]
        assert [len(res.cycle) for _, res in done] == [40, 360, 350]
        cycles = np.concatenate([res.cycle for _, res in done])
        assert np.all(np.diff(cycles) == 1)
        np.testing.assert_array_equal(np.concatenate([res.target_rad for _, res in done]), block)
        # while idle the loop keeps the SYNC going with the last targets: the drives stay where they are
        n0 = r.master.cycle_count
        wait_until(lambda: r.master.cycle_count > n0 + 10, what="10 more idle cycles")
        np.testing.assert_allclose(r.master.feedback.position_rad, block[-1], atol=1e-4)
        assert gc.get_freeze_count() > 10_000  # what was loaded is out of the collector's way while it runs
    finally:
        r.close()
    assert gc.get_freeze_count() == 0


def test_real_clock_underrun_while_moving_is_a_coordinated_stop():
    r = ThreadedRig()
    try:
        block = rest_to_rest(r.start_rad, 200)[:100]  # ends at full speed: nothing follows it
        r.master.submit(block, "cut")
        with pytest.raises(DriveFault) as err:
            r.master.drain()
        assert "setpoint underrun" in str(err.value) and "quick stop sent to all 9 axes" in str(err.value)
        assert r.master.stopped
        (tag, res), = r.master.take_completed()
        assert tag == "cut" and len(res.cycle) == 100  # every row ran before the buffer went dry
        with pytest.raises(DriveFault):
            r.master.submit(block, "again")
    finally:
        r.close()


def test_real_clock_quick_stop_all_is_sent_by_the_cycle_loop():
    r = ThreadedRig()
    try:
        n0 = r.master.cycle_count
        r.master.submit(rest_to_rest(r.start_rad, 2500), "long")  # 10 s
        wait_until(lambda: r.master.cycle_count > n0 + 25, what="the block to start")
        fault = r.master.quick_stop_all("operator pressed stop")
        assert "operator pressed stop" in str(fault)
        (tag, res), = r.master.take_completed()
        assert tag == "long" and 0 < len(res.cycle) < 2500  # cut short, with what ran
        assert [r.sim.state_of(n) for n in range(1, 10)] == [State.QUICK_STOP_ACTIVE] * 9
        # no further cycles; the master's heartbeat goes on, so the drives keep holding, not faulting
        n0 = r.master.cycle_count
        r.frames()
        seen: list = []
        t_stop = time.monotonic()

        def held_past_the_consumer_time():
            # at least three master heartbeats, and longer than the drives' consumer time (a lower bound)
            seen.extend(r.frames())
            beats = [m.arbitration_id for m in seen].count(0x700 + r.cfg.master_node_id)
            return beats >= 3 and time.monotonic() - t_stop > 3 * r.cfg.heartbeat_timeout_s
        wait_until(held_past_the_consumer_time, what="three master heartbeats after the stop")
        r.sim.process()
        frames = seen + r.frames()
        assert r.master.cycle_count == n0
        assert not [m for m in frames if m.arbitration_id == 0x80 or 0x200 < m.arbitration_id < 0x280]
        assert [m.arbitration_id for m in frames].count(0x700 + r.cfg.master_node_id) >= 3
        assert [r.sim.state_of(n) for n in range(1, 10)] == [State.QUICK_STOP_ACTIVE] * 9
    finally:
        r.close()


def test_two_threaded_buses_share_the_process_tuning_and_the_last_one_restores_it():
    import sys

    before = sys.getswitchinterval()
    a = ThreadedRig()
    try:
        b = ThreadedRig()
        try:
            tuned = sys.getswitchinterval()
            assert tuned <= 0.1 * PERIOD + 1e-12 < before
        finally:
            b.close()
        # the other bus still runs its cycle loop: its switch interval and frozen objects stay
        assert sys.getswitchinterval() == tuned
        assert gc.get_freeze_count() > 0
        a.master.stream(np.tile(a.master.feedback.position_rad, (10, 1)))
    finally:
        a.close()
    assert sys.getswitchinterval() == before
    assert gc.get_freeze_count() == 0


class CountingPeer:
    """Any in-process peer will do: the master knows only channel_id() and process()."""

    def __init__(self, sim):
        self.sim = sim
        self.calls = 0

    def channel_id(self, name):
        return self.sim.channel_id(name)

    def process(self):
        self.calls += 1
        self.sim.process()


def test_the_constructor_takes_any_transport_and_the_peer_is_pumped_after_every_send():
    from cdpr_printer.bus.transport import PumpedTransport

    cfg, clock = make_bus(n_axes=2), VirtualClock()
    sim = SimulatedDrives(cfg, MOTOR, SERVO, clock)
    peer = CountingPeer(sim)
    master = DriveBus(cfg, clock, PumpedTransport(peer), motor=MOTOR)
    try:
        master.start()
        before = peer.calls
        res = master.stream(np.tile(master.feedback.position_rad, (25, 1)))
        assert len(res.cycle) == 25 and res.fresh().all()
        assert peer.calls - before == 25  # one exchange per SYNC: 2 RPDOs and the SYNC, then the answers
    finally:
        master.close()
        sim.close()
    with pytest.raises(ValueError, match="not both"):
        DriveBus.open(cfg, clock, peer, motor=MOTOR, bus_factory=lambda ch: None)
