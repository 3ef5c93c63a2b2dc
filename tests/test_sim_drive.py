"""The simulated drive: its cascade (Figure 15, Tables 2-3), its CiA-402 slave, faults and the clock."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from cdpr_printer.bus.clock import RealClock, VirtualClock
from cdpr_printer.bus.master import DriveBus
from cdpr_printer.config.machine import Bus, BusChannel, DriveAxis, Motor, Servo
from cdpr_printer.errors import ConfigError
from cdpr_printer.sim.cascade import N_INPUTS, CascadeInput, CascadeModel, CascadeState
from cdpr_printer.sim.drives import SimulatedDrives
from cdpr_printer.sim.faults import FaultInjector, parse_sim_fault

MOTOR = Motor(torque_max_nm=6.0, speed_max_rad_s=100 * 2 * np.pi / 60, peak_torque_nm=18.0,
              current_at_torque_max_a=5.6, rotor_inertia_kg_m2=4.4e-4)
SERVO = Servo(kp_per_s=33.33, kv_a_per_rad_s=0.480, tv_s=1e-3, ki_v_per_a=40.6, ti_s=0.8e-3)
PERIOD = 0.004


def make_bus(n_axes=9, **kw) -> Bus:
    channel = BusChannel(name="can0", interface="virtual", channel="can0", bitrate=1_000_000, fd=False,
                         data_bitrate=0)
    names = tuple(f"cable{k}" for k in range(1, 9)) + ("extruder",)
    axes = tuple(DriveAxis(axis=names[k], node_id=k + 1, channel="can0", counts_per_rev=2**20, direction=1)
                 for k in range(n_axes))
    bus = Bus(period_s=PERIOD, channels=(channel,), axes=axes, load_ceiling=0.8,
              velocity_feedforward="interpolator", following_error_window_rad=0.5, heartbeat_period_s=0.1,
              heartbeat_timeout_s=0.25, sdo_timeout_s=0.3, state_timeout_s=1.0, simulated=True,
              sim_process=False)
    return replace(bus, **kw)


def run_ramp(model: CascadeModel, speed: float, seconds: float, feedforward: bool, load_nm=0.0):
    n = model.n
    u = np.zeros((n, N_INPUTS))
    u[:, CascadeInput.SETPOINT_SLOPE] = speed
    u[:, CascadeInput.VELOCITY_FEEDFORWARD] = speed if feedforward else 0.0
    u[:, CascadeInput.LOAD_TORQUE] = load_nm
    powered = np.ones(n, dtype=bool)
    for _ in range(int(seconds / model.period_s)):
        model.step(u, powered)
    return model.state


def test_cascade_is_stable_and_holds_a_load_without_error():
    model = CascadeModel(2, MOTOR, SERVO, PERIOD)
    assert np.all(np.linalg.eigvals(model.a_cont)[1:].real <= 1e-9)
    x = run_ramp(model, 0.0, 1.0, True, load_nm=2.0)
    np.testing.assert_allclose(model.kt * x[:, CascadeState.CURRENT], 2.0, rtol=1e-6)  # torque balances the load
    np.testing.assert_allclose(x[:, CascadeState.POSITION], 0.0, atol=1e-9)  # velocity-PI integral removes the sag


def test_the_integrators_hold_the_load_current_and_its_winding_voltage():
    """At rest under a load the speed and both PI errors are zero, so the velocity PI's integral is the whole
    current demand (A) and the current PI's integral is the whole winding voltage R·i (V): the holding state
    the twin's bumpless enable writes into the columns of these names."""
    model = CascadeModel(1, MOTOR, SERVO, PERIOD)
    x = run_ramp(model, 0.0, 1.0, True, load_nm=2.0)
    i_hold = 2.0 / MOTOR.torque_constant_nm_per_a  # 1.87 A for 6 N·m at 5.6 A
    assert x[0, CascadeState.VELOCITY] == pytest.approx(0.0, abs=1e-9)
    assert x[0, CascadeState.VELOCITY_INTEGRAL] == pytest.approx(i_hold, rel=1e-6)
    assert x[0, CascadeState.CURRENT_INTEGRAL] == pytest.approx(3.0 * i_hold, rel=1e-6)  # R = 3 Ω (MotorElectrical)


