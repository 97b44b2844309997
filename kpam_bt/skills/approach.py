"""Approach: carry the held object on a collision-free path to the pre-place pose of the action."""

from __future__ import annotations

from typing import Any

import numpy as np
from py_trees.common import Status
from py_trees.ports import PortInformation

from kpam_bt.kpam.solution import KpamSolution
from kpam_bt.skills.codes import ErrorCode
from kpam_bt.skills.grasp import ExecutedGrasp
from kpam_bt.skills.motion_skill import MotionSkill
from kpam_bt.skills.solve_kpam import KPAM_SOLUTION_DOC
from kpam_bt.skills import dataflow as keys


def preplace_pose(problem: Any, X_WT_place: np.ndarray) -> np.ndarray:
    """The tool at the pre-place pose: the place pose moved by the spec's approach offset (world frame).

    T_approach = offset * T_action, so T_approach X_WT0 is X_WT_place translated by the offset.
    """
    X_WT = np.array(X_WT_place, dtype=float)
    if problem.approach_offset_W is not None:
        X_WT[:3, 3] += problem.approach_offset_W
    return X_WT


class PlaceSkill(MotionSkill):
    """What Approach and Place share: the task's kPAM problem (for its approach offset), and what a
    plan that fails before the arm moves means: a path that collides everywhere the planner looked
    (the primitives report COLLISION) leaves the goal UNREACHABLE for this action, so the carry's
    recovery may try another kPAM solution or grasp. A collision while moving stays COLLISION."""

    def setup(self, **kwargs: Any) -> None:
        from kpam_bt.kpam.problem import build_problem
        from kpam_bt.world.layout import fixture_frames

        super().setup(**kwargs)
        self.problem = build_problem(self.resources.require("task", self.name).kpam, fixture_frames(self.robot.scene.layout))

    def retry(self, failure: Any) -> Any:
        if self.motion.steps_taken == 0 and failure.code is ErrorCode.COLLISION:
            return self.fail(ErrorCode.UNREACHABLE, f"no collision-free path: {failure.reason}")
        return None


class Approach(PlaceSkill):
    """Move the held object to the pre-place pose, the proxy of the object carried in the path check.

    The place pose is ``X_WT_goal = T_action X_WT_grasp`` (the object moves rigidly with the hand);
    the pre-place pose is that moved by the spec's approach offset (T_approach). The arm goes to an
    IK solution there from which it can follow the place line (kpam_bt.manipulation.carry.
    preplace_configuration, seeded at home, then where the arm is).
    """

    INPUT_PORTS = {
        keys.ACTION: PortInformation(KpamSolution, description="the action to carry out: " + KPAM_SOLUTION_DOC),
        keys.GRASP: PortInformation(ExecutedGrasp, description="the executed grasp and the held object"),
    }
    OUTPUT_PORTS = {keys.PLACE_POSE: PortInformation(np.ndarray, description="4x4 X_WT of the tool at the place goal")}
    errors = frozenset({ErrorCode.UNREACHABLE, ErrorCode.GRASP_LOST, ErrorCode.COLLISION, ErrorCode.TIMEOUT})

    def start(self) -> Any:
        from kpam_bt.manipulation.carry import move_tool_to, preplace_configuration
        from kpam_bt.manipulation.motion import PlanningError
        from kpam_bt.world.robot import HOME_Q

        grasp = self.get_input(keys.GRASP)
        self.X_WT_place = grasp.X_WT_goal(self.get_input(keys.ACTION).T_action)
        X_WT_preplace = preplace_pose(self.problem, self.X_WT_place)
        recorder = self.resources.recorder
        if recorder is not None:
            recorder.log_pose("approach", X_WT_preplace)
            recorder.log_pose("place", self.X_WT_place)
        seeds = (np.array(HOME_Q), self.robot.joint_positions())
        try:
            q_preplace = preplace_configuration(self.toolbox, X_WT_preplace, self.X_WT_place, seeds)
        except PlanningError as error:
            return self.fail(ErrorCode.UNREACHABLE, str(error))
        return move_tool_to(self.toolbox, X_WT_preplace, held=grasp.held, q_seed=q_preplace)

    def done(self) -> Status:
        self._set_output(keys.PLACE_POSE, self.X_WT_place)
        self.feedback_message = "at the pre-place pose"
        return Status.SUCCESS
