"""`SimRobot`: the robot interface (kpam_bt/robot_interface.py) implemented on the pybullet cell.

It is the only way skills and the motion layer reach the simulation. It exposes what a real Panda
senses (joint states, gripper width and force, the external-torque estimate, camera images) and
takes its commands (joint targets, gripper targets); the object's body, pose and asset stay in the
cell, which the trial runner keeps. Captures carry no segmentation image; each capture is also
handed to `on_capture` (the runner notes the object's true pose then, to score perception after
the run: nothing flows back), and the runner may watch every step (`on_step`: its safety monitor and the
faults of the world, kpam_bt/eval/faults.py).

An injected fault of the robot's own hardware (`RobotFault`: a hand that ignores a command, a damaged
image) sits between the commands and the cell, or between the cell and a capture; skills cannot tell it
is there, only what it does.

Simulator artefacts worked around here, named as such:

- `release_finger_anchors`: pybullet's anchored finger contacts glue opening fingers to what they
  held (see `Robot.drop_finger_contacts`); opening the hand drops them first.
- the external-torque estimate (`kpam_bt.world.external_torque`) uses the dynamics pybullet really
  simulates (its inertias; the Panda's link damping is off), read back from it, and reports nothing for a joint
  held at its position limit, whose constraint torque pybullet does not report.

The estimate is updated by `step()` only: steps the cell takes otherwise (the runner settling the
scene) leave it as it was.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np
import pybullet as p

from kpam_bt.robot_interface import KnownScene
from kpam_bt.world.camera import Observation
from kpam_bt.world.cell import Cell
from kpam_bt.world.external_torque import ExternalTorqueConfig, ExternalTorqueEstimator
from kpam_bt.world.fixtures import Part
from kpam_bt.world.layout import FIXTURE_NAMES
from kpam_bt.world.robot import ARM_JOINTS, FINGER_JOINTS


@dataclass(frozen=True)
class JointControlGains:
    """pybullet's POSITION_CONTROL gains for the arm: the simulator's stand-in for Franka's joint impedance controller."""

    position_gain: float = 0.3  # normalised Kp
    velocity_gain: float = 1.0  # normalised Kd


class RobotFault(Protocol):
    """An injected fault of the robot's hardware (kpam_bt.eval.faults.Injection implements it)."""

    def gripper_command(self, width_m: float, force_N: float) -> tuple[float, float] | None:
        """The hand's command as the hand carries it out (None: ignored)."""
        ...

    def observation(self, observation: Observation) -> Observation:
        """A capture as the camera delivers it."""
        ...


class SimRobot:
    """The Panda of a `Cell` behind the robot interface; the cell must hold its object already."""

    def __init__(
        self,
        cell: Cell,
        gains: JointControlGains = JointControlGains(),
        torque_config: ExternalTorqueConfig = ExternalTorqueConfig(),
        on_capture: Callable[[Observation], None] | None = None,
        on_step: Callable[[], None] | None = None,
        fault: RobotFault | None = None,
    ):
        self._cell = cell
        self._robot = cell.robot
        self._gains = gains
        self._on_capture = on_capture
        self._on_step = on_step
        self._fault = fault
        self._scene = KnownScene(cell.layout, tuple(name for name in cell.bodies if name in FIXTURE_NAMES))
        self._torques = ExternalTorqueEstimator(cell.client, cell.robot.body, cell.time_step_s, torque_config)
        self._opened_to_m = self._robot.gripper_width()

    @property
    def control_period_s(self) -> float:
        return self._cell.time_step_s

    @property
    def scene(self) -> KnownScene:
        return self._scene

    def time_s(self) -> float:
        return self._cell.sim_time_s

    def step(self) -> None:
        self._torques.before_step()
        self._cell.step()
        self._torques.after_step()
        if self._on_step is not None:
            self._on_step()

    def joint_positions(self) -> np.ndarray:
        return self._robot.q()

    def joint_velocities(self) -> np.ndarray:
        states = p.getJointStates(self._robot.body, ARM_JOINTS, physicsClientId=self._cell.client)
        return np.array([s[1] for s in states])

    def command_joints(self, q: np.ndarray, dq: np.ndarray | None = None) -> None:
        n = len(ARM_JOINTS)
        dq = np.zeros(n) if dq is None else np.asarray(dq, float)
        p.setJointMotorControlArray(
            self._robot.body,
            ARM_JOINTS,
            p.POSITION_CONTROL,
            targetPositions=[float(a) for a in q],
            targetVelocities=[float(v) for v in dq],
            forces=list(self._robot.gains.arm_max_force_N),
            positionGains=[self._gains.position_gain] * n,
            velocityGains=[self._gains.velocity_gain] * n,
            physicsClientId=self._cell.client,
        )

    def external_torques(self) -> np.ndarray:
        return self._torques.tau_ext()

    def link_boxes(self) -> list[Part]:
        return self._robot.collision_boxes()

    def gripper_width(self) -> float:
        return self._robot.gripper_width()

    def gripper_speed(self) -> float:
        states = p.getJointStates(self._robot.body, FINGER_JOINTS, physicsClientId=self._cell.client)
        return float(max(abs(s[1]) for s in states))

    def gripper_force(self) -> float:
        states = p.getJointStates(self._robot.body, FINGER_JOINTS, physicsClientId=self._cell.client)
        return float(np.mean([abs(s[3]) for s in states]))

    def command_gripper(self, width_m: float, force_N: float) -> None:
        if self._fault is not None:
            carried_out = self._fault.gripper_command(width_m, force_N)
            if carried_out is None:
                return
            width_m, force_N = carried_out
        if width_m > self._robot.gripper_width():
            self.release_finger_anchors()
        self._robot.command_gripper(width_m, force_N)

    def release_finger_anchors(self) -> None:
        """SIMULATOR ARTEFACT: drop the fingers' anchored contact points before they open (`Robot.drop_finger_contacts`)."""
        self._robot.drop_finger_contacts()

    def camera_names(self) -> Sequence[str]:
        return tuple(self._cell.cameras)

    def camera_pose(self, camera: str) -> np.ndarray:
        return self._cell.cameras[camera].X_WC()

    def capture(self, camera: str) -> Observation:
        observation = self._cell.capture(camera)
        if self._on_capture is not None:
            self._on_capture(observation)
        if self._fault is not None:
            observation = self._fault.observation(observation)
        return replace(observation, segmentation=None)
