"""What Perceive and RePerceive share: the perception stage (segmenter + detector) and one look with it.

A perception stage is a named (segmenter, keypoint detector) pair, chosen per run
(``run_trial(..., perception=NAME)``, ``kpam-bt run/eval --perception NAME``) and handed to the
skills in ``Resources.extras[PERCEPTION_STAGE]``, so a tree is built once for every stage:

- ``learned`` (the default): `kpam_bt.perception.learned.segmenter.LearnedSegmenter` and
  `kpam_bt.perception.learned.detector.NetworkKeypointDetector`, the shipped networks
  (``kpam_bt/models/*.pt``), loaded once per process. Its confidence is calibrated,
  P(error <= 2 cm), and it predicts a covariance per keypoint.
- ``oracle``: an ablation that READS GROUND TRUTH, the upper bound. The geometric segmenter
  (`kpam_bt.perception.segmentation`, depth alone) and `kpam_bt.perception.oracle.OracleKeypointDetector`,
  which takes the object's true keypoints (the trial runner hands them over as a callable in
  ``Resources.extras[ORACLE_GROUND_TRUTH]``) and gives each a confidence from what the camera sees.

A skill's ``segmenter`` and ``detector`` config fields default to ``stage`` (the run's stage's
own); naming one (``segmenter: geometric`` is the fallback segmenter) overrides it for that skill.
Both segmenters drop what the robot knows about the cell: points below the table margin, inside a
fixture, or inside a box around each of its links' collision pieces posed by the joint state (its
own geometry, not ground truth about the object).

The tree never reads ground truth outside the oracle stage. To score perception after a run, the
skills that act on keypoints append a `PerceivedKeypoints` to the ``perception_log`` output (the
runner learns of every capture from the simulator's side of the robot interface, `SimRobot`'s
``on_capture``; nothing flows back into the tree).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import cache
from typing import Any, Protocol

import numpy as np
from py_trees.ports import NoDataAvailable

from kpam_bt.errors import UserInputError, choices
from kpam_bt.perception.keypoints import KeypointEstimate
from kpam_bt.skills.base import MissingResourceError, Resources, Skill
from kpam_bt.skills import dataflow as keys

ORACLE_GROUND_TRUTH = "oracle_ground_truth_keypoints_W"
"""``Resources.extras`` key of the oracle's ground truth: a callable returning name -> p_W (3,) [m] now."""

PERCEPTION_STAGE = "perception"
"""``Resources.extras`` key of the run's perception stage name (absent: DEFAULT_STAGE)."""

DETECTOR_WRAPPER = "detector_wrapper"
"""``Resources.extras`` key of a callable the runner may give: detector -> the detector as the skills get it (an
injected fault of the perception system, kpam_bt/eval/faults.py; absent: the detector itself)."""

STAGE_CONFIG = "stage"
"""The value of a skill's ``segmenter`` / ``detector`` config field that means: the run's stage's own."""

PERCEPTION_LOG_DOC = "what the skills acted on (PerceivedKeypoints), in order, for the runner to score after the run"
"""The description of every ``perception_log`` output port."""


@dataclass(frozen=True)
class PerceptionStage:
    """A named (segmenter, detector) pair; `reads_ground_truth` marks the oracle ablation."""

    name: str
    segmenter: str  # a SEGMENTERS name
    detector: str  # a DETECTORS name
    reads_ground_truth: bool
    doc: str

    @property
    def uses_networks(self) -> bool:
        """Whether the stage runs a network (the runner then limits torch to one thread)."""
        return self.segmenter == "learned" or self.detector == "network"


STAGES: dict[str, PerceptionStage] = {
    "learned": PerceptionStage(
        "learned", "learned", "network", False, "the shipped segmentation and keypoint networks (kpam_bt/models)"
    ),
    "oracle": PerceptionStage(
        "oracle", "geometric", "oracle", True,
        "READS GROUND TRUTH: true keypoints seen through the camera, geometric segmentation (the upper bound)",
    ),
}
DEFAULT_STAGE = "learned"
SEGMENTERS = ("learned", "geometric")
DETECTORS = ("network", "oracle")


def perception_stage(name: str, where: str = "--perception") -> PerceptionStage:
    """The stage called `name`; an unknown name is a UserInputError naming `where` and the choices."""
    if name not in STAGES:
        raise UserInputError(f"{where}: '{name}' is not a perception stage {choices(STAGES)}")
    return STAGES[name]


class Segmenter(Protocol):
    source: str

    def segment(
        self, observation: Any, expected_W: np.ndarray, layout: Any, fixtures: Sequence[str], robot_parts: Sequence[Any]
    ) -> Any: ...


