"""Cameras: projection maths, TinyRenderer agreement with K and X_WC, metric depth, and the depth-noise model."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from kpam_bt.perception.pointcloud import backproject, project
from kpam_bt.transforms import look_at
from kpam_bt.world.camera import CameraConfig, CameraIntrinsics, DepthNoise, depth_edges
from kpam_bt.world.cell import Cell

SMALL = CameraIntrinsics.from_fov(160, 120, 42.5)
EXACT = CameraConfig(intrinsics=SMALL, noise=None)


@pytest.fixture(scope="module")
def cell():
    with Cell.build(camera_configs={"wrist": EXACT, "fixed": EXACT}) as built:
        yield built


def test_from_fov_gives_the_field_of_view():
    intrinsics = CameraIntrinsics.from_fov(640, 480, 60.0)
    assert np.degrees(2 * np.arctan(0.5 * 480 / intrinsics.fy)) == pytest.approx(60.0)
    assert intrinsics.K[0, 2] == pytest.approx(319.5) and intrinsics.K[1, 2] == pytest.approx(239.5)


def test_projection_backprojection_round_trip_under_a_millimetre():
    rng = np.random.default_rng(0)
    K = CameraIntrinsics(200, 150, 180.0, 175.0, 101.3, 72.9).K
    X_WC = look_at(np.array([0.8, -0.3, 0.6]), np.array([0.4, 0.1, 0.0]))
    depth = rng.uniform(0.2, 2.0, (150, 200)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = 0.0
    points_W = backproject(depth, K, X_WC)
    assert len(points_W) == np.count_nonzero(depth)
    uv, z = project(points_W, K, X_WC)
    v, u = np.nonzero(depth)
    assert np.abs(uv - np.column_stack([u, v])).max() < 1e-6
    assert np.abs(z - depth[v, u]).max() < 1e-6
    # World -> pixel -> world: an image rebuilt from the projections gives the same points back.
    rebuilt = np.zeros_like(depth)
    rebuilt[np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)] = z
    assert np.linalg.norm(backproject(rebuilt, K, X_WC) - points_W, axis=1).max() < 1e-3


def test_mask_selects_pixels():
    K = SMALL.K
    depth = np.full((120, 160), 0.5, np.float32)
    mask = np.zeros_like(depth, bool)
    mask[10:20, 30:35] = True
    assert backproject(depth, K, np.eye(4), mask).shape == (50, 3)


def test_rendered_spheres_land_where_projection_puts_them(cell):
    rng = np.random.default_rng(1)
    visual = p.createVisualShape(p.GEOM_SPHERE, radius=0.015, rgbaColor=[1, 0, 0, 1], physicsClientId=cell.client)
    centers = np.array(cell.layout.object_start.center_xy + (0.03,)) + rng.uniform(-0.1, 0.1, (6, 3)) * [1, 1, 0.2]
    bodies = [p.createMultiBody(0, -1, visual, basePosition=c.tolist(), physicsClientId=cell.client) for c in centers]
    try:
        observation = cell.capture("wrist")
        uv, _ = project(centers, observation.K, observation.X_WC)
        offsets = []
        for body, expected in zip(bodies, uv):
            v, u = np.nonzero(observation.segmentation == body)
            assert len(u) > 20
            offsets.append([u.mean() - expected[0], v.mean() - expected[1]])
        offsets = np.abs(np.array(offsets))
        assert offsets.max() < 0.35 and offsets.mean() < 0.15  # pixels
    finally:
        for body in bodies:
            p.removeBody(body, physicsClientId=cell.client)


def test_rendered_depth_is_metric(cell):
    observation = cell.capture("wrist")
    table = observation.segmentation == cell.bodies["table"]
    assert table.mean() > 0.9
    points_W = backproject(observation.depth, observation.K, observation.X_WC, table)
    assert np.abs(points_W[:, 2]).max() < 1e-3  # the table top is z = 0


def test_noise_off_is_exact_and_noise_is_seeded(cell):
    clean = cell.capture("wrist")
    assert np.array_equal(clean.depth, cell.capture("wrist").depth)
    noise = DepthNoise()
    noisy_a = noise.apply(clean.depth, SMALL.fx, np.random.default_rng(5))
    noisy_b = noise.apply(clean.depth, SMALL.fx, np.random.default_rng(5))
    assert np.array_equal(noisy_a, noisy_b)
    kept = noisy_a > 0
    assert 0 < np.abs(noisy_a[kept] - clean.depth[kept]).mean() < 0.005


@pytest.mark.parametrize("z_m", [0.4, 1.0, 1.6])
def test_gaussian_sigma_grows_with_depth(z_m):
    noise = DepthNoise(disparity_step_px=0.0, edge_dropout=0.0, random_dropout=0.0)
    depth = np.full((200, 200), z_m, np.float32)
    measured = noise.apply(depth, 600.0, np.random.default_rng(2)).std()
    assert measured == pytest.approx(noise.sigma_m(z_m), rel=0.05)
    assert noise.sigma_m(z_m) > noise.sigma_m(z_m - 0.3)


def test_quantisation_follows_disparity_steps():
    noise = DepthNoise(sigma_base_m=0.0, sigma_quadratic_per_m=0.0, edge_dropout=0.0, random_dropout=0.0)
    fx = 600.0
    depth = np.linspace(0.3, 1.5, 1000, dtype=np.float32)[None, :]
    quantised = noise.apply(depth, fx, np.random.default_rng(0))
    steps = fx * noise.baseline_m / (quantised.astype(float) * noise.disparity_step_px)
    assert np.abs(steps - np.round(steps)).max() < 1e-3
    # Steps coarsen with depth: the error bound is z^2 * step / (fx * baseline) / 2.
    bound = depth.astype(float) ** 2 * noise.disparity_step_px / (fx * noise.baseline_m) / 2
    assert np.all(np.abs(quantised - depth) <= bound * 1.01 + 1e-6)


def test_dropout_hits_edges_more_than_flat_areas():
    noise = DepthNoise(sigma_base_m=0.0, sigma_quadratic_per_m=0.0, disparity_step_px=0.0)
    depth = np.full((300, 300), 0.8, np.float32)
    depth[:, 150:] = 0.5
    edges = depth_edges(depth, noise.edge_threshold_m)
    assert edges.sum() == 2 * 300
    lost = noise.apply(depth, 600.0, np.random.default_rng(3)) == 0
    assert lost[edges].mean() == pytest.approx(noise.edge_dropout, abs=0.07)
    assert lost[~edges].mean() == pytest.approx(noise.random_dropout, abs=0.002)
