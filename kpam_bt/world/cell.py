"""The simulated work cell: one pybullet DIRECT client with floor, table, Panda, fixtures, cameras and an object.

Several cells can live in one process: every pybullet call names this cell's client.

    with Cell.build(fixtures=("rack",)) as cell:
        cell.drop_object(load_asset(path), np.random.default_rng(seed), pose="upright")
        observation = cell.capture("wrist")
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pybullet as p
from scipy.spatial.transform import Rotation

from kpam_bt.errors import KpamBtError, UserInputError, choices
from kpam_bt.transforms import look_at, make_X, rot_z
from kpam_bt.world.camera import Camera, CameraConfig, Observation, WristMount
from kpam_bt.world.fixtures import create_fixture, create_floor, create_table
from kpam_bt.world.layout import DEFAULT_LAYOUT, FIXTURE_NAMES, CellLayout
from kpam_bt.world.objects.asset import ObjectAsset
from kpam_bt.world.objects.spawn import object_pose, set_object_pose, spawn_object
from kpam_bt.world.robot import Robot

ObjectPose = Literal["upright", "lying", "any"]
OBJECT_POSES: tuple[str, ...] = ("upright", "lying", "any")
CAMERA_NAMES: tuple[str, ...] = ("wrist", "fixed")
FIXED_CAMERA_EYE_W: tuple[float, float, float] = (1.05, -0.40, 0.60)  # front right of the table, 0.7 m from the holding point
SETTLE_MAX_STEPS = 1200  # 5 s at 240 Hz
SOLVER_RESIDUAL_THRESHOLD = 1e-5  # pybullet's contact solver stops here (its default 1e-7)


class ObjectNotSettled(KpamBtError):
    """A dropped object was still moving when the step budget ran out."""


@dataclass(frozen=True)
class SettleCriteria:
    """When an object counts as at rest: both speeds below tolerance for hold_steps consecutive steps."""

    linear_tol_m_s: float = 0.005
    angular_tol_rad_s: float = 0.05
    hold_steps: int = 24


class Cell:
    """A built cell. Use `Cell.build(...)`; close it (or use it as a context manager) to disconnect."""

    def __init__(
        self,
        client: int,
        layout: CellLayout,
        bodies: dict[str, int],
        robot: Robot,
        cameras: dict[str, Camera],
        time_step_s: float,
        noise_rng: np.random.Generator,
    ):
        self.client = client
        self.layout = layout
        self.bodies = bodies
        self.robot = robot
        self.cameras = cameras
        self.time_step_s = time_step_s
        self.noise_rng = noise_rng
        self.asset: ObjectAsset | None = None
        self.steps = 0

    @classmethod
    def build(
        cls,
        fixtures: Sequence[str] = (),
        layout: CellLayout = DEFAULT_LAYOUT,
        camera_configs: Mapping[str, CameraConfig] | None = None,
        wrist_mount: WristMount = WristMount(),
        fixed_camera_eye_W: tuple[float, float, float] = FIXED_CAMERA_EYE_W,
        time_step_s: float = 1.0 / 240,
        noise_seed: int = 0,
    ) -> Cell:
        """Connect a DIRECT client and build table, robot (at HOME_Q), the named fixtures and both cameras.

        camera_configs maps 'wrist' and/or 'fixed' to a CameraConfig (default: 640x480 with noise).
        noise_seed seeds the depth noise of captures that are not given their own Generator.
        """
        unknown = [name for name in fixtures if name not in FIXTURE_NAMES]
        if unknown:
            raise UserInputError(f"scene.fixtures: unknown fixture(s) {', '.join(unknown)} {choices(FIXTURE_NAMES)}")
        configs = dict(camera_configs or {})
        unknown = sorted(set(configs) - set(CAMERA_NAMES))
        if unknown:
            raise UserInputError(f"camera_configs: unknown camera(s) {', '.join(unknown)} {choices(CAMERA_NAMES)}")
        client = p.connect(p.DIRECT)
        try:
            p.setGravity(0.0, 0.0, -9.81, physicsClientId=client)
            p.setTimeStep(time_step_s, physicsClientId=client)
            # The contact solver stops at a residual of 1e-5 instead of pybullet's 1e-7, which a resting
            # mug's 55 contact points never reach in 50 iterations: 0.23 against 0.46 ms a step. At 1e-4
            # (as fast) a lying mug dropped on the table still crept after 5 s (1 drop in 120).
            p.setPhysicsEngineParameter(solverResidualThreshold=SOLVER_RESIDUAL_THRESHOLD, physicsClientId=client)
            bodies = {"floor": create_floor(client, layout), "table": create_table(client, layout)}
            robot = Robot.load(client)
            bodies["robot"] = robot.body
            for name in fixtures:
                bodies[name] = create_fixture(client, name, layout)
        except BaseException:
            p.disconnect(physicsClientId=client)
            raise
        X_HC = wrist_mount.X_HC()
        X_WC_fixed = look_at(np.array(fixed_camera_eye_W), np.array(layout.holding_point_W))
        cameras = {
            "wrist": Camera("wrist", configs.get("wrist", CameraConfig()), lambda: robot.X_WHand() @ X_HC),
            "fixed": Camera("fixed", configs.get("fixed", CameraConfig()), lambda: X_WC_fixed),
        }
        return cls(client, layout, bodies, robot, cameras, time_step_s, np.random.default_rng(noise_seed))

    def close(self) -> None:
        if self.client >= 0:
            p.disconnect(physicsClientId=self.client)
            self.client = -1

    def __enter__(self) -> Cell:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def sim_time_s(self) -> float:
        return self.steps * self.time_step_s

    def step(self, n: int = 1) -> None:
        """Advance the simulation n steps of time_step_s."""
        for _ in range(n):
            p.stepSimulation(physicsClientId=self.client)
        self.steps += n

    def add_object(self, asset: ObjectAsset, X_WO: np.ndarray) -> int:
        """Spawn the asset (kpam_bt.world.objects.asset) with its frame O at X_WO; it becomes bodies['object']."""
        if "object" in self.bodies:
            raise KpamBtError("the cell already holds an object; build a new cell for another")
        self.bodies["object"] = spawn_object(self.client, asset, X_WO)
        self.asset = asset
        return self.bodies["object"]

    def X_WO(self) -> np.ndarray:
        """The object's pose (its asset frame O) in the world."""
        return object_pose(self.client, self.bodies["object"])

    def settle(self, max_steps: int = SETTLE_MAX_STEPS, body: int | None = None, criteria: SettleCriteria = SettleCriteria()) -> bool:
        """Step until the body (default: the object) is at rest; True if it settled within max_steps."""
        body = self.bodies["object"] if body is None else body
        calm = 0
        for _ in range(max_steps):
            self.step()
            linear, angular = p.getBaseVelocity(body, physicsClientId=self.client)
            still = np.linalg.norm(linear) < criteria.linear_tol_m_s and np.linalg.norm(angular) < criteria.angular_tol_rad_s
            calm = calm + 1 if still else 0
            if calm >= criteria.hold_steps:
                return True
        return False

    def drop_object(
        self,
        asset: ObjectAsset,
        rng: np.random.Generator,
        pose: ObjectPose = "upright",
        clearance_m: float = 0.003,
        max_steps: int = SETTLE_MAX_STEPS,
    ) -> np.ndarray:
        """Drop the asset in the start area (layout.object_start) and let it settle; the resting X_WO.

        The centre of the object's bounding box starts at a uniform position in a disc of radius
        jitter_xy_m around center_xy, with a uniform yaw;
        'upright' keeps the object's +z up, 'lying' turns it onto its side (a uniform roll about
        a horizontal axis), 'any' draws a uniform random orientation. The lowest point of its
        collision shape starts clearance_m above the table.
        """
        if pose not in OBJECT_POSES:
            raise UserInputError(f"scene.object_pose: '{pose}' is not a start pose {choices(OBJECT_POSES)}")
        start = self.layout.object_start
        radius, angle = start.jitter_xy_m * np.sqrt(rng.random()), rng.uniform(-np.pi, np.pi)
        xy = np.array(start.center_xy) + radius * np.array([np.cos(angle), np.sin(angle)])
        R_yaw = rot_z(rng.uniform(*start.yaw_range_rad))
        if pose == "upright":
            R_WO = R_yaw
        elif pose == "lying":
            R_WO = R_yaw @ Rotation.from_euler("y", np.pi / 2).as_matrix() @ rot_z(rng.uniform(-np.pi, np.pi))
        else:
            R_WO = Rotation.random(random_state=rng).as_matrix()
        xy = xy - (R_WO @ asset.bounds_O.mean(axis=0))[:2]  # the sample places the mesh's bounding-box centre
        spawn_height_m = 0.5
        body = self.add_object(asset, make_X(R_WO, [*xy, spawn_height_m]))
        gap_m = min(c[8] for c in p.getClosestPoints(body, self.bodies["table"], 2 * spawn_height_m, physicsClientId=self.client))
        set_object_pose(self.client, body, asset, make_X(R_WO, [*xy, spawn_height_m - gap_m + clearance_m]))
        if not self.settle(max_steps, body):
            raise ObjectNotSettled(f"object '{asset.name}' still moving after {max_steps} steps")
        return self.X_WO()

    def capture(self, camera_name: str, rng: np.random.Generator | None = None) -> Observation:
        """Render one camera now; depth noise is drawn from rng (default: the cell's noise stream)."""
        if camera_name not in self.cameras:
            raise UserInputError(f"camera '{camera_name}' is not a camera of the cell {choices(self.cameras)}")
        return self.cameras[camera_name].capture(self.client, self.noise_rng if rng is None else rng, self.sim_time_s)
