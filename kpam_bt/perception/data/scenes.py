"""Labelled frames of one randomised scene: sample it in the cell, render the trees' views, label them.

A scene is one object instance resting on the table of a freshly built cell (the category's task
fixtures, the trials' cameras: wrist 320 x 240, fixed 640 x 480), with randomised looks and 0-3
distractors. It yields ``config.views`` frames in that order (default: 2 ``wrist_perceive``, 4
``wrist_viewpoint``, 2 ``fixed_in_hand``; in-hand views come last because they lift the object):

- ``wrist_perceive``: the arm at HOME_Q plus Gaussian joint jitter (the Perceive skill's first view).
- ``wrist_viewpoint``: the camera at p_WC = c + r (cos e cos a, cos e sin a, sin e) looking at c
  (kpam_bt/perception/viewpoints.py), c the object's box centre jittered per axis, a uniform,
  e and r uniform in their ranges; the hand at X_WH = X_WC X_HC^-1 by closed-form IK. Poses
  without IK, or where the arm touches the table, a fixture, the object or a distractor, are
  redrawn (``ik_tries`` times, then the view falls back to a ``wrist_perceive`` frame).
- ``fixed_in_hand``: a simulated top-down grasp, shown to the fixed camera. The tool frame T
  (its +z the approach axis) points down, tilted by up to ``grasp_tilt_deg`` about a random
  horizontal axis, at a random yaw, with its origin ``grasp_depth_m`` below a random point of the
  object's top 1.5 cm. Each finger closes from its open position to the outermost object point
  in its pad's slab (|x_T| < 1 cm, |z_T| < 0.9 cm); the object keeps X_TO = X_WT^-1 X_WO from
  the grasp. The hand is then turned by a uniform yaw about the vertical and placed (IK on T)
  so the object's box centre is at holding_point_W plus jitter; the object is teleported with it.
  No physics: only the rendering (fingers and arm occlude it as they would).

Randomisation (``domain_randomisation``, on by default): object colour (HSV), table colour and a
noise or stripe texture (PNG written with cv2, loaded with p.loadTexture), fixture colours,
per-frame lighting (direction, colour, ambient / diffuse / specular coefficients, shadows) passed
to getCameraImage with the cameras' exact view and projection matrices, the fixed camera's eye
and look-at point, the gripper opening in wrist views, and distractors (the other category's
instances, boxes, cylinders) standing 1-20 cm from the object, so some occlude it. Off, a scene
renders as a trial does (asset colours, default light, no distractors, exact fixed camera).

Labels: ``semantic`` maps each pixel's body (pybullet's segmentation buffer: data generation
and judges only) to CATEGORY_IDS of the object there, 0 elsewhere; ``target`` is the labelled
object's pixels. A keypoint is ``out_of_view`` when z_C <= the near plane or its pixel
(rounded) is outside the image, ``occluded`` when the clean depth there is more than
``occlusion_margin_m`` in front of it, else ``visible``.

Randomness: scene i draws from SeedSequence([seed, crc32(category), split id, i, key]); key 0
picks the instances (`scene_instances`), key 1 + attempt the scene (an object that does not
settle redraws it), key 1000 + frame the frame's depth noise.
"""

from __future__ import annotations

import colorsys
import contextlib
import ctypes
import os
import sys
import tempfile
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pybullet as p
from scipy.spatial.transform import Rotation

from kpam_bt import registry
from kpam_bt.errors import KpamBtError
from kpam_bt.perception.data.format import CATEGORY_IDS, KEYPOINT_STATES, VIEW_KINDS
from kpam_bt.perception.pointcloud import project
from kpam_bt.transforms import inv, look_at, make_X, rot_z, transform_points
from kpam_bt.world.camera import (
    Camera,
    CameraConfig,
    CameraIntrinsics,
    Observation,
    WristMount,
    metric_depth,
    opengl_projection_matrix,
    opengl_view_matrix,
)
from kpam_bt.world.cell import FIXED_CAMERA_EYE_W, Cell, ObjectNotSettled
from kpam_bt.world.layout import DEFAULT_LAYOUT, CellLayout
from kpam_bt.world.objects.asset import ObjectAsset, load_asset
from kpam_bt.world.objects.instance import SPLIT_IDS, instance_name
from kpam_bt.world.objects.spawn import set_object_pose, spawn_object
from kpam_bt.world.robot import ARM_JOINTS, HOME_Q

