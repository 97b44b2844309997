"""Straight-line Cartesian moves of a tool frame, solved into joint paths by IK waypoint by waypoint.

The line of a frame T (the tool frame by default) from X_WT_start to X_WT_goal interpolates the translation linearly and the rotation by
slerp, with one pose every max_translation_step_m / max_rotation_step_rad (whichever needs more).
Each pose is solved by IK seeded with the previous solution (and, where that only finds a far
branch, with q7 shifted a little); a failed solve, or any joint moving more than
max_joint_jump_rad between neighbours (the solver jumped to another branch, so the tool would
leave the line between the waypoints), rejects the line. Near a singularity the joints move fast
but continuously along a line: there a step whose joints move too far is halved (up to
max_subdivisions times), and the line passes when the halves' moves shrink under the limit; a
jump to another branch does not shrink, and still rejects it. `trajectory_along_path` then
times the joint path without stopping at its points.

This is the paper's approach to the place pose: T_approach -> T_action, a straight line along the
task's approach axis (`approach_pose`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from kpam_bt.errors import KpamBtError
from kpam_bt.motion.ik import IkConfig, solve_ik
from kpam_bt.motion.kinematics import TOOL_FRAME
from kpam_bt.transforms import make_X


class CartesianPathError(KpamBtError):
    """A straight line could not be followed: IK failed or jumped at one of its waypoints."""

    def __init__(self, waypoint: int, count: int, reason: str):
        self.waypoint = waypoint
        self.reason = reason
        super().__init__(f"straight-line move: waypoint {waypoint} of {count}: {reason}")


@dataclass(frozen=True)
class CartesianConfig:
    max_translation_step_m: float = 0.005
    max_rotation_step_rad: float = math.radians(2.0)
    max_joint_jump_rad: float = 0.15  # between neighbouring waypoints, any joint
    max_subdivisions: int = 2  # a step jumping further is halved this many times at most (steps down to 1/4)
    q7_shifts_rad: tuple[float, ...] = (0.03, -0.03, 0.08, -0.08)  # tried when the seed's q7 leaves only a far branch
    ik: IkConfig = IkConfig()


@dataclass(frozen=True)
class CartesianPath:
    X_WT: np.ndarray  # (N, 4, 4) tool poses along the line
    q: np.ndarray  # (N, 7) their IK solutions; q[0] is the start configuration


def approach_pose(X_WT: np.ndarray, approach_axis_W: np.ndarray, distance_m: float) -> np.ndarray:
    """The pose distance_m back along approach_axis_W (the direction of travel) from X_WT, same rotation."""
    axis = np.asarray(approach_axis_W, dtype=float)
    X = X_WT.copy()
    X[:3, 3] -= distance_m * axis / np.linalg.norm(axis)
    return X


def interpolate_line(X_WT_start: np.ndarray, X_WT_goal: np.ndarray, config: CartesianConfig = CartesianConfig()) -> np.ndarray:
    """Poses (N, 4, 4) from start to goal inclusive: linear translation, slerped rotation."""
    distance = float(np.linalg.norm(X_WT_goal[:3, 3] - X_WT_start[:3, 3]))
    rotations = Rotation.from_matrix(np.stack([X_WT_start[:3, :3], X_WT_goal[:3, :3]]))
    angle = float((rotations[0].inv() * rotations[1]).magnitude())
    n = max(1, math.ceil(distance / config.max_translation_step_m), math.ceil(angle / config.max_rotation_step_rad))
    fractions = np.linspace(0.0, 1.0, n + 1)
    R = Slerp([0.0, 1.0], rotations)(fractions).as_matrix()
    p = (1 - fractions)[:, None] * X_WT_start[:3, 3] + fractions[:, None] * X_WT_goal[:3, 3]
    return np.stack([make_X(R[i], p[i]) for i in range(n + 1)])


def plan_cartesian_line(
    X_WT_start: np.ndarray,
    X_WT_goal: np.ndarray,
    q_start: np.ndarray,
    frame: str = TOOL_FRAME,
    config: CartesianConfig = CartesianConfig(),
) -> CartesianPath:
    """The joint path that keeps `frame` (the tool T, or panda_hand) on the line from X_WT_start to
    X_WT_goal; q_start must put it at X_WT_start.

    Raises CartesianPathError naming the first waypoint where IK fails or a joint jumps.
    """
    poses = interpolate_line(X_WT_start, X_WT_goal, config)
    path_X, path_q = [poses[0]], [np.asarray(q_start, dtype=float)]
    for i, X in enumerate(poses[1:], start=1):
        failure = _extend(path_X, path_q, X, frame, config, config.max_subdivisions)
        if failure is not None:
            raise CartesianPathError(i, len(poses) - 1, failure)
    return CartesianPath(np.stack(path_X), np.stack(path_q))


def _extend(path_X: list, path_q: list, X: np.ndarray, frame: str, config: CartesianConfig, subdivisions: int) -> str | None:
    """Append the step from the path's last pose to X (halved while its joints jump and
    `subdivisions` allow); the reason it fails, or None."""
    q_next = _nearest_solution(X, path_q[-1], frame, config)
    if q_next is None:
        return "no IK solution"
    jump = float(np.max(np.abs(q_next - path_q[-1])))
    if jump <= config.max_joint_jump_rad:
        path_X.append(X)
        path_q.append(q_next)
        return None
    if subdivisions == 0:
        return f"a joint jumps {jump:.3f} rad (limit {config.max_joint_jump_rad})"
    middle = _midpoint(path_X[-1], X)
    return _extend(path_X, path_q, middle, frame, config, subdivisions - 1) or _extend(path_X, path_q, X, frame, config, subdivisions - 1)


def _midpoint(X_a: np.ndarray, X_b: np.ndarray) -> np.ndarray:
    """The pose halfway from X_a to X_b: mean translation, slerped rotation."""
    rotation = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([X_a[:3, :3], X_b[:3, :3]])))(0.5).as_matrix()
    return make_X(rotation, 0.5 * (X_a[:3, 3] + X_b[:3, 3]))


def _nearest_solution(X: np.ndarray, q_previous: np.ndarray, frame: str, config: CartesianConfig) -> np.ndarray | None:
    """The IK solution for X nearest q_previous. IK keeps the seed's q7 where it can, which near a
    joint limit may only leave a far branch; then q7 is moved a little (config.q7_shifts_rad) to
    stay on the arm's branch, and the nearest of those solutions wins."""
    best: np.ndarray | None = None
    for shift in (0.0, *config.q7_shifts_rad):
        seed = q_previous.copy()
        seed[6] += shift
        outcome = solve_ik(X, frame=frame, q_seed=seed, config=config.ik)
        if outcome.success and (best is None or np.max(np.abs(outcome.q - q_previous)) < np.max(np.abs(best - q_previous))):
            best = np.asarray(outcome.q, dtype=float)
        if best is not None and np.max(np.abs(best - q_previous)) <= config.max_joint_jump_rad:
            return best
    return best
