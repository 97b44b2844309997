"""SolveKpam: T_action from the task's kPAM spec and the perceived keypoints (kpam_bt.kpam.solver)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from py_trees.common import Status
from py_trees.ports import PortInformation

from kpam_bt.kpam.solution import KpamSolution
from kpam_bt.perception.keypoints import KeypointEstimate
from kpam_bt.skills.base import Skill
from kpam_bt.skills.codes import ErrorCode
from kpam_bt.skills.perception_stage import PERCEPTION_LOG_DOC, perception_log_with
from kpam_bt.skills import dataflow as keys


KPAM_SOLUTION_DOC = "the action: a KpamSolution (T_action, cost, residuals, status)"
"""What a port typed `KpamSolution` carries (kpam_bt.kpam.solution: no solver imports, so a tree builds offline)."""


def solve_near(problem, keypoints_W: dict[str, np.ndarray], R_reference: np.ndarray):
    """The kPAM solution whose rotation is nearest R_reference (3x3) among those of equal cost (a KpamSolution)."""
    from kpam_bt.kpam.preference import MinimalRotation
    from kpam_bt.kpam.solver import solve_problem

    return solve_problem(problem, keypoints_W, preference=MinimalRotation(R_reference=R_reference))


def rotation_angle_deg(R: np.ndarray) -> float:
    """The angle of a rotation matrix [deg]."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


class SolveKpam(Skill):
    """Solve kPAM for T_action; alternative solutions along the spec's free degree of freedom by index.

    Among the actions of equal cost, solution k is the one whose rotation is nearest to a turn
    of ``yaw_alternatives_deg[k]`` about the world's vertical (a secondary preference: the
    spec's costs and constraints are untouched). Solution 0 rotates the object least. When the
    spec fixes the yaw (no free degree of freedom), an alternative equals solution 0 and the
    skill fails EXHAUSTED rather than hand back the same action. It refuses (LOW_CONFIDENCE) to act
    on a spec keypoint below ``min_confidence``; trees without CheckKeypointConfidence (the single
    view variant) rely on it. The optimum (index 0: straight after a perception round) is noted
    in ``perception_log`` as the first detection, for the runner to score.
    """

    @dataclass(frozen=True)
    class Config:
        yaw_alternatives_deg: tuple[float, ...] = (0.0, 90.0, -90.0, 180.0)  # preferred turn about world z per index
        same_action_deg: float = 5.0  # an alternative rotating less than this away from solution 0 is the same
        min_confidence: float = 0.25  # [1] a spec keypoint below this confidence is not acted on (LOW_CONFIDENCE)

    INPUT_PORTS = {
        keys.KEYPOINTS: PortInformation(KeypointEstimate, description="the fused keypoints (world frame)"),
        keys.KPAM_SOLUTION_INDEX: PortInformation(
            int, description="which solution along the free degree of freedom (0 = the optimum)", default_value=0
        ),
    }
    OUTPUT_PORTS = {
        keys.KPAM_SOLUTION: PortInformation(KpamSolution, description=KPAM_SOLUTION_DOC),
        keys.PERCEPTION_LOG: PortInformation(tuple, description=PERCEPTION_LOG_DOC),
    }
    errors = frozenset({ErrorCode.INFEASIBLE, ErrorCode.EXHAUSTED, ErrorCode.LOW_CONFIDENCE})

    def setup(self, **kwargs) -> None:
        from kpam_bt.kpam.problem import build_problem
        from kpam_bt.world.layout import DEFAULT_LAYOUT, fixture_frames

        super().setup(**kwargs)
        task = self.resources.require("task", self.name)
        layout = self.resources.robot.scene.layout if self.resources.robot is not None else DEFAULT_LAYOUT
        self.problem = build_problem(task.kpam, fixture_frames(layout))

    def _solve(self, keypoints_W: dict[str, np.ndarray], index: int):
        from kpam_bt.transforms import rot_z

        return solve_near(self.problem, keypoints_W, rot_z(np.deg2rad(self.config.yaw_alternatives_deg[index])))

    def update(self) -> Status:
        estimate = self.get_input(keys.KEYPOINTS)
        index = self.get_input(keys.KPAM_SOLUTION_INDEX)
        low = estimate.low_confidence(self.config.min_confidence, self.problem.keypoints)
        if low:
            seen = ", ".join(f"{name} {c:.2f}" for name, c in estimate.confidence_of(low).items())
            return self.fail(ErrorCode.LOW_CONFIDENCE, f"the spec's keypoints are below {self.config.min_confidence:g}: {seen}")
        if index >= len(self.config.yaw_alternatives_deg):
            return self.fail(
                ErrorCode.EXHAUSTED, f"all {len(self.config.yaw_alternatives_deg)} solutions along the free DoF were tried"
            )
        keypoints_W = estimate.as_dict()
        solution = self._solve(keypoints_W, index)
        if solution.status == "infeasible":
            return self.fail(ErrorCode.INFEASIBLE, solution.message)
        if index > 0:
            optimum = self._solve(keypoints_W, 0)
            if rotation_angle_deg(solution.T_action[:3, :3] @ optimum.T_action[:3, :3].T) < self.config.same_action_deg:
                message = f"the spec leaves no free degree of freedom: solution {index} is the optimum"
                return self.fail(ErrorCode.EXHAUSTED, message)
        self._set_output(keys.KPAM_SOLUTION, solution)
        if index == 0:
            log = perception_log_with(self, "first", keypoints_W, estimate.confidence_of())
            self._set_output(keys.PERCEPTION_LOG, log)
        self._record(solution, keypoints_W)
        self.feedback_message = f"solution {index}: {solution.status}, cost {solution.cost:.3g}"
        return Status.SUCCESS

    def _record(self, solution, keypoints_W: dict[str, np.ndarray]) -> None:
        recorder = self.resources.recorder
        if recorder is None:
            return
        targets_W = {self.problem.keypoints[i]: p_W for i, p_W in zip(self.problem.target_index, self.problem.target_W)}
        used = {name: keypoints_W[name] for name in self.problem.keypoints}
        recorder.log_kpam(targets_W, solution.T_action, used)
        recorder.log_scalar("kpam/cost", solution.cost)
        recorder.log_scalar("kpam/max_violation", solution.max_violation)