GENERATOR_VERSION = "1"
"""The manifest's generator_version: bump it when the sampling here changes (the same seed then gives other frames)."""

WRIST_CAMERA = CameraConfig(intrinsics=CameraIntrinsics.from_fov(320, 240, 42.5))  # kpam_bt/eval/trial.py's wrist camera
CATEGORY_FIXTURES: dict[str, tuple[tuple[str, ...], ...]] = {"mug": (("rack",), ("shelf",)), "shoe": (("shoe_rack",),)}
"""The fixtures of each category's tasks (kpam_bt/tasks/*.yaml); a scene builds one set of them."""
DEFAULT_VIEWS = ("wrist_perceive",) * 2 + ("wrist_viewpoint",) * 4 + ("fixed_in_hand",) * 2


class SceneError(KpamBtError):
    """A scene could not be sampled (the object never settled in any attempt)."""


@dataclass(frozen=True)
class SceneConfig:
    """How scenes are sampled; the defaults are what `kpam-bt data generate` renders (lengths [m], angles [deg])."""

    views: tuple[str, ...] = DEFAULT_VIEWS
    instance_pool: int = 100  # instance indices 0 .. pool-1 of the split
    pose_weights: dict[str, tuple[float, float, float]] = field(
        default_factory=lambda: {"mug": (0.5, 0.3, 0.2), "shoe": (0.8, 0.1, 0.1)}
    )  # upright, lying, any (cell.drop_object)
    start_jitter_xy_m: float = 0.08  # the start disc's radius (trials: 0.04)
    domain_randomisation: bool = True
    home_q_sigma_rad: float = 0.03
    elevation_deg: tuple[float, float] = (15.0, 60.0)
    distance_m: tuple[float, float] = (0.30, 0.55)
    look_at_jitter_m: float = 0.03
    ik_tries: int = 12
    grasp_tilt_deg: float = 20.0
    grasp_depth_m: tuple[float, float] = (0.005, 0.02)
    holding_jitter_m: float = 0.03
    fixed_camera_jitter_m: float = 0.02
    max_distractors: int = 3
    distractor_gap_m: tuple[float, float] = (0.01, 0.20)  # between the object's and the distractor's footprints
    texture_probability: float = 0.7
    shadow_probability: float = 0.5
    occlusion_margin_m: float = 0.01
    scene_attempts: int = 4


@dataclass(frozen=True, eq=False)
class LabelledFrame:
    """One rendered, labelled frame at the camera's trial resolution; every array is a plain copy (safe to keep).

    keypoints_W (P, 3) [m] are the object's true keypoints at capture, in keypoint_names order;
    keypoint_state (P,) indexes KEYPOINT_STATES. robot_parts are the robot's boxes at capture
    (kpam_bt.world.robot.Robot.collision_boxes, as the robot interface's link_boxes). clean_depth is the exact rendered depth [m].
    """

    observation: Observation
    semantic: np.ndarray
    target: np.ndarray
    keypoint_names: tuple[str, ...]
    keypoints_W: np.ndarray
    keypoint_state: np.ndarray
    view: str
    pose: str
    instance: int
    scene: int
    tags: tuple[str, ...]
    robot_parts: tuple[Any, ...]
    fixtures: tuple[str, ...]
    layout: CellLayout
    clean_depth: np.ndarray


def scene_stream(category: str, split: str, scene_index: int, seed: int, key: int) -> np.random.Generator:
    """The random stream `key` of scene `scene_index` (see the module docstring)."""
    return np.random.default_rng(
        np.random.SeedSequence([seed, zlib.crc32(category.encode()), SPLIT_IDS[split], scene_index, key])
    )


def scene_instances(category: str, split: str, scene_index: int, seed: int, config: SceneConfig = SceneConfig()) -> dict[str, int]:
    """The instance index per category scene `scene_index` may show: its object's, then each other category's
    (the distractor of that category, if the scene draws one)."""
    rng = scene_stream(category, split, scene_index, seed, 0)
    ordered = [category, *(name for name in CATEGORY_IDS if name != category)]
    return {name: int(rng.integers(config.instance_pool)) for name in ordered}


