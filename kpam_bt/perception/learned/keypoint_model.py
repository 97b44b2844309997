"""From an object's crop to camera-frame keypoints: the context a crop carries and the heads' decoding.

Training (validation, calibration) and the detector both decode through `decode`, so the numbers
on a model card are those of the detector.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from kpam_bt.perception.learned import inputs as prep
from kpam_bt.perception.learned.calibration import confidence_features
from kpam_bt.perception.learned.votes import decode_mankey, decode_votes, mankey_points_C


@dataclass(frozen=True, eq=False)
class CropContext:
    """A batch of crops: network inputs (B, 8, S, S), crop boxes (B, 3) as (u0, v0, side) in the frames'
    pixels, the frames' K (B, 3, 3), centroids c_C (B, 3) [m], mask pixel counts and border fractions (B,)."""

    inputs: torch.Tensor
    boxes: torch.Tensor
    K: torch.Tensor
    centroid_C: torch.Tensor
    mask_pixels: torch.Tensor
    border_fraction: torch.Tensor


def crop_context(
    frames: Sequence[prep.Frame], masks: Sequence[np.ndarray], boxes: Sequence[prep.CropBox],
    centroids_C: Sequence[np.ndarray], statistics: Sequence[tuple[int, float]],
) -> CropContext:
    """The crops of objects (one mask, box, centroid and inputs.mask_statistics per frame)."""
    x = [prep.keypoint_input(f, m, b, c, prep.CROP_SIZE) for f, m, b, c in zip(frames, masks, boxes, centroids_C)]
    return CropContext(
        torch.from_numpy(np.stack(x)),
        torch.tensor([[b.u0, b.v0, b.side] for b in boxes], dtype=torch.float64),
        torch.from_numpy(np.stack([f.K for f in frames])).double(),
        torch.from_numpy(np.stack(centroids_C)).double(),
        torch.tensor([s[0] for s in statistics]),
        torch.tensor([s[1] for s in statistics], dtype=torch.float32),
    )


@dataclass(frozen=True, eq=False)
class Decoded:
    """p_C (B, P, 3) [m]; spread_C (B, P, 3, 3) [m^2] and features (B, P, F) of the vote head (None for mankey);
    weights (B, P, h, w), the heatmaps' softmax."""

    p_C: torch.Tensor
    spread_C: torch.Tensor | None
    features: torch.Tensor | None
    weights: torch.Tensor


def decode(raw: torch.Tensor, head: str, count: int, context: CropContext) -> Decoded:
    """The camera-frame keypoints of the network's raw output for `count` keypoints."""
    scale = prep.XYZ_SCALE_PER_M
    if head == "votes":
        mean, spread, weights, _ = decode_votes(raw, context.inputs, count)
        features = confidence_features(spread, weights, mean, context.mask_pixels, context.border_fraction)
        p_C = context.centroid_C[:, None] + mean.double() / scale
        return Decoded(p_C, spread.double() / scale**2, features.double(), weights)
    g, depth, weights = decode_mankey(raw, count)
    p_C = mankey_points_C(g.double(), depth.double(), context.boxes, context.K, context.centroid_C, scale)
    return Decoded(p_C, None, None, weights)