def test_without_feedforward_the_position_loop_lags_by_v_over_kp():
    model = CascadeModel(1, MOTOR, SERVO, PERIOD)
    x = run_ramp(model, 3.0, 1.0, feedforward=False)
    lag = x[0, CascadeState.SETPOINT] - x[0, CascadeState.POSITION]
    assert lag == pytest.approx(3.0 / SERVO.kp_per_s, rel=0.01)  # ~0.09 rad, 6 mm of cable


def test_with_feedforward_a_ramp_has_no_lag():
    model = CascadeModel(1, MOTOR, SERVO, PERIOD)
    x = run_ramp(model, 3.0, 1.0, feedforward=True)
    assert abs(x[0, CascadeState.SETPOINT] - x[0, CascadeState.POSITION]) < 1e-6
    assert x[0, CascadeState.VELOCITY] == pytest.approx(3.0)


def test_exact_step_matches_fine_substeps():
    coarse = CascadeModel(1, MOTOR, SERVO, PERIOD)
    fine = CascadeModel(1, MOTOR, SERVO, PERIOD / 40)
    u = np.zeros((1, N_INPUTS))
    u[0, CascadeInput.SETPOINT_SLOPE], u[0, CascadeInput.VELOCITY_FEEDFORWARD] = 1.0, 1.0
    u[0, CascadeInput.LOAD_TORQUE], u[0, CascadeInput.CURRENT_FEEDFORWARD] = 0.5, 0.1
    powered = np.ones(1, dtype=bool)
    for _ in range(50):
        coarse.step(u, powered)
        for _ in range(40):
            fine.step(u, powered)
    np.testing.assert_allclose(coarse.state, fine.state, rtol=1e-6, atol=1e-9)


def test_current_saturates_at_peak_torque():
    model = CascadeModel(1, MOTOR, SERVO, PERIOD)
    u = np.zeros((1, N_INPUTS))
    u[0, CascadeInput.LOAD_TORQUE] = 40.0  # more than the 18 N·m peak
    for _ in range(20):
        model.step(u, np.ones(1, dtype=bool))
    assert model.saturated_periods > 0
    assert abs(model.kt * model.state[0, CascadeState.CURRENT]) <= MOTOR.peak_torque_nm + 1e-9
    assert model.state[0, CascadeState.VELOCITY] < 0  # the load wins


def predicted_error_amplitude(model: CascadeModel, amplitude: float, omega: float,
                              feedforward: bool) -> float:
    """|s - θ| of the linear cascade for s = A sin ωt, with or without exact velocity feed-forward."""
    a, b = model.a_cont, model.b_cont
    # the slope drives the setpoint (and the feed-forward)
    b_in = b[:, CascadeInput.SETPOINT_SLOPE] + (b[:, CascadeInput.VELOCITY_FEEDFORWARD] if feedforward else 0.0)
    c = np.zeros(a.shape[0])
    c[CascadeState.SETPOINT], c[CascadeState.POSITION] = 1.0, -1.0
    h = c @ np.linalg.solve(1j * omega * np.eye(a.shape[0]) - a, b_in)
    return abs(h) * amplitude * omega


@pytest.mark.parametrize("feedforward", ["interpolator", "none"])
def test_csp_sinusoid_is_followed_within_the_lag_the_cascade_predicts(feedforward):
    cfg = make_bus(velocity_feedforward=feedforward)
    clock = VirtualClock()
    sim = SimulatedDrives(cfg, MOTOR, SERVO, clock)
    sim.initial_position_rad = np.zeros(9)
    master = DriveBus.open(cfg, clock, sim, motor=MOTOR)
    try:
        master.start()
        amplitude, omega = 1.0, 3.0  # 3 rad/s peak
        t = np.arange(1, 1501)[:, None] * PERIOD
        # start with zero speed: s = A (1 - cos ωt)
        res = master.stream(np.repeat(amplitude * (1 - np.cos(omega * t)), 9, axis=1))
        # the drive reaches target k at the next SYNC (linear interpolation over 0x60C2)
        err = res.target_rad[:-1] - res.position_rad[1:]
        steady = np.abs(err[500:]).max(axis=0)
        predicted = predicted_error_amplitude(sim.model, amplitude, omega, feedforward != "none")
        quantum = 2 * np.pi / 2**20
        if feedforward == "none":
            # the P loop's v / kp lag, 0.09 rad at 3 rad/s, as the linear cascade predicts it
            assert predicted == pytest.approx(amplitude * omega / SERVO.kp_per_s, rel=0.05)
            assert np.all(steady <= 1.05 * predicted) and np.all(steady >= 0.95 * predicted)
        else:
            # continuous error is ~1e-6 rad; the interpolator's slope changes by A ω² T each period and
            # the velocity loop (crossover kv·kt/J) takes it up within Δv / ω_v, plus encoder quantisation
            omega_v = SERVO.kv_a_per_rad_s * MOTOR.torque_constant_nm_per_a / MOTOR.rotor_inertia_kg_m2
            bound = predicted + amplitude * omega**2 * PERIOD / omega_v + 2 * quantum
            assert np.all(steady <= bound)
            assert steady.max() < 0.001 * amplitude * omega / SERVO.kp_per_s
    finally:
        master.close()
        sim.close()


