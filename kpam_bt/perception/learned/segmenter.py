"""The learned segmenter: per-pixel classes from RGB, depth and height above the table, then the instance.

The network labels each pixel background / mug / shoe at 160 x 120 (logits upsampled bilinearly).
The pixels of any object class (the logsumexp of the object classes' logits over the background's,
upsampled to the observation's resolution) are split into connected components. A component counts
as the asked-for category when its pixels' logit for that category beats every other object class
on average; near expected_W such components come first, but one the network mistook for another
category is still taken when no other is there (a small shoe held end-on at the fixed camera can
look like a mug: the robot knows which object it holds). Each component's points go through the geometric segmenter's
filter (above the table margin, over the table, outside known fixtures and robot parts); among the
components whose filtered centroid lies within search_radius_m of expected_W the one of the
category showing the largest area wins, joined by the components within fragment_gap_m of it (an object split by an
occluder), as in kpam_bt.perception.segmentation. The mask is the network's pixels of those
components (what the keypoint network saw in training: whole instance masks); the points are the
filtered ones (what the grasp planner may touch).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from scipy.spatial import cKDTree
from torch.nn import functional as F

from kpam_bt.perception.data.format import NETWORK_SIZE
from kpam_bt.perception.learned import checkpoint
from kpam_bt.perception.learned import inputs as prep
from kpam_bt.perception.learned.dataset import CLASSES
from kpam_bt.perception.learned.networks import inference_network
from kpam_bt.perception.pointcloud import backproject
from kpam_bt.perception.segmentation import (
    ObjectNotFoundError,
    Segmentation,
    SegmentationConfig,
    candidate_points,
    fixture_parts,
)
from kpam_bt.world.camera import Observation
from kpam_bt.world.fixtures import Part
from kpam_bt.world.layout import DEFAULT_LAYOUT, FIXTURE_NAMES, CellLayout

MIN_COMPONENT_PIXELS = 30  # at the network resolution (320 x 240): smaller components are noise
_LOADED: dict[tuple[str, str], "LearnedSegmenter"] = {}


@dataclass(frozen=True, eq=False)
class _Component:
    """One connected component of the category's pixels: its seen area [m^2], mask (observation pixels) and the
    points the robot's known geometry leaves of it (N, 3) [m]."""

    area_m2: float
    mask: np.ndarray
    points_W: np.ndarray
    ours: bool  # the network calls most of it the asked-for category rather than another one


def _with_fragments(seed: _Component, candidates: Sequence[_Component], gap_m: float) -> list[_Component]:
    """The seed and every component whose points come within gap_m of the ones chosen so far (the object split into
    pieces by an occluder, e.g. the fingers across a held shoe)."""
    chosen, rest = [seed], [c for c in candidates if c is not seed]
    while rest:
        tree = cKDTree(np.concatenate([c.points_W for c in chosen]))
        joining = [c for c in rest if np.min(tree.query(c.points_W)[0]) <= gap_m]
        if not joining:
            break
        chosen += joining
        rest = [c for c in rest if not any(c is j for j in joining)]
    return chosen


