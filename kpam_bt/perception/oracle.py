"""The oracle keypoint detector: ground-truth keypoints, seen through the camera.

This stage READS SIMULATOR GROUND TRUTH (the object's true keypoints). It exists only as the
named oracle stage that stands in for a learned detector and for ablations; nothing else in a
behaviour tree may read ground truth. It still goes through the camera, so it fails where a real
detector would: a keypoint's confidence is the product of

- in view: 0 if it projects behind the camera or outside the image;
- range: 1 up to ``full_range_m`` from the camera, falling linearly to 0 at ``max_range_m``;
- presence: the object mask must cover at least ``presence_fraction`` of a disc of radius
  ``presence_radius_m`` around the keypoint's pixel (the object is actually seen there), scaled
  linearly below that;
- unblocked: the fraction of the pixels within ``window_radius_m`` of the keypoint's pixel that
  do not hide it. A pixel hides the keypoint when it lies outside the image or has no depth;
  when it is an object pixel whose surface lies more than the keypoint's inferable depth in
  front of it (the object's own body occludes it); or when it is a non-object pixel more than
  ``occluder_margin_m`` in front of the object there (a finger, a fixture, another object);
- outlined (surface keypoints only): the apparent area of the object surface the camera sees
  within ``feature_radius_m`` of the keypoint and on its feature's side, over ``feature_area_m2``
  (capped at 1). Each object pixel at depth d shows (d / fx)(d / fy) square metres. The feature's
  side is, by default, beyond the keypoint outward from the centroid of the seen object points
  (a handle's outer part); a keypoint on an extremity, such as the shoe's ``heel_top`` on the top
  edge of the heel counter, has nothing beyond it, so FEATURE_TOWARD names another keypoint and
  the feature is the surface from the keypoint towards that one (the heel counter's wall, from
  ``heel_top`` down towards ``heel_bottom``).

Interior keypoints are never on a visible surface: a mug's ``top_center`` floats at the centre of
its rim and ``bottom_center`` sits under the body (and below the table margin segmentation cuts
off), yet a detector infers them from the visible body. The config's ``inferable_depth_m`` lists
them with how far behind the visible surface they may lie (about the object's width;
``OracleDetectorConfig.for_category`` takes them from INFERABLE_DEPTH_M), and they skip the
outline test. Every other keypoint is a surface feature with ``default_inferable_depth_m``, such
as ``handle_center`` in the handle's opening. From the handle's side the ray meets the handle tube
1 to 4 cm in front of it or passes through the opening, and the handle's outer part, beyond the
keypoint, is in plain view. From the far side, low, the mug body lies 8 to 12 cm in front of it
(blocked); higher up the ray reaches it over the rim past the far wall only 2 to 3 cm in front,
but nothing beyond it is seen except perhaps the top of the handle peeking over the rim (a small
area, a low confidence).

Radii are in metres on the object and become pixels as f * r / z at the keypoint's depth z.
Positions are the truth plus Gaussian noise of sigma = position_noise_m + unseen_noise_m (1 - c),
drawn from a Generator seeded by the config; a keypoint with c = 0 gets no position (NaN).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from kpam_bt.perception.keypoints import KeypointEstimate
from kpam_bt.perception.pointcloud import backproject, project
from kpam_bt.world.camera import Observation

# Keypoints a detector infers from the body around them, and how far [m] behind the visible
# surface they may lie: about the largest width of the category's instances.
INFERABLE_DEPTH_M: dict[str, dict[str, float]] = {
    "mug": {"top_center": 0.12, "bottom_center": 0.12},
    "shoe": {"toe_bottom": 0.08, "ball_bottom": 0.14, "arch_bottom": 0.14, "heel_bottom": 0.08},
}


# Surface keypoints on an extremity of the object, and the keypoint towards which their feature
# (the surface a detector recognises them by) runs from them.
FEATURE_TOWARD: dict[str, dict[str, str]] = {
    "shoe": {"heel_top": "heel_bottom"},
}


@dataclass(frozen=True)
class OracleDetectorConfig:
    window_radius_m: float = 0.008  # disc around a keypoint's pixel checked for occlusion
    presence_radius_m: float = 0.025  # disc in which the object mask must show up
    presence_fraction: float = 0.25  # mask fraction of that disc that counts as fully present
    occluder_margin_m: float = 0.02  # a non-object surface this far in front of the object hides it
    default_inferable_depth_m: float = 0.045  # own-body occlusion tolerance of surface keypoints
    feature_radius_m: float = 0.03  # the surface feature around a surface keypoint
    feature_area_m2: float = 2e-4  # apparent area of its outer part (beyond the keypoint) that is fully seen
    inferable_depth_m: tuple[tuple[str, float], ...] = ()  # (name, depth [m]) of the interior keypoints
    feature_toward: tuple[tuple[str, str], ...] = ()  # (name, other keypoint) of the extremity keypoints
    full_range_m: float = 1.2
    max_range_m: float = 2.5
    position_noise_m: float = 0.0  # sigma of the Gaussian position error at full confidence
    unseen_noise_m: float = 0.0  # extra sigma, times (1 - confidence)
    seed: int = 0

    @classmethod
    def for_category(cls, category: str, **overrides: object) -> OracleDetectorConfig:
        """The config with the category's interior and extremity keypoints (INFERABLE_DEPTH_M, FEATURE_TOWARD;
        none for an unknown category)."""
        return cls(
            inferable_depth_m=tuple(sorted(INFERABLE_DEPTH_M.get(category, {}).items())),
            feature_toward=tuple(sorted(FEATURE_TOWARD.get(category, {}).items())),
            **overrides,
        )


def _disc(radius_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column offsets of the pixels within radius_px of a centre pixel."""
    dv, du = np.mgrid[-radius_px : radius_px + 1, -radius_px : radius_px + 1]
    inside = dv**2 + du**2 <= radius_px**2
    return dv[inside], du[inside]


