"""Simulated RGB-D cameras: pinhole intrinsics, TinyRenderer images, metric depth and a depth-noise model.

Conventions (kpam_bt/perception/pointcloud.py has the projection maths): the camera frame C is
OpenCV's (z forward, x right, y down), X_WC is its pose in the world, pixel centres are at integer
(u, v). pybullet's OpenGL view and projection matrices are derived from K and X_WC exactly, so a
point projected with `project` lands on the pixel where TinyRenderer draws it.

Depth is metric z along the optical axis in metres, float32; a pixel without a valid reading
(nothing within the far plane, or dropped by the noise model) holds 0.0, as a RealSense reports.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pybullet as p

from kpam_bt.transforms import inv, look_at

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])  # X_CGl: OpenGL's camera frame (y up, z back) in C


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels, for an image of width x height."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_fov(cls, width: int, height: int, fov_y_deg: float) -> CameraIntrinsics:
        """Square pixels and a centred principal point; fov_y_deg is the full vertical field of view."""
        f = 0.5 * height / np.tan(np.deg2rad(fov_y_deg) / 2)
        return cls(width, height, f, f, (width - 1) / 2, (height - 1) / 2)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class DepthNoise:
    """A structured-light / stereo depth error model, applied to a clean metric depth image.

    In order: (1) axial Gaussian noise with sigma(z) = sigma_base_m + sigma_quadratic_per_m * z^2
    (stereo depth error grows with z^2); (2) quantisation in disparity d = fx * baseline_m / z to
    steps of disparity_step_px (0 turns it off), which coarsens depth with distance; (3) dropout:
    pixels next to a depth discontinuity larger than edge_threshold_m are lost with probability
    edge_dropout, any other pixel with probability random_dropout. Defaults are of a RealSense
    D415-like sensor at 0.3-1 m (about 1 mm sigma at 0.5 m).
    """

    sigma_base_m: float = 0.0005
    sigma_quadratic_per_m: float = 0.002  # [1/m]: sigma grows by this times z^2
    baseline_m: float = 0.055
    disparity_step_px: float = 1.0 / 16
    edge_threshold_m: float = 0.02
    edge_dropout: float = 0.5
    random_dropout: float = 0.002

    def sigma_m(self, z_m: np.ndarray) -> np.ndarray:
        """The axial standard deviation [m] at depth z_m [m]."""
        return self.sigma_base_m + self.sigma_quadratic_per_m * np.square(z_m)

    def apply(self, depth: np.ndarray, fx: float, rng: np.random.Generator) -> np.ndarray:
        """A noisy copy of depth (HxW metres, 0 = invalid) for a camera with focal length fx [px]."""
        valid = depth > 0
        z = depth.astype(float)
        noisy = z + rng.standard_normal(z.shape) * self.sigma_m(z)
        if self.disparity_step_px > 0:
            fb = fx * self.baseline_m
            with np.errstate(divide="ignore"):
                steps = np.round(fb / (noisy * self.disparity_step_px))
            noisy = fb / (np.maximum(steps, 1.0) * self.disparity_step_px)
        dropped = rng.random(z.shape) < np.where(depth_edges(z, self.edge_threshold_m), self.edge_dropout, self.random_dropout)
        return np.where(valid & ~dropped & (noisy > 0), noisy, 0.0).astype(np.float32)


def depth_edges(depth: np.ndarray, threshold_m: float) -> np.ndarray:
    """Pixels whose depth differs from a 4-neighbour's by more than threshold_m (an invalid pixel counts as far)."""
    z = np.where(depth > 0, depth, 1e3)
    edges = np.zeros(depth.shape, dtype=bool)
    rows = np.abs(np.diff(z, axis=0)) > threshold_m
    cols = np.abs(np.diff(z, axis=1)) > threshold_m
    edges[1:, :] |= rows
    edges[:-1, :] |= rows
    edges[:, 1:] |= cols
    edges[:, :-1] |= cols
    return edges


@dataclass(frozen=True)
class CameraConfig:
    """What a camera renders: intrinsics, clipping planes and the depth noise (None = exact depth)."""

    intrinsics: CameraIntrinsics = field(default_factory=lambda: CameraIntrinsics.from_fov(640, 480, 42.5))
    near_m: float = 0.03
    far_m: float = 3.0
    noise: DepthNoise | None = field(default_factory=DepthNoise)