def test_nmt_reset_boots_into_pre_operational_and_restores_defaults():
    cfg = make_bus(n_axes=2)
    clock = VirtualClock()
    sim = SimulatedDrives(cfg, MOTOR, SERVO, clock)
    master = DriveBus.open(cfg, clock, sim, motor=MOTOR)
    try:
        master.start()
        assert sim.nmt_state == [5, 5]
        master.nodes[0].nmt.send_command(0x81)
        assert sim.nmt_state[0] == 127 and sim.nmt_state[1] == 5
        assert sim.mode[0] == 0 and master.nodes[0].sdo[0x6060].raw == 0
        assert master.nodes[0].sdo[0x1017].raw == 0
    finally:
        master.close()
        sim.close()


def test_load_hook_feeds_the_twin_and_initial_position_is_absolute():
    cfg = make_bus(n_axes=2)
    clock = VirtualClock()
    sim = SimulatedDrives(cfg, MOTOR, SERVO, clock)
    sim.initial_position_rad = [1.0, -2.0]
    seen = []

    def twin(position_rad, velocity_rad_s, dt):
        seen.append((position_rad.copy(), dt))
        return np.array([0.3, 0.6])

    sim.on_step = twin
    master = DriveBus.open(cfg, clock, sim, motor=MOTOR)
    try:
        master.start()
        np.testing.assert_allclose(master.feedback.position_rad, [1.0, -2.0], atol=1e-5)
        master.stream(np.tile([1.0, -2.0], (200, 1)))
        assert seen and seen[-1][1] == PERIOD
        np.testing.assert_allclose(master.feedback.torque_nm, [0.3, 0.6], atol=0.007)
    finally:
        master.close()
        sim.close()


def test_fault_specs_parse_and_bad_ones_say_why():
    assert parse_sim_fault("fault:3@2.5") == parse_sim_fault(" fault : 3 @ 2.5 ")
    f = parse_sim_fault("late-tpdo:9@0")
    assert (f.kind, f.node, f.time_s) == ("late-tpdo", 9, 0.0)
    with pytest.raises(ConfigError, match="unknown kind 'melt'"):
        parse_sim_fault("melt:3@1")
    with pytest.raises(ConfigError, match="KIND:NODE@SECONDS"):
        parse_sim_fault("fault@3")
    with pytest.raises(ConfigError, match="node 12 is not on the bus"):
        FaultInjector(["fault:12@1"]).check_nodes(range(1, 10))
    inj = FaultInjector(["fault:2@1", "heartbeat:3@0.5"])
    assert not inj.take_due("fault", 0.9) and len(inj.take_due("fault", 1.0)) == 1
    assert not inj.take_due("fault", 2.0)  # once
    assert inj.active("heartbeat", 3, 0.6) and not inj.active("heartbeat", 3, 0.4)


def test_virtual_clock_only_moves_when_told_and_real_clock_sleeps():
    clock = VirtualClock(1.0)
    clock.sleep_until(0.5)
    assert clock.now() == 1.0
    clock.sleep_until(2.0)
    clock.advance(0.25)
    assert clock.now() == 2.25
    with pytest.raises(ValueError):
        clock.advance(-1)
    real = RealClock()
    t = real.now()
    real.sleep_until(t + 0.002)
    assert real.now() >= t + 0.002