class KeypointDetector(Protocol):
    source: str

    def detect(self, observation: Any, object_mask: np.ndarray) -> KeypointEstimate: ...


class GeometricSegmenter:
    """`kpam_bt.perception.segmentation.segment_object`: depth alone, the cell's known geometry removed."""

    source = "geometric"

    def segment(
        self, observation: Any, expected_W: np.ndarray, layout: Any, fixtures: Sequence[str], robot_parts: Sequence[Any]
    ) -> Any:
        from kpam_bt.perception.segmentation import segment_object

        return segment_object(observation, expected_W, layout=layout, fixtures=tuple(fixtures), robot_parts=robot_parts)


@dataclass(frozen=True)
class NetworkSegmenter:
    """The shipped segmentation network (a LearnedSegmenter) for one category, the cell's known geometry removed."""

    model: Any
    category: str
    source = "learned"

    def segment(
        self, observation: Any, expected_W: np.ndarray, layout: Any, fixtures: Sequence[str], robot_parts: Sequence[Any]
    ) -> Any:
        return self.model.segment(
            observation, self.category, expected_W=expected_W, layout=layout, fixtures=tuple(fixtures), robot_parts=robot_parts
        )


@cache
def _learned_segmenter() -> Any:
    from kpam_bt.perception.learned.segmenter import LearnedSegmenter

    return LearnedSegmenter.load()


@cache
def _network_detector(category: str) -> Any:
    from kpam_bt.perception.learned.detector import NetworkKeypointDetector

    return NetworkKeypointDetector.load(category)


def load_networks(category: str) -> tuple[Any, Any]:
    """The shipped segmenter and the category's keypoint detector, loaded once per process (ModelError if absent)."""
    return _learned_segmenter(), _network_detector(category)


def _chosen(field: str, value: str, valid: Sequence[str], stage_value: str, skill: str) -> str:
    if value == STAGE_CONFIG:
        return stage_value
    if value not in valid:
        raise UserInputError(f"skill '{skill}' config {field}: '{value}' is not one {choices([STAGE_CONFIG, *valid])}")
    return value


def make_segmenter(name: str, resources: Resources, skill: str) -> Segmenter:
    """The segmenter `name` (``stage`` = the run's stage's) for the run's task category."""
    stage = perception_stage(resources.extras.get(PERCEPTION_STAGE, DEFAULT_STAGE), "resources.extras['perception']")
    if _chosen("segmenter", name, SEGMENTERS, stage.segmenter, skill) == "geometric":
        return GeometricSegmenter()
    category = resources.require("task", skill).category
    return NetworkSegmenter(_learned_segmenter(), category)


def make_detector(name: str, resources: Resources, skill: str, seed: int = 0) -> KeypointDetector:
    """The detector `name` (``stage`` = the run's stage's) for the run's task category; `skill` names the asker."""
    stage = perception_stage(resources.extras.get(PERCEPTION_STAGE, DEFAULT_STAGE), "resources.extras['perception']")
    category = resources.require("task", skill).category
    wrapped: Callable[[KeypointDetector], KeypointDetector] = resources.extras.get(DETECTOR_WRAPPER, lambda detector: detector)
    if _chosen("detector", name, DETECTORS, stage.detector, skill) == "network":
        return wrapped(_network_detector(category))
    from kpam_bt.perception.oracle import OracleDetectorConfig, OracleKeypointDetector

    ground_truth: Callable[[], Mapping[str, np.ndarray]] | None = resources.extras.get(ORACLE_GROUND_TRUTH)
    if ground_truth is None:
        raise MissingResourceError(
            f"skill '{skill}' uses the oracle detector, which needs resources.extras['{ORACLE_GROUND_TRUTH}']"
        )
    return wrapped(OracleKeypointDetector(ground_truth, OracleDetectorConfig.for_category(category, seed=seed)))


@dataclass(frozen=True, eq=False)
class Look:
    """One view: the observation, the object's mask and segmented points (N, 3) [m], the detected keypoints, and
    the detector's diagnostics (a network's crop, heatmaps...; None for the oracle)."""

    observation: Any
    mask: np.ndarray
    points_W: np.ndarray
    keypoints: KeypointEstimate
    diagnostics: Any = None