class LearnedSegmenter:
    """Segmentation by the learned network (one model for every category)."""

    source = "learned"

    def __init__(self, network: torch.jit.ScriptModule, path: Path, config: SegmentationConfig = SegmentationConfig()):
        self.network = network
        self.path = path
        self.config = config

    @classmethod
    def load(cls, path: str | Path | None = None) -> "LearnedSegmenter":
        """The segmenter of a checkpoint (None: the shipped one), loaded once per process and sha256."""
        path = Path(path) if path is not None else checkpoint.shipped_model_path("segmentation")
        loaded = checkpoint.load(path, "segmentation")
        key = (str(path.resolve()), loaded.sha256)
        if key not in _LOADED:
            c = loaded.contents
            if tuple(c.get("categories", ())) != CLASSES[1:]:
                raise checkpoint.ModelError(f"{path}: categories {c.get('categories')} are not this code's {list(CLASSES[1:])}")
            width, height = (n // prep.SEGMENTER_STRIDE for n in NETWORK_SIZE)
            _LOADED[key] = cls(inference_network(c["network"], c["state_dict"], (1, prep.SEGMENTER_CHANNELS, height, width)), path)
        return _LOADED[key]

    def _logits(self, frame: prep.Frame) -> torch.Tensor:
        x = torch.from_numpy(prep.segmenter_input(prep.segmenter_frame(frame)))[None]
        with torch.inference_mode():
            return self.network(x)

    def probabilities(self, observation: Observation) -> np.ndarray:
        """(classes, H, W) float32 class probabilities at the observation's resolution (background, then CATEGORY_IDS order)."""
        logits = self._logits(prep.network_frame(observation))
        with torch.inference_mode():
            up = F.interpolate(logits, size=observation.depth.shape, mode="bilinear", align_corners=False)
            return torch.softmax(up, dim=1)[0].numpy()

    def segment(
        self,
        observation: Observation,
        category: str,
        expected_W: np.ndarray | None = None,
        layout: CellLayout = DEFAULT_LAYOUT,
        fixtures: Sequence[str] = FIXTURE_NAMES,
        robot_parts: Sequence[Part] = (),
    ) -> Segmentation:
        """The `category` object's mask and points (see the module docstring); ObjectNotFoundError when none is seen."""
        if category not in CLASSES[1:]:
            raise ValueError(f"category '{category}' is none of {list(CLASSES[1:])}")
        frame = prep.network_frame(observation)
        ours = CLASSES.index(category)
        with torch.inference_mode():
            logits = self._logits(frame)
            # any object class over background (the margin), and ours over the other object classes, upsampled
            objects = torch.cat([logits[:, 1:ours], logits[:, ours + 1 :]], dim=1)
            maps = torch.cat(
                [torch.logsumexp(logits[:, 1:], dim=1, keepdim=True) - logits[:, :1], logits[:, ours : ours + 1] - objects.amax(dim=1, keepdim=True)],
                dim=1,
            )
            maps = F.interpolate(maps, size=observation.depth.shape, mode="bilinear", align_corners=False)[0].numpy()
        margin, ours_over_others = maps
        labelled = margin >= 0
        count, components, stats, _ = cv2.connectedComponentsWithStats(labelled.astype(np.uint8), connectivity=8)
        scale2 = (observation.depth.shape[1] / frame.depth_m.shape[1]) ** 2
        parts = [*fixture_parts(layout, tuple(fixtures)), *robot_parts]
        depth = np.nan_to_num(np.asarray(observation.depth, np.float32))
        fx_fy = observation.K[0, 0] * observation.K[1, 1]  # a pixel at depth z shows z^2 / (fx fy) square metres
        candidates = []
        for k in range(1, count):
            if stats[k, cv2.CC_STAT_AREA] < MIN_COMPONENT_PIXELS * scale2:
                continue
            mask = components == k
            points_W = backproject(depth, observation.K, observation.X_WC, mask)
            keep = candidate_points(points_W, layout, parts, self.config)
            if keep.sum() < MIN_COMPONENT_PIXELS * scale2:
                continue
            z = depth[mask & (depth > 0)].astype(float)[keep]
            ours_mostly = float(np.mean(ours_over_others[mask])) >= 0
            candidates.append(_Component(float(np.sum(z**2) / fx_fy), mask, points_W[keep], ours_mostly))
        where = f"camera '{observation.camera}'"
        if not candidates:
            raise ObjectNotFoundError(f"{where}: the learned segmenter sees no {category} above the table")
        near = candidates
        if expected_W is not None:
            near = [c for c in candidates if np.linalg.norm(c.points_W.mean(axis=0) - np.asarray(expected_W, float)) <= self.config.search_radius_m]
        if not near:
            centroids = [np.round(c.points_W.mean(axis=0), 3).tolist() for c in candidates]
            raise ObjectNotFoundError(
                f"{where}: no {category} within {self.config.search_radius_m} m of {np.round(expected_W, 3).tolist()} (seen at {centroids})"
            )
        chosen = _with_fragments(max(near, key=lambda c: (c.ours, c.area_m2)), candidates, self.config.fragment_gap_m)
        mask = np.logical_or.reduce([c.mask for c in chosen])
        points_W = np.concatenate([c.points_W for c in chosen])
        return Segmentation(mask, points_W, points_W.mean(axis=0), observation.camera, len(candidates))

