"""CheckKeypointConfidence: the keypoints the task and the grasp need are all confidently seen."""

from __future__ import annotations

from dataclasses import dataclass

from py_trees.common import Status
from py_trees.ports import PortInformation

from kpam_bt.perception.keypoints import KeypointEstimate
from kpam_bt.skills.base import Skill
from kpam_bt.skills.codes import ErrorCode
from kpam_bt.skills import dataflow as keys


def needed_keypoints(task) -> tuple[str, ...]:
    """The keypoints a trial acts on: those of the task's kPAM spec, then those the category's grasp planner reads."""
    from kpam_bt.motion.grasp_candidates import MUG_KEYPOINTS, SHOE_KEYPOINTS

    planner = {"mug": MUG_KEYPOINTS, "shoe": SHOE_KEYPOINTS}.get(task.category, ())
    return tuple(dict.fromkeys([*task.kpam.keypoints, *planner]))


class CheckKeypointConfidence(Skill):
    """Condition: every needed keypoint has at least the threshold confidence, else LOW_CONFIDENCE.

    Needed are the configured keypoints, or by default those of the task's kPAM spec and those
    the grasp planner of its category reads (a mug's handle, to grasp away from it). On the
    learned stage the confidence is the network's calibrated P(error <= 2 cm), so the viewpoint
    recovery fires on what the network itself is unsure of; on the oracle stage it is visibility.
    """

    @dataclass(frozen=True)
    class Config:
        threshold: float = 0.5  # [1] the lowest confidence that counts as seen
        keypoints: tuple[str, ...] = ()  # the keypoints to check; () = the task's and the grasp planner's

    INPUT_PORTS = {keys.KEYPOINTS: PortInformation(KeypointEstimate, description="the fused keypoints")}
    errors = frozenset({ErrorCode.LOW_CONFIDENCE})

    def setup(self, **kwargs) -> None:
        super().setup(**kwargs)
        self.needed = self.config.keypoints or needed_keypoints(self.resources.require("task", self.name))

    def update(self) -> Status:
        estimate = self.get_input(keys.KEYPOINTS)
        low = estimate.low_confidence(self.config.threshold, self.needed)
        if low:
            seen = estimate.confidence_of(low)
            detail = ", ".join(f"{name} {seen[name]:.2f}" for name in low)
            return self.fail(ErrorCode.LOW_CONFIDENCE, f"below {self.config.threshold:g}: {detail}")
        self.feedback_message = f"{', '.join(self.needed)} >= {self.config.threshold:g}"
        return Status.SUCCESS
