"""Grasp: pregrasp, approach, close, lift and verify the object is held, with the candidate the index names."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from py_trees.common import Status
from py_trees.ports import PortInformation

from kpam_bt.motion.grasp import Grasp as GraspCandidate
from kpam_bt.perception.keypoints import KeypointEstimate
from kpam_bt.skills.codes import ErrorCode
from kpam_bt.skills.motion_skill import MotionSkill
from kpam_bt.skills import dataflow as keys

if TYPE_CHECKING:
    from kpam_bt.manipulation.held import HeldObject


@dataclass(frozen=True, eq=False)
class ExecutedGrasp:
    """A grasp that held after the lift: the candidate, its index, and the object as the robot believes it sits.

    `X_WT_grasp` is the tool pose at the grasp (4x4), where the pre-grasp keypoints were seen: a
    tight grasp moves the object with the tool, so an action T_action (moving the object from
    where it was seen) needs the tool at ``T_action @ X_WT_grasp`` (`X_WT_goal`).
    """

    candidate: GraspCandidate
    index: int
    X_WT_grasp: np.ndarray
    held: HeldObject

    def X_WT_goal(self, T_action: np.ndarray) -> np.ndarray:
        """The tool pose that puts the object where T_action moves it: T_action X_WT_grasp."""
        return np.asarray(T_action, float) @ self.X_WT_grasp


class Grasp(MotionSkill):
    """Grasp and lift: open, pregrasp, approach, close, lift, verify held (kpam_bt.manipulation.pick).

    The candidate is ``grasp_candidates[grasp_index]``; past the last one the skill fails
    EXHAUSTED. The held object (pose in the tool frame, collision proxy) comes from the
    perceived keypoints and cloud, never from the simulator.
    """

    @dataclass(frozen=True)
    class Config(MotionSkill.Config):
        lift_m: float = 0.10  # straight up after closing
        lift_fallback_fractions: tuple[float, ...] = (0.5,)  # of lift_m, tried in turn where the arm cannot follow the full lift

    INPUT_PORTS = {
        keys.GRASP_CANDIDATES: PortInformation(tuple, description="grasp candidates, best first"),
        keys.GRASP_INDEX: PortInformation(int, description="which candidate (0 = the best)", default_value=0),
        keys.KEYPOINTS: PortInformation(KeypointEstimate, description="the keypoints seen before the grasp"),
        keys.OBJECT_POINTS: PortInformation(np.ndarray, description="(N, 3) [m] the object's points seen before the grasp"),
    }
    OUTPUT_PORTS = {keys.GRASP: PortInformation(ExecutedGrasp, description="the executed grasp and the held object")}
    errors = frozenset(
        {ErrorCode.UNREACHABLE, ErrorCode.GRASP_FAILED, ErrorCode.EXHAUSTED, ErrorCode.COLLISION, ErrorCode.TIMEOUT}
    )

    def start(self) -> Any:
        from kpam_bt.manipulation.pick import pick

        candidates = self.get_input(keys.GRASP_CANDIDATES)
        self.index = self.get_input(keys.GRASP_INDEX)
        if self.index >= len(candidates):
            return self.fail(ErrorCode.EXHAUSTED, f"all {len(candidates)} grasp candidates were tried")
        self.candidate = candidates[self.index]
        recorder = self.resources.recorder
        if recorder is not None:
            recorder.log_pose("grasp", self.candidate.X_WG)
            recorder.log_pose("pregrasp", self.candidate.X_WGpregrasp)
        self.feedback_message = f"candidate {self.index}: {self.candidate.kind}"
        return pick(self.toolbox, self.candidate, lift_m=self.config.lift_m, lift_fallback_fractions=self.config.lift_fallback_fractions)

    def done(self) -> Status:
        from kpam_bt.manipulation.held import held_object_from_points

        estimate = self.get_input(keys.KEYPOINTS)
        seen = {name: p_W for name, p_W in estimate.as_dict().items() if np.all(np.isfinite(p_W))}
        X_WT = self.candidate.X_WG
        held = held_object_from_points(self.get_input(keys.OBJECT_POINTS), seen, X_WT)
        self._set_output(keys.GRASP, ExecutedGrasp(self.candidate, self.index, X_WT, held))
        self.feedback_message = f"holding with candidate {self.index} ({self.candidate.kind})"
        return Status.SUCCESS


