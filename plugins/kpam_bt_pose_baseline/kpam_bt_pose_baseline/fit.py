"""The pose fit of a reference instance's keypoints to detected ones: rigid (Kabsch) or similarity (Umeyama).

Given reference keypoints p_i (frame O of the reference instance) and detected keypoints q_i
(world frame W) with weights w_i > 0, find the rotation R, translation t and, optionally, the
uniform scale s > 0 minimising

    E(s, R, t) = sum_i w_i || s R p_i + t - q_i ||^2.

With centroids p0 = sum w p / sum w, q0 likewise, the optimal rotation is Kabsch's for the
centred points (independent of s; SciPy's `Rotation.align_vectors`), the optimal scale
s = sum w (R (p - p0)) . (q - q0) / sum w ||p - p0||^2 (Umeyama, 1991), and t = q0 - s R p0.
The fitted frame X_WO = [R, t] is where the reference's frame O lands; with a scale the
reference's keypoints land at X_WO (s p), so s tells how much larger the detected object is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from kpam_bt.errors import KpamBtError
from kpam_bt.transforms import make_X

MIN_SPREAD_RATIO = 0.05
"""Second over first singular value of the centred reference points below which they count as collinear
(the rotation about their line would be left to noise)."""


class DegenerateFitError(KpamBtError):
    """Too few keypoints, or keypoints on one line: the fit leaves the pose undetermined."""


@dataclass(frozen=True)
class PoseFit:
    """A fitted pose: X_WO (4x4, rigid), the uniform scale (1.0 for a rigid fit) and the weighted RMS residual.

    rms_m = sqrt(sum w ||s R p + t - q||^2 / sum w) [m].
    """

    X_WO: np.ndarray
    scale: float
    rms_m: float


def fit_pose(p_O: np.ndarray, q_W: np.ndarray, weights: np.ndarray | None = None, *, with_scale: bool = False) -> PoseFit:
    """The rigid (or, `with_scale`, similarity) transform taking reference points `p_O` (N, 3) onto `q_W` (N, 3).

    Raises `DegenerateFitError` for fewer than three points or points on one line.
    """
    p_O, q_W = np.asarray(p_O, float).reshape(-1, 3), np.asarray(q_W, float).reshape(-1, 3)
    w = np.ones(len(p_O)) if weights is None else np.asarray(weights, float).reshape(-1)
    if not (len(p_O) == len(q_W) == len(w)):
        raise ValueError(f"{len(p_O)} reference points, {len(q_W)} detected points and {len(w)} weights")
    if len(p_O) < 3:
        raise DegenerateFitError(f"a pose fit needs three or more keypoints, got {len(p_O)}")
    if np.any(w <= 0.0) or not np.all(np.isfinite(w)):
        raise ValueError(f"weights must be positive and finite, got {w}")
    w = w / w.sum()
    p0, q0 = w @ p_O, w @ q_W
    p_c, q_c = p_O - p0, q_W - q0
    sigma = np.linalg.svd(p_c * np.sqrt(w)[:, None], compute_uv=False)
    if sigma[1] < MIN_SPREAD_RATIO * sigma[0]:
        raise DegenerateFitError("the keypoints lie on one line: the rotation about it is undetermined")
    rotation, _ = Rotation.align_vectors(q_c, p_c, weights=w)
    R = rotation.as_matrix()
    scale = float(w @ np.einsum("ij,ij->i", p_c @ R.T, q_c) / (w @ np.einsum("ij,ij->i", p_c, p_c))) if with_scale else 1.0
    if scale <= 0.0:
        raise DegenerateFitError(f"the best uniform scale is {scale:.3g}: the keypoints do not match the reference's shape")
    t = q0 - scale * R @ p0
    residual = scale * p_O @ R.T + t - q_W
    rms_m = float(np.sqrt(w @ np.einsum("ij,ij->i", residual, residual)))
    return PoseFit(make_X(R, t), scale, rms_m)
