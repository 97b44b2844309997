"""What Perceive and RePerceive share: the pluggable keypoint detector, and one look (capture, segment, detect).

The detector is a named stage. ``oracle`` is `kpam_bt.perception.oracle.OracleKeypointDetector`:
it READS GROUND TRUTH (the object's true keypoints), and it is the only place a tree touches
it. The trial runner hands it the ground truth as a callable in ``Resources.extras`` under
`ORACLE_GROUND_TRUTH`; a confidence still comes from what the camera sees. A learned detector
will be another name here, taking its network from ``Resources.models``.

Segmentation removes what the robot knows about itself: a box around each of its links' collision
pieces, posed by the joint state (its own geometry, not ground truth about the object).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from kpam_bt.errors import UserInputError, choices
from kpam_bt.perception.keypoints import KeypointEstimate
from kpam_bt.skills.base import MissingResourceError, Resources

ORACLE_GROUND_TRUTH = "oracle_ground_truth_keypoints_W"
"""``Resources.extras`` key of the oracle's ground truth: a callable returning name -> p_W (3,) [m] now."""

DETECTORS = ("oracle",)


class KeypointDetector(Protocol):
    source: str

    def detect(self, observation: Any, object_mask: np.ndarray) -> KeypointEstimate: ...


def make_detector(name: str, resources: Resources, skill: str, seed: int = 0) -> KeypointDetector:
    """The detector stage called `name` for the run's task category; `skill` names the asking skill in errors."""
    if name not in DETECTORS:
        raise UserInputError(f"skill '{skill}': detector '{name}' is not a detector stage {choices(DETECTORS)}")
    from kpam_bt.perception.oracle import OracleDetectorConfig, OracleKeypointDetector

    ground_truth: Callable[[], Mapping[str, np.ndarray]] | None = resources.extras.get(ORACLE_GROUND_TRUTH)
    if ground_truth is None:
        raise MissingResourceError(
            f"skill '{skill}' uses the oracle detector, which needs resources.extras['{ORACLE_GROUND_TRUTH}']"
        )
    category = resources.require("task", skill).category
    return OracleKeypointDetector(ground_truth, OracleDetectorConfig.for_category(category, seed=seed))


def robot_parts(cell: Any) -> list:
    """Boxes the robot occupies now: per collision piece of every link, the box bounding its vertices in the
    link's inertial frame, posed where the link is (its joint state; segmentation drops the points inside)."""
    import pybullet as p

    from kpam_bt.transforms import from_pos_quat, make_X
    from kpam_bt.world.fixtures import Part

    client, body = cell.client, cell.robot.body
    parts = []
    for link in range(-1, p.getNumJoints(body, physicsClientId=client)):
        if link < 0:
            X_WI = from_pos_quat(*p.getBasePositionAndOrientation(body, physicsClientId=client))
        else:
            X_WI = from_pos_quat(*p.getLinkState(body, link, computeForwardKinematics=True, physicsClientId=client)[:2])
        for index in range(len(p.getCollisionShapeData(body, link, physicsClientId=client))):
            _, vertices_I = p.getMeshData(body, link, collisionShapeIndex=index, physicsClientId=client)
            if not vertices_I:
                continue
            lower, upper = np.min(vertices_I, axis=0), np.max(vertices_I, axis=0)
            parts.append(Part(X_WI @ make_X(p=0.5 * (lower + upper)), half_extents_m=tuple(0.5 * (upper - lower))))
    return parts


@dataclass(frozen=True, eq=False)
class Look:
    """One view: the observation, the object's segmented points (N, 3) [m] and the detected keypoints."""

    observation: Any
    points_W: np.ndarray
    keypoints: KeypointEstimate


def look(cell: Any, camera: str, detector: KeypointDetector, expected_W: np.ndarray, fixtures: tuple[str, ...]) -> Look:
    """Capture `camera`, segment the object near `expected_W` (robot removed), detect its keypoints.

    Raises `kpam_bt.perception.segmentation.ObjectNotFoundError` when the view misses the object.
    """
    from kpam_bt.perception.segmentation import segment_object

    observation = cell.capture(camera)
    segmentation = segment_object(
        observation, expected_W, layout=cell.layout, fixtures=fixtures, robot_parts=robot_parts(cell)
    )
    return Look(observation, segmentation.points_W, detector.detect(observation, segmentation.mask))


def record_look(recorder: Any, name: str, category: str, view: Look) -> None:
    """Log a look (camera images, the object's points, keypoints sized by confidence, confidence scalars)."""
    if recorder is None:
        return
    recorder.log_observation(view.observation)
    recorder.log_points(name, view.points_W)
    record_keypoints(recorder, name, category, view.keypoints)


def record_keypoints(recorder: Any, name: str, category: str, estimate: KeypointEstimate) -> None:
    """Log the seen keypoints of an estimate at world/perception/<name>, and each confidence at metrics/confidence."""
    if recorder is None:
        return
    seen = estimate.confidence > 0
    names = [keypoint for keypoint, shown in zip(estimate.names, seen) if shown]
    recorder.log_keypoints(name, category, names, estimate.p_W[seen], estimate.confidence[seen])
    for keypoint, confidence in estimate.confidence_of().items():
        recorder.log_scalar(f"confidence/{name}/{keypoint}", confidence)
