"""The perceived hull of a segmented cloud: it covers what the camera saw and the unseen part down to
the support plane, is inflated as asked, copes with a flat cloud, and refuses too little or a line;
on a rendered mug it covers the mug's true keypoints from above and reaches the table."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from kpam_bt import registry
from kpam_bt.errors import KpamBtError
from kpam_bt.motion.obstacles import PerceivedHullError, perceived_hull_W
from kpam_bt.perception.segmentation import segment_object
from kpam_bt.transforms import transform_points
from kpam_bt.world.camera import CameraConfig, CameraIntrinsics
from kpam_bt.world.cell import Cell
from kpam_bt.world.objects.asset import load_asset


def inside(hull_W: np.ndarray, points_W: np.ndarray, tolerance_m: float = 1e-9) -> np.ndarray:
    """Which points lie in the convex hull of hull_W (in 2D or 3D, by the dimension of the rows)."""
    equations = ConvexHull(hull_W).equations  # rows [n, d]: n . x + d <= 0 inside
    return np.all(points_W @ equations[:, :-1].T + equations[:, -1] <= tolerance_m, axis=1)


def box_seen_from_above(rng: np.random.Generator) -> np.ndarray:
    """Points on the top face (its corners too) and the upper half of the four sides of a 6 x 4 x 10 cm box on z = 0."""
    top = np.column_stack([rng.uniform(-0.03, 0.03, 200), rng.uniform(-0.02, 0.02, 200), np.full(200, 0.10)])
    sides = []
    for axis, half in ((0, 0.03), (1, 0.02)):
        for sign in (-1, 1):
            side = np.column_stack([rng.uniform(-0.03, 0.03, 50), rng.uniform(-0.02, 0.02, 50), rng.uniform(0.05, 0.10, 50)])
            side[:, axis] = sign * half
            sides.append(side)
    rim = np.array([[sx * 0.03, sy * 0.02, 0.10] for sx in (-1, 1) for sy in (-1, 1)])
    return np.vstack([top, *sides, rim]) + np.array([0.5, 0.05, 0.0])


def test_the_hull_reaches_the_support_plane_and_holds_the_cloud_and_extras():
    cloud_W = box_seen_from_above(np.random.default_rng(0))
    extra_W = np.array([[0.5, 0.05, 0.13], [np.nan, 0.0, 0.0]])  # a keypoint above it, and one not seen
    hull_W = perceived_hull_W(cloud_W, support_z_m=0.0, inflate_m=0.005, extra_points_W=extra_W)
    assert np.all(inside(hull_W, np.vstack([cloud_W, extra_W[:1]])))
    corners_W = np.array([[0.5 + sx * 0.03, 0.05 + sy * 0.02, 0.0] for sx in (-1, 1) for sy in (-1, 1)])
    assert np.all(inside(hull_W, corners_W))  # the unseen bottom of the box
    assert hull_W[:, 2].min() == pytest.approx(-0.005, abs=0.002)  # the table plane, less the inflation
    floating = perceived_hull_W(cloud_W, support_z_m=None)
    assert floating[:, 2].min() == pytest.approx(0.05, abs=0.006)  # only what was seen
    assert np.all(np.isfinite(hull_W)) and hull_W.shape[1] == 3


def test_each_vertex_is_pushed_out_from_the_centroid_by_the_inflation():
    cloud_W = box_seen_from_above(np.random.default_rng(1))
    bare_W = perceived_hull_W(cloud_W, inflate_m=0.0)
    inflated_W = perceived_hull_W(cloud_W, inflate_m=0.01)
    outward = bare_W - bare_W.mean(axis=0)
    np.testing.assert_allclose(inflated_W - bare_W, 0.01 * outward / np.linalg.norm(outward, axis=1, keepdims=True), atol=1e-12)


def test_a_flat_cloud_gets_a_thickness_instead_of_failing():
    rng = np.random.default_rng(2)
    face_W = np.column_stack([rng.uniform(0.4, 0.5, 100), np.full(100, 0.1), rng.uniform(0.05, 0.15, 100)])  # a wall seen face on
    hull_W = perceived_hull_W(face_W, support_z_m=None, inflate_m=0.004)
    assert np.all(inside(hull_W, face_W))
    assert np.ptp(hull_W[:, 1]) >= 2 * 0.004
    vertical_W = perceived_hull_W(face_W, support_z_m=0.0, inflate_m=0.004)  # a vertical plane stays flat when dropped
    assert vertical_W[:, 2].min() < 0.0 and np.ptp(vertical_W[:, 1]) >= 2 * 0.004


def test_too_few_points_or_a_line_is_a_typed_error():
    assert issubclass(PerceivedHullError, KpamBtError)
    rng = np.random.default_rng(3)
    nine = rng.uniform(0.0, 0.1, (9, 3))
    with pytest.raises(PerceivedHullError, match="at least 10 finite points, got 9"):
        perceived_hull_W(np.vstack([nine, np.full((5, 3), np.nan)]))
    line_W = np.column_stack([np.linspace(0.4, 0.5, 20), np.full(20, 0.1), np.full(20, 0.3)])
    with pytest.raises(PerceivedHullError, match="two directions"):
        perceived_hull_W(line_W, support_z_m=None)


@pytest.fixture(scope="module")
def mug_cell(tmp_path_factory):
    asset = load_asset(registry.load("category", "mug").generate("test", 1, tmp_path_factory.mktemp("mug")))
    wrist = CameraConfig(intrinsics=CameraIntrinsics.from_fov(320, 240, 42.5))
    with Cell.build(fixtures=("rack",), camera_configs={"wrist": wrist}) as cell:
        cell.drop_object(asset, np.random.default_rng(0))
        yield cell, asset


def test_the_hull_of_a_rendered_mug_covers_its_keypoints_from_above_and_reaches_the_table(mug_cell):
    cell, asset = mug_cell
    start = cell.layout.object_start
    cloud_W = segment_object(cell.capture("wrist"), np.array([*start.center_xy, 0.04]), fixtures=("rack",)).points_W
    hull_W = perceived_hull_W(cloud_W)
    keypoints_W = transform_points(cell.X_WO(), np.array(list(asset.keypoints_O.values())))  # truth, to judge by
    assert np.all(inside(hull_W[:, :2], keypoints_W[:, :2])), keypoints_W
    assert hull_W[:, 2].min() <= 0.0 < hull_W[:, 2].min() + 0.01  # down to the table plane, not through it
    assert hull_W[:, 2].max() >= keypoints_W[:, 2].max() - 0.01  # up to the rim
