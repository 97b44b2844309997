"""From a kPAM action to the gripper's place and pre-place poses.

The keypoints measured now (with the tool at X_WT_now) move by T_action to satisfy the task; if
the grasp is tight, the object moves rigidly with the hand, so the tool goes to

    X_WT_place = T_action X_WT_now,    X_WT_preplace = T_approach X_WT_now,

where T_approach is T_action followed by the spec's approach offset (a world translation,
`kpam_bt.kpam.problem.approach_transform`). Measuring the keypoints again after the grasp (the
RePerceive skill, or ground truth in the scripted acceptance) and solving with them corrects for
the object shifting in the hand as the fingers close.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from kpam_bt.kpam.preference import MinimalRotation
from kpam_bt.kpam.problem import KpamProblem, approach_transform
from kpam_bt.kpam.solver import KpamSolution, solve_problem
from kpam_bt.manipulation.motion import PlanningError
from kpam_bt.skills.codes import ErrorCode


@dataclass(frozen=True)
class PlaceGoal:
    X_WT_place: np.ndarray
    X_WT_preplace: np.ndarray
    solution: KpamSolution

    @property
    def T_action(self) -> np.ndarray:
        return self.solution.T_action


def solve_action(problem: KpamProblem, keypoints_W: Mapping[str, np.ndarray]) -> KpamSolution:
    """T_action for the keypoints, preferring the least rotation among equal-cost actions; INFEASIBLE raises."""
    solution = solve_problem(problem, keypoints_W, preference=MinimalRotation())
    if solution.status == "infeasible":
        raise PlanningError(ErrorCode.INFEASIBLE, f"kPAM: {solution.message}")
    return solution


def gripper_goal(problem: KpamProblem, keypoints_W_now: Mapping[str, np.ndarray], X_WT_now: np.ndarray) -> PlaceGoal:
    """The place and pre-place tool poses for keypoints measured now with the tool at X_WT_now."""
    solution = solve_action(problem, keypoints_W_now)
    return PlaceGoal(
        solution.T_action @ X_WT_now, approach_transform(problem, solution.T_action) @ X_WT_now, solution
    )
