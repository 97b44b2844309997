"""PCA normals of point clouds (kpam_bt.perception.normals), used by the grasp planner."""

from __future__ import annotations

import numpy as np

from kpam_bt.perception.normals import estimate_normals


def test_normals_of_a_noisy_plane_are_its_normal():
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-0.1, 0.1, (2000, 2)), rng.normal(0.0, 0.001, 2000)])
    normals = estimate_normals(points)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-9)
    assert np.median(np.abs(normals[:, 2])) > np.cos(np.deg2rad(10.0))


def test_normals_of_a_sphere_are_radial():
    rng = np.random.default_rng(1)
    directions = rng.normal(size=(3000, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    normals = estimate_normals(0.05 * directions)
    alignment = np.abs(np.einsum("ij,ij->i", normals, directions))
    assert np.percentile(alignment, 5) > np.cos(np.deg2rad(10.0))


def test_fewer_than_three_points_have_no_normals():
    assert np.isnan(estimate_normals(np.zeros((2, 3)))).all()
    assert estimate_normals(np.zeros((0, 3))).shape == (0, 3)
