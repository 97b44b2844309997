"""The learned segmenter: per-pixel classes from RGB, depth and height above the table, then the instance.

The network labels each pixel background / mug / shoe at 160 x 120 (logits upsampled bilinearly).
The instance is a connected component of the category's pixels at the network resolution; its
points at the observation's resolution go through the geometric segmenter's filter (above the
table margin, over the table, outside known fixtures and robot parts), and among the components
whose centroid lies within search_radius_m of expected_W the one showing the largest area wins, as
in kpam_bt.perception.segmentation.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import torch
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

MIN_COMPONENT_PIXELS = 30  # at the network resolution: smaller components are noise
_LOADED: dict[tuple[str, str], "LearnedSegmenter"] = {}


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
            others = torch.cat([logits[:, :ours], logits[:, ours + 1 :]], dim=1).amax(dim=1, keepdim=True)
            # the category's logit margin over the best other class, upsampled (one map, not one per class)
            margin = F.interpolate(logits[:, ours : ours + 1] - others, size=frame.depth_m.shape, mode="bilinear", align_corners=False)
        labelled = margin[0, 0].numpy() >= 0
        count, components, stats, _ = cv2.connectedComponentsWithStats(labelled.astype(np.uint8), connectivity=8)
        s = observation.depth.shape[1] // frame.depth_m.shape[1]
        parts = [*fixture_parts(layout, tuple(fixtures)), *robot_parts]
        depth = np.nan_to_num(np.asarray(observation.depth, np.float32))
        fx_fy = observation.K[0, 0] * observation.K[1, 1]  # a pixel at depth z shows z^2 / (fx fy) square metres
        candidates = []
        for k in range(1, count):
            if stats[k, cv2.CC_STAT_AREA] < MIN_COMPONENT_PIXELS:
                continue
            mask = np.kron(components == k, np.ones((s, s), bool)) & (depth > 0)
            points_W = backproject(depth, observation.K, observation.X_WC, mask)
            keep = candidate_points(points_W, layout, parts, self.config)
            if keep.sum() < MIN_COMPONENT_PIXELS:
                continue
            rows, cols = np.nonzero(mask)
            mask[rows[~keep], cols[~keep]] = False
            area_m2 = float(np.sum(depth[mask].astype(float) ** 2) / fx_fy)
            candidates.append((area_m2, mask, points_W[keep]))
        where = f"camera '{observation.camera}'"
        if not candidates:
            raise ObjectNotFoundError(f"{where}: the learned segmenter sees no {category} above the table")
        near = candidates
        if expected_W is not None:
            near = [c for c in candidates if np.linalg.norm(c[2].mean(axis=0) - np.asarray(expected_W, float)) <= self.config.search_radius_m]
        if not near:
            centroids = [np.round(c[2].mean(axis=0), 3).tolist() for c in candidates]
            raise ObjectNotFoundError(
                f"{where}: no {category} within {self.config.search_radius_m} m of {np.round(expected_W, 3).tolist()} (seen at {centroids})"
            )
        _, mask, points_W = max(near, key=lambda c: c[0])
        return Segmentation(mask, points_W, points_W.mean(axis=0), observation.camera, len(candidates))