def instance_directory(category: str, split: str, index: int, instances_dir: Path) -> Path:
    """The asset directory of instance `index`, generated into instances_dir when it is not there yet."""
    directory = Path(instances_dir) / instance_name(category, split, index)
    if not (directory / "object.yaml").is_file():
        directory = registry.load("category", category).generate(split, index, Path(instances_dir))
    return directory


def keypoint_labels(
    keypoints_W: np.ndarray, K: np.ndarray, X_WC: np.ndarray, clean_depth: np.ndarray, near_m: float, margin_m: float
) -> np.ndarray:
    """KEYPOINT_STATES index per keypoint, from their projection and the clean depth image."""
    uv, z = project(keypoints_W, K, X_WC)
    height, width = clean_depth.shape
    states = np.full(len(z), KEYPOINT_STATES.index("out_of_view"), np.uint8)
    pixel = np.round(np.nan_to_num(uv, nan=-1.0, posinf=-1.0, neginf=-1.0)).astype(np.int64)
    inside = (z > near_m) & np.all(np.isfinite(uv), axis=1)
    inside &= (pixel[:, 0] >= 0) & (pixel[:, 0] < width) & (pixel[:, 1] >= 0) & (pixel[:, 1] < height)
    for i in np.flatnonzero(inside):
        seen_z = clean_depth[pixel[i, 1], pixel[i, 0]]
        occluded = 0 < seen_z < z[i] - margin_m
        states[i] = KEYPOINT_STATES.index("occluded" if occluded else "visible")
    return states


@contextlib.contextmanager
def quiet_output(fd: int = 1) -> Iterator[None]:
    """Send a file descriptor (default stdout) to /dev/null meanwhile: pybullet's C code prints on connect."""
    libc = ctypes.CDLL(None)
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(fd)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), fd)
            yield
    finally:
        libc.fflush(None)  # C stdio buffers what it printed; flush it while it still goes to /dev/null
        os.dup2(saved, fd)
        os.close(saved)


@dataclass(frozen=True)
class _Lighting:
    """getCameraImage's lighting arguments (empty: pybullet's defaults, as the trials render)."""

    arguments: dict[str, Any]


def _random_lighting(rng: np.random.Generator, config: SceneConfig) -> _Lighting:
    if not config.domain_randomisation:
        return _Lighting({})
    azimuth, elevation = rng.uniform(-np.pi, np.pi), rng.uniform(np.deg2rad(30), np.deg2rad(90))
    return _Lighting(
        {
            "lightDirection": [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)],
            "lightColor": rng.uniform(0.75, 1.0, 3).tolist(),
            "lightDistance": 2.0,
            "lightAmbientCoeff": float(rng.uniform(0.3, 0.8)),
            "lightDiffuseCoeff": float(rng.uniform(0.3, 0.8)),
            "lightSpecularCoeff": float(rng.uniform(0.0, 0.5)),
            "shadow": int(rng.random() < config.shadow_probability),
        }
    )


def render(
    client: int, name: str, camera: CameraConfig, X_WC: np.ndarray, lighting: _Lighting, noise_rng: np.random.Generator
) -> tuple[Observation, np.ndarray]:
    """Camera.capture's rendering (same view and projection matrices, same noise model) with lighting; also the clean depth."""
    intrinsics = camera.intrinsics
    _, _, rgba, zbuffer, segmentation = p.getCameraImage(
        intrinsics.width,
        intrinsics.height,
        viewMatrix=opengl_view_matrix(X_WC),
        projectionMatrix=opengl_projection_matrix(intrinsics, camera.near_m, camera.far_m),
        renderer=p.ER_TINY_RENDERER,
        physicsClientId=client,
        **lighting.arguments,
    )
    shape = (intrinsics.height, intrinsics.width)
    clean = metric_depth(np.reshape(zbuffer, shape), camera.near_m, camera.far_m)
    depth = clean if camera.noise is None else camera.noise.apply(clean, intrinsics.fx, noise_rng)
    observation = Observation(
        rgb=np.ascontiguousarray(np.reshape(rgba, (*shape, 4))[..., :3], dtype=np.uint8),
        depth=depth,
        K=intrinsics.K,
        X_WC=np.array(X_WC, float),
        camera=name,
        segmentation=np.reshape(segmentation, shape).astype(np.int32),
    )
    return observation, clean


