"""MoveToViewpoint: carry the wrist camera to the most novel reachable viewpoint around the object."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from py_trees.common import Status
from py_trees.ports import NoDataAvailable, PortInformation

from kpam_bt.skills.codes import ErrorCode
from kpam_bt.skills.motion_skill import MotionSkill
from kpam_bt.skills import dataflow as keys


class MoveToViewpoint(MotionSkill):
    """Move the wrist camera to the next viewpoint around the object (kpam_bt.perception.viewpoints).

    The viewpoints look at the centroid of the object's points seen so far (the start area when
    none were), ordered farthest first from the cameras of this round's views; the first one
    with an IK solution whose collision-free path plans is taken (at most ``max_plans`` paths are
    planned). After ``max_viewpoints`` moves, or when none is reachable, the skill fails EXHAUSTED.
    """

    @dataclass(frozen=True)
    class Config(MotionSkill.Config):
        camera: str = "wrist"  # the camera on the hand to move
        max_viewpoints: int = 4  # viewpoints moved to per run
        max_plans: int = 3  # viewpoints with an IK solution whose path is planned per move (planning may be slow)
        expected_height_m: float = 0.05  # the target above the start area when no points were seen

    INPUT_PORTS = {
        keys.OBJECT_POINTS: PortInformation(np.ndarray, required=False, description="(N, 3) [m] the object's points seen"),
        keys.KEYPOINT_VIEWS: PortInformation(tuple, required=False, description="this round's views (their cameras)"),
    }
    OUTPUT_PORTS = {keys.VIEWPOINT_INDEX: PortInformation(int, description="how many viewpoints were moved to")}
    errors = frozenset({ErrorCode.EXHAUSTED, ErrorCode.UNREACHABLE, ErrorCode.COLLISION, ErrorCode.TIMEOUT})

    def _optional(self, port: str, default: Any) -> Any:
        try:
            return self.get_input(port)
        except NoDataAvailable:
            return default

    def start(self) -> Any:
        from kpam_bt.motion.kinematics import HAND_FRAME, X_HT
        from kpam_bt.perception.viewpoints import viewpoints_around
        from kpam_bt.transforms import inv

        try:
            self.used = self.get_last_output(keys.VIEWPOINT_INDEX)
        except NoDataAvailable:
            self.used = 0
        if self.used >= self.config.max_viewpoints:
            return self.fail(ErrorCode.EXHAUSTED, f"all {self.config.max_viewpoints} viewpoint moves were used")
        points_W = self._optional(keys.OBJECT_POINTS, np.empty((0, 3)))
        if len(points_W):
            target_W = points_W.mean(axis=0)
        else:
            target_W = np.array([*self.robot.scene.layout.object_start.center_xy, self.config.expected_height_m])
        seen_X_WC = [view.X_WC for view in self._optional(keys.KEYPOINT_VIEWS, ()) if view.X_WC is not None]
        X_HC = inv(self.toolbox.panda.fk(self.robot.joint_positions(), HAND_FRAME)) @ self.robot.camera_pose(self.config.camera)
        self.views = iter(viewpoints_around(target_W, X_HC, seen_X_WC))
        self.X_HT = X_HT
        self.failures: list[str] = []
        return self._next_motion()

    def _next_motion(self) -> Any:
        from kpam_bt.manipulation.carry import move_tool_to
        from kpam_bt.manipulation.pick import reachable

        has_ik = reachable(self.toolbox, self.robot.joint_positions())
        view = next((view for view in self.views if has_ik(view.X_WH @ self.X_HT)), None)
        if view is None or len(self.failures) >= self.config.max_plans:
            reasons = "; ".join(self.failures[-2:]) or "none has an IK solution"
            return self.fail(ErrorCode.EXHAUSTED, f"no viewpoint is reachable ({len(self.failures)} planned; {reasons})")
        self.view = view
        recorder = self.resources.recorder
        if recorder is not None:
            recorder.log_pose("viewpoint", view.X_WC)
        return move_tool_to(self.toolbox, view.X_WH @ self.X_HT)

    def retry(self, failure: Any) -> Any:
        if self.motion.steps_taken > 0 or failure.code not in (ErrorCode.UNREACHABLE, ErrorCode.COLLISION):
            return None
        self.failures.append(failure.reason or failure.code.name)
        return self._next_motion()

    def done(self) -> Status:
        self._set_output(keys.VIEWPOINT_INDEX, self.used + 1)
        self.feedback_message = (
            f"viewpoint {self.used + 1}: azimuth {np.degrees(self.view.azimuth_rad):.0f} deg, "
            f"elevation {np.degrees(self.view.elevation_rad):.0f} deg"
        )
        return Status.SUCCESS
