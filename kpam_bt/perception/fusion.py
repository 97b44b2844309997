"""Fusion of the keypoint estimates of one (unmoved) object from several views.

Two rules, chosen by what the views carry:

- with a predicted covariance (a network detector): information-form fusion, per keypoint;
- without one (the oracle stage): the confidence-weighted mean with noisy-OR confidences.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from kpam_bt.perception.keypoints import KeypointEstimate

COVARIANCE_FLOOR_M = 0.002  # [m] isotropic standard deviation added to every predicted covariance
CONFIDENCE_FLOOR = 0.1  # [1] views less confident than this in a keypoint do not move its fused position


def fuse(
    estimates: Sequence[KeypointEstimate],
    *,
    confidence_floor: float = CONFIDENCE_FLOOR,
    covariance_floor_m: float = COVARIANCE_FLOOR_M,
) -> KeypointEstimate:
    """One estimate from several views of the same object standing still between them.

    The keypoint names must be the same set in every estimate (rows follow the first one's order).
    Either every estimate carries ``covariance_W`` or none does. A keypoint no view saw (every
    confidence 0) keeps confidence 0 and a NaN position.

    With covariances, per keypoint over the views i whose confidence c_i >= `confidence_floor`
    (when none reaches it: the single most confident view), each view's covariance S_i (3x3)
    regularised as S_i + s^2 I with s = `covariance_floor_m` (a network's covariance can be
    overconfident or singular)::

        W_i = c_i S_i^-1                           (the view's information, scaled by its confidence)
        p   = (sum_i W_i)^-1 sum_i W_i p_i         (information-weighted mean)
        S   = (sum_i W_i)^-1                       (its covariance)
        c   = max_i c_i                            (the confidence of the best view)

    A view whose covariance is large along some direction barely moves the result along it. The
    confidence is calibrated, c_i = P(error_i <= 2 cm); noisy-OR, 1 - prod_i (1 - c_i), would treat
    the views' failures as independent, but the views of a round fail together (the same hidden
    handle, the same ambiguous shape), so two views at 0.6 would claim 0.84 for what neither saw
    well. The information-weighted mean is at least as good as its best view when the covariances
    are right, so the best view's confidence is a lower bound we can stand by.

    Without covariances, per keypoint over the views with c_i > 0::

        p = sum_i c_i p_i / sum_i c_i              (confidence-weighted mean)
        c = 1 - prod_i (1 - c_i)                   (noisy-OR: seen if any view saw it)

    The oracle's confidence is visibility, not a probability of being right, and its views do see
    independently what another one missed. In both rules the weights are the views' raw
    confidences, so fuse every view at once rather than fusing a fused estimate again.
    """
    if not estimates:
        raise ValueError("fuse needs at least one estimate")
    names = estimates[0].names
    for estimate in estimates[1:]:
        if set(estimate.names) != set(names):
            raise ValueError(f"cannot fuse estimates of different keypoints: {names} and {estimate.names}")
    with_covariance = [estimate.covariance_W is not None for estimate in estimates]
    if any(with_covariance) and not all(with_covariance):
        raise ValueError("cannot fuse estimates with and without covariance_W: " + ", ".join(e.source for e in estimates))
    rows = [np.array([estimate.index(name) for name in names]) for estimate in estimates]
    c = np.stack([estimate.confidence[row] for estimate, row in zip(estimates, rows)])  # (views, N)
    p = np.stack([estimate.p_W[row] for estimate, row in zip(estimates, rows)])  # (views, N, 3)
    cameras = "+".join(estimate.camera for estimate in estimates)
    if all(with_covariance):
        S = np.stack([estimate.covariance_W[row] for estimate, row in zip(estimates, rows)])  # (views, N, 3, 3)
        p_W, covariance_W, confidence = _information_form(p, S, c, confidence_floor, covariance_floor_m)
        return KeypointEstimate(names, p_W, confidence, "fused", cameras, None, covariance_W)
    weight_sum = c.sum(axis=0)
    seen = weight_sum > 0
    p_W = np.full((len(names), 3), np.nan)
    p_W[seen] = np.einsum("vn,vnk->nk", c[:, seen], np.nan_to_num(p[:, seen])) / weight_sum[seen, None]
    confidence = 1.0 - np.prod(1.0 - c, axis=0)
    return KeypointEstimate(names, p_W, confidence, "fused", cameras, None)


def _information_form(
    p: np.ndarray, S: np.ndarray, c: np.ndarray, confidence_floor: float, covariance_floor_m: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions (N, 3), covariances (N, 3, 3) and confidences (N,) from views p (V, N, 3), S (V, N, 3, 3), c (V, N)."""
    count = p.shape[1]
    p_W = np.full((count, 3), np.nan)
    covariance_W = np.full((count, 3, 3), np.nan)
    confidence = np.zeros(count)
    for k in range(count):
        if not np.any(c[:, k] > 0):
            continue
        views = np.flatnonzero(c[:, k] >= confidence_floor)
        if len(views) == 0:
            views = np.array([int(np.argmax(c[:, k]))])
        information = np.zeros((3, 3))
        weighted = np.zeros(3)
        for i in views:
            W_i = c[i, k] * np.linalg.inv(S[i, k] + covariance_floor_m**2 * np.eye(3))
            information += W_i
            weighted += W_i @ p[i, k]
        covariance_W[k] = np.linalg.inv(information)
        p_W[k] = covariance_W[k] @ weighted
        confidence[k] = float(c[views, k].max())
    return p_W, covariance_W, confidence