def _random_rgba(rng: np.random.Generator, saturation_max: float = 0.9) -> list[float]:
    r, g, b = colorsys.hsv_to_rgb(rng.uniform(0, 1), rng.uniform(0, saturation_max), rng.uniform(0.15, 0.95))
    return [r, g, b, 1.0]


def _table_texture(rng: np.random.Generator, rgba: list[float], directory: Path) -> Path:
    """A 128 x 128 PNG: blurred noise or stripes at a random angle and period, tinted by rgba (BGR on disk)."""
    size = 128
    if rng.random() < 0.5:
        noise = rng.standard_normal((size, size)).astype(np.float32)
        pattern = cv2.GaussianBlur(noise, (0, 0), sigmaX=float(rng.uniform(0.5, 6.0)))
        pattern = (pattern - pattern.min()) / max(float(np.ptp(pattern)), 1e-6)
    else:
        v, u = np.mgrid[0:size, 0:size].astype(np.float32)
        angle, period = rng.uniform(0, np.pi), rng.uniform(4.0, 32.0)
        pattern = 0.5 + 0.5 * np.sin(2 * np.pi * (u * np.cos(angle) + v * np.sin(angle)) / period)
    contrast = rng.uniform(0.2, 0.7)
    shade = (1 - contrast) + contrast * pattern[..., None]
    image = np.clip(shade * np.array(rgba[:3])[::-1] * 255, 0, 255).astype(np.uint8)
    path = directory / f"table_{rng.integers(1 << 30)}.png"
    cv2.imwrite(str(path), image)
    return path


