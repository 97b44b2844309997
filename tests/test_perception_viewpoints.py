"""Candidate re-perception viewpoints around an object (pure numpy)."""

import numpy as np
import pytest

from kpam_bt.perception.viewpoints import ViewpointConfig, candidate_viewpoints, viewpoints_around
from kpam_bt.transforms import look_at
from kpam_bt.world.camera import WristMount

TARGET_W = np.array([0.5, 0.05, 0.05])
X_HC = WristMount().X_HC()


def test_every_viewpoint_looks_at_the_target_from_the_configured_distance_and_carries_the_camera():
    config = ViewpointConfig(distance_m=0.35, elevations_deg=(50.0, 20.0), azimuth_count=6)
    views = candidate_viewpoints(TARGET_W, X_HC, config)
    assert len(views) == 12
    for view in views:
        to_target = TARGET_W - view.X_WC[:3, 3]
        assert np.linalg.norm(to_target) == pytest.approx(0.35)
        assert np.allclose(view.X_WC[:3, 2], to_target / 0.35)  # optical axis through the target
        assert view.X_WC[2, 1] < 0  # image down points down in the world
        assert np.allclose(view.X_WH @ X_HC, view.X_WC)
        assert np.allclose(view.X_WC[:3, :3].T @ view.X_WC[:3, :3], np.eye(3))
        height = view.X_WC[2, 3] - TARGET_W[2]
        assert height == pytest.approx(0.35 * np.sin(view.elevation_rad))


def test_with_nothing_seen_the_first_view_faces_the_robot():
    first = viewpoints_around(TARGET_W, X_HC)[0]
    toward_base = -TARGET_W[:2] / np.linalg.norm(TARGET_W[:2])
    offset = first.X_WC[:2, 3] - TARGET_W[:2]
    assert np.allclose(offset / np.linalg.norm(offset), toward_base)
    assert first.elevation_rad == pytest.approx(np.deg2rad(45.0))


def test_after_one_view_the_opposite_side_comes_first_and_the_order_is_a_permutation():
    config = ViewpointConfig(elevations_deg=(40.0,), azimuth_count=8)
    target_W = np.array([0.5, 0.0, 0.05])  # on the x axis: azimuths every 45 degrees from pi
    seen_X_WC = look_at(target_W + 0.4 * np.array([0.0, np.cos(np.deg2rad(40)), np.sin(np.deg2rad(40))]), target_W)
    ordered = viewpoints_around(target_W, X_HC, [seen_X_WC], config)
    assert ordered[0].azimuth_rad == pytest.approx(-np.pi / 2)  # seen from +y: next from -y
    second_offset = ordered[1].X_WC[:2, 3] - target_W[:2]
    assert abs(second_offset[1]) < 1e-9  # then halfway between the two seen sides
    all_views = candidate_viewpoints(target_W, X_HC, config)
    assert sorted(v.azimuth_rad for v in ordered) == pytest.approx(sorted(v.azimuth_rad for v in all_views))


def test_ordering_is_farthest_first_and_deterministic():
    seen = [candidate_viewpoints(TARGET_W, X_HC)[3].X_WC]
    ordered = viewpoints_around(TARGET_W, X_HC, seen)
    again = viewpoints_around(TARGET_W, X_HC, seen)
    assert all(np.array_equal(a.X_WC, b.X_WC) for a, b in zip(ordered, again))
    directions = [(v.X_WC[:3, 3] - TARGET_W) / 0.4 for v in ordered]
    picked = [(seen[0][:3, 3] - TARGET_W) / 0.4]
    gaps = []
    for d in directions:
        gaps.append(min(np.arccos(np.clip(d @ s, -1, 1)) for s in picked))
        picked.append(d)
    assert all(a >= b - 1e-9 for a, b in zip(gaps, gaps[1:]))  # each pick opens a smaller gap than the last
