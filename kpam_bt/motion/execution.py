"""Running a joint trajectory in the pybullet cell a bounded number of steps at a time.

A skill calls `advance(max_steps)` once per tick; each call steps the simulation at most
max_steps times and returns at once, so the tree stays responsive and can pre-empt the motion
with `stop()`. Every step commands pybullet's POSITION_CONTROL motors with the trajectory's
position and velocity at the current sim time (velocity feed-forward), within the Panda's torque
ratings, then checks tracking error and contacts. After the trajectory's end the arm is held at the
final configuration until it settles within the goal tolerance.

The fingers are not commanded here: their motors keep whatever the gripper last commanded, so a
held object stays gripped while the arm moves.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import pybullet as p

from kpam_bt.motion.trajectory import JointTrajectory
from kpam_bt.world.robot import ARM_JOINTS, Robot


class ExecutionState(enum.Enum):
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"
    STOPPED = "stopped"  # pre-empted by stop(); the arm holds where it was


@dataclass(frozen=True)
class ExecutionConfig:
    position_gain: float = 0.3  # pybullet's normalised Kp for POSITION_CONTROL
    velocity_gain: float = 1.0  # pybullet's normalised Kd
    max_tracking_error_rad: float = 0.05  # any joint further than this from its reference fails the run
    goal_tolerance_rad: float = 2e-3  # every joint this close to the final configuration ...
    goal_velocity_tolerance_rad_s: float = 0.02  # ... and this slow counts as arrived
    settle_timeout_s: float = 1.5  # time allowed after the trajectory's end to arrive
    contact_force_threshold_N: float = 0.5  # contact points pushing less than this are ignored


@dataclass(frozen=True)
class ContactReport:
    """A contact that was not allowed: robot link (or 'held object') against a body, by name."""

    link: str
    body: str
    normal_force_N: float


@dataclass(frozen=True)
class ExecutionStatus:
    state: ExecutionState
    sim_time_s: float  # time since the execution started, on the simulation's clock
    tracking_error_rad: float  # max over joints of |q - q_ref| at the last step
    reason: str | None = None  # why it failed or stopped
    contacts: tuple[ContactReport, ...] = ()


class TrajectoryExecution:
    """One trajectory being executed on one robot; create a new one for every motion.

    ``allowed_contact_bodies`` are body ids the robot (and the held body) may touch (a grasped
    object, the object being grasped); the held body always may. Any other contact of the robot,
    including self contact, or of ``held_body`` with anything but the robot, fails the execution. ``body_names`` maps names to
    body ids (a cell's ``bodies``) so failures name what was hit.
    """

    def __init__(
        self,
        robot: Robot,
        trajectory: JointTrajectory,
        config: ExecutionConfig = ExecutionConfig(),
        allowed_contact_bodies: tuple[int, ...] = (),
        held_body: int | None = None,
        body_names: Mapping[str, int] | None = None,
    ):
        self.robot = robot
        self.trajectory = trajectory
        self.config = config
        self._allowed = set(allowed_contact_bodies) | ({held_body} if held_body is not None else set())
        self._held_body = held_body
        self._names = {body: name for name, body in (body_names or {}).items()}
        self._dt_s = float(p.getPhysicsEngineParameters(physicsClientId=robot.client)["fixedTimeStep"])
        self._steps = 0
        offset = float(np.max(np.abs(self._joint_state()[0] - trajectory.q_start)))
        if offset > config.max_tracking_error_rad:
            self._status = ExecutionStatus(ExecutionState.FAILED, 0.0, offset, f"the trajectory starts {offset:.3f} rad away from the arm")
        else:
            self._status = ExecutionStatus(ExecutionState.RUNNING, 0.0, offset)

    @property
    def status(self) -> ExecutionStatus:
        return self._status

    @property
    def steps_taken(self) -> int:
        """Simulation steps stepped so far."""
        return self._steps

    def advance(self, max_steps: int) -> ExecutionStatus:
        """Step the simulation up to max_steps times along the trajectory; never blocks longer."""
        if self._status.state is not ExecutionState.RUNNING:
            return self._status
        for _ in range(max_steps):
            self._steps += 1
            t = self._steps * self._dt_s
            q_ref, qd_ref = self.trajectory.sample(t)
            self._command(q_ref, qd_ref)
            p.stepSimulation(physicsClientId=self.robot.client)
            q, qd = self._joint_state()
            error = float(np.max(np.abs(q - q_ref)))
            contacts = self._unexpected_contacts()
            if contacts:
                return self._halt(ExecutionState.FAILED, t, error, "unexpected contact", contacts)
            if error > self.config.max_tracking_error_rad:
                return self._halt(ExecutionState.FAILED, t, error, f"tracking error {error:.3f} rad")
            if t >= self.trajectory.duration_s:
                arrived = error <= self.config.goal_tolerance_rad and np.max(np.abs(qd)) <= self.config.goal_velocity_tolerance_rad_s
                if arrived:
                    self._status = ExecutionStatus(ExecutionState.DONE, t, error)
                    return self._status
                if t >= self.trajectory.duration_s + self.config.settle_timeout_s:
                    return self._halt(ExecutionState.FAILED, t, error, f"did not settle: error {error:.4f} rad")
            self._status = ExecutionStatus(ExecutionState.RUNNING, t, error)
        return self._status

    def stop(self) -> ExecutionStatus:
        """Pre-empt the motion: hold the arm where it is now (zero velocity target). Idempotent."""
        if self._status.state is ExecutionState.RUNNING:
            self._halt(ExecutionState.STOPPED, self._status.sim_time_s, self._status.tracking_error_rad, "stopped")
        return self._status

    def _halt(
        self, state: ExecutionState, t: float, error: float, reason: str, contacts: tuple[ContactReport, ...] = ()
    ) -> ExecutionStatus:
        q, _ = self._joint_state()
        self._command(q, np.zeros_like(q))
        self._status = ExecutionStatus(state, t, error, reason, contacts)
        return self._status

    def _command(self, q: np.ndarray, qd: np.ndarray) -> None:
        n = len(ARM_JOINTS)
        p.setJointMotorControlArray(
            self.robot.body,
            ARM_JOINTS,
            p.POSITION_CONTROL,
            targetPositions=q.tolist(),
            targetVelocities=qd.tolist(),
            forces=list(self.robot.gains.arm_max_force_N),
            positionGains=[self.config.position_gain] * n,
            velocityGains=[self.config.velocity_gain] * n,
            physicsClientId=self.robot.client,
        )

    def _joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        states = p.getJointStates(self.robot.body, ARM_JOINTS, physicsClientId=self.robot.client)
        return np.array([s[0] for s in states]), np.array([s[1] for s in states])

    def _unexpected_contacts(self) -> tuple[ContactReport, ...]:
        client, robot = self.robot.client, self.robot.body
        reports = []
        threshold = self.config.contact_force_threshold_N
        for c in p.getContactPoints(bodyA=robot, physicsClientId=client):
            if c[2] not in self._allowed and c[9] >= threshold:
                other = "self:" + self.robot.link_names[c[4]] if c[2] == robot else self._name(c[2])
                reports.append(ContactReport(self.robot.link_names[c[3]] if c[3] >= 0 else "base", other, c[9]))
        if self._held_body is not None:
            for c in p.getContactPoints(bodyA=self._held_body, physicsClientId=client):
                if c[2] != robot and c[2] not in self._allowed and c[9] >= threshold:
                    reports.append(ContactReport("held object", self._name(c[2]), c[9]))
        return tuple(reports)

    def _name(self, body: int) -> str:
        return self._names.get(body, f"body {body}")