class _Scene:
    """One sampled scene in its own cell: the object at rest, the randomised looks, the distractors."""

    def __init__(self, category: str, split: str, index: int, seed: int, asset: ObjectAsset, instances: dict[str, int],
                 instances_dir: Path, config: SceneConfig, rng: np.random.Generator, scratch: Path):
        self.category, self.split, self.index, self.seed = category, split, index, seed
        self.asset, self.instances, self.config, self.rng = asset, instances, config, rng
        options = CATEGORY_FIXTURES[category]
        self.fixtures = options[int(rng.integers(len(options)))]
        self.pose = str(rng.choice(["upright", "lying", "any"], p=np.asarray(config.pose_weights[category]) / sum(config.pose_weights[category])))
        start = replace(DEFAULT_LAYOUT.object_start, jitter_xy_m=config.start_jitter_xy_m)
        layout = replace(DEFAULT_LAYOUT, object_start=start)
        with quiet_output():
            self.cell = Cell.build(fixtures=self.fixtures, layout=layout, camera_configs={"wrist": WRIST_CAMERA})
        try:
            self.cell.drop_object(asset, rng, pose=self.pose)
            self.X_WO_rest = self.cell.X_WO()
            self.category_of_body = {self.cell.bodies["object"]: CATEGORY_IDS[category]}
            self.obstacles = [self.cell.bodies[name] for name in ("table", *self.fixtures)]
            if config.domain_randomisation:
                self._randomise_looks(scratch)
                self._add_distractors(instances_dir)
        except BaseException:
            self.cell.close()
            raise
        self.X_HC = WristMount().X_HC()
        self.points_O = None

    def _randomise_looks(self, scratch: Path) -> None:
        client, rng = self.cell.client, self.rng
        p.changeVisualShape(self.cell.bodies["object"], -1, rgbaColor=_random_rgba(rng), physicsClientId=client)
        table_rgba = _random_rgba(rng, 0.5)
        if rng.random() < self.config.texture_probability:
            texture = p.loadTexture(str(_table_texture(rng, table_rgba, scratch)), physicsClientId=client)
            p.changeVisualShape(self.cell.bodies["table"], -1, textureUniqueId=texture, rgbaColor=[1, 1, 1, 1], physicsClientId=client)
        else:
            p.changeVisualShape(self.cell.bodies["table"], -1, rgbaColor=table_rgba, physicsClientId=client)
        for name in self.fixtures:
            p.changeVisualShape(self.cell.bodies[name], -1, rgbaColor=_random_rgba(rng, 0.6), physicsClientId=client)

    def _footprint(self, corners_W: np.ndarray) -> tuple[np.ndarray, float]:
        lower, upper = corners_W[:, :2].min(axis=0), corners_W[:, :2].max(axis=0)
        return 0.5 * (lower + upper), 0.5 * float(np.linalg.norm(upper - lower))

    def _add_distractors(self, instances_dir: Path) -> None:
        """0..max_distractors bodies standing around the object, none touching the object, a fixture, the robot or each other."""
        client, rng = self.cell.client, self.rng
        others = [name for name in CATEGORY_IDS if name != self.category]
        center_W, radius_m = self._footprint(transform_points(self.X_WO_rest, _box_corners(self.asset.bounds_O)))
        placed: list[int] = []
        for _ in range(int(rng.integers(self.config.max_distractors + 1))):
            kind = rng.choice(["instance", "box", "cylinder"])
            yaw = rng.uniform(-np.pi, np.pi)
            if kind == "instance":
                other = str(rng.choice(others))
                asset = load_asset(instance_directory(other, self.split, self.instances[other], instances_dir))
                size_radius = 0.5 * float(np.linalg.norm(np.ptp(asset.bounds_O[:, :2], axis=0)))
            elif kind == "box":
                half = rng.uniform([0.015, 0.015, 0.01], [0.06, 0.06, 0.07])
                size_radius = float(np.linalg.norm(half[:2]))
            else:
                radius, half_height = rng.uniform(0.015, 0.05), rng.uniform(0.015, 0.08)
                size_radius = radius
            distance = radius_m + size_radius + rng.uniform(*self.config.distractor_gap_m)
            angle = rng.uniform(-np.pi, np.pi)
            xy = center_W + distance * np.array([np.cos(angle), np.sin(angle)])
            rgba = _random_rgba(rng)
            if kind == "instance":
                center_O = asset.bounds_O.mean(axis=0)
                R_WO = rot_z(yaw)
                position = np.array([*xy, 0.001]) - R_WO @ np.array([center_O[0], center_O[1], asset.bounds_O[0, 2]])
                body = spawn_object(client, asset, make_X(R_WO, position))
                self.category_of_body[body] = CATEGORY_IDS[other]
            else:
                if kind == "box":
                    shape = dict(shapeType=p.GEOM_BOX, halfExtents=half.tolist())
                    collision = p.createCollisionShape(**shape, physicsClientId=client)
                    visual = p.createVisualShape(**shape, rgbaColor=rgba, physicsClientId=client)
                    height = half[2]
                else:
                    shape = dict(shapeType=p.GEOM_CYLINDER, radius=radius)
                    collision = p.createCollisionShape(**shape, height=2 * half_height, physicsClientId=client)
                    visual = p.createVisualShape(**shape, length=2 * half_height, rgbaColor=rgba, physicsClientId=client)
                    height = half_height
                quat = Rotation.from_euler("z", yaw).as_quat().tolist()
                body = p.createMultiBody(0.0, collision, visual, [*xy, height + 0.001], quat, physicsClientId=client)
            p.changeVisualShape(body, -1, rgbaColor=rgba, physicsClientId=client)
            blockers = [self.cell.bodies["object"], self.cell.robot.body, *self.obstacles[1:], *placed]
            if any(p.getClosestPoints(body, other_body, 0.0, physicsClientId=client) for other_body in blockers):
                p.removeBody(body, physicsClientId=client)
                self.category_of_body.pop(body, None)
                continue
            placed.append(body)
        self.obstacles.extend(placed)

    def close(self) -> None:
        self.cell.close()

    def _robot_touches(self, bodies: list[int]) -> bool:
        """Whether a link beyond the base and shoulder (which stand on the table) penetrates one of the bodies."""
        client, robot = self.cell.client, self.cell.robot.body
        return any(
            c[3] >= 2 and c[8] < -0.001 for body in bodies for c in p.getClosestPoints(robot, body, 0.0, physicsClientId=client)
        )

    def _set_arm(self, q: np.ndarray, gripper_width_m: float) -> None:
        robot = self.cell.robot
        robot.set_q(np.clip(q, robot.q_lower, robot.q_upper))
        robot.set_gripper_width(gripper_width_m)

    def _gripper_width(self) -> float:
        return float(self.rng.uniform(0.04, 0.08)) if self.config.domain_randomisation else 0.08

    def place_perceive(self) -> bool:
        q = np.array(HOME_Q) + self.rng.normal(0.0, self.config.home_q_sigma_rad, len(ARM_JOINTS))
        self._set_arm(q, self._gripper_width())
        return True

    def place_viewpoint(self) -> bool:
        from kpam_bt.motion.ik import solve_ik
        from kpam_bt.motion.kinematics import HAND_FRAME

        config, rng = self.config, self.rng
        center_W = transform_points(self.X_WO_rest, self.asset.bounds_O.mean(axis=0))
        target_W = center_W + rng.uniform(-config.look_at_jitter_m, config.look_at_jitter_m, 3)
        azimuth = rng.uniform(-np.pi, np.pi)
        elevation = np.deg2rad(rng.uniform(*config.elevation_deg))
        distance = rng.uniform(*config.distance_m)
        direction = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
        X_WC = look_at(target_W + distance * direction, target_W)
        result = solve_ik(X_WC @ inv(self.X_HC), frame=HAND_FRAME, q_seed=np.array(HOME_Q))
        if not result.success:
            return False
        self._set_arm(result.q, self._gripper_width())
        return not self._robot_touches([self.cell.bodies["object"], *self.obstacles])

    def _object_points_O(self) -> np.ndarray:
        """The visual mesh's vertices and face centres (frame O), for the grasp's finger contacts."""
        if self.points_O is None:
            import trimesh

            mesh = trimesh.load(self.asset.visual_path, force="mesh", process=False)
            self.points_O = np.vstack([mesh.vertices, mesh.triangles_center])
        return self.points_O

    def place_in_hand(self) -> bool:
        from kpam_bt.motion.ik import solve_ik
        from kpam_bt.motion.kinematics import TOOL_FRAME

        config, rng = self.config, self.rng
        points_W = transform_points(self.X_WO_rest, self._object_points_O())
        top = points_W[points_W[:, 2] > points_W[:, 2].max() - 0.015]
        R_down = np.diag([1.0, -1.0, -1.0])
        tilt_axis = rot_z(rng.uniform(-np.pi, np.pi))[:, 0]
        R_tilt = Rotation.from_rotvec(tilt_axis * np.deg2rad(rng.uniform(0, config.grasp_tilt_deg))).as_matrix()
        R_WT = R_tilt @ rot_z(rng.uniform(-np.pi, np.pi)) @ R_down
        grasp_W = top[int(rng.integers(len(top)))] + R_WT[:, 2] * rng.uniform(*config.grasp_depth_m)
        X_WT_grasp = make_X(R_WT, grasp_W)
        points_T = transform_points(inv(X_WT_grasp), points_W)
        slab = points_T[(np.abs(points_T[:, 0]) < 0.01) & (np.abs(points_T[:, 2]) < 0.009)]
        left = slab[(slab[:, 1] > 0) & (slab[:, 1] < 0.04), 1]
        right = -slab[(slab[:, 1] < 0) & (slab[:, 1] > -0.04), 1]
        half_width = max(0.002, left.max(initial=0.0), right.max(initial=0.0))
        X_TO = inv(X_WT_grasp) @ self.X_WO_rest
        center_T = transform_points(X_TO, self.asset.bounds_O.mean(axis=0))
        R_WT_hold = rot_z(rng.uniform(-np.pi, np.pi)) @ R_WT
        holding_W = np.array(self.cell.layout.holding_point_W) + rng.uniform(-1, 1, 3) * config.holding_jitter_m
        X_WT_hold = make_X(R_WT_hold, holding_W - R_WT_hold @ center_T)
        result = solve_ik(X_WT_hold, frame=TOOL_FRAME, q_seed=np.array(HOME_Q))
        if not result.success:
            return False
        self._set_arm(result.q, 2 * half_width + 0.001)
        set_object_pose(self.cell.client, self.cell.bodies["object"], self.asset, X_WT_hold @ X_TO)
        return not self._robot_touches(self.obstacles)

    def fixed_camera_pose(self) -> np.ndarray:
        eye_W, target_W = np.array(FIXED_CAMERA_EYE_W), np.array(self.cell.layout.holding_point_W)
        if self.config.domain_randomisation:
            jitter = self.config.fixed_camera_jitter_m
            eye_W, target_W = eye_W + self.rng.uniform(-jitter, jitter, 3), target_W + self.rng.uniform(-jitter, jitter, 3)
        return look_at(eye_W, target_W)

    def frame(self, view: str, frame_index: int) -> LabelledFrame:
        """Place the robot (and object) for `view` and render it; a wrist_perceive frame when the view finds no pose."""
        placements = {"wrist_viewpoint": self.place_viewpoint, "fixed_in_hand": self.place_in_hand}
        if view in placements and not any(placements[view]() for _ in range(self.config.ik_tries)):
            view = "wrist_perceive"
        if view == "wrist_perceive":
            self.place_perceive()
        camera_name = "fixed" if view == "fixed_in_hand" else "wrist"
        camera: Camera = self.cell.cameras[camera_name]
        X_WC = self.fixed_camera_pose() if camera_name == "fixed" else camera.X_WC()
        noise_rng = scene_stream(self.category, self.split, self.index, self.seed, 1000 + frame_index)
        observation, clean = render(
            self.cell.client, camera_name, camera.config, X_WC, _random_lighting(self.rng, self.config), noise_rng
        )
        ids = observation.segmentation
        semantic = np.zeros(ids.shape, np.uint8)
        for body, category_id in self.category_of_body.items():
            semantic[ids == body] = category_id
        names = tuple(self.asset.keypoints_O)
        keypoints_W = transform_points(self.cell.X_WO(), np.array([self.asset.keypoints_O[name] for name in names]))
        states = keypoint_labels(keypoints_W, observation.K, X_WC, clean, camera.config.near_m, self.config.occlusion_margin_m)
        return LabelledFrame(
            observation=observation,
            semantic=semantic,
            target=ids == self.cell.bodies["object"],
            keypoint_names=names,
            keypoints_W=keypoints_W,
            keypoint_state=states,
            view=view,
            pose=self.pose,
            instance=self.instances[self.category],
            scene=self.index,
            tags=self.asset.tags,
            robot_parts=tuple(self.cell.robot.collision_boxes()),
            fixtures=self.fixtures,
            layout=self.cell.layout,
            clean_depth=clean,
        )


