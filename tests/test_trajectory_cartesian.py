"""Straight-line Cartesian moves: planned by IK waypoint by waypoint, executed in pybullet, measured on the line."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kpam_bt.motion.cartesian import CartesianConfig, CartesianPathError, approach_pose, interpolate_line, plan_cartesian_line
from kpam_bt.motion.execution import ExecutionState, TrajectoryExecution
from kpam_bt.motion.kinematics import TOOL_FRAME, X_HT, panda_model
from kpam_bt.motion.trajectory import panda_speed_limits, trajectory_along_path
from kpam_bt.transforms import make_X
from kpam_bt.world.cell import Cell
from kpam_bt.world.sim_robot import SimRobot


def _distance_to_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    u = np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + u * (b - a))))


def test_interpolation_is_fine_and_ends_exactly():
    X_a = make_X(p=[0.4, 0.0, 0.3])
    X_b = make_X(Rotation.from_euler("z", 30, degrees=True).as_matrix(), [0.4, 0.1, 0.2])
    poses = interpolate_line(X_a, X_b)
    np.testing.assert_allclose(poses[0], X_a)
    np.testing.assert_allclose(poses[-1], X_b, atol=1e-12)
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert steps.max() <= 0.005 + 1e-12 and np.ptp(steps) < 1e-12  # uniform, at most 5 mm
    angles = [(Rotation.from_matrix(a[:3, :3]).inv() * Rotation.from_matrix(b[:3, :3])).magnitude() for a, b in zip(poses[:-1], poses[1:])]
    assert max(angles) <= np.radians(2.0) + 1e-9


def test_approach_pose_backs_off_along_the_axis():
    X = make_X(p=[0.5, 0.2, 0.3])
    np.testing.assert_allclose(approach_pose(X, np.array([0.0, 0.0, -2.0]), 0.1)[:3, 3], [0.5, 0.2, 0.4])


def test_a_straight_line_is_followed_in_the_simulator():
    with Cell.build() as cell:
        robot = cell.robot
        q_start = robot.q()
        X_start = panda_model().fk(q_start, TOOL_FRAME)
        R_turn = Rotation.from_euler("xz", [15, 25], degrees=True).as_matrix()
        X_goal = make_X(X_start[:3, :3] @ R_turn, X_start[:3, 3] + np.array([0.05, -0.18, -0.15]))
        path = plan_cartesian_line(X_start, X_goal, q_start)
        length_m = np.linalg.norm(X_goal[:3, 3] - X_start[:3, 3])
        assert len(path.q) == 1 + np.ceil(length_m / 0.005)  # 5 mm steps
        trajectory = trajectory_along_path(path.q, panda_speed_limits(), 0.5)
        execution = TrajectoryExecution(SimRobot(cell), trajectory)
        worst_m = 0.0
        while execution.advance(8).state is ExecutionState.RUNNING:
            p_WT = (robot.X_WHand() @ X_HT)[:3, 3]
            worst_m = max(worst_m, _distance_to_segment(p_WT, X_start[:3, 3], X_goal[:3, 3]))
        assert execution.status.state is ExecutionState.DONE, execution.status.reason
        X_end = robot.X_WHand() @ X_HT
        print(f"Cartesian line: worst distance from the line {1000 * worst_m:.2f} mm, duration {trajectory.duration_s:.2f} s")
        assert worst_m < 0.003
        assert np.linalg.norm(X_end[:3, 3] - X_goal[:3, 3]) < 0.002
        assert Rotation.from_matrix(X_end[:3, :3].T @ X_goal[:3, :3]).magnitude() < 0.005


def test_an_unreachable_line_is_refused_at_the_first_bad_waypoint():
    q_start = np.array([0.0523, -0.2563, 0.0174, -2.1855, 0.0063, 1.9268, 0.8546])
    X_start = panda_model().fk(q_start, TOOL_FRAME)
    X_goal = X_start.copy()
    X_goal[0, 3] += 1.0  # far out of reach
    with pytest.raises(CartesianPathError, match="waypoint") as refused:
        plan_cartesian_line(X_start, X_goal, q_start)
    assert 0 < refused.value.waypoint < 200


def test_a_fast_but_continuous_stretch_near_the_wrist_singularity_is_followed_in_halved_steps():
    # Joint 6 at 0.02 rad (the wrist nearly straight): 5 mm steps of this line make a joint move
    # more than the jump limit, halved steps do not; the tool stays on the line all along.
    panda = panda_model()
    q_start = np.array([0.4549, -0.1779, 0.4419, -2.6938, -0.3404, 0.02, 1.0966])
    X_start = panda.fk(q_start, TOOL_FRAME)
    X_goal = X_start.copy()
    X_goal[:3, 3] += [-0.0141, -0.0309, 0.0367]
    with pytest.raises(CartesianPathError, match="jumps"):
        plan_cartesian_line(X_start, X_goal, q_start, TOOL_FRAME, CartesianConfig(max_subdivisions=0))
    path = plan_cartesian_line(X_start, X_goal, q_start, TOOL_FRAME, CartesianConfig(max_subdivisions=2))
    assert len(path.q) > len(interpolate_line(X_start, X_goal))  # extra waypoints where steps were halved
    assert np.max(np.abs(np.diff(path.q, axis=0))) <= CartesianConfig().max_joint_jump_rad
    for q in path.q:
        assert _distance_to_segment(panda.fk(q, TOOL_FRAME)[:3, 3], X_start[:3, 3], X_goal[:3, 3]) < 1e-4
    assert np.allclose(panda.fk(path.q[-1], TOOL_FRAME), X_goal, atol=1e-4)
