"""Pinhole projection and back-projection between pixels with metric depth and world points.

Camera frame C follows OpenCV: z forward (optical axis), x right, y down; pixel (u, v) has u along
image columns, v along rows, integer values at pixel centres. With K = [[fx, 0, cx], [0, fy, cy],
[0, 0, 1]] a point p_C = (x, y, z) lands at u = fx x / z + cx, v = fy y / z + cy, and ``depth`` is z
(distance along the optical axis, not along the ray).
"""

from __future__ import annotations

import numpy as np

from kpam_bt.transforms import inv, transform_points


def project(points_W: np.ndarray, K: np.ndarray, X_WC: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) as (u, v) and depths z (N,) [m] of world points (N, 3); z <= 0 is behind the camera."""
    p_C = transform_points(inv(X_WC), np.atleast_2d(points_W))
    z = p_C[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.column_stack([K[0, 0] * p_C[:, 0] / z + K[0, 2], K[1, 1] * p_C[:, 1] / z + K[1, 2]])
    return uv, z


def backproject(depth: np.ndarray, K: np.ndarray, X_WC: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """World points (N, 3) of every valid pixel (finite depth > 0, and inside mask when given), row-major order."""
    valid = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        valid &= mask.astype(bool)
    v, u = np.nonzero(valid)
    z = depth[v, u].astype(float)
    p_C = np.column_stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z])
    return transform_points(X_WC, p_C)