def _box_corners(bounds: np.ndarray) -> np.ndarray:
    return np.array([[bounds[i, 0], bounds[j, 1], bounds[k, 2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])


def scene_frames(
    category: str,
    split: str,
    scene_index: int,
    seed: int,
    instances_dir: Path,
    config: SceneConfig = SceneConfig(),
) -> Iterator[LabelledFrame]:
    """The len(config.views) labelled frames of scene `scene_index`, in config.views order (see the module docstring).

    One cell renders them all (it is built on the first next() and closed when the iterator is
    exhausted or closed); each frame holds its own arrays, so frames stay valid after the
    iterator advances. The instance is generated into instances_dir when it is not there yet.
    """
    if category not in CATEGORY_IDS or split not in SPLIT_IDS:
        raise ValueError(f"category {category!r} / split {split!r} not in {sorted(CATEGORY_IDS)} / {sorted(SPLIT_IDS)}")
    unknown = sorted(set(config.views) - set(VIEW_KINDS))
    if unknown:
        raise ValueError(f"SceneConfig.views: unknown view kind(s) {unknown}, valid: {VIEW_KINDS}")
    instances = scene_instances(category, split, scene_index, seed, config)
    asset = load_asset(instance_directory(category, split, instances[category], instances_dir))
    with tempfile.TemporaryDirectory(prefix="kpam_bt_scene_") as scratch:
        scene = None
        for attempt in range(config.scene_attempts):
            rng = scene_stream(category, split, scene_index, seed, 1 + attempt)
            try:
                scene = _Scene(category, split, scene_index, seed, asset, instances, instances_dir, config, rng, Path(scratch))
                break
            except ObjectNotSettled:
                continue
        if scene is None:
            raise SceneError(f"scene {scene_index}: {asset.name} did not settle in {config.scene_attempts} attempts")
        try:
            for frame_index, view in enumerate(config.views):
                yield scene.frame(view, frame_index)
        finally:
            scene.close()
