"""Trajectory execution in the pybullet cell: tracking, pre-emption, contact detection, speed."""

from __future__ import annotations

import time

import numpy as np
import pybullet as p
import pytest

from kpam_bt.motion.execution import ExecutionState, TrajectoryExecution
from kpam_bt.motion.trajectory import panda_speed_limits, trajectory_through_waypoints
from kpam_bt.world.cell import Cell
from kpam_bt.world.robot import HOME_Q

LIMITS = panda_speed_limits()
Q_HOME = np.array(HOME_Q)
Q_AWAY = Q_HOME + np.array([0.7, 0.35, -0.3, 0.45, 0.4, -0.35, 0.8])
TICK_STEPS = 24  # 0.1 s of simulation per tick at 240 Hz


@pytest.fixture
def cell():
    with Cell.build() as built:
        yield built


def _run(execution: TrajectoryExecution, max_ticks: int = 400):
    for tick in range(max_ticks):
        status = execution.advance(TICK_STEPS)
        if status.state is not ExecutionState.RUNNING:
            return status, tick + 1
    raise AssertionError("execution never finished")


def test_trajectory_is_tracked_to_the_goal(cell):
    trajectory = trajectory_through_waypoints([Q_HOME, Q_AWAY, Q_HOME + 0.2], LIMITS, 0.6)
    cell.robot.set_q(Q_AWAY)
    X_goal = cell.robot.X_WT()
    cell.robot.set_q(Q_HOME + 0.2)
    X_end = cell.robot.X_WT()
    cell.robot.set_q(Q_HOME)
    execution = TrajectoryExecution(cell.robot, trajectory, body_names=cell.bodies)
    worst = 0.0
    passed_goal = np.inf
    for _ in range(400):
        status = execution.advance(TICK_STEPS)
        worst = max(worst, status.tracking_error_rad)
        passed_goal = min(passed_goal, np.linalg.norm(cell.robot.X_WT()[:3, 3] - X_goal[:3, 3]))
        if status.state is not ExecutionState.RUNNING:
            break
    assert status.state is ExecutionState.DONE, status.reason
    assert status.sim_time_s <= trajectory.duration_s + 0.5
    assert np.max(np.abs(cell.robot.q() - (Q_HOME + 0.2))) < 2e-3  # rad
    assert np.linalg.norm(cell.robot.X_WT()[:3, 3] - X_end[:3, 3]) < 2e-3  # m
    assert worst < 0.02  # rad, all along the way
    assert passed_goal < 0.01  # the middle waypoint was visited (a stop there)


def test_advance_is_bounded_and_reports_speed(cell):
    trajectory = trajectory_through_waypoints([Q_HOME, Q_AWAY], LIMITS, 0.5)
    execution = TrajectoryExecution(cell.robot, trajectory)
    start = time.perf_counter()
    status = execution.advance(TICK_STEPS)
    assert status.state is ExecutionState.RUNNING
    assert status.sim_time_s == pytest.approx(TICK_STEPS * cell.time_step_s)
    status, ticks = _run(execution)
    steps_per_s = ticks * TICK_STEPS / (time.perf_counter() - start)
    print(f"execution: {steps_per_s:.0f} sim steps per second")
    assert status.state is ExecutionState.DONE
    assert steps_per_s > 1000


def test_a_trajectory_that_does_not_start_at_the_arm_is_refused(cell):
    trajectory = trajectory_through_waypoints([Q_AWAY, Q_HOME], LIMITS)
    execution = TrajectoryExecution(cell.robot, trajectory)
    assert execution.status.state is ExecutionState.FAILED and "starts" in execution.status.reason
    assert execution.advance(TICK_STEPS) == execution.status
    np.testing.assert_allclose(cell.robot.q(), Q_HOME, atol=1e-9)  # nothing moved


def test_stop_halts_the_arm_where_it_is(cell):
    trajectory = trajectory_through_waypoints([Q_HOME, Q_AWAY], LIMITS, 0.5)
    execution = TrajectoryExecution(cell.robot, trajectory)
    while execution.status.sim_time_s < 0.5 * trajectory.duration_s:
        execution.advance(TICK_STEPS)
    q_at_stop = cell.robot.q()
    status = execution.stop()
    assert status.state is ExecutionState.STOPPED
    assert execution.advance(TICK_STEPS).state is ExecutionState.STOPPED  # no more steps taken
    cell.step(240)  # one more second of simulation with the motors holding
    drift = np.max(np.abs(cell.robot.q() - q_at_stop))
    assert drift < 0.05  # it braked from full speed near where it was ...
    assert np.max(np.abs(cell.robot.q() - Q_AWAY)) > 0.2  # ... and did not go on to the goal
    q_held = cell.robot.q()
    cell.step(120)
    assert np.max(np.abs(cell.robot.q() - q_held)) < 1e-3  # and holds still


def test_unexpected_contact_fails_and_names_the_body(cell):
    cell.robot.set_q(Q_AWAY)
    p_away = cell.robot.X_WT()[:3, 3]
    cell.robot.set_q(Q_HOME)
    p_home = cell.robot.X_WT()[:3, 3]
    middle = 0.5 * (p_home + p_away)
    shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.04, 0.04, 0.04], physicsClientId=cell.client)
    cell.bodies["obstacle"] = p.createMultiBody(0.0, shape, basePosition=middle.tolist(), physicsClientId=cell.client)
    trajectory = trajectory_through_waypoints([Q_HOME, Q_AWAY], LIMITS, 0.5)
    status, _ = _run(TrajectoryExecution(cell.robot, trajectory, body_names=cell.bodies))
    assert status.state is ExecutionState.FAILED
    assert status.reason == "unexpected contact"
    assert {c.body for c in status.contacts} == {"obstacle"}
    assert status.sim_time_s < trajectory.duration_s
    # The same motion with the obstacle allowed runs into it, pushes and is stopped by tracking error instead.
    cell.robot.set_q(Q_HOME)
    allowed = TrajectoryExecution(cell.robot, trajectory, allowed_contact_bodies=(cell.bodies["obstacle"],))
    status, _ = _run(allowed)
    assert status.state is ExecutionState.FAILED and status.reason.startswith("tracking error")
