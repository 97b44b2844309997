"""Collision-free joint motions between two configurations: lift-move-descend, else RRT-Connect.

`plan_motion` first tries the manipulation planner's usual shape: lift the tool straight up to a
safe height (the hand and the held object clearance_m above the highest obstacle), move over in
joint space, descend straight down to the goal (the descent is solved upwards from q_goal and
reversed, so it ends exactly at q_goal). The three run as one smooth, time-optimally timed pass
(a spline through the lift, the move over sampled every `move_sample_rad`, and the descent), or,
where its rounded corners collide, as three pieces that stop at the corners. Every candidate is
checked as it will run against what the path checker knows (the known scene and the obstacles
perception set on it); if both collide, a bounded RRT-Connect
in joint space (Kuffner and LaValle, 2000) searches from q_start to q_goal, and its path is
shortcut. A motion that is still in collision is never returned: NoPathFound carries the collision
report of the direct attempt.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from kpam_bt.errors import KpamBtError
from kpam_bt.motion.cartesian import CartesianConfig, CartesianPathError, plan_cartesian_line
from kpam_bt.motion.kinematics import TOOL_FRAME, panda_model
from kpam_bt.motion.path_check import Allowance, AttachedBody, PathChecker, PathCheckResult
from kpam_bt.motion.trajectory import (
    JointSpeedLimits,
    JointTrajectory,
    concatenate,
    trajectory_along_path,
    trajectory_through_waypoints,
)

class NoPathFound(KpamBtError):
    """Neither lift-move-descend nor the sampling planner found a collision-free motion."""

    def __init__(self, message: str, direct: PathCheckResult | None = None):
        self.direct = direct
        super().__init__(message)


@dataclass(frozen=True)
class PlannerConfig:
    clearance_m: float = 0.05  # moving over, the hand and held object stay this far above the highest obstacle
    speed_fraction: float = 1.0  # of the joint limits, the hand empty (the arm tracks within 0.01 rad)
    holding_speed_fraction: float = 1.0  # carrying an object (0.5 before: the same successes over 20 seeds a task at 1.0)
    move_sample_rad: float = 0.05  # lift-move-descend: the move over is sampled this finely (max over joints) for the spline
    rrt_step_rad: float = 0.25  # longest edge RRT-Connect adds (max over joints)
    rrt_max_iterations: int = 1500
    shortcut_attempts: int = 60
    cartesian: CartesianConfig = CartesianConfig()


@dataclass(frozen=True)
class MotionPlan:
    trajectory: JointTrajectory
    method: str  # 'direct', 'lift-move-descend' or 'rrt-connect'
    waypoints: np.ndarray  # (N, 7): the checked path is the polyline through these


@dataclass(frozen=True)
class _Checking:
    """The collision query every candidate path of one planning request is checked with."""

    checker: PathChecker
    finger_width_m: float | None
    allowances: Sequence[Allowance]
    attached: AttachedBody | None

    def check(self, path: np.ndarray) -> PathCheckResult:
        return self.checker.check(path, self.finger_width_m, self.allowances, self.attached)

    def free(self, path: np.ndarray) -> bool:
        return self.check(path).collision_free


def plan_motion(
    q_start: np.ndarray,
    q_goal: np.ndarray,
    checker: PathChecker,
    limits: JointSpeedLimits,
    rng: np.random.Generator,
    config: PlannerConfig = PlannerConfig(),
    finger_width_m: float | None = None,
    allowances: Sequence[Allowance] = (),
    attached: AttachedBody | None = None,
) -> MotionPlan:
    """A checked, timed motion from q_start to q_goal: direct if free, else lift-move-descend, else RRT-Connect."""
    checking = _Checking(checker, finger_width_m, allowances, attached)
    speed = config.speed_fraction if attached is None else config.holding_speed_fraction
    q_start, q_goal = np.asarray(q_start, float), np.asarray(q_goal, float)
    direct = np.stack([q_start, q_goal])
    direct_result = checking.check(direct)
    if direct_result.collision_free:
        return MotionPlan(trajectory_through_waypoints(direct, limits, speed), "direct", direct)
    plan = _lift_move_descend(q_start, q_goal, checking, limits, speed, config)
    if plan is not None:
        return plan
    limits_rad = panda_model().arm_limits
    path = rrt_connect(q_start, q_goal, checking.free, limits_rad.lower, limits_rad.upper, rng, config)
    if path is None:
        raise NoPathFound(
            f"no collision-free motion within {config.rrt_max_iterations} RRT-Connect iterations; direct: {direct_result.describe()}",
            direct_result,
        )
    path = shortcut(path, checking.free, rng, config.shortcut_attempts)
    return MotionPlan(trajectory_through_waypoints(path, limits, speed), "rrt-connect", path)


def _lift_move_descend(
    q_start: np.ndarray,
    q_goal: np.ndarray,
    checking: _Checking,
    limits: JointSpeedLimits,
    speed_fraction: float,
    config: PlannerConfig,
) -> MotionPlan | None:
    X_start, X_goal = panda_model().fk(q_start, TOOL_FRAME), panda_model().fk(q_goal, TOOL_FRAME)
    checker, width, attached = checking.checker, checking.finger_width_m, checking.attached
    reach_below_tool_m = X_start[2, 3] - checker.lowest_held_point_m(q_start, width, attached)
    z_top = checker.highest_obstacle_point_m(attached)
    z_safe = max(z_top + config.clearance_m + reach_below_tool_m, X_start[2, 3], X_goal[2, 3])
    X_start_up, X_goal_up = X_start.copy(), X_goal.copy()
    X_start_up[2, 3] = X_goal_up[2, 3] = z_safe
    try:
        lift = plan_cartesian_line(X_start, X_start_up, q_start, TOOL_FRAME, config.cartesian).q
        descent = plan_cartesian_line(X_goal, X_goal_up, q_goal, TOOL_FRAME, config.cartesian).q[::-1]
    except CartesianPathError:
        return None
    gap = float(np.max(np.abs(descent[0] - lift[-1])))
    over = np.linspace(lift[-1], descent[0], max(2, math.ceil(gap / config.move_sample_rad) + 1))
    for trajectory in (
        # One smooth pass, no stop at the top of the lift or of the descent; where its rounded corners
        # collide, the three pieces stopping at the corners.
        lambda: trajectory_along_path(np.vstack([lift, over[1:-1], descent]), limits, speed_fraction),
        lambda: concatenate(
            [
                trajectory_along_path(lift, limits, speed_fraction),
                trajectory_through_waypoints([lift[-1], descent[0]], limits, speed_fraction),
                trajectory_along_path(descent, limits, speed_fraction),
            ]
        ),
    ):
        timed = trajectory()
        executed_path = timed.path_samples(checker.config.max_step_rad)  # the splines as they will run
        if checking.free(executed_path):
            return MotionPlan(timed, "lift-move-descend", executed_path)
    return None


def _steer(q_from: np.ndarray, q_to: np.ndarray, step_rad: float) -> np.ndarray:
    gap = float(np.max(np.abs(q_to - q_from)))
    return q_to if gap <= step_rad else q_from + (q_to - q_from) * step_rad / gap


def rrt_connect(
    q_start: np.ndarray,
    q_goal: np.ndarray,
    segment_free: Callable[[np.ndarray], bool],
    q_lower: np.ndarray,
    q_upper: np.ndarray,
    rng: np.random.Generator,
    config: PlannerConfig = PlannerConfig(),
) -> np.ndarray | None:
    """RRT-Connect in joint space: (N, 7) from q_start to q_goal, or None within the iteration budget.

    segment_free(path) says whether the straight segments through the rows of path are free.
    Nearest neighbours use the max-norm over joints, the same norm the step is measured in.
    """
    start_tree: tuple[list, list] = ([q_start], [-1])  # (nodes, parent index of each node)
    trees = [start_tree, ([q_goal], [-1])]

    def extend(tree: tuple[list, list], q_target: np.ndarray) -> int | None:
        nodes, parents = tree
        nearest = int(np.argmin(np.max(np.abs(np.asarray(nodes) - q_target), axis=1)))
        q_new = _steer(nodes[nearest], q_target, config.rrt_step_rad)
        if not segment_free(np.stack([nodes[nearest], q_new])):
            return None
        nodes.append(q_new)
        parents.append(nearest)
        return len(nodes) - 1

    def branch(tree: tuple[list, list], index: int) -> list[np.ndarray]:
        nodes, parents = tree
        out = []
        while index >= 0:
            out.append(nodes[index])
            index = parents[index]
        return out

    for _ in range(config.rrt_max_iterations):
        grow, other = trees
        new = extend(grow, rng.uniform(q_lower, q_upper))
        if new is not None:
            q_new = grow[0][new]
            while True:  # connect: extend the other tree towards q_new until blocked or there
                reached = extend(other, q_new)
                if reached is None or np.array_equal(other[0][reached], q_new):
                    break
            if reached is not None:
                half_a, half_b = branch(grow, new), branch(other, reached)
                from_start = half_a[::-1] + half_b[1:] if grow is start_tree else half_b[::-1] + half_a[1:]
                return np.stack(from_start)
        trees = [other, grow]
    return None


def shortcut(
    path: np.ndarray, segment_free: Callable[[np.ndarray], bool], rng: np.random.Generator, attempts: int
) -> np.ndarray:
    """Random shortcutting: join two random waypoints directly where that segment is free."""
    path = np.asarray(path)
    for _ in range(attempts):
        if len(path) <= 2:
            break
        i, j = sorted(rng.choice(len(path), size=2, replace=False))
        if j - i >= 2 and segment_free(np.stack([path[i], path[j]])):
            path = np.concatenate([path[: i + 1], path[j:]])
    return path
