"""The twin's drives with their velocity loop sampled at the drive's rate and the current loop as a lag
(sim/cascade.py `sampled_loop`, twin/coupling.py `TwinCascade`, machine.cfg `twin.velocity_loop_period`,
`twin.current_loop_bandwidth`): the recursion by hand, the continuous limit, and a period long enough to
destabilise the loop, in the eigen analysis and in the time response alike."""

from __future__ import annotations

import math

import numpy as np
import pytest
from machines import machine_text, make_machine, modified

from cdpr_printer.config.loader import parse_machine
from cdpr_printer.errors import ConfigError
from cdpr_printer.sim.cascade import (
    N_INPUTS,
    CascadeInput,
    CascadeModel,
    CascadeState,
    MotorElectrical,
    sampled_loop,
)
from cdpr_printer.twin.body import Twin, TwinParams
from cdpr_printer.twin.coupling import DirectDrives
from cdpr_printer.twin.stability import closed_loop_modes

PRINTING_POSE = np.array([0.005, 0.0, -0.17, 0.0, 0.0, 0.0])  # as in test_twin.py


@pytest.fixture(scope="module")
def machine():
    return make_machine("optim")


def one_sample(machine, sample_s, electrical, bandwidth_rad_s):
    """The map of one whole sample of `sampled_loop` for one axis of Table 3's cascade."""
    c = CascadeModel(1, machine.motor, machine.servo, machine.bus.period_s, electrical)
    ad, bd, smp, smp_u = sampled_loop(c.a_cont, c.b_cont, c.c_icmd, c.d_icmd, sample_s, sample_s=sample_s,
                                      kt=c.kt, servo=machine.servo, electrical=electrical,
                                      current_bandwidth_rad_s=bandwidth_rad_s)
    return ad @ smp, ad @ smp_u + bd


@pytest.mark.parametrize("bandwidth_hz", [0.0, 1500.0])
def test_a_position_step_follows_the_hand_derived_discrete_pi_recursion(machine, bandwidth_hz):
    """A rotor too heavy to move (θ, ω stay 0) and a setpoint step δ: the velocity error is e = kp δ at every
    sample, so the forward-Euler PI gives i_h[k] = kv e + zv[k], zv[k+1] = zv[k] + T kv / tv · e, and a
    current loop of bandwidth ω_c follows each held demand as i[k+1] = a i[k] + (1 − a) i_h[k],
    a = exp(−ω_c T). Table 3's current PI on a winding with L / R = ti is that lag with ω_c = ki / L
    (the PI zero cancels the winding's pole: C·P = ki / (R ti s)), so both current models obey it."""
    electrical = MotorElectrical(extra_inertia_kg_m2=1e12)
    t_s, delta_rad = 125e-6, 1e-3
    sv = machine.servo
    wc = 2 * math.pi * bandwidth_hz if bandwidth_hz else sv.ki_v_per_a / electrical.inductance_h
    a_map, b_map = one_sample(machine, t_s, electrical, 2 * math.pi * bandwidth_hz)
    x = np.zeros(a_map.shape[0])
    x[CascadeState.SETPOINT] = delta_rad
    u = np.zeros(N_INPUTS)
    e = sv.kp_per_s * delta_rad
    zv = i = 0.0
    a = math.exp(-wc * t_s)
    for _ in range(40):
        x = a_map @ x + b_map @ u
        i_h = sv.kv_a_per_rad_s * e + zv
        zv += t_s * sv.kv_a_per_rad_s / sv.tv_s * e
        i = a * i + (1 - a) * i_h
        assert x[-1] == pytest.approx(i_h, rel=1e-9)  # the held demand
        assert x[CascadeState.VELOCITY_INTEGRAL] == pytest.approx(zv, rel=1e-9)
        assert x[CascadeState.CURRENT] == pytest.approx(i, rel=1e-6, abs=1e-12)
        assert abs(x[CascadeState.POSITION]) < 1e-12
    assert i > 3 * sv.kv_a_per_rad_s * e  # the integral has grown the demand well past its proportional part


def test_the_velocity_feedforward_and_current_offset_enter_the_held_demand(machine):
    """The CSP interpolator's inputs reach the sampled loop: a velocity feed-forward v adds kv v to the held
    demand and (T kv / tv) v to the integral per sample; a current offset adds itself, not to the integral."""
    a_map, b_map = one_sample(machine, 125e-6, MotorElectrical(extra_inertia_kg_m2=1e12), 0.0)
    sv = machine.servo
    u = np.zeros(N_INPUTS)
    u[CascadeInput.VELOCITY_FEEDFORWARD], u[CascadeInput.CURRENT_FEEDFORWARD] = 0.2, 0.5
    x = a_map @ np.zeros(a_map.shape[0]) + b_map @ u
    assert x[-1] == pytest.approx(sv.kv_a_per_rad_s * 0.2 + 0.5, rel=1e-9)
    assert x[CascadeState.VELOCITY_INTEGRAL] == pytest.approx(125e-6 * sv.kv_a_per_rad_s / sv.tv_s * 0.2, rel=1e-9)


