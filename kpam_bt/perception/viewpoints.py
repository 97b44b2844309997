"""Candidate viewpoints around an object for re-perception, ordered to see what was not yet seen.

A viewpoint looks at a target point (the segmented object's centroid) from azimuth a and
elevation e at distance r: the camera sits at

    p_WC = target + r (cos e cos a, cos e sin a, sin e)

with its optical axis through the target and the image's up direction as close to world up as it
gets (kpam_bt.transforms.look_at). The hand pose that puts a wrist camera there is
X_WH = X_WC X_HC^-1, for the camera's mount X_HC on the hand; whether the arm can reach it is
for IK to say (try the next viewpoint when it cannot).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from kpam_bt.transforms import inv, look_at


@dataclass(frozen=True)
class ViewpointConfig:
    distance_m: float = 0.40  # camera to target
    elevations_deg: tuple[float, ...] = (45.0, 25.0)  # above the horizontal plane through the target
    azimuth_count: int = 8  # evenly spaced, the first pointing from the target towards the robot base
    robot_base_xy: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True, eq=False)
class Viewpoint:
    """One camera pose looking at the target, and the hand pose that carries the camera there."""

    X_WC: np.ndarray
    X_WH: np.ndarray
    azimuth_rad: float  # world frame, of the direction from the target to the camera
    elevation_rad: float


def candidate_viewpoints(
    target_W: np.ndarray, X_HC: np.ndarray, config: ViewpointConfig = ViewpointConfig()
) -> list[Viewpoint]:
    """Every (elevation, azimuth) viewpoint of the config, elevation-major, in a fixed order."""
    target_W = np.asarray(target_W, float)
    toward_base = np.asarray(config.robot_base_xy, float) - target_W[:2]
    azimuth_0 = float(np.arctan2(toward_base[1], toward_base[0]))
    azimuths = azimuth_0 + 2 * np.pi * np.arange(config.azimuth_count) / config.azimuth_count
    X_CH = inv(X_HC)
    views = []
    for elevation in np.deg2rad(config.elevations_deg):
        for azimuth in azimuths:
            horizontal = np.cos(elevation) * np.array([np.cos(azimuth), np.sin(azimuth)])
            direction = np.array([*horizontal, np.sin(elevation)])
            X_WC = look_at(target_W + config.distance_m * direction, target_W)
            views.append(Viewpoint(X_WC, X_WC @ X_CH, float(np.angle(np.exp(1j * azimuth))), float(elevation)))
    return views


def _view_direction(X_WC: np.ndarray, target_W: np.ndarray) -> np.ndarray:
    """Unit vector from the target to the camera."""
    d = X_WC[:3, 3] - target_W
    return d / np.linalg.norm(d)


def order_by_novelty(
    views: Sequence[Viewpoint], target_W: np.ndarray, seen_X_WC: Sequence[np.ndarray] = ()
) -> list[Viewpoint]:
    """The views in farthest-first order: each next one maximises its smallest angle to every
    direction already seen (the cameras in seen_X_WC, then the views picked before it).

    After one view from azimuth a the first pick is the opposite side, a + pi. With nothing seen,
    the first view of the list comes first. Ties go to the earlier view in the list.
    """
    target_W = np.asarray(target_W, float)
    directions = np.array([_view_direction(view.X_WC, target_W) for view in views]).reshape(-1, 3)
    seen = [_view_direction(X_WC, target_W) for X_WC in seen_X_WC]
    remaining = list(range(len(views)))
    ordered = []
    while remaining:
        if seen:
            cosines = directions[remaining] @ np.array(seen).T
            pick = remaining[int(np.argmin(cosines.max(axis=1)))]
        else:
            pick = remaining[0]
        ordered.append(views[pick])
        seen.append(directions[pick])
        remaining.remove(pick)
    return ordered


def viewpoints_around(
    target_W: np.ndarray,
    X_HC: np.ndarray,
    seen_X_WC: Sequence[np.ndarray] = (),
    config: ViewpointConfig = ViewpointConfig(),
) -> list[Viewpoint]:
    """The candidate viewpoints around target_W, most novel first given the cameras already used."""
    return order_by_novelty(candidate_viewpoints(target_W, X_HC, config), target_W, seen_X_WC)
