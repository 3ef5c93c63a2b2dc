"""The cable robot as the planner sees it (`model.motion_limits.CableRobotLimits`): the pose cache, its
invalidation when the reference tension changes (SET_PRELOAD), the typed failure, and the check mode that
never rejects. On the small machine of tests/machines.py."""

from __future__ import annotations

import numpy as np
import pytest
from machines import machine_text, make_machine, modified

from cdpr_printer.config.loader import parse_machine
from cdpr_printer.errors import GCodeError
from cdpr_printer.launch import make_host
from cdpr_printer.model.motion_limits import CableRobotLimits
from cdpr_printer.model.robot import CableRobot
from cdpr_printer.motion.planner import InfeasibleMoveError, Planner
from cdpr_printer.motion.protocols import PathSamples
from cdpr_printer.motion.trajectory import SetpointBlock, tip_to_platform


def low_torque_machine(torque_max_nm: float = 3.5):
    """The test machine with weaker motors: 3.5 N·m holds the tensions near 30 N but not near 60 N."""
    return parse_machine(machine_text(modified(lambda d: d["motor"].update(torque_max=torque_max_nm))), "t.cfg")


def tip(x_mm: float, y_mm: float, z_mm: float, machine) -> np.ndarray:
    """Robot-frame tip pose (6,) at G-code mm."""
    return np.concatenate([machine.volume.origin_m + np.array([x_mm, y_mm, z_mm]) * 1e-3, np.zeros(3)])


def back_and_forth(planner: Planner, machine, times: int, z_mm: float = 10.0) -> None:
    """6 mm moves near the bed centre, where the tensions have room (margin ≈ 23 N against 5 N)."""
    planner.set_position(tip(0.0, 0.0, z_mm, machine), 0.0)
    for _ in range(times):
        planner.add_move(tip(8.0, 3.0, z_mm, machine), 0.0, 0.1)
        planner.add_move(tip(2.0, 3.0, z_mm, machine), 0.0, 0.1)
    planner.flush()


def planner_on(machine, model) -> Planner:
    return Planner.of(machine, model)


def test_poses_in_cells_passed_with_room_to_spare_are_not_checked_again():
    machine = make_machine()
    robot = CableRobot(machine)
    roomy = CableRobotLimits.of(robot)
    # 50 mm cells need 5 + 200·√3·0.05 + 50·√3·0.02 ≈ 24 N of margin: more than these poses have
    tight = CableRobotLimits(robot, machine.motor.speed_max_rad_s, machine.motion.winch_max_accel_rad_s2, cell_m=0.05)
    fast, exact = planner_on(machine, roomy), planner_on(machine, tight)
    back_and_forth(fast, machine, 200)
    back_and_forth(exact, machine, 200)
    # only the first batch (the look-ahead's moves and the start) is checked; 401 poses without the cache
    assert roomy.checked_poses <= machine.motion.lookahead_moves + 1 and tight.checked_poses >= 400
    # the cached Jacobians give the same speed caps, raised by at most the cell's rate factor
    assert fast.stats.print_time_s == pytest.approx(exact.stats.print_time_s, rel=0.05)


def test_an_infeasible_pose_is_rejected_after_other_cells_were_cached():
    machine = make_machine()
    robot = CableRobot(machine)
    x_bad = 450.0  # mm: no tension distribution within the margin there (cable 5's side of the frame)
    assert robot.evaluate(tip_to_platform(tip(x_bad, 0.0, 150.0, machine)[None, :],
                                          machine.platform.tool_offset_m)).kind[0] == "tension"
    model = CableRobotLimits.of(robot)
    planner = planner_on(machine, model)
    back_and_forth(planner, machine, 20, z_mm=150.0)
    planner.add_move(tip(x_bad, 0.0, 150.0, machine), 0.0, 0.1, line_no=77)
    with pytest.raises(InfeasibleMoveError) as err:
        planner.flush()
    assert err.value.line_no == 77 and err.value.failure.limit == "tension"
    assert "is not feasible" in str(err.value)