def test_a_fast_sampled_loop_converges_to_the_continuous_cascade(machine):
    """closed_loop_modes with the velocity loop sampled 512 times per 4 ms period (7.8 µs) gives the
    continuous cascade's modes; at the AX5000's 125 µs the margin shrinks by about what a dead time of one
    sample does (half a sample from the hold, half from the forward-Euler integral, which dominates the PI
    at the 9.7 Hz roll: 1 / (ω tv) ≈ 16)."""
    cont = closed_loop_modes(machine, PRINTING_POSE, params=TwinParams(velocity_loop_period_s=0.0))
    fast = closed_loop_modes(machine, PRINTING_POSE, params=TwinParams(velocity_loop_period_s=4e-3 / 512))
    assert fast.growth_per_s == pytest.approx(cont.growth_per_s, abs=2e-3)
    for (f1, z1), (f2, z2) in zip(fast.modes(40), cont.modes(40), strict=True):
        assert f1 == pytest.approx(f2, abs=0.01) and z1 == pytest.approx(z2, abs=2e-4)
    ax = closed_loop_modes(machine, PRINTING_POSE, params=TwinParams(velocity_loop_period_s=125e-6))
    dead = closed_loop_modes(machine, PRINTING_POSE, params=TwinParams(velocity_loop_period_s=0.0,
                                                                       drive_dead_time_s=125e-6))
    print(f"optim growth: continuous {cont.growth_per_s:+.4f}/s, 7.8 µs {fast.growth_per_s:+.4f}, "
          f"125 µs {ax.growth_per_s:+.4f}, continuous + 125 µs dead time {dead.growth_per_s:+.4f}")
    assert cont.growth_per_s + 0.01 < ax.growth_per_s < 0.0
    assert ax.growth_per_s == pytest.approx(dead.growth_per_s, abs=0.004)


def test_a_long_velocity_loop_period_is_unstable_in_the_eigen_analysis_and_in_time(machine):
    """A 1 ms velocity loop (4 samples per bus period) destabilises the ≈ 66 Hz rotor–cable mode: the
    linearisation says it grows, and a tiny kick on the held platform grows in the twin's own time
    response at that rate (the envelope of the motors' speed over 20 ms windows)."""
    params = TwinParams(velocity_loop_period_s=1e-3)
    modes = closed_loop_modes(machine, PRINTING_POSE, params=params)
    assert not modes.stable and modes.growth_per_s > 10.0 and 40.0 < modes.frequency_hz < 100.0
    twin = Twin(machine, params)
    theta = twin.set_rest(PRINTING_POSE, twin.robot.inverse(PRINTING_POSE[None, :]).tension_n[0])
    drv = DirectDrives(machine, twin)
    drv.hold_at(theta)
    hold = drv.position_rad
    twin.w_b = twin.w_b + np.array([1e-5, 0.0, 0.0])
    window = 5  # periods: 20 ms
    env = []
    for _ in range(12):
        peak = 0.0
        for _ in range(window):
            drv.cycle(hold)
            peak = max(peak, float(np.abs(drv.model.state[:, CascadeState.VELOCITY]).max()))
        env.append(peak)
    env = np.array(env)
    assert drv.model.saturated_periods == 0 and twin.slack_events.sum() == 0  # still the linear regime
    measured = math.log(env[-1] / env[4]) / (window * drv.period_s * (len(env) - 5))
    print(f"1 ms velocity loop: predicted growth {modes.growth_per_s:+.2f}/s at {modes.frequency_hz:.1f} Hz, "
          f"measured {measured:+.2f}/s")
    assert measured == pytest.approx(modes.growth_per_s, rel=0.15)
    # the same kick with the AX5000's 125 µs loop dies away
    assert closed_loop_modes(machine, PRINTING_POSE, params=TwinParams(velocity_loop_period_s=125e-6)).stable


def test_the_loop_rates_are_twin_options_read_once_in_si(machine):
    def with_twin(**opts):
        return parse_machine(machine_text(modified(lambda d: d.setdefault("twin", {}).update(opts))), "test.cfg",
                             "optim")
    assert machine.twin.velocity_loop_period_s == pytest.approx(125e-6)  # the default: the AX5000's 8 kHz
    assert machine.twin.current_loop_bandwidth_hz == 0.0  # Table 3's current PI
    m = with_twin(velocity_loop_period=0.25, current_loop_bandwidth=2000)
    assert m.twin.velocity_loop_period_s == pytest.approx(2.5e-4) and m.twin.current_loop_bandwidth_hz == 2000.0
    assert TwinParams().resolved(m).velocity_loop_period_s == pytest.approx(2.5e-4)
    with pytest.raises(ConfigError, match=r"test\.cfg:\d+: twin\.velocity_loop_period: .*divides the bus period"):
        with_twin(velocity_loop_period=0.3)
    with pytest.raises(ConfigError, match=r"test\.cfg:\d+: twin\.current_loop_bandwidth"):
        with_twin(current_loop_bandwidth=-5)
