"""The platform twin: rest state, geometry against the controller's model, settling, energy, slack, mismatch."""

from __future__ import annotations

import math

import numpy as np
import pytest
from machines import held_twin, machine_text, make_machine, modified

from cdpr_printer.bus.clock import VirtualClock
from cdpr_printer.bus.master import DriveBus
from cdpr_printer.config.loader import parse_machine
from cdpr_printer.twin.body import OMEGA_H_TARGET, Twin, TwinParams, choose_substeps
from cdpr_printer.twin.coupling import TwinDrives
from cdpr_printer.twin.laser_tracker import LaserTracker
from cdpr_printer.twin.mismatch import Mismatch, perturb
from cdpr_printer.twin.stability import closed_loop_modes, needed_loss_factor

START = np.array([0.1, 0.0, -0.2, 0.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def machine():
    return make_machine("optim")


def rest_twin(machine, pose=START, **params):
    twin = Twin(machine, TwinParams(**params))
    t = twin.robot.inverse(np.asarray(pose)[None, :]).tension_n[0]
    twin.set_rest(pose, t)
    return twin, t


def test_at_rest_the_twin_tensions_equal_the_distribution_within_1mN(machine):
    pose = np.array([0.05, -0.03, -0.1, 0.02, -0.01, 0.03])
    twin, t = rest_twin(machine, pose)
    assert np.abs(twin.tension_n - t).max() < 1e-3
    twin.run_free(0.2, 2.5e-4)  # and it stays there: the state is an equilibrium
    assert np.abs(twin.tension_n - t).max() < 1e-3
    assert np.abs(twin.pose - pose).max() < 1e-9


def test_cable_lengths_and_directions_match_the_controller_model(machine):
    twin = Twin(machine)
    rng = np.random.default_rng(3)
    for _ in range(5):
        pose = np.concatenate([rng.uniform(-0.1, 0.1, 3), rng.uniform(-0.05, 0.05, 3)])
        inv = twin.robot.inverse(pose[None, :])
        twin.place(pose)
        twin.set_motors(inv.motor_angle_rad[0])
        U, length, free, r_e = twin.cable_state(twin.c, twin.R, twin.theta)
        w = twin.robot.wrench_matrix(pose[None, :])[0]
        assert np.allclose(U[:3], w[:3], atol=1e-12)
        assert np.allclose(length, inv.length_m[0], atol=1e-12)
        assert np.allclose(free, inv.free_length_m[0], atol=1e-10)
        assert np.allclose(r_e, inv.radius_m[0], atol=1e-15)


def test_a_released_platform_settles_where_the_forward_model_says(machine):
    target = np.array([-0.04, 0.06, -0.15, 0.01, 0.0, -0.02])
    twin, _ = rest_twin(machine, target, damping_model="stiffness", damping_ratio=0.3)
    theta = twin.theta.copy()
    twin.place(target + np.array([2e-3, -1e-3, 1.5e-3, 5e-3, -4e-3, 3e-3]))  # released off its rest pose
    twin.set_motors(theta)
    twin.run_free(1.5, 2.5e-4)
    fk, resid = twin.robot.forward(theta, guess=target + 1e-3)
    assert resid < 1e-9
    assert np.abs(twin.pose[:3] - fk[:3]).max() < 1e-6  # 1 µm
    assert np.abs(twin.pose[3:] - fk[3:]).max() < 1e-5
    assert np.linalg.norm(twin.v) < 1e-4


def test_energy_does_not_grow_in_free_vibration_without_damping(machine):
    twin, _ = rest_twin(machine)
    twin.damping = False
    e_rest = twin.energy_j()
    twin.place(START + np.array([1e-3, -0.5e-3, 0.7e-3, 2e-3, -1e-3, 3e-3]))
    e0 = twin.energy_j()
    h = 2.5e-4
    omega_h = twin.highest_rate_rad_s() * h
    energies = []
    for _ in range(8000):  # 2 s, about 30 periods of the slowest mode
        twin.step(twin.theta, twin.theta_dot, h)
        energies.append(twin.energy_j())
    e = (np.array(energies) - e0) / (e0 - e_rest)
    # leapfrog: the energy error is bounded by O((ω h)²) of the vibration energy and does not drift
    bound = omega_h**2
    print(f"ω_max h = {omega_h:.3f}, relative energy error max {np.abs(e).max():.2e} (bound {bound:.2e}), "
          f"last 0.1 s mean {e[-400:].mean():+.2e}")
    assert np.abs(e).max() < bound
    assert abs(e[-400:].mean()) < 0.2 * bound


def test_a_cable_let_out_goes_slack_with_zero_tension_and_is_counted(machine):
    twin, _ = rest_twin(machine)
    theta = twin.theta.copy()
    theta[6] -= 0.05  # 3 mm more free length than the cable needs: slack
    twin.step(theta, np.zeros(8), 2.5e-4)
    assert twin.tension_n[6] == 0.0
    assert twin.slack_events[6] == 1 and twin.slack_events.sum() == 1


def test_mismatch_is_seeded_and_moves_each_anchor_by_its_magnitude(machine):
    a = perturb(machine, Mismatch(seed=7, anchor_m=0.5e-3))
    b = perturb(machine, Mismatch(seed=7, anchor_m=0.5e-3))
    c = perturb(machine, Mismatch(seed=8, anchor_m=0.5e-3))
    d = np.linalg.norm(a.platform.anchors_m - machine.platform.anchors_m, axis=1)
    assert np.allclose(d, 0.5e-3)
    assert np.array_equal(a.platform.anchors_m, b.platform.anchors_m)
    assert not np.array_equal(a.platform.anchors_m, c.platform.anchors_m)
    pairs = zip(a.cables, machine.cables, strict=True)
    assert all(np.array_equal(x.pulley.position_m, y.pulley.position_m) for x, y in pairs)
    e = perturb(machine, Mismatch(seed=1, radius_m=0.1e-3, youngs_rel=0.05, mass_rel=0.02))
    assert np.allclose([abs(c.winch.disk_radius_m - 0.06) for c in e.cables], 0.1e-3)
    assert np.isclose(abs(e.material.youngs_modulus_pa / machine.material.youngs_modulus_pa - 1), 0.05)
    assert np.isclose(abs(e.platform.mass_kg / machine.platform.mass_kg - 1), 0.02)


def test_substeps_resolve_the_fastest_mode(machine):
    twin, _ = rest_twin(machine)
    j = machine.motor.rotor_inertia_kg_m2
    n = choose_substeps(twin, 0.004, j)
    assert twin.highest_rate_rad_s(j) * 0.004 / n <= OMEGA_H_TARGET
    assert n == 16


def test_drives_hold_the_platform_and_feel_its_tensions(machine):
    """The loop closed through the CiA-402 master: torque feedback / r_e is the twin's tension."""
    twin, t = rest_twin(machine)
    clock = VirtualClock()
    sim = TwinDrives(machine.bus, machine.motor, machine.servo, clock, twin)
    sim.hold_at(twin.theta)
    bus = DriveBus.open(machine.bus, clock, sim, motor=machine.motor)
    try:
        bus.start()
        res = bus.stream(np.tile(bus.feedback.position_rad, (50, 1)))
    finally:
        bus.close()
        sim.close()
    estimate = res.torque_nm[-1][sim.cable_axes] / twin.radius_m
    # the torque is reported in per mille of 6 N·m (0.1 N of tension); the hold target in encoder counts
    assert np.abs(estimate - twin.tension_n).max() < 0.06
    assert np.abs(twin.tension_n - t).max() < 0.05
    assert np.abs(twin.pose[:3] - START[:3]).max() < 1e-6


def test_laser_tracker_samples_at_200_hz_with_seeded_noise(machine):
    runs = []
    for _ in range(2):
        twin, _ = rest_twin(machine)
        tr = LaserTracker(machine.platform.anchors_m[0], noise_m=21e-6, seed=5, start_s=0.005)
        twin.observers.append(tr)
        twin.run_free(0.1, 2.5e-4)
        runs.append(tr.samples())
    t, p = runs[0]
    assert len(t) == 20 and np.allclose(np.diff(t), 0.005)
    assert np.array_equal(p, runs[1][1])
    true = START[:3] + machine.platform.anchors_m[0]
    assert 5e-6 < np.std(p - true) < 50e-6


# --- closed-loop stability (docs/twin.md, "Closed-loop stability") --------------------------------------------

PRINTING_POSE = np.array([0.005, 0.0, -0.17, 0.0, 0.0, 0.0])  # the nozzle on the first layer of a centred part


def machine_with(change, platform):
    """The test machine with `change(dict)` applied to its configuration."""
    return parse_machine(machine_text(modified(change)), "test.cfg", platform)


def stiffer_velocity_loop(d):
    """The servo change proposed in docs/twin.md: velocity loop kv 0.48 → 0.96 A/(rad/s), tv 1 → 0.5 ms."""
    d["servo"].update(kv=0.96, tv=0.5)


def tilt_kick_amplitudes(machine, duration_s: float, pose=PRINTING_POSE, kick_rad_s: float = 2e-3):
    """At rest at `pose`, drives holding (DirectDrives), a roll-rate kick: the roll angle's envelope (rad)
    over successive 0.5 s windows."""
    twin, drv, hold = held_twin(machine, pose)
    twin.w_b = twin.w_b + np.array([kick_rad_s, 0.0, 0.0])
    n = int(round(0.5 / drv.period_s))
    env = []
    for _ in range(int(round(duration_s / 0.5))):
        roll = []
        for _ in range(n):
            drv.cycle(hold)
            roll.append(twin.pose[3] - pose[3])
        env.append(np.abs(roll).max())
    return np.array(env), twin


def test_table_3_gains_feed_negative_damping_that_the_ropes_loss_factor_covers(machine):
    """The outside check (docs/twin.md, "Closed-loop stability"): Table 3's cascade puts negative damping
    into the platform modes below √(kp/tv) ≈ 29 Hz. With undamped cables every low mode of both platforms
    grows; with the old stiffness-proportional law (2 % at 16 Hz, ≈ 1.2 % at optim's 9.5 Hz roll) optim's
    roll still grows; with a rate-independent loss factor of 4 % (ζ = 2 % at every frequency, the check's
    independent model: optim −0.16 /s) both decay. The damping the servo needs lies between."""
    init_x = make_machine("init_x")
    for m in (machine, init_x):
        assert closed_loop_modes(m, PRINTING_POSE, params=TwinParams(damping_model="none")).growth_per_s > 0.3
    old_law = closed_loop_modes(machine, PRINTING_POSE, params=TwinParams(damping_model="stiffness"))
    assert old_law.growth_per_s > 0.1 and 9.0 < old_law.frequency_hz < 10.0
    loss = closed_loop_modes(machine, PRINTING_POSE, params=TwinParams(damping_model="loss_factor", loss_factor=0.04))
    assert loss.growth_per_s < -0.05 and loss.loss_factor == 0.04
    assert loss.locked_modes_hz[0] == pytest.approx(loss.frequency_hz, rel=0.05)
    # the check's needed ζ at optim's 9.2 Hz roll: 1.68–1.74 %, i.e. η 3.4–3.5 %
    eta = needed_loss_factor(machine, PRINTING_POSE)
    assert 0.025 < eta < 0.04
    at_need = closed_loop_modes(machine, PRINTING_POSE, params=TwinParams(damping_model="loss_factor", loss_factor=eta))
    assert abs(at_need.growth_per_s) < 0.02
    # a servo that is a pure proportional velocity loop adds damping instead: every mode decays
    no_integral = machine_with(lambda d: d["servo"].update(tv=1e6), "optim")
    rates = closed_loop_modes(no_integral, PRINTING_POSE, params=TwinParams(damping_model="none")).rates_per_s
    assert rates[rates.imag > 2 * math.pi].real.max() < -1.0  # (its slow real poles are the lost integral)


def test_the_loss_factor_damps_every_platform_mode_alike(machine):
    """Rate-independent damping: with the motors locked, each of the six platform modes (≈ 10–50 Hz) decays
    with ζ = η / 2 — read from the eigenvalues of the twin's own sub-step map, not from the branch formula —
    where the stiffness-proportional law gives ζ ∝ f (1.2 % at 9.5 Hz, 6 % at 48 Hz)."""
    def locked_zetas(params):
        twin, _ = rest_twin(machine, PRINTING_POSE, **params)
        r0, theta, h = twin.R.copy(), twin.theta.copy(), 2.5e-4
        x0 = twin.state_vector(r0)
        eps = np.full(len(x0), 1e-7)
        eps[12:] = 1e-4  # tensions and branch forces, N
        jac = np.empty((len(x0), len(x0)))
        for j in range(len(x0)):
            out = []
            for sgn in (1.0, -1.0):
                x = x0.copy()
                x[j] += sgn * eps[j]
                twin.set_state(x, r0, theta, np.zeros(twin.n))
                twin.step(theta, np.zeros(twin.n), h)
                out.append(twin.state_vector(r0))
            jac[:, j] = (out[0] - out[1]) / (2 * eps[j])
        s = np.log(np.linalg.eigvals(jac).astype(complex)) / h
        s = s[(s.imag > 2 * math.pi * 5) & (s.imag < 2 * math.pi * 80)]
        return np.sort(s.imag / (2 * math.pi)), (-s.real / np.abs(s))[np.argsort(s.imag)]

    f, zeta = locked_zetas({"damping_model": "loss_factor", "loss_factor": 0.04})
    assert len(f) == 6
    assert np.all(np.abs(zeta - 0.02) < 0.002), zeta
    f, zeta = locked_zetas({"damping_model": "stiffness"})
    assert zeta[0] < 0.014 and zeta[-1] > 0.04  # ζ ∝ f: 2 % at 16 Hz


def test_drive_dead_time_is_a_config_option_that_erodes_the_margin(machine):
    """Dead time in the velocity loop (first-order Padé in the twin's cascade): Table 3 keeps its margin at
    the AX5000's 0.1–0.25 ms and loses the low modes only beyond ≈ 1 ms; the proposal (kv 0.96, tv 0.5 ms)
    goes unstable at 0.5 ms, where Table 3 is still stable (the check: do not adopt it)."""
    dead = machine_with(lambda d: d.setdefault("twin", {}).update(drive_dead_time=0.25), "optim")
    assert dead.twin.drive_dead_time_s == pytest.approx(2.5e-4)
    base = closed_loop_modes(machine, PRINTING_POSE).growth_per_s
    slow = closed_loop_modes(dead, PRINTING_POSE).growth_per_s
    assert base < slow < 0.0  # less margin, still stable
    half_ms = TwinParams(drive_dead_time_s=5e-4, substeps=64)  # a multiple of the 32 velocity-loop samples
    assert closed_loop_modes(machine, PRINTING_POSE, params=half_ms).stable
    assert not closed_loop_modes(machine_with(stiffer_velocity_loop, "optim"), PRINTING_POSE, params=half_ms).stable


def test_the_linearised_loop_predicts_the_growth_of_a_kick(machine):
    modes = closed_loop_modes(machine, PRINTING_POSE)
    env, twin = tilt_kick_amplitudes(machine, 3.0)
    measured = math.log(env[-1] / env[2]) / (0.5 * (len(env) - 3))
    print(f"optim, Table 3: predicted growth {modes.growth_per_s:+.3f}/s, measured {measured:+.3f}/s")
    assert measured == pytest.approx(modes.growth_per_s, abs=0.05)
    assert twin.slack_events.sum() == 0


@pytest.mark.parametrize("platform", ["optim", "init_x"])
def test_a_small_kick_dies_away_at_a_printing_pose(platform):
    """Regression: held still at a printing pose, a 2 mrad/s roll kick decays on both platforms with Table 3's
    gains and the rope's loss factor (machine.cfg's defaults)."""
    m = make_machine(platform)
    modes = closed_loop_modes(m, PRINTING_POSE)
    env, twin = tilt_kick_amplitudes(m, 4.0)
    print(f"{platform}: growth {modes.growth_per_s:+.3f}/s at {modes.frequency_hz:.2f} Hz, "
          f"roll envelope {np.round(env * 1e6, 2)} µrad")
    assert modes.stable
    assert env[-1] < 0.75 * env[1] and twin.slack_events.sum() == 0  # optim: −0.14 /s over 3.5 s is 0.61


def test_simulate_reports_the_loss_factor_each_layer_needs_and_warns_below_it(machine, tmp_path):
    """`simulate` gives per layer the cables' loss factor the servo needs at the layer's pose (one secant
    through η = 0 and the configured η, shared by the layers in one 5 mm cell) and warns when the configured
    one is below it. optim (the test machine's roll at ≈ 9.7 Hz needs ≈ 3.5 %) with a 2 % rope: warned; the
    per-layer figure agrees with the refined `needed_loss_factor` at the same pose."""
    from cdpr_printer.twin.simulate import SimulateSpec, simulate_file
    from cdpr_printer.twin.simulate_report import format_report

    lines = ["M109 S210", "G28", "G90", "M83", "G1 Z5 F3000"]
    for z in (0.2, 0.4):
        lines += [";LAYER_CHANGE", f"G1 Z{z} F3000", "G1 X-5 Y-5 F6000"]
        lines += [f"G1 X{x} Y{y} E0.33 F1800" for x, y in ((5, -5), (5, 5), (-5, 5), (-5, -5))]
    path = tmp_path / "square.gcode"
    path.write_text("\n".join(lines) + "\n")
    weak = TwinParams(damping_model="loss_factor", loss_factor=0.02)
    run = simulate_file(machine, path, SimulateSpec(params=weak))
    rows = {r["layer"]: r for r in run.summary()["layers"]}
    one, two = rows["1"], rows["2"]
    assert one["loss_factor"] == 0.02 and 0.025 < one["needed_loss_factor"] < 0.045
    assert two["needed_loss_factor"] == one["needed_loss_factor"]  # 0.2 mm apart: the same cell, computed once
    report = format_report(run)
    assert "is below the" in report and "the servo needs" in report
    chk = run.pose_checks[run.layer_labels.index("1")]
    assert chk["closed_loop_growth_per_s"] > 0.0  # below the need, the loop is indeed unstable there
    # near the layer's pose (PRINTING_POSE is a first layer at the centre): the refined secant, three more steps
    refined = needed_loss_factor(machine, PRINTING_POSE)
    print(f"needed loss factor: layer 1 {one['needed_loss_factor']:.4f} (one secant), "
          f"refined at the printing pose {refined:.4f}")
    assert one["needed_loss_factor"] == pytest.approx(refined, abs=0.003)


def _layout_search():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "tools" / "layout_search.py"
    spec = importlib.util.spec_from_file_location("layout_search", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_layout_screens_polygon_test_agrees_with_a_linear_program():
    """tools/layout_search.py's vectorised feasibility (the 2-D polygon in the null space) against scipy's
    linprog on random 6 × 8 wrench matrices and wrenches, feasible and not."""
    from scipy.optimize import linprog

    ls = _layout_search()
    rng = np.random.default_rng(7)
    w = rng.normal(size=(300, 6, 8))
    t_true = rng.uniform(0.0, 120.0, size=(300, 8))  # some outside [10, 90]: those may be infeasible
    ext = -np.einsum("kij,kj->ki", w, t_true) + rng.normal(scale=5.0, size=(300, 6))
    ok, sv = ls.feasible_2d(w, ext, 10.0, 90.0)
    lp = np.array([linprog(np.zeros(8), A_eq=w[k], b_eq=-ext[k], bounds=[(10.0, 90.0)] * 8).status == 0
                   for k in range(len(w))])
    assert 20 < lp.sum() < 280  # both kinds present
    assert np.array_equal(ok, lp)
    assert np.allclose(sv, np.linalg.svd(w, compute_uv=False)[:, -1])
