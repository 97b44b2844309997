"""Trajectory execution through the robot interface: tracking, pre-emption, and collisions
decided from the external-torque estimate alone (no contact query), outside expected contact."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pybullet as p
import pytest

from kpam_bt.manipulation.motion import ExecutionMotion, MotionState
from kpam_bt.motion.cartesian import plan_cartesian_line
from kpam_bt.motion.collision_detector import CollisionConfig
from kpam_bt.motion.execution import ExecutionConfig, ExecutionState, TrajectoryExecution
from kpam_bt.motion.kinematics import TOOL_FRAME, panda_model
from kpam_bt.motion.trajectory import panda_speed_limits, trajectory_along_path, trajectory_through_waypoints
from kpam_bt.skills.codes import ErrorCode
from kpam_bt.world.cell import Cell
from kpam_bt.world.robot import HOME_Q
from kpam_bt.world.sim_robot import SimRobot

LIMITS = panda_speed_limits()
Q_HOME = np.array(HOME_Q)
Q_AWAY = Q_HOME + np.array([0.7, 0.35, -0.3, 0.45, 0.4, -0.35, 0.8])
TICK_STEPS = 24  # 0.1 s of simulation per tick at 240 Hz
CONTACT_EXECUTION = ExecutionConfig(goal_tolerance_rad=0.01, goal_velocity_tolerance_rad_s=0.05)


@pytest.fixture
def cell():
    with Cell.build() as built:
        yield built


@pytest.fixture
def robot(cell):
    return SimRobot(cell)


def _run(execution: TrajectoryExecution, max_ticks: int = 400):
    for tick in range(max_ticks):
        status = execution.advance(TICK_STEPS)
        if status.state is not ExecutionState.RUNNING:
            return status, tick + 1
    raise AssertionError("execution never finished")


def _box(cell: Cell, centre_W: np.ndarray, half_extent_m: float = 0.04) -> int:
    shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[half_extent_m] * 3, physicsClientId=cell.client)
    return p.createMultiBody(0.0, shape, basePosition=list(centre_W), physicsClientId=cell.client)


def _tool_W(robot: SimRobot) -> np.ndarray:
    return panda_model().fk(robot.joint_positions(), TOOL_FRAME)[:3, 3]


def test_trajectory_is_tracked_to_the_goal_with_no_external_torque(cell, robot):
    trajectory = trajectory_through_waypoints([Q_HOME, Q_AWAY, Q_HOME + 0.2], LIMITS, 0.6)
    p_goal = panda_model().fk(Q_AWAY, TOOL_FRAME)[:3, 3]
    p_end = panda_model().fk(Q_HOME + 0.2, TOOL_FRAME)[:3, 3]
    execution = TrajectoryExecution(robot, trajectory)
    worst, passed_goal = 0.0, np.inf
    for _ in range(400):
        status = execution.advance(TICK_STEPS)
        worst = max(worst, status.tracking_error_rad)
        passed_goal = min(passed_goal, np.linalg.norm(_tool_W(robot) - p_goal))
        if status.state is not ExecutionState.RUNNING:
            break
    assert status.state is ExecutionState.DONE, status.reason
    assert status.sim_time_s <= trajectory.duration_s + 0.5
    assert np.max(np.abs(robot.joint_positions() - (Q_HOME + 0.2))) < 2e-3  # rad
    assert np.linalg.norm(cell.robot.X_WT()[:3, 3] - p_end) < 2e-3  # m, measured in the simulator
    assert worst < 0.02  # rad, all along the way
    assert passed_goal < 0.01  # the middle waypoint was visited (a stop there)
    assert status.collision is None and status.peak_torque_ratio < 1e-3  # nothing touched, nothing sensed


def test_advance_is_bounded(robot):
    # How fast it steps is `kpam-bt bench trial`'s to measure (physics, estimator, detector), not a unit test's.
    trajectory = trajectory_through_waypoints([Q_HOME, Q_AWAY], LIMITS, 0.5)
    execution = TrajectoryExecution(robot, trajectory)
    status = execution.advance(TICK_STEPS)
    assert status.state is ExecutionState.RUNNING
    assert status.sim_time_s == pytest.approx(TICK_STEPS * robot.control_period_s)
    status, _ = _run(execution)
    assert status.state is ExecutionState.DONE


def test_a_trajectory_that_does_not_start_at_the_arm_is_refused(robot):
    trajectory = trajectory_through_waypoints([Q_AWAY, Q_HOME], LIMITS)
    execution = TrajectoryExecution(robot, trajectory)
    assert execution.status.state is ExecutionState.FAILED and "starts" in execution.status.reason
    assert execution.advance(TICK_STEPS) == execution.status
    np.testing.assert_allclose(robot.joint_positions(), Q_HOME, atol=1e-9)  # nothing moved


def test_stop_halts_the_arm_where_it_is(robot):
    trajectory = trajectory_through_waypoints([Q_HOME, Q_AWAY], LIMITS, 0.5)
    execution = TrajectoryExecution(robot, trajectory)
    while execution.status.sim_time_s < 0.5 * trajectory.duration_s:
        execution.advance(TICK_STEPS)
    q_at_stop = robot.joint_positions()
    status = execution.stop()
    assert status.state is ExecutionState.STOPPED
    assert execution.advance(TICK_STEPS).state is ExecutionState.STOPPED  # no more steps taken
    for _ in range(240):  # one more second with the controller holding
        robot.step()
    assert np.max(np.abs(robot.joint_positions() - q_at_stop)) < 0.05  # it braked from full speed near where it was ...
    assert np.max(np.abs(robot.joint_positions() - Q_AWAY)) > 0.2  # ... and did not go on to the goal
    q_held = robot.joint_positions()
    for _ in range(120):
        robot.step()
    assert np.max(np.abs(robot.joint_positions() - q_held)) < 1e-3  # and holds still


def test_a_box_in_the_path_is_a_collision_found_from_the_external_torque(cell, robot):
    p_away = panda_model().fk(Q_AWAY, TOOL_FRAME)[:3, 3]
    p_home = panda_model().fk(Q_HOME, TOOL_FRAME)[:3, 3]
    box = _box(cell, 0.5 * (p_home + p_away))
    trajectory = trajectory_through_waypoints([Q_HOME, Q_AWAY], LIMITS, 0.5)
    motion = ExecutionMotion(TrajectoryExecution(robot, trajectory))
    while not motion.advance(TICK_STEPS).finished:
        pass
    status = motion.execution.status
    assert status.state is ExecutionState.FAILED and status.collision is not None
    collision = status.collision
    assert abs(collision.torque_Nm) > collision.threshold_Nm == CollisionConfig().thresholds_Nm[collision.joint - 1]
    assert status.peak_torque_ratio > 1.0
    assert status.sim_time_s < 0.75 * trajectory.duration_s  # stopped at the box, not pushed through
    # The motion maps to COLLISION, naming the joint and the torque.
    assert motion.advance(TICK_STEPS).code is ErrorCode.COLLISION
    assert motion.advance(TICK_STEPS).reason == collision.describe()
    assert collision.describe().startswith(f"external torque {abs(collision.torque_Nm):.1f} N m on joint {collision.joint}")
    # Measured in the simulator: the arm stopped against the box and stays there, not beyond it.
    q_stopped = robot.joint_positions()
    for _ in range(120):
        robot.step()
    assert np.max(np.abs(robot.joint_positions() - q_stopped)) < 0.02
    assert p.getClosestPoints(cell.robot.body, box, 0.01, physicsClientId=cell.client)


def _press_down_line(robot: SimRobot, depth_m: float) -> tuple:
    """A line of the tool 12 cm down onto a box whose top is depth_m above where the line ends."""
    q = robot.joint_positions()
    X_start = panda_model().fk(q, TOOL_FRAME)
    X_goal = X_start.copy()
    X_goal[2, 3] -= 0.12
    trajectory = trajectory_along_path(plan_cartesian_line(X_start, X_goal, q, TOOL_FRAME).q, LIMITS, 0.25)
    top_W = X_goal[:3, 3] + np.array([0.0, 0.0, depth_m])
    return trajectory, top_W


def test_contact_inside_the_expected_window_does_not_fail_and_outside_it_does(cell, robot):
    trajectory, top_W = _press_down_line(robot, 0.004)  # the fingertips end 4 mm into the box
    box = _box(cell, top_W - np.array([0.0, 0.0, 0.04 + 0.012]))  # the pads' tips are 12 mm below the tool point
    status, _ = _run(TrajectoryExecution(robot, trajectory, CONTACT_EXECUTION, expected_contact=(0.5, 1.0)))
    assert status.state is ExecutionState.DONE, status.reason
    assert status.peak_contact_ratio > 1.0  # it pressed harder than a collision outside the window
    assert p.getClosestPoints(cell.robot.body, box, 0.002, physicsClientId=cell.client)  # the hand is on the box
    # The same line with no contact expected fails on the external torque.
    cell.robot.set_q(Q_HOME)
    status, _ = _run(TrajectoryExecution(robot, trajectory, CONTACT_EXECUTION))
    assert status.state is ExecutionState.FAILED and status.collision is not None, status.reason


def test_a_line_held_short_by_a_contact_has_arrived_where_the_stall_tolerance_allows(cell, robot):
    trajectory, top_W = _press_down_line(robot, 0.015)  # the box stops the fingertips 15 mm before the line's end
    _box(cell, top_W - np.array([0.0, 0.0, 0.06 + 0.012]), half_extent_m=0.06)  # wider than the open fingers
    strict, _ = _run(TrajectoryExecution(robot, trajectory, CONTACT_EXECUTION, expected_contact=(0.5, 1.0)))
    assert strict.state is ExecutionState.FAILED and "did not settle" in strict.reason, strict.reason
    assert CONTACT_EXECUTION.goal_tolerance_rad < strict.tracking_error_rad < 0.04
    cell.robot.set_q(Q_HOME)
    robot = SimRobot(cell)  # its torque estimate starts afresh, not from the pressing above
    stalling = replace(CONTACT_EXECUTION, stall_tolerance_rad=0.04)
    held, _ = _run(TrajectoryExecution(robot, trajectory, stalling, expected_contact=(0.5, 1.0)))
    assert held.state is ExecutionState.DONE and "short of the goal" in held.reason, held.reason
    # It arrived once at rest for the dwell, long before the settle timeout.
    assert held.sim_time_s < trajectory.duration_s + stalling.stall_dwell_s + 0.3 < strict.sim_time_s
