"""Geometric instance segmentation of the one object on the table, from depth alone.

The robot knows the cell's static geometry (table plane, fixtures, its own links), so the object
is what is left: back-project the depth image to world points, keep those above the table top
(z = 0) by a margin and inside the workspace, drop those inside a known fixture or robot part,
cluster the rest into connected components of a voxel grid, and take the cluster near where the
object is expected that shows the largest surface area, with the fragments self-occlusion split
off it. It never reads the simulator's segmentation image (ground truth).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache

import numpy as np
from scipy.ndimage import binary_dilation
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from kpam_bt.errors import KpamBtError
from kpam_bt.perception.pointcloud import backproject
from kpam_bt.transforms import inv, make_X, transform_points
from kpam_bt.world.camera import Observation
from kpam_bt.world.fixtures import FIXTURE_PARTS, Part
from kpam_bt.world.layout import DEFAULT_LAYOUT, FIXTURE_NAMES, CellLayout


class ObjectNotFoundError(KpamBtError):
    """No point cluster big enough lies near where the object was expected (the view missed it)."""


@dataclass(frozen=True)
class SegmentationConfig:
    table_margin_m: float = 0.006  # points below z = margin are table (depth noise lifts some above 0)
    workspace_height_m: float = 0.70  # points above the table top higher than this are ignored
    part_margin_m: float = 0.008  # points this close outside a fixture or robot part belong to it
    voxel_m: float = 0.005  # edge of the clustering grid's cells
    link_voxels: float = 2.5  # occupied cells closer than this many edges (centre to centre) are connected
    min_cluster_points: int = 80  # smaller clusters are noise or fragments
    fragment_gap_m: float = 0.06  # a cluster bordering the object in the image and this close in 3D is part of it
    search_radius_m: float = 0.20  # distance from the expected point within which the object's centroid lies


@dataclass(frozen=True, eq=False)
class Segmentation:
    """The object's pixels and points in one observation.

    mask: HxW bool, the object's pixels. points_W: (M, 3) [m], the object's points, row-major
    pixel order (as ``mask``'s True pixels). centroid_W: (3,) their mean. camera: the camera name.
    cluster_count: how many clusters above min_cluster_points the view held (1 = only the object).
    """

    mask: np.ndarray
    points_W: np.ndarray
    centroid_W: np.ndarray
    camera: str
    cluster_count: int


def box_part(lower_W: np.ndarray, upper_W: np.ndarray) -> Part:
    """A world-axis-aligned box part from its corners, e.g. a robot link's AABB from pybullet's getAABB."""
    lower_W, upper_W = np.asarray(lower_W, float), np.asarray(upper_W, float)
    return Part(make_X(p=0.5 * (lower_W + upper_W)), half_extents_m=tuple(0.5 * (upper_W - lower_W)))


@cache
def fixture_parts(layout: CellLayout = DEFAULT_LAYOUT, names: tuple[str, ...] = FIXTURE_NAMES) -> tuple[Part, ...]:
    """The primitives of the named fixtures, as the cell builds them (known geometry, not object ground truth)."""
    return tuple(part for name in names for part in FIXTURE_PARTS[name](layout))


def inside_part(points_W: np.ndarray, part: Part, margin_m: float) -> np.ndarray:
    """Which points (N, 3) lie inside the part (a box, or a cylinder along its z axis) grown by margin_m."""
    p_P = transform_points(inv(part.X_WP), points_W)
    if part.half_extents_m is not None:
        return np.all(np.abs(p_P) <= np.asarray(part.half_extents_m) + margin_m, axis=1)
    radial = np.hypot(p_P[:, 0], p_P[:, 1])
    along = np.abs(p_P[:, 2]) <= 0.5 * part.cylinder_length_m + margin_m
    return (radial <= part.cylinder_radius_m + margin_m) & along


def candidate_points(
    points_W: np.ndarray, layout: CellLayout, parts: Sequence[Part], config: SegmentationConfig
) -> np.ndarray:
    """Which points are above the table, over it, below the workspace ceiling and outside every known part."""
    keep = (points_W[:, 2] > config.table_margin_m) & (points_W[:, 2] < config.workspace_height_m)
    rows = np.flatnonzero(keep)
    above_W = points_W[rows]
    table = layout.table
    inside = np.all(np.abs(above_W[:, :2] - np.asarray(table.center_xy)) <= 0.5 * np.asarray(table.size_xy), axis=1)
    for part in parts:
        inside[inside] &= ~inside_part(above_W[inside], part, config.part_margin_m)
    keep[rows] = inside
    return keep


def _voxel_clusters(points_W: np.ndarray, config: SegmentationConfig) -> tuple[np.ndarray, int]:
    """A cluster label per point: connected components of the occupied voxels (cells within link_voxels)."""
    cells = np.floor(points_W / config.voxel_m).astype(np.int64)
    cells -= cells.min(axis=0)
    extent = cells.max(axis=0) + 1
    keys, point_cell = np.unique((cells[:, 0] * extent[1] + cells[:, 1]) * extent[2] + cells[:, 2], return_inverse=True)
    occupied = np.column_stack([keys // (extent[1] * extent[2]), keys // extent[2] % extent[1], keys % extent[2]])
    pairs = cKDTree(occupied).query_pairs(config.link_voxels, output_type="ndarray")
    n = len(occupied)
    graph = coo_matrix((np.ones(len(pairs), dtype=np.int8), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    count, cell_label = connected_components(graph, directed=False)
    return cell_label[point_cell.reshape(-1)], count


def segment_object(
    observation: Observation,
    expected_W: np.ndarray | None = None,
    config: SegmentationConfig = SegmentationConfig(),
    layout: CellLayout = DEFAULT_LAYOUT,
    fixtures: Sequence[str] = FIXTURE_NAMES,
    robot_parts: Sequence[Part] = (),
) -> Segmentation:
    """The object's mask and points in one RGB-D observation (depth only; never its segmentation image).

    expected_W: where the object should be, (3,) [m] (e.g. a few cm above layout.object_start's
    centre, or the centroid of an earlier segmentation); the object is the cluster showing the
    largest area [m^2] whose centroid lies within config.search_radius_m of it (anywhere when None).
    fixtures: the fixtures standing in the cell; robot_parts: boxes the robot occupies now (e.g.
    ``box_part(*p.getAABB(robot, link))`` per link), empty to skip. Raises ObjectNotFoundError.
    """
    depth = observation.depth
    valid = np.isfinite(depth) & (depth > 0)
    points_W = backproject(depth, observation.K, observation.X_WC, valid)
    keep = candidate_points(points_W, layout, [*fixture_parts(layout, tuple(fixtures)), *robot_parts], config)
    kept_W = points_W[keep]
    where = f"camera '{observation.camera}'"
    if len(kept_W) < config.min_cluster_points:
        raise ObjectNotFoundError(f"{where}: only {len(kept_W)} points above the table outside the fixtures")
    label, count = _voxel_clusters(kept_W, config)
    big = np.flatnonzero(np.bincount(label, minlength=count) >= config.min_cluster_points)
    # A pixel at depth z shows about z^2 / (fx fy) square metres: clusters compare by seen area, not pixel count,
    # so a small thing near the camera does not outweigh the object behind it.
    z = depth[valid][keep].astype(float)
    area_m2 = np.bincount(label, weights=z**2 / (observation.K[0, 0] * observation.K[1, 1]), minlength=count)
    centroids = np.array([kept_W[label == k].mean(axis=0) for k in big]).reshape(-1, 3)
    candidates = big
    if expected_W is not None:
        candidates = big[np.linalg.norm(centroids - np.asarray(expected_W, float), axis=1) <= config.search_radius_m]
    if len(candidates) == 0:
        near = "" if expected_W is None else f" within {config.search_radius_m} m of {np.round(expected_W, 3).tolist()}"
        raise ObjectNotFoundError(
            f"{where}: no cluster of >= {config.min_cluster_points} points{near} "
            f"(cluster centroids: {np.round(centroids, 3).tolist()})"
        )
    rows, cols = np.nonzero(valid)
    label_image = np.full(depth.shape, -1)
    label_image[rows[keep], cols[keep]] = label
    chosen = _with_fragments(label_image, kept_W, label, int(candidates[np.argmax(area_m2[candidates])]), config)
    mask = np.isin(label_image, chosen)
    object_W = kept_W[np.isin(label, chosen)]
    return Segmentation(mask, object_W, object_W.mean(axis=0), observation.camera, len(big))


def _with_fragments(
    label_image: np.ndarray, kept_W: np.ndarray, label: np.ndarray, seed: int, config: SegmentationConfig
) -> list[int]:
    """The seed cluster and every cluster that touches it in the image and comes within fragment_gap_m of it in 3D.

    Self-occlusion splits an object in depth: a mug handle seen edge-on stands a hole's width in
    front of the body, its joins hidden behind it, yet its pixels border the body's.
    """
    chosen = [seed]
    tree = cKDTree(kept_W[label == seed])
    while True:
        rows, cols = np.nonzero(np.isin(label_image, chosen))
        top, left = max(rows.min() - 3, 0), max(cols.min() - 3, 0)
        window = label_image[top : rows.max() + 4, left : cols.max() + 4]
        ring = binary_dilation(np.isin(window, chosen), iterations=2)
        touching = set(np.unique(window[ring]).tolist()) - {-1, *chosen}
        new = [k for k in sorted(touching) if np.min(tree.query(kept_W[label == k])[0]) <= config.fragment_gap_m]
        if not new:
            return chosen
        chosen += new
        tree = cKDTree(kept_W[np.isin(label, chosen)])
