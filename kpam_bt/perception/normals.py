"""Surface normals of a point cloud by local principal component analysis.

For each point p_i, the normal is the eigenvector of the smallest eigenvalue of the covariance
of its k nearest neighbours,

    C_i = (1/k) sum_j (p_j - c_i)(p_j - c_i)^T,   c_i = (1/k) sum_j p_j,

i.e. the direction in which the neighbourhood is thinnest. The normals are unoriented (n and -n
are the same answer): a cloud from one or two cameras has no reliable inside/outside, and the
grasp planner only needs |n . axis|.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def estimate_normals(points: np.ndarray, neighbours: int = 24) -> np.ndarray:
    """Unit normals (N, 3) of `points` (N, 3) [m] from their `neighbours` nearest neighbours.

    Fewer than 3 points give an (N, 3) array of NaNs: a plane needs three points.
    """
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    if len(points) < 3:
        return np.full(points.shape, np.nan)
    k = min(neighbours, len(points))
    _, index = cKDTree(points).query(points, k=k)
    local = points[index]  # (N, k, 3)
    local = local - local.mean(axis=1, keepdims=True)
    covariance = np.einsum("nki,nkj->nij", local, local) / k
    _, eigenvectors = np.linalg.eigh(covariance)  # eigenvalues ascending
    return eigenvectors[:, :, 0]