@dataclass(frozen=True)
class WristMount:
    """Where the wrist camera sits on ``panda_hand`` (frame H: +z approach axis, fingers open along y).

    The camera is offset to the side of the hand (along H's x, clear of the fingers) and looks
    along the approach axis, toed in so its optical axis crosses the approach axis convergence_m
    ahead of the hand; the image's down direction points towards the fingers.
    """

    offset_H_m: tuple[float, float, float] = (0.065, 0.0, 0.035)
    convergence_m: float = 0.40

    def X_HC(self) -> np.ndarray:
        """The camera's pose in the hand frame (image up = the hand's +x, away from the fingers)."""
        return look_at(np.array(self.offset_H_m), np.array([0.0, 0.0, self.convergence_m]), up_W=np.array([1.0, 0.0, 0.0]))


@dataclass(frozen=True)
class Observation:
    """One RGB-D capture.

    rgb: HxWx3 uint8. depth: HxW float32 metric z [m], 0.0 where invalid. K: 3x3 intrinsics.
    X_WC: the camera pose (OpenCV convention). segmentation: HxW int32 pybullet body ids (-1 for
    nothing): ground truth, for data generation and judging only; None in what the robot interface
    hands the tree (kpam_bt/world/sim_robot.py). sim_time_s: simulated time of the capture.
    """

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    X_WC: np.ndarray
    camera: str
    segmentation: np.ndarray | None
    sim_time_s: float = 0.0


def opengl_view_matrix(X_WC: np.ndarray) -> list[float]:
    """pybullet's view matrix (column-major 4x4) for a camera at X_WC (OpenCV convention)."""
    return inv(X_WC @ OPENCV_TO_OPENGL).T.flatten().tolist()


def opengl_projection_matrix(intrinsics: CameraIntrinsics, near_m: float, far_m: float) -> list[float]:
    """pybullet's projection matrix (column-major 4x4) reproducing K exactly, pixel centres at integers.

    TinyRenderer samples pixel column u at NDC x_n = 2 u / W - 1 and row v (counted from the top)
    at y_n = 1 - 2 (v + 1) / H (measured with small spheres; tests/test_camera.py checks it).
    Requiring u = fx x / z + cx and v = fy y / z + cy there gives the entries below.
    """
    w, h = intrinsics.width, intrinsics.height
    P = np.zeros((4, 4))
    P[0, 0] = 2 * intrinsics.fx / w
    P[0, 2] = 1 - 2 * intrinsics.cx / w
    P[1, 1] = 2 * intrinsics.fy / h
    P[1, 2] = 2 * (intrinsics.cy + 1) / h - 1
    P[2, 2] = -(far_m + near_m) / (far_m - near_m)
    P[2, 3] = -2 * far_m * near_m / (far_m - near_m)
    P[3, 2] = -1.0
    return P.T.flatten().tolist()


def metric_depth(zbuffer: np.ndarray, near_m: float, far_m: float) -> np.ndarray:
    """Metric z [m] from an OpenGL depth buffer in [0, 1]; the far plane (nothing hit) becomes 0."""
    z = far_m * near_m / (far_m - (far_m - near_m) * zbuffer.astype(float))
    return np.where(zbuffer < 1.0 - 1e-7, z, 0.0).astype(np.float32)


class Camera:
    """A named camera whose pose comes from a callable (fixed in the world, or following a link)."""

    def __init__(self, name: str, config: CameraConfig, X_WC: Callable[[], np.ndarray]):
        self.name = name
        self.config = config
        self._X_WC = X_WC

    def X_WC(self) -> np.ndarray:
        return self._X_WC()

    def capture(self, client: int, rng: np.random.Generator | None, sim_time_s: float = 0.0) -> Observation:
        """Render RGB, depth and segmentation with TinyRenderer; noise applies when configured and rng is given."""
        intrinsics, X_WC = self.config.intrinsics, self.X_WC()
        _, _, rgba, zbuffer, segmentation = p.getCameraImage(
            intrinsics.width,
            intrinsics.height,
            viewMatrix=opengl_view_matrix(X_WC),
            projectionMatrix=opengl_projection_matrix(intrinsics, self.config.near_m, self.config.far_m),
            renderer=p.ER_TINY_RENDERER,
            physicsClientId=client,
        )
        shape = (intrinsics.height, intrinsics.width)
        depth = metric_depth(np.reshape(zbuffer, shape), self.config.near_m, self.config.far_m)
        if self.config.noise is not None and rng is not None:
            depth = self.config.noise.apply(depth, intrinsics.fx, rng)
        return Observation(
            rgb=np.ascontiguousarray(np.reshape(rgba, (*shape, 4))[..., :3], dtype=np.uint8),
            depth=depth,
            K=intrinsics.K,
            X_WC=X_WC,
            camera=self.name,
            segmentation=np.reshape(segmentation, shape).astype(np.int32),
            sim_time_s=sim_time_s,
        )