@dataclass(frozen=True)
class Perception:
    """One skill's perception: its segmenter and detector."""

    segmenter: Segmenter
    detector: KeypointDetector

    @classmethod
    def for_skill(cls, segmenter: str, detector: str, resources: Resources, skill: str) -> Perception:
        """The perception a skill's ``segmenter`` / ``detector`` config fields name, for the run's resources."""
        return cls(
            make_segmenter(segmenter, resources, skill),
            make_detector(detector, resources, skill, resources.extras.get("seed", 0)),
        )

    def look(
        self,
        robot: Any,
        camera: str,
        expected_W: np.ndarray,
        fixtures: Sequence[str],
        *,
        anywhere_lowest_m: float | None = None,
    ) -> Look:
        """Capture `camera` of the robot interface, segment the object near `expected_W` (robot removed), detect its keypoints.

        With `anywhere_lowest_m`, a view with no object near `expected_W` is searched again over the
        whole table (an object a failed grasp pushed away), for an object standing on it: its lowest
        point at most `anywhere_lowest_m` [m] above the table top (z = 0), not something floating
        over it (an occluder near the lens). Raises `kpam_bt.perception.segmentation.ObjectNotFoundError`
        when the view misses the object.
        """
        from kpam_bt.perception.segmentation import ObjectNotFoundError

        observation = robot.capture(camera)
        boxes = robot.link_boxes()
        try:
            segmentation = self.segmenter.segment(observation, expected_W, robot.scene.layout, fixtures, boxes)
        except ObjectNotFoundError as near:
            if anywhere_lowest_m is None:
                raise
            segmentation = self.segmenter.segment(observation, None, robot.scene.layout, fixtures, boxes)
            lowest_m = float(segmentation.points_W[:, 2].min())
            if lowest_m > anywhere_lowest_m:
                raise ObjectNotFoundError(
                    f"{near}; elsewhere over the table nothing stands on it (the most visible cluster's lowest point "
                    f"is {1000 * lowest_m:.0f} mm up, over {1000 * anywhere_lowest_m:.0f} mm)"
                ) from near
        keypoints = self.detector.detect(observation, segmentation.mask)
        diagnostics = getattr(self.detector, "last_diagnostics", None)
        return Look(observation, segmentation.mask, segmentation.points_W, keypoints, diagnostics)


@dataclass(frozen=True, eq=False)
class PerceivedKeypoints:
    """Keypoints a skill acted on, for the runner to score against ground truth after the run.

    moment: ``first`` (the fused keypoints SolveKpam solved with) or ``reperceived`` (the keypoints
    RePerceive measured or fitted in the hand). keypoints_W: name -> p_W (3,) [m] (NaN: unseen).
    confidence: name -> [1], the detector's (absent where the keypoint was predicted, not seen).
    sim_time_s: when the skill acted; the object has not moved since the latest capture before it.
    """

    moment: str
    skill: str
    keypoints_W: Mapping[str, np.ndarray]
    confidence: Mapping[str, float]
    sim_time_s: float


def perception_log_with(
    skill: Skill, moment: str, keypoints_W: Mapping[str, np.ndarray], confidence: Mapping[str, float]
) -> tuple[PerceivedKeypoints, ...]:
    """The skill's ``perception_log`` output so far with what it acts on now appended (the skill writes it back)."""
    robot = skill.resources.robot
    record = PerceivedKeypoints(
        moment,
        skill.name,
        {name: np.array(p_W, float) for name, p_W in keypoints_W.items()},
        dict(confidence),
        float(robot.time_s()) if robot is not None else 0.0,
    )
    try:
        logged = skill.get_last_output(keys.PERCEPTION_LOG)
    except NoDataAvailable:
        logged = ()
    return (*logged, record)


def record_look(recorder: Any, name: str, category: str, view: Look) -> None:
    """Log a look: camera images and the object mask, the object's points, keypoints sized by confidence,
    confidence scalars, and the network's view (crop, heatmaps) at perception/<name> when it has one."""
    if recorder is None:
        return
    recorder.log_observation(view.observation)
    recorder.log_mask(view.observation.camera, category, view.mask)
    recorder.log_points(name, view.points_W)
    record_keypoints(recorder, name, category, view.keypoints)
    if view.diagnostics is not None:
        recorder.log_detection(name, category, view.observation.camera, view.diagnostics)


def record_keypoints(recorder: Any, name: str, category: str, estimate: KeypointEstimate) -> None:
    """Log the seen keypoints of an estimate at world/perception/<name>, and each confidence at metrics/confidence."""
    if recorder is None:
        return
    seen = estimate.confidence > 0
    names = [keypoint for keypoint, shown in zip(estimate.names, seen) if shown]
    recorder.log_keypoints(name, category, names, estimate.p_W[seen], estimate.confidence[seen])
    for keypoint, confidence in estimate.confidence_of().items():
        recorder.log_scalar(f"confidence/{name}/{keypoint}", confidence)
