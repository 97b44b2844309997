"""The planner gets round an obstacle the direct path hits, and the planned motion runs clean in the simulator."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from kpam_bt.motion.execution import ExecutionState, ExecutionStatus, TrajectoryExecution
from kpam_bt.motion.path_check import PathChecker
from kpam_bt.motion.planner import NoPathFound, PlannerConfig, plan_motion, rrt_connect, shortcut
from kpam_bt.motion.trajectory import JointTrajectory, panda_speed_limits, trajectory_through_waypoints
from kpam_bt.transforms import make_X, transform_points
from kpam_bt.world.cell import Cell
from kpam_bt.world.sim_robot import SimRobot

Q_LOW = np.array([0.0523, -0.2563, 0.0174, -2.1855, 0.0063, 1.9268, 0.8546])  # tool 0.39 m above the table
Q_LOW_SWUNG = Q_LOW + np.array([-1.6, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
LIMITS = panda_speed_limits()
PILLAR_CENTER_W, PILLAR_HALF_EXTENTS_M = (0.32, -0.32, 0.25), (0.05, 0.05, 0.25)


@pytest.fixture
def cell():
    """The cell with a 50 cm pillar between Q_LOW and Q_LOW_SWUNG."""
    with Cell.build() as built:
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=PILLAR_HALF_EXTENTS_M, physicsClientId=built.client)
        built.bodies["pillar"] = p.createMultiBody(0.0, shape, basePosition=PILLAR_CENTER_W, physicsClientId=built.client)
        built.robot.set_q(Q_LOW)
        yield built


def _checker(cell: Cell) -> PathChecker:
    """The robot's checker, told of the pillar as perception would: a convex obstacle where it stands."""
    checker = PathChecker(SimRobot(cell))
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    checker.set_obstacle("pillar", transform_points(make_X(p=PILLAR_CENTER_W), signs * PILLAR_HALF_EXTENTS_M))
    return checker


def _execute(cell: Cell, trajectory: JointTrajectory) -> ExecutionStatus:
    execution = TrajectoryExecution(SimRobot(cell), trajectory)
    while execution.advance(24).state is ExecutionState.RUNNING:
        pass
    return execution.status


def test_rrt_connect_finds_a_checked_path_around_the_pillar_that_runs_clean(cell):
    with _checker(cell) as checker:
        assert not checker.check([Q_LOW, Q_LOW_SWUNG]).collision_free

        def free(path: np.ndarray) -> bool:
            return checker.check(path).collision_free

        rng = np.random.default_rng(0)
        path = rrt_connect(Q_LOW, Q_LOW_SWUNG, free, cell.robot.q_lower, cell.robot.q_upper, rng)
        assert path is not None
        np.testing.assert_array_equal(path[[0, -1]], [Q_LOW, Q_LOW_SWUNG])
        short = shortcut(path, free, rng, 60)
        assert len(short) <= len(path)
        assert checker.check(short).collision_free
    # In the simulator the direct motion hits the pillar, the planned one does not.
    direct = _execute(cell, trajectory_through_waypoints([Q_LOW, Q_LOW_SWUNG], LIMITS, 0.6))
    assert direct.state is ExecutionState.FAILED and direct.collision is not None, direct.reason
    cell.robot.set_q(Q_LOW)
    status = _execute(cell, trajectory_through_waypoints(short, LIMITS, 0.6))
    assert status.state is ExecutionState.DONE, status.reason


def test_plan_motion_goes_over_the_pillar(cell):
    with _checker(cell) as checker:
        plan = plan_motion(Q_LOW, Q_LOW_SWUNG, checker, LIMITS, np.random.default_rng(1))
    assert plan.method == "lift-move-descend"
    np.testing.assert_allclose(plan.trajectory.q_end, Q_LOW_SWUNG, atol=1e-9)
    status = _execute(cell, plan.trajectory)
    assert status.state is ExecutionState.DONE, status.reason
    np.testing.assert_allclose(cell.robot.q(), Q_LOW_SWUNG, atol=2e-3)


def test_an_impossible_goal_raises_with_the_collision_report(cell):
    q_inside = Q_LOW.copy()
    q_inside[1] += 0.9  # the hand pushed down through the table
    with _checker(cell) as checker:
        with pytest.raises(NoPathFound, match="table") as failure:
            plan_motion(Q_LOW, q_inside, checker, LIMITS, np.random.default_rng(2), PlannerConfig(rrt_max_iterations=30))
    assert not failure.value.direct.collision_free
