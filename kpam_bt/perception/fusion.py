"""Confidence-weighted fusion of keypoint estimates of one (unmoved) object from several views."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from kpam_bt.perception.keypoints import KeypointEstimate


def fuse(estimates: Sequence[KeypointEstimate]) -> KeypointEstimate:
    """One estimate from several views of the same object standing still between them.

    Per keypoint k over the views i with confidence c_i > 0 (zero-confidence views are ignored):

        p_k = sum_i c_i p_ik / sum_i c_i          (confidence-weighted mean)
        c_k = 1 - prod_i (1 - c_i)                (noisy-OR: seen if any view saw it)

    A keypoint no view saw keeps confidence 0 and a NaN position. The weights are the raw
    confidences, so fuse every view at once rather than fusing a fused estimate again. The
    keypoint names must be the same set in every estimate (rows follow the first one's order).
    """
    if not estimates:
        raise ValueError("fuse needs at least one estimate")
    names = estimates[0].names
    for estimate in estimates[1:]:
        if set(estimate.names) != set(names):
            raise ValueError(f"cannot fuse estimates of different keypoints: {names} and {estimate.names}")
    rows = [np.array([estimate.index(name) for name in names]) for estimate in estimates]
    c = np.stack([estimate.confidence[row] for estimate, row in zip(estimates, rows)])  # (views, N)
    p = np.stack([estimate.p_W[row] for estimate, row in zip(estimates, rows)])  # (views, N, 3)
    weight_sum = c.sum(axis=0)
    seen = weight_sum > 0
    p_W = np.full((len(names), 3), np.nan)
    p_W[seen] = np.einsum("vn,vnk->nk", c[:, seen], np.nan_to_num(p[:, seen])) / weight_sum[seen, None]
    confidence = 1.0 - np.prod(1.0 - c, axis=0)
    cameras = "+".join(estimate.camera for estimate in estimates)
    return KeypointEstimate(names, p_W, confidence, "fused", cameras, None)