def _pixels(u: float, v: float, radius_px: int, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A disc of pixels around (u, v): rows, columns (clipped into the image) and which ones lie inside it."""
    dv, du = _disc(radius_px)
    rows, cols = int(round(v)) + dv, int(round(u)) + du
    inside = (rows >= 0) & (rows < shape[0]) & (cols >= 0) & (cols < shape[1])
    return np.clip(rows, 0, shape[0] - 1), np.clip(cols, 0, shape[1] - 1), inside


class OracleKeypointDetector:
    """Ground-truth keypoints with a camera-based confidence (see the module docstring).

    ground_truth_keypoints_W: returns the object's true keypoints now, name -> p_W (3,) [m],
    e.g. ``lambda: {n: transform_points(cell.X_WO(), p) for n, p in asset.keypoints_O.items()}``.
    Call `detect` right after the capture, while the object has not moved.
    """

    source = "oracle"

    def __init__(
        self,
        ground_truth_keypoints_W: Callable[[], Mapping[str, np.ndarray]],
        config: OracleDetectorConfig = OracleDetectorConfig(),
    ):
        self._ground_truth = ground_truth_keypoints_W
        self.config = config
        self._rng = np.random.default_rng(config.seed)

    def detect(self, observation: Observation, object_mask: np.ndarray) -> KeypointEstimate:
        """The keypoints as this observation shows them; object_mask (HxW bool) from segmentation."""
        truth = self._ground_truth()
        names = tuple(truth)
        p_W = np.array([truth[name] for name in names], dtype=float).reshape(-1, 3)
        uv, z = project(p_W, observation.K, observation.X_WC)
        interior = dict(self.config.inferable_depth_m)
        seen_W = backproject(observation.depth, observation.K, observation.X_WC, object_mask)
        seen_depth = observation.depth[object_mask & np.isfinite(observation.depth) & (observation.depth > 0)]
        pixel_area_m2 = seen_depth.astype(float) ** 2 / (observation.K[0, 0] * observation.K[1, 1])
        toward = dict(self.config.feature_toward)
        default_m = self.config.default_inferable_depth_m
        centroid_W = seen_W.mean(axis=0) if len(seen_W) else np.zeros(3)
        confidence = np.zeros(len(names))
        for i, name in enumerate(names):
            confidence[i] = self._visibility(uv[i], z[i], interior.get(name, default_m), observation, object_mask)
            if name not in interior:
                feature_dir_W = truth[toward[name]] - p_W[i] if name in toward else p_W[i] - centroid_W
                confidence[i] *= self._outlined(p_W[i], feature_dir_W, seen_W, pixel_area_m2)
        sigma = self.config.position_noise_m + self.config.unseen_noise_m * (1.0 - confidence)
        noisy_W = p_W + self._rng.standard_normal(p_W.shape) * sigma[:, None]
        return KeypointEstimate(names, noisy_W, confidence, self.source, observation.camera, observation.X_WC)

    def _outlined(
        self, p_WK: np.ndarray, feature_dir_W: np.ndarray, seen_W: np.ndarray, pixel_area_m2: np.ndarray
    ) -> float:
        """Seen area [m^2] within feature_radius_m of the keypoint, on the side of feature_dir_W (3,), over
        feature_area_m2 (<= 1)."""
        if len(seen_W) == 0:
            return 0.0
        outward = feature_dir_W / max(float(np.linalg.norm(feature_dir_W)), 1e-9)
        offset = seen_W - p_WK
        near = np.einsum("ij,ij->i", offset, offset) <= self.config.feature_radius_m**2
        near_beyond = near & (offset @ outward > 0)
        return min(1.0, float(pixel_area_m2[near_beyond].sum()) / self.config.feature_area_m2)

    def _visibility(
        self, uv: np.ndarray, z: float, inferable_m: float, observation: Observation, mask: np.ndarray
    ) -> float:
        """In view x presence x unblocked x range, for a keypoint at pixel uv and depth z (module docstring)."""
        c = self.config
        height, width = mask.shape
        if not (np.isfinite(z) and z > 0) or not np.all(np.isfinite(uv)):
            return 0.0
        if not (-0.5 <= uv[0] < width - 0.5 and -0.5 <= uv[1] < height - 0.5):
            return 0.0
        f_px = observation.K[0, 0]
        depth = observation.depth

        rows, cols, inside = _pixels(uv[0], uv[1], max(1, int(np.ceil(f_px * c.presence_radius_m / z))), mask.shape)
        presence = min(1.0, np.mean(mask[rows, cols] & inside) / c.presence_fraction)

        rows, cols, inside = _pixels(uv[0], uv[1], max(1, int(np.ceil(f_px * c.window_radius_m / z))), mask.shape)
        d, on_object = depth[rows, cols].astype(float), mask[rows, cols]
        valid = inside & np.isfinite(d) & (d > 0)
        object_front = min(z, float(d[valid & on_object].min())) if np.any(valid & on_object) else z
        hidden = ~valid
        hidden |= valid & on_object & (d < z - inferable_m)
        hidden |= valid & ~on_object & (d < object_front - c.occluder_margin_m)
        unblocked = 1.0 - float(np.mean(hidden))

        in_range = float(np.clip((c.max_range_m - z) / (c.max_range_m - c.full_range_m), 0.0, 1.0))
        return float(np.clip(presence * unblocked * in_range, 0.0, 1.0))