def test_a_higher_preload_is_seen_by_the_next_plan_of_the_same_moves():
    # SET_PRELOAD changes CableRobot.t_ref_n in place. At 30 N the torques stay below 3.5 N·m and the cells
    # are cached with room to spare; at 60 N the same poses need more than 3.5 N·m.
    machine = low_torque_machine()
    robot = CableRobot(machine)
    planner = planner_on(machine, CableRobotLimits.of(robot))
    back_and_forth(planner, machine, 10, z_mm=0.0)
    robot.t_ref_n = 60.0
    with pytest.raises(InfeasibleMoveError) as err:
        back_and_forth(planner, machine, 10, z_mm=0.0)
    failure = err.value.failure
    assert failure.limit == "torque" and failure.unit == "N·m" and failure.joint >= 0
    assert f"cable {failure.joint + 1}" in str(err.value)
    # the amount is the torque over the limit at that pose, from the whole inverse model
    pose = tip_to_platform(tip(0.0, 0.0, 0.0, machine)[None, :], machine.platform.tool_offset_m)
    inv = robot.inverse(pose)
    over = (inv.tension_n * inv.radius_m).max() - 3.5
    assert over > 0.1 and failure.amount == pytest.approx(over, rel=0.2)


def test_set_preload_on_the_host_reaches_the_planner_s_check(tmp_path):
    host = make_host(low_torque_machine(), tmp_path)
    host.start()
    try:
        moves = ["G1 X8 Y3 F6000", "G1 X2 Y3", "G1 X8 Y3", "G1 X2 Y3", "M400"]
        for i, text in enumerate(["G28", "G1 Z0 F3000", *moves]):
            host.run_line(text, i + 1)
        # 60 N needs 3.9 N·m here: SET_PRELOAD itself refuses it before anything streams
        with pytest.raises(GCodeError, match="LEVEL=60 N is not feasible at the present pose"):
            host.run_line("SET_PRELOAD LEVEL=60", 20)
        # 45 N needs 2.85 N·m here, but 3.59 N·m at X140 Y140 (2.46 N·m at the default 30 N): the planner's check
        host.run_line("SET_PRELOAD LEVEL=45", 21)
        with pytest.raises(InfeasibleMoveError) as err:
            host.run_line("G1 X140 Y140 F6000", 30)
            host.run_line("M400", 31)
        assert err.value.line_no == 30 and err.value.failure.limit == "torque"
    finally:
        host.close()


def test_the_failure_names_the_limit_the_cable_and_how_far():
    machine = low_torque_machine()
    robot = CableRobot(machine)
    robot.t_ref_n = 60.0
    pose = tip_to_platform(tip(0.0, 0.0, 0.0, machine)[None, :], machine.platform.tool_offset_m)
    limits = CableRobotLimits.of(robot).limit_moves(PathSamples(pose, np.zeros((1, 6)), np.zeros(1, int), 1))
    inv = robot.inverse(pose)
    torque = inv.tension_n[0] * inv.radius_m[0]
    f = limits.failure
    assert f is not None and (f.sample, f.move, f.limit) == (0, 0, "torque")
    assert f.joint == int(np.argmax(torque)) and f.joint_name == f"cable {f.joint + 1}"
    assert f.amount == pytest.approx(torque.max() - 3.5, rel=1e-6)


def test_the_check_mode_plans_through_infeasible_poses_within_the_winch_speed():
    # 10 rpm motors: about 70 mm/s of cable on a 65 mm winding, less than the 150 mm/s Cartesian limit
    machine = parse_machine(machine_text(modified(lambda d: d["motor"].update(speed_max=10))), "t.cfg")
    robot = CableRobot(machine)
    blocks: list[SetpointBlock] = []
    planner = Planner(machine.motion, machine.extruder, machine.platform, machine.volume,
                      CableRobotLimits.of(robot, reject_infeasible=False), sink=blocks.append)
    planner.set_position(tip(0.0, 0.0, 150.0, machine), 0.0)
    planner.add_move(tip(450.0, 0.0, 150.0, machine), 0.0, 10.0)  # through the infeasible region, F600000
    planner.flush()
    b = SetpointBlock.concatenate(blocks)
    speed = np.abs(robot.winch_rates(b.poses, b.velocities)).max()
    assert speed <= machine.motor.speed_max_rad_s * (1 + 1e-6)
    assert speed >= 0.9 * machine.motor.speed_max_rad_s  # the winches, not the Cartesian limits, slowed it
