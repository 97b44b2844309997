"""Where to look for grasps: candidate grasp frames sampled around a category's keypoints.

The keypoints shrink the search to the part worth grasping (the paper's point); the point cloud
then decides (kpam_bt.motion.grasp_evaluation).

- mug, upright (axis within `upright_max_tilt_rad` of vertical): pinch the rim wall from above,
  one finger inside, one outside, closing radially, at azimuths away from the handle
  (``rim_top_down``).
- mug, lying or tilted: the same wall pinch at the open end with the approach tilted about the
  radial axis, from along the mug axis to from above (``rim_side``), and grasps closing across
  the body from directions perpendicular to the axis (``body_across``; only mugs narrower than
  the stroke pass the evaluation).
- shoe: pinch the heel counter at ``heel_top`` from above, closing along the shoe's length
  (one finger inside the shoe, one behind the heel) (``heel_pinch``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from kpam_bt.errors import UserInputError, choices
from kpam_bt.motion.grasp_evaluation import Candidate
from kpam_bt.transforms import make_X

MUG_KEYPOINTS = ("top_center", "bottom_center", "handle_center")
SHOE_KEYPOINTS = ("toe_bottom", "heel_bottom", "heel_top")
WORLD_UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class SamplingConfig:
    azimuths: int = 24  # rim samples around the mug axis
    handle_exclusion_rad: float = np.deg2rad(60.0)  # no rim grasps this close (in azimuth) to the handle
    upright_max_tilt_rad: float = np.deg2rad(45.0)
    rim_depths_m: tuple[float, ...] = (0.015, 0.022)  # pad centre below the rim, along the mug axis
    rim_tilts_rad: tuple[float, ...] = tuple(np.deg2rad([-45.0, -22.5, 0.0, 22.5, 45.0]))
    side_rim_tilts_rad: tuple[float, ...] = tuple(np.deg2rad([-60.0, -30.0, 0.0, 30.0, 60.0]))
    rim_percentile: float = 99.0  # [%] of the points' heights along the axis: the rim
    rim_band_m: float = 0.02  # points this far below the rim estimate the rim radius
    wall_window_m: float = 0.012  # a wall pinch closes on clusters within this of the estimated wall
    heel_radius_m: float = 0.015  # points this close to heel_top (across the up axis) give the counter's top
    body_stations: int = 7  # positions along the axis for grasps across the body
    body_directions: int = 12  # approach directions around the axis
    heel_depths_m: tuple[float, ...] = (0.016, 0.024)  # pad centre below heel_top
    heel_yaws_rad: tuple[float, ...] = tuple(np.deg2rad([-30.0, -15.0, 0.0, 15.0, 30.0]))
    heel_tilts_rad: tuple[float, ...] = tuple(np.deg2rad([-20.0, 0.0, 20.0]))
    heel_offsets_m: tuple[float, ...] = (-0.01, 0.0, 0.01)  # sideways along the counter


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _perpendicular(v: np.ndarray, hint: np.ndarray) -> np.ndarray:
    """The unit part of `hint` perpendicular to unit `v`, or any unit vector perpendicular to v."""
    w = hint - (hint @ v) * v
    if np.linalg.norm(w) < 1e-6:
        w = np.cross(v, [1.0, 0.0, 0.0] if abs(v[0]) < 0.9 else [0.0, 1.0, 0.0])
    return _unit(w)


def _frame(y: np.ndarray, z: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """X_WG with closing axis y, approach z (orthonormal) and the given origin."""
    return make_X(np.column_stack([np.cross(y, z), y, z]), origin)


def require_keypoints(category: str, keypoints_W: dict[str, np.ndarray], names: tuple[str, ...]) -> None:
    missing = [name for name in names if name not in keypoints_W]
    if missing:
        raise UserInputError(
            f"plan_grasps({category!r}): keypoints_W lacks {', '.join(missing)} (needs {choices(names)})"
        )


def mug_candidates(
    points_W: np.ndarray, keypoints_W: dict[str, np.ndarray], config: SamplingConfig, rng: np.random.Generator
) -> list[Candidate]:
    top = np.asarray(keypoints_W["top_center"], float)
    bottom = np.asarray(keypoints_W["bottom_center"], float)
    handle = np.asarray(keypoints_W["handle_center"], float)
    height_m = float(np.linalg.norm(top - bottom))
    if height_m < 1e-3:
        return []
    axis = (top - bottom) / height_m
    u0 = _perpendicular(axis, handle - bottom)  # azimuth zero points at the handle
    v0 = np.cross(axis, u0)

    # The rim's height and radius come from the cloud (the keypoints only give the axis), so a
    # centimetre of keypoint error along the axis does not put the pads above the rim.
    along = (points_W - bottom) @ axis
    radial = np.linalg.norm(points_W - bottom - np.outer(along, axis), axis=1)
    rim_along_m = float(np.percentile(along, config.rim_percentile))
    near_rim = along >= rim_along_m - config.rim_band_m
    rim_radius_m = float(np.median(radial[near_rim]))
    rim_centre = bottom + rim_along_m * axis

    upright = np.arccos(np.clip(axis @ WORLD_UP, -1.0, 1.0)) <= config.upright_max_tilt_rad
    kind = "rim_top_down" if upright else "rim_side"
    tilts = config.rim_tilts_rad if upright else config.side_rim_tilts_rad
    phase = rng.uniform(0.0, 2 * np.pi / config.azimuths)
    candidates = []
    for theta in phase + np.arange(config.azimuths) * 2 * np.pi / config.azimuths:
        if abs(np.angle(np.exp(1j * theta))) < config.handle_exclusion_rad:
            continue
        u = np.cos(theta) * u0 + np.sin(theta) * v0
        rim_point = rim_centre + rim_radius_m * u
        for tilt in tilts:
            z = Rotation.from_rotvec(tilt * u).apply(-axis)
            for depth in config.rim_depths_m:
                candidates.append(Candidate(_frame(u, z, rim_point - depth * axis), kind, config.wall_window_m))
    if upright:
        return candidates

    for station in np.linspace(0.12, 0.88, config.body_stations) * height_m:
        centre = bottom + station * axis
        for psi in np.arange(config.body_directions) * 2 * np.pi / config.body_directions:
            z = -(np.cos(psi) * u0 + np.sin(psi) * v0)
            candidates.append(Candidate(_frame(np.cross(axis, z), z, centre), "body_across", np.inf))
    return candidates


def shoe_candidates(
    points_W: np.ndarray, keypoints_W: dict[str, np.ndarray], config: SamplingConfig
) -> list[Candidate]:
    toe = np.asarray(keypoints_W["toe_bottom"], float)
    heel = np.asarray(keypoints_W["heel_bottom"], float)
    heel_top = np.asarray(keypoints_W["heel_top"], float)
    if np.linalg.norm(toe - heel) < 1e-3:
        return []
    forward = _unit(toe - heel)
    up = _perpendicular(forward, heel_top - heel)
    # The counter's top edge from the cloud, as for the mug's rim: the highest points near heel_top.
    relative = points_W - heel_top
    height = relative @ up
    nearby = np.linalg.norm(relative - np.outer(height, up), axis=1) <= config.heel_radius_m
    if nearby.any():
        heel_top = heel_top + float(np.percentile(height[nearby], config.rim_percentile)) * up
    candidates = []
    for yaw in config.heel_yaws_rad:
        y = Rotation.from_rotvec(yaw * up).apply(forward)
        side = np.cross(up, y)
        for tilt in config.heel_tilts_rad:
            z = Rotation.from_rotvec(tilt * y).apply(-up)
            for depth in config.heel_depths_m:
                for sideways_m in config.heel_offsets_m:
                    origin = heel_top + sideways_m * side + depth * z
                    candidates.append(Candidate(_frame(y, z, origin), "heel_pinch", config.wall_window_m))
    return candidates
