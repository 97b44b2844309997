"""Obstacles as perception knows them: the convex hull of what a camera saw of an object.

`perceived_hull_W` turns a segmented cloud (world frame) into the vertices of a convex collision
proxy for the path checker (`PathChecker.set_obstacle`, or `AttachedBody.vertices_O` once held):

1. the finite points, plus optional extra points (e.g. the keypoints, some of which the network
   regresses where the camera saw nothing);
2. a copy of each of them on the support plane z = support_z_m the object stood on, since a camera
   above never sees the underside (None: the object stood on nothing, e.g. it is in the hand);
3. the convex hull's vertices, each pushed inflate_m outwards from their centroid (depth noise
   and the unseen far side).

A flat cloud (every point within FLAT_M of one plane, e.g. a box's one visible face with no support
plane) has no volume for a hull; rather than fail, it is given a thickness: each point is copied
max(inflate_m, FLAT_M) to both sides of that plane before the hull is taken. A cloud with fewer
than MIN_POINTS finite points, or one with no extent in two directions (a line or a spot), raises
PerceivedHullError.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from kpam_bt.errors import KpamBtError

MIN_POINTS = 10  # fewer finite points than this are not an object
FLAT_M = 5e-4  # a cloud thinner than this [m] across its thinnest direction is flat


class PerceivedHullError(KpamBtError):
    """A cloud too small or too degenerate to give a convex hull."""


def perceived_hull_W(
    points_W: np.ndarray,
    support_z_m: float | None = 0.0,
    inflate_m: float = 0.005,
    extra_points_W: np.ndarray | None = None,
) -> np.ndarray:
    """The vertices (M, 3) [m] of the convex proxy of a segmented cloud points_W (N, 3), world frame.

    support_z_m: the height of the surface the object stood on [m] (None: not on one).
    inflate_m: how far each hull vertex is pushed out from the vertices' centroid [m].
    extra_points_W: (K, 3) more points the hull must contain (non-finite rows are dropped).
    """
    points_W = np.asarray(points_W, dtype=float).reshape(-1, 3)
    points_W = points_W[np.all(np.isfinite(points_W), axis=1)]
    if len(points_W) < MIN_POINTS:
        raise PerceivedHullError(f"a perceived hull needs at least {MIN_POINTS} finite points, got {len(points_W)}")
    cloud_W = points_W
    if extra_points_W is not None:
        extra_W = np.asarray(extra_points_W, dtype=float).reshape(-1, 3)
        cloud_W = np.vstack([cloud_W, extra_W[np.all(np.isfinite(extra_W), axis=1)]])
    if support_z_m is not None:
        cloud_W = np.vstack([cloud_W, np.column_stack([cloud_W[:, :2], np.full(len(cloud_W), support_z_m)])])
    hull_W = _hull_vertices(_thickened_if_flat(cloud_W, inflate_m))
    centroid_W = hull_W.mean(axis=0)
    outward = hull_W - centroid_W
    return hull_W + inflate_m * outward / np.maximum(np.linalg.norm(outward, axis=1, keepdims=True), 1e-9)


def _thickened_if_flat(cloud_W: np.ndarray, inflate_m: float) -> np.ndarray:
    """The cloud, or for a flat one, two copies of it shifted to either side of its plane."""
    centred = cloud_W - cloud_W.mean(axis=0)
    _, _, directions = np.linalg.svd(centred, full_matrices=False)  # rows: principal directions, widest first
    extents = np.ptp(centred @ directions.T, axis=0)
    if extents[1] < FLAT_M:
        raise PerceivedHullError(
            f"a perceived hull needs a cloud spread in at least two directions; this one spans "
            f"{1000 * extents[0]:.1f} x {1000 * extents[1]:.2f} x {1000 * extents[2]:.2f} mm"
        )
    if extents[2] >= FLAT_M:
        return cloud_W
    offset_W = max(inflate_m, FLAT_M) * directions[2]
    return np.vstack([cloud_W + offset_W, cloud_W - offset_W])


def _hull_vertices(cloud_W: np.ndarray) -> np.ndarray:
    try:
        return cloud_W[ConvexHull(cloud_W).vertices]
    except QhullError as error:  # a cloud that passed the flatness test yet is degenerate to qhull
        raise PerceivedHullError(f"the convex hull of {len(cloud_W)} points failed: {error}") from error
