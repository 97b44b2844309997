"""FuseKeypoints: fusion of the keypoints of every view of this perception round (kpam_bt.perception.fusion)."""

from __future__ import annotations

from dataclasses import dataclass

from py_trees.common import Status
from py_trees.ports import NoDataAvailable, PortInformation

from kpam_bt.perception.fusion import CONFIDENCE_FLOOR, COVARIANCE_FLOOR_M
from kpam_bt.perception.keypoints import KeypointEstimate
from kpam_bt.skills.base import Skill
from kpam_bt.skills import dataflow as keys


class FuseKeypoints(Skill):
    """Fuse this round's views: by predicted covariance and confidence, or by confidence alone (the oracle).

    Views with a predicted covariance (the network) are fused in information form, weighted by
    confidence times inverse covariance, with the best view's confidence; views without one (the
    oracle) by their confidences with noisy-OR confidences (kpam_bt.perception.fusion). The
    object has not moved between the views of a round (the tree forgets the views when a pick
    attempt starts), so every view is fused at once, each with its raw confidences.
    """

    @dataclass(frozen=True)
    class Config:
        confidence_floor: float = CONFIDENCE_FLOOR  # [1] views below this in a keypoint do not move it (covariance fusion)
        covariance_floor_m: float = COVARIANCE_FLOOR_M  # [m] isotropic sigma added to each predicted covariance

    INPUT_PORTS = {keys.KEYPOINTS_VIEW: PortInformation(KeypointEstimate, description="the latest view's keypoints")}
    OUTPUT_PORTS = {
        keys.KEYPOINT_VIEWS: PortInformation(tuple, description="this round's views (KeypointEstimate), latest last"),
        keys.KEYPOINTS: PortInformation(KeypointEstimate, description="the keypoints fused over this round's views"),
    }

    def update(self) -> Status:
        from kpam_bt.perception.fusion import fuse
        from kpam_bt.skills.perception_stage import record_keypoints

        try:
            views = self.get_last_output(keys.KEYPOINT_VIEWS)
        except NoDataAvailable:
            views = ()
        views = (*views, self.get_input(keys.KEYPOINTS_VIEW))
        fused = fuse(
            views, confidence_floor=self.config.confidence_floor, covariance_floor_m=self.config.covariance_floor_m
        )
        self._set_output(keys.KEYPOINT_VIEWS, views)
        self._set_output(keys.KEYPOINTS, fused)
        task = self.resources.task
        if task is not None:
            record_keypoints(self.resources.recorder, "fused", task.category, fused)
        confidences = ", ".join(f"{name} {c:.2f}" for name, c in fused.confidence_of().items())
        self.feedback_message = f"{len(views)} view(s): {confidences}"
        return Status.SUCCESS
