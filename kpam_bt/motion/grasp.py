"""Keypoint-guided grasp planning on a segmented point cloud (the kPAM paper's "Robot Grasping").

The keypoints say which part to grasp (a mug's rim away from its handle, a shoe's heel counter;
kpam_bt.motion.grasp_candidates); local geometry from the point cloud alone says how
(kpam_bt.motion.grasp_evaluation: antipodal normals, points between the pads, finger and hand
clearance, no table contact). Candidates that pass are scored, ranked (by the caller's `rank`
first, where given, then by score) and, best first, checked with the caller's `reachable`
callback (e.g. IK) until `max_grasps` are found.

Score (higher is better), every term in [0, 1]:

    score = w_antipodal * alignment + w_support * min(contacts / (2 * min_contacts), 1)
          + w_handle * min(handle distance / handle_far_m, 1)        (mugs only)
          + w_from_above * max(0, -z_G . z_W) + w_narrow * (1 - opening / max_opening)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from kpam_bt.errors import UserInputError, choices
from kpam_bt.motion.grasp_candidates import (
    MUG_KEYPOINTS,
    SHOE_KEYPOINTS,
    SamplingConfig,
    mug_candidates,
    require_keypoints,
    shoe_candidates,
)
from kpam_bt.motion.grasp_evaluation import Evaluation, EvaluationConfig, evaluate_candidate
from kpam_bt.motion.grasp_hand import HandGeometry
from kpam_bt.perception.normals import estimate_normals
from kpam_bt.transforms import make_X

CATEGORIES = ("mug", "shoe")
X_GGflipped = make_X(np.diag([-1.0, -1.0, 1.0]))  # the same parallel grasp, hand turned by pi about z


@dataclass(frozen=True)
class Grasp:
    """One grasp: X_WG (4x4, frame G as in kpam_bt.motion.grasp_hand) and how far to open and close."""

    X_WG: np.ndarray
    width_m: float  # the object's width between the contacts: the fingers close on this
    opening_m: float  # how far to open before the approach
    score: float
    kind: str  # 'rim_top_down', 'rim_side', 'body_across', 'heel_pinch'
    pregrasp_distance_m: float

    @property
    def X_WGpregrasp(self) -> np.ndarray:
        """The pregrasp: X_WG moved back along its approach axis (-z_G) by pregrasp_distance_m."""
        return self.X_WG @ make_X(p=[0.0, 0.0, -self.pregrasp_distance_m])


@dataclass(frozen=True)
class ScoreWeights:
    antipodal: float = 1.0
    support: float = 0.5
    handle: float = 0.5
    from_above: float = 0.3
    narrow: float = 0.2
    handle_far_m: float = 0.08


@dataclass(frozen=True)
class GraspPlannerConfig:
    hand: HandGeometry = field(default_factory=HandGeometry)
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    weights: ScoreWeights = field(default_factory=ScoreWeights)
    normal_neighbours: int = 24
    max_points: int = 8000  # larger clouds are subsampled to this many points
    min_points: int = 50  # fewer points than this give no grasps
    max_grasps: int = 10
    pregrasp_distance_m: float = 0.1
    min_handle_distance_m: float = 0.035  # mug contacts closer than this to handle_center are refused


def _score(evaluation: Evaluation, handle_W: np.ndarray | None, config: GraspPlannerConfig) -> float:
    w = config.weights
    score = w.antipodal * evaluation.normal_alignment
    score += w.support * min(evaluation.contact_points / (2 * config.evaluation.min_contact_points), 1.0)
    score += w.from_above * max(0.0, -float(evaluation.X_WG[2, 2]))
    score += w.narrow * (1.0 - evaluation.opening_m / config.hand.max_opening_m)
    if handle_W is not None:
        score += w.handle * min(_handle_distance_m(evaluation, handle_W) / w.handle_far_m, 1.0)
    return score


def _handle_distance_m(evaluation: Evaluation, handle_W: np.ndarray) -> float:
    return min(float(np.linalg.norm(contact - handle_W)) for contact in evaluation.contacts_W)


def plan_grasps(
    category: str,
    points_W: np.ndarray,
    keypoints_W: dict[str, np.ndarray],
    *,
    table_z_m: float = 0.0,
    reachable: Callable[[np.ndarray], bool] | None = None,
    pregrasp_reachable: Callable[[np.ndarray], bool] | None = None,
    rank: Callable[[np.ndarray], float] | None = None,
    config: GraspPlannerConfig = GraspPlannerConfig(),
    rng: np.random.Generator | None = None,
) -> list[Grasp]:
    """Grasps of the object seen as `points_W` (N, 3) [m], best first; empty when none passes.

    `reachable(X_WG)` is asked for the grasp and `pregrasp_reachable` (default: `reachable`) for its
    pregrasp (both must pass); when either refuses, the same grasp with the hand turned by pi about
    its approach axis is tried. `rank(X_WG)`, where given, orders the candidates before their score
    does (lowest first; it must give a grasp and its turned twin the same rank), so that the tests
    run only until `max_grasps` of the best-ranked pass. `rng` only subsamples clouds larger than
    `config.max_points` and phases the sampled azimuths.
    """
    if category not in CATEGORIES:
        raise UserInputError(f"plan_grasps: category '{category}' has no grasp strategy {choices(CATEGORIES)}")
    require_keypoints(category, keypoints_W, MUG_KEYPOINTS if category == "mug" else SHOE_KEYPOINTS)
    rng = np.random.default_rng(0) if rng is None else rng
    points_W = np.asarray(points_W, dtype=float).reshape(-1, 3)
    points_W = points_W[np.all(np.isfinite(points_W), axis=1)]
    if len(points_W) < config.min_points:
        return []
    if len(points_W) > config.max_points:
        points_W = points_W[rng.choice(len(points_W), config.max_points, replace=False)]
    normals_W = estimate_normals(points_W, config.normal_neighbours)

    if category == "mug":
        candidates = mug_candidates(points_W, keypoints_W, config.sampling, rng)
        handle_W = np.asarray(keypoints_W["handle_center"], float)
    else:
        candidates = shoe_candidates(points_W, keypoints_W, config.sampling)
        handle_W = None

    scored: list[tuple[float, Evaluation]] = []
    for candidate in candidates:
        evaluation = evaluate_candidate(
            candidate, points_W, normals_W, table_z_m=table_z_m, hand=config.hand, config=config.evaluation
        )
        if evaluation is None:
            continue
        if handle_W is not None and _handle_distance_m(evaluation, handle_W) < config.min_handle_distance_m:
            continue
        scored.append((_score(evaluation, handle_W, config), evaluation))
    if rank is None:
        scored.sort(key=lambda item: -item[0])
    else:
        scored.sort(key=lambda item: (rank(item[1].X_WG), -item[0]))

    pregrasp_reachable = pregrasp_reachable or reachable
    grasps: list[Grasp] = []
    for score, evaluation in scored:
        for X_WG in (evaluation.X_WG, evaluation.X_WG @ X_GGflipped):
            grasp = Grasp(
                X_WG=X_WG,
                width_m=evaluation.width_m,
                opening_m=evaluation.opening_m,
                score=score,
                kind=evaluation.kind,
                pregrasp_distance_m=config.pregrasp_distance_m,
            )
            if (reachable is None or reachable(grasp.X_WG)) and (
                pregrasp_reachable is None or pregrasp_reachable(grasp.X_WGpregrasp)
            ):
                grasps.append(grasp)
                break
        if len(grasps) == config.max_grasps:
            break
    return grasps
