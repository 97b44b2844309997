"""The Panda hand: open to a width, close with a force limit, run tick by tick; grasp detection.

Each finger is a prismatic joint driven by a pybullet POSITION_CONTROL motor whose force is capped
at the requested grip force, so closing on an object squeezes it with that force per finger and
the motors keep squeezing while the arm moves (the arm's execution never commands the fingers).

The fingers stay symmetric through the gear constraint `Robot.load` adds (the URDF's mimic joint),
and they do not collide with each other, so closing on nothing closes them fully.

Opening first drops every contact point the fingers hold (`Robot.drop_finger_contacts`), so released
fingers come away from the object instead of staying glued to it by anchored contacts pybullet kept
from the grip.

A grasp is detected from two measurements: the opening is neither fully closed nor at the width the
hand was opened to (something stopped the fingers), and both finger links touch the object. A 3 mm
mug wall squeezed with 40 N measures 2.7 mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as p

from kpam_bt.motion.execution import ExecutionState
from kpam_bt.world.robot import FINGER_JOINTS, FINGER_MAX_OPENING_M, Robot


@dataclass(frozen=True)
class GripperConfig:
    close_force_N: float = 40.0  # per finger; the Panda hand grips with up to 70 N continuous
    open_force_N: float = 20.0  # per finger, when opening
    still_speed_m_s: float = 0.001  # both fingers slower than this ...
    still_steps: int = 12  # ... for this many consecutive steps: the fingers have stopped
    min_motion_s: float = 0.1  # not before this: fingers just commanded have not picked up speed yet
    timeout_s: float = 2.0  # a motion still going after this fails
    closed_width_m: float = 0.002  # narrower than this: closed on nothing
    blocked_margin_m: float = 0.004  # this much short of the commanded opening: something is in the way


@dataclass(frozen=True)
class GripperStatus:
    state: ExecutionState  # RUNNING, DONE (fingers stopped) or FAILED (timeout)
    width_m: float
    sim_time_s: float
    reason: str | None = None


@dataclass(frozen=True)
class GraspCheck:
    """Whether `body` is held: the opening is between closed and open, and both fingers touch it."""

    held: bool
    width_m: float
    left_contact: bool
    right_contact: bool
    reason: str | None = None  # why not held


class Gripper:
    """The hand of one robot. `open` / `close` start a motion; `advance` runs it in bounded chunks."""

    def __init__(self, robot: Robot, config: GripperConfig = GripperConfig()):
        self.robot = robot
        self.config = config
        self._dt_s = float(p.getPhysicsEngineParameters(physicsClientId=robot.client)["fixedTimeStep"])
        self._opened_to_m = self.width_m()
        self._start_motion()

    @property
    def steps_taken(self) -> int:
        """Simulation steps stepped since the last open or close."""
        return self._steps

    def width_m(self) -> float:
        """The distance between the finger pads [m]."""
        return self.robot.gripper_width()

    def open(self, width_m: float = 2 * FINGER_MAX_OPENING_M, force_N: float | None = None) -> None:
        """Start opening (or closing) to width_m, 0 to 0.08 m, each finger pushing with at most force_N
        (default: the config's open force)."""
        self._opened_to_m = float(np.clip(width_m, 0.0, 2 * FINGER_MAX_OPENING_M))
        self.robot.drop_finger_contacts()
        self.robot.command_gripper(self._opened_to_m, self.config.open_force_N if force_N is None else force_N)
        self._start_motion()

    def hold(self) -> None:
        """Keep the fingers where they are now (no squeezing, no pushing), e.g. after opening was blocked."""
        self._opened_to_m = self.width_m()
        self.robot.command_gripper(self._opened_to_m, self.config.open_force_N)
        self._start_motion()

    def close(self, force_N: float | None = None) -> None:
        """Start closing, each finger pushing with at most force_N (default: the config's)."""
        self.robot.command_gripper(0.0, self.config.close_force_N if force_N is None else force_N)
        self._start_motion()

    def advance(self, max_steps: int) -> GripperStatus:
        """Step the simulation up to max_steps times; DONE once the fingers have stopped moving."""
        if self._status.state is not ExecutionState.RUNNING:
            return self._status
        for _ in range(max_steps):
            p.stepSimulation(physicsClientId=self.robot.client)
            self._steps += 1
            t = self._steps * self._dt_s
            speeds = [abs(s[1]) for s in p.getJointStates(self.robot.body, FINGER_JOINTS, physicsClientId=self.robot.client)]
            self._still = self._still + 1 if max(speeds) < self.config.still_speed_m_s else 0
            if self._still >= self.config.still_steps and t >= self.config.min_motion_s:
                self._status = GripperStatus(ExecutionState.DONE, self.width_m(), t)
                return self._status
            if t >= self.config.timeout_s:
                self._status = GripperStatus(ExecutionState.FAILED, self.width_m(), t, "fingers still moving at timeout")
                return self._status
            self._status = GripperStatus(ExecutionState.RUNNING, self.width_m(), t)
        return self._status

    def grasp_check(self, body: int) -> GraspCheck:
        """Is `body` held? Measured now: finger opening and finger-body contact points."""
        width = self.width_m()
        left, right = (
            len(p.getContactPoints(self.robot.body, body, linkIndexA=finger, physicsClientId=self.robot.client)) > 0
            for finger in FINGER_JOINTS
        )
        if width <= self.config.closed_width_m:
            reason = f"fingers closed ({1000 * width:.1f} mm): nothing between them"
        elif width >= self._opened_to_m - self.config.blocked_margin_m:
            reason = f"fingers still open ({1000 * width:.1f} mm)"
        elif not (left and right):
            reason = "the object touches " + ("no finger" if not (left or right) else "only one finger")
        else:
            reason = None
        return GraspCheck(reason is None, width, left, right, reason)

    def _start_motion(self) -> None:
        self._steps = 0
        self._still = 0
        self._status = GripperStatus(ExecutionState.RUNNING, self.width_m(), 0.0)
