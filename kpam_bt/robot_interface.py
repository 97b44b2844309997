"""The robot interface: everything a skill, the motion layer and the executive may sense and command.

A real Panda knows its joint states, its gripper's width and force, an estimate of the external
joint torques, its camera images (with intrinsics and calibrated poses) and the static scene it
was told about (the table and the fixtures of the layout). Skills and the motion layer receive a
`RobotInterface` and nothing else of the world: no body ids, no object pose, no asset, no
simulator client. This is ros2_control's split of state and command interfaces, with libfranka's
quantities (``q``, ``dq``, ``tau_ext_hat_filtered``, the gripper's width and force).

`kpam_bt.world.sim_robot.SimRobot` implements it on the pybullet cell; a driver for a real arm
implements the same methods (docs/architecture.md, "The robot interface"). The trial runner keeps
the cell; only the judges and the oracle ablation reach ground truth, through the runner.

Time advances only through `step()`: one control period of `control_period_s` (the simulator
steps its physics, a real driver waits for the next state). A joint or gripper command holds
until the next one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from kpam_bt.world.camera import Observation
from kpam_bt.world.fixtures import Part
from kpam_bt.world.layout import CellLayout


@dataclass(frozen=True)
class KnownScene:
    """The static scene the robot was told about: the layout (table, start area, fixture frames) and
    which fixtures stand in it. Their geometry follows from the layout (kpam_bt.world.fixtures)."""

    layout: CellLayout
    fixtures: tuple[str, ...]


@runtime_checkable
class RobotInterface(Protocol):
    """A Panda arm with its hand and cameras, as a controller sees it (SI units, world frame W)."""

    @property
    def control_period_s(self) -> float:
        """The duration of one `step()` [s]."""
        ...

    @property
    def scene(self) -> KnownScene:
        """The static scene the robot was told about."""
        ...

    def time_s(self) -> float:
        """The robot's clock [s] since the run started."""
        ...

    def step(self) -> None:
        """Let one control period pass with the current commands."""
        ...

    # Arm
    def joint_positions(self) -> np.ndarray:
        """The 7 arm joint angles q [rad]."""
        ...

    def joint_velocities(self) -> np.ndarray:
        """The 7 arm joint velocities dq [rad/s]."""
        ...

    def command_joints(self, q: np.ndarray, dq: np.ndarray | None = None) -> None:
        """Track q (7,) [rad] with velocity feed-forward dq (default zero), within the torque ratings."""
        ...

    def external_torques(self) -> np.ndarray:
        """The estimated external joint torques (7,) [N m]: measured minus the model's (gravity,
        inertia, Coriolis), as Franka reports them: a push F on the arm reads -J^T F. Contact with
        anything, including what the hand holds, shows here."""
        ...

    def link_boxes(self) -> list[Part]:
        """Boxes bounding the robot's collision geometry now (from its model and joint state)."""
        ...

    # Gripper
    def gripper_width(self) -> float:
        """The distance between the finger pads [m]."""
        ...

    def gripper_speed(self) -> float:
        """The fastest finger's speed [m/s]."""
        ...

    def gripper_force(self) -> float:
        """The force each finger pushes with now [N] (its motor's effort)."""
        ...

    def command_gripper(self, width_m: float, force_N: float) -> None:
        """Drive the fingers towards an opening of width_m, each pushing with at most force_N."""
        ...

    # Cameras
    def camera_names(self) -> Sequence[str]:
        ...

    def camera_pose(self, camera: str) -> np.ndarray:
        """X_WC of a camera now (OpenCV convention; a wrist camera moves with the hand)."""
        ...

    def capture(self, camera: str) -> Observation:
        """One RGB-D image of a camera now (``segmentation`` is None: a real camera has none)."""
        ...
