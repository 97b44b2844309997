"""PoseBaselineAction: the pose-based pick-and-place baseline of the kPAM paper (Sec. 5), as a drop-in for SolveKpam.

A pose-based pipeline represents the object by the pose of a template and the task by the
template's target pose. At run time it

1. fits the reference instance's keypoints p_O to the detected ones q_W (the confident ones,
   weighted by confidence): rigid, X_WO_fit = argmin sum w ||X p - q||^2 (Kabsch), or with a
   uniform scale s (Umeyama, ``with_scale``), see `kpam_bt_pose_baseline.fit`;
2. moves the fitted frame to the reference's target pose: T_action = X_WO_goal inv(X_WO_fit).

No kPAM program is solved for the object at hand: X_WO_goal was made once, for the reference
(`kpam_bt_pose_baseline.reference`). With a scale the fit is better, but the goal is still the
reference's pose, which a pose cannot adapt to size: the object's keypoints land at
X_WO_goal (s p_O), not where the task wants them (the paper's small mug whose handle misses the
peg). The skill has SolveKpam's ports and writes a `KpamSolution` (a `PoseBaselineSolution`), so
the rest of a tree runs unchanged; like SolveKpam it notes the keypoints it acted on in
``perception_log``, so a trial scores the perception of pose trees too.
"""

from __future__ import annotations

from dataclasses import dataclass

from py_trees.common import Status
from py_trees.ports import PortInformation

from kpam_bt.errors import UserInputError
from kpam_bt.kpam.solution import KpamSolution
from kpam_bt.perception.keypoints import KeypointEstimate
from kpam_bt.skills.base import Skill
from kpam_bt.skills.codes import ErrorCode
from kpam_bt.skills.perception_stage import PERCEPTION_LOG_DOC, perception_log_with
from kpam_bt.skills import dataflow as keys


class PoseBaselineAction(Skill):
    """Pose baseline (kPAM paper, Sec. 5): fit the reference instance to the keypoints, apply its target pose.

    The keypoints at or above `min_confidence` are fitted, weighted by their confidence; three
    non-collinear ones are needed (else LOW_CONFIDENCE), and every keypoint of the task's spec
    must have been seen, so the spec can be evaluated at the action. A pose target is a single
    pose: solution indices above 0 fail EXHAUSTED.
    """

    @dataclass(frozen=True)
    class Config:
        reference_split: str = "train"  # the category's generated instance that is the template ...
        reference_index: int = 0  # ... its index in that split
        reference_object: str = ""  # or an asset directory (object.yaml) as the template
        with_scale: bool = False  # fit a uniform scale too (Umeyama); the goal pose stays the reference's
        min_confidence: float = 0.5  # [1] keypoints below this are left out of the fit

        def __post_init__(self) -> None:
            if not 0.0 < self.min_confidence <= 1.0:
                raise UserInputError(f"PoseBaselineAction config min_confidence: {self.min_confidence} is not in (0, 1]")
            self.reference_source()  # validates split and index

        def reference_source(self):
            """The `ReferenceSource` these fields name."""
            from kpam_bt_pose_baseline.reference import ReferenceSource

            return ReferenceSource(self.reference_split, self.reference_index, self.reference_object)

    INPUT_PORTS = {
        keys.KEYPOINTS: PortInformation(KeypointEstimate, description="the fused keypoints (world frame)"),
        keys.KPAM_SOLUTION_INDEX: PortInformation(
            int, description="which solution: only 0 exists, a pose target is one pose", default_value=0
        ),
    }
    OUTPUT_PORTS = {
        keys.KPAM_SOLUTION: PortInformation(
            KpamSolution, description="the action: a PoseBaselineSolution, a KpamSolution with the pose fit behind it"
        ),
        keys.PERCEPTION_LOG: PortInformation(tuple, description=PERCEPTION_LOG_DOC),
    }
    errors = frozenset({ErrorCode.LOW_CONFIDENCE, ErrorCode.EXHAUSTED})

    def setup(self, **kwargs) -> None:
        from kpam_bt.kpam.problem import build_problem
        from kpam_bt.world.layout import DEFAULT_LAYOUT, fixture_frames
        from kpam_bt_pose_baseline.reference import reference_instance

        super().setup(**kwargs)
        task = self.resources.require("task", self.name)
        layout = self.resources.robot.scene.layout if self.resources.robot is not None else DEFAULT_LAYOUT
        frames = fixture_frames(layout)
        self.problem = build_problem(task.kpam, frames)
        self.reference = reference_instance(task, frames, self.config.reference_source())

    def update(self) -> Status:
        from kpam_bt_pose_baseline.fit import DegenerateFitError
        from kpam_bt_pose_baseline.solution import pose_baseline_action

        estimate = self.get_input(keys.KEYPOINTS)
        index = self.get_input(keys.KPAM_SOLUTION_INDEX)
        if index > 0:
            return self.fail(ErrorCode.EXHAUSTED, "a pose target is a single pose: there is no other solution to try")
        confidence = estimate.confidence_of()
        unseen = [name for name in self.problem.keypoints if confidence.get(name, 0.0) == 0.0]
        if unseen:
            return self.fail(ErrorCode.LOW_CONFIDENCE, f"the spec's keypoints {', '.join(unseen)} were not seen")
        weights = {
            name: c for name, c in confidence.items() if name in self.reference.keypoints_O and c >= self.config.min_confidence
        }
        try:
            solution = pose_baseline_action(
                self.reference, self.problem, estimate.as_dict(), weights, with_scale=self.config.with_scale
            )
        except DegenerateFitError as error:
            return self.fail(
                ErrorCode.LOW_CONFIDENCE, f"{error} (keypoints >= {self.config.min_confidence:g}: {', '.join(weights) or 'none'})"
            )
        self._set_output(keys.KPAM_SOLUTION, solution)
        self._set_output(keys.PERCEPTION_LOG, perception_log_with(self, "first", estimate.as_dict(), confidence))
        self._record(solution, estimate)
        self.feedback_message = (
            f"fit to {self.reference.name}: rms {1000 * solution.fit_rms_m:.1f} mm, scale {solution.scale:.3f}; "
            f"spec violation at the action {1000 * solution.max_violation:.1f} mm"
        )
        return Status.SUCCESS

    def _record(self, solution, estimate: KeypointEstimate) -> None:
        from kpam_bt.transforms import transform_points

        recorder = self.resources.recorder
        if recorder is None:
            return
        names = self.problem.keypoints
        # The pose target, drawn as the reference's keypoints at its goal pose.
        targets_W = dict(zip(names, transform_points(self.reference.X_WO_goal, self.reference.points_O(names))))
        recorder.log_kpam(targets_W, solution.T_action, {name: estimate.p_W[estimate.index(name)] for name in names})
        recorder.log_scalar("kpam/cost", solution.cost)
        recorder.log_scalar("kpam/max_violation", solution.max_violation)
        recorder.log_scalar("pose_baseline/fit_rms_m", solution.fit_rms_m)
        recorder.log_scalar("pose_baseline/scale", solution.scale)


class PoseBaselineActionScaled(PoseBaselineAction):
    """Pose baseline with a uniform scale in the fit (Umeyama): a closer fit, but still the reference's target pose."""

    @dataclass(frozen=True)
    class Config(PoseBaselineAction.Config):
        with_scale: bool = True  # fit a uniform scale too (Umeyama); the goal pose stays the reference's
