"""Perceive: capture a camera, segment the object, detect its keypoints with confidence (one view)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from py_trees.common import Status
from py_trees.ports import NoDataAvailable, PortInformation

from kpam_bt.perception.keypoints import KeypointEstimate
from kpam_bt.skills.base import Skill
from kpam_bt.skills.codes import ErrorCode
from kpam_bt.skills import dataflow as keys


class Perceive(Skill):
    """Capture a view, segment the object and detect its keypoints with confidence.

    The object is searched for near the start area (``layout.object_start``, `expected_height_m`
    above the table), and where a view shows nothing there, over the whole table for an object
    standing on it (its lowest point at most `anywhere_lowest_m` up; an occluder near the lens floats
    over the table): a failed grasp may have pushed the object away. The first view of a perception round (the tree forgets
    ``object_points`` when a pick attempt starts) writes its segmented points to ``object_points``, the cloud the
    grasp planner works on, and puts the object into the planning scene there (its hull, standing
    on the table: kpam_bt.manipulation.scene.see_object); later views add keypoint evidence only. (Merging the clouds of the
    oblique recovery views misled the grasp planner: on mug_on_shelf seeds 0 and 3 the fingers
    wedged on the wall and would not let go.) Segmenter and detector are the run's perception stage's
    (kpam_bt.skills.perception_stage: ``learned`` by default; ``oracle`` reads ground truth) unless named.
    """

    @dataclass(frozen=True)
    class Config:
        camera: str = "wrist"  # the robot camera to capture
        segmenter: str = "stage"  # 'stage' (the run's perception stage's), or learned | geometric (the fallback)
        detector: str = "stage"  # 'stage' (the run's perception stage's), or network | oracle (reads ground truth)
        expected_height_m: float = 0.05  # the object's expected centroid height above the start area
        anywhere_lowest_m: float = 0.03  # [m] an object found away from the start area has its lowest point this low

    OUTPUT_PORTS = {
        keys.KEYPOINTS_VIEW: PortInformation(
            KeypointEstimate, description="this view's keypoints (world frame, confidence)"
        ),
        keys.OBJECT_POINTS: PortInformation(
            np.ndarray, description="(N, 3) [m] the object's segmented points in the round's first view"
        ),
    }
    errors = frozenset({ErrorCode.NO_OBJECT})

    def setup(self, **kwargs) -> None:
        from kpam_bt.skills.perception_stage import Perception

        super().setup(**kwargs)
        self.robot = self.resources.require("robot", self.name)
        self.toolbox = self.resources.require("toolbox", self.name)
        self.task = self.resources.require("task", self.name)
        self.perception = Perception.for_skill(self.config.segmenter, self.config.detector, self.resources, self.name)
        start = self.robot.scene.layout.object_start
        self.expected_W = np.array([*start.center_xy, self.config.expected_height_m])
        self.views = 0

    def update(self) -> Status:
        from kpam_bt.perception.segmentation import ObjectNotFoundError
        from kpam_bt.skills.perception_stage import record_look

        try:
            view = self.perception.look(
                self.robot, self.config.camera, self.expected_W, self.task.scene.fixtures,
                anywhere_lowest_m=self.config.anywhere_lowest_m,
            )
        except ObjectNotFoundError as error:
            return self.fail(ErrorCode.NO_OBJECT, str(error))
        self.views += 1
        record_look(self.resources.recorder, f"{self.config.camera}_view", self.task.category, view)
        self._set_output(keys.KEYPOINTS_VIEW, view.keypoints)
        try:
            self.get_last_output(keys.OBJECT_POINTS)
        except NoDataAvailable:
            from kpam_bt.manipulation.scene import see_object

            self._set_output(keys.OBJECT_POINTS, view.points_W)
            see_object(self.toolbox, view.points_W, view.keypoints.as_dict())
        confidences = ", ".join(f"{name} {c:.2f}" for name, c in view.keypoints.confidence_of().items())
        self.feedback_message = f"view {self.views}: {len(view.points_W)} points; {confidences}"
        return Status.SUCCESS
