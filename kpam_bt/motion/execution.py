"""Running a joint trajectory on the robot a bounded number of control steps at a time.

A skill calls `advance(max_steps)` once per tick; each call steps the robot at most max_steps
times and returns at once, so the tree stays responsive and can pre-empt the motion with `stop()`.
Every step commands the trajectory's position and velocity at the motion's time
(`RobotInterface.command_joints`: the robot's joint controller tracks them within its torque
ratings), lets one control period pass (`step()`), then reads what the robot senses: joint
positions and velocities, and the external-torque estimate. Only that decides the outcome:

- a joint further than `max_tracking_error_rad` from its reference fails the motion;
- an external torque over its threshold (`kpam_bt.motion.collision_detector`) outside the part of
  the motion where the plan expects contact fails it as a collision, naming the joint (a held
  load's torques taken out first);
- after the trajectory's end the arm is held at the final configuration until it settles within
  the goal tolerance, or fails when it does not; a line that ends in contact may instead come to
  rest a little short of it, held by what it touches (`stall_tolerance_rad`), which counts as
  arrived (a mug on its peg or shelf stops the hand 0.01-0.03 rad short).

The fingers are not commanded here: the hand keeps whatever the gripper last commanded, so a held
object stays gripped while the arm moves.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from kpam_bt.motion.collision_detector import CollisionConfig, CollisionDetector, TorqueCollision
from kpam_bt.motion.kinematics import panda_model
from kpam_bt.motion.trajectory import JointTrajectory
from kpam_bt.robot_interface import RobotInterface


class ExecutionState(enum.Enum):
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"
    STOPPED = "stopped"  # pre-empted by stop(); the arm holds where it was


@dataclass(frozen=True)
class ExecutionConfig:
    max_tracking_error_rad: float = 0.05  # any joint further than this from its reference fails the run
    goal_tolerance_rad: float = 2e-3  # every joint this close to the final configuration ...
    goal_velocity_tolerance_rad_s: float = 0.02  # ... and this slow counts as arrived
    settle_timeout_s: float = 1.5  # time allowed after the trajectory's end to arrive
    # After the trajectory's end, an arm at rest (goal_velocity_tolerance) for stall_dwell_s within this of
    # the final configuration has arrived, held short by a contact (0: only the goal tolerance counts).
    stall_tolerance_rad: float = 0.0
    stall_dwell_s: float = 0.25
    collision: CollisionConfig = CollisionConfig()


@dataclass(frozen=True)
class ExecutionStatus:
    state: ExecutionState
    sim_time_s: float  # time since the execution started, on the robot's clock
    tracking_error_rad: float  # max over joints of |q - q_ref| at the last step
    reason: str | None = None  # why it failed or stopped
    collision: TorqueCollision | None = None  # the external torque that failed it
    peak_torque_ratio: float = 0.0  # max so far of |tau_ext| / threshold, outside expected contact
    peak_contact_ratio: float = 0.0  # the same inside the expected-contact window (where it does not fail)


class TrajectoryExecution:
    """One trajectory being executed on one robot; create a new one for every motion, when it starts.

    ``expected_contact=(f0, f1)``: the fractions of the trajectory's duration between which contact
    is expected (time after its end counts as 1.0); there the external torque does not fail
    the motion (the tracking-error limit still does). ``holding``: the hand holds an object of unknown
    mass, identified from the external torques now, at the start (the arm must be at rest).
    """

    def __init__(
        self,
        robot: RobotInterface,
        trajectory: JointTrajectory,
        config: ExecutionConfig = ExecutionConfig(),
        *,
        expected_contact: tuple[float, float] | None = None,
        holding: bool = False,
    ):
        self.robot = robot
        self.trajectory = trajectory
        self.config = config
        self.expected_contact = expected_contact
        self._dt_s = robot.control_period_s
        self._steps = 0
        self._at_rest_since_s: float | None = None  # after the trajectory's end: since when the arm has been at rest
        # The reference at every step to the end and one past it (held there after), sampled at once.
        steps_to_end = math.ceil(trajectory.duration_s / self._dt_s) + 1
        self._q_ref, self._qd_ref = trajectory.sample_many(self._dt_s * np.arange(1, steps_to_end + 1))
        q = robot.joint_positions()
        self._detector = CollisionDetector(
            panda_model(), config.collision, self._dt_s, holding=holding, q_start=q, tau_ext_start=robot.external_torques()
        )
        offset = float(np.max(np.abs(q - trajectory.q_start)))
        if offset > config.max_tracking_error_rad:
            self._status = ExecutionStatus(ExecutionState.FAILED, 0.0, offset, f"the trajectory starts {offset:.3f} rad away from the arm")
        else:
            self._status = ExecutionStatus(ExecutionState.RUNNING, 0.0, offset)

    @property
    def status(self) -> ExecutionStatus:
        return self._status

    @property
    def steps_taken(self) -> int:
        """Control steps stepped so far."""
        return self._steps

    def contact_expected(self, t_s: float) -> bool:
        """Whether the plan expects contact at time t_s of the motion."""
        if self.expected_contact is None:
            return False
        duration = self.trajectory.duration_s
        fraction = 1.0 if t_s >= duration else t_s / duration
        return self.expected_contact[0] <= fraction <= self.expected_contact[1]

    def advance(self, max_steps: int) -> ExecutionStatus:
        """Step the robot up to max_steps times along the trajectory; never blocks longer."""
        if self._status.state is not ExecutionState.RUNNING:
            return self._status
        for _ in range(max_steps):
            self._steps += 1
            t = self._steps * self._dt_s
            row = min(self._steps, len(self._q_ref)) - 1
            q_ref, qd_ref = self._q_ref[row], self._qd_ref[row]
            self.robot.command_joints(q_ref, qd_ref)
            self.robot.step()
            q, qd = self.robot.joint_positions(), self.robot.joint_velocities()
            error = float(np.max(np.abs(q - q_ref)))
            collision = self._detector.update(t, q, qd, self.robot.external_torques(), self.contact_expected(t))
            if collision is not None:
                return self._halt(ExecutionState.FAILED, t, error, collision.describe(), collision)
            if error > self.config.max_tracking_error_rad:
                return self._halt(ExecutionState.FAILED, t, error, f"tracking error {error:.3f} rad")
            if t >= self.trajectory.duration_s:
                at_rest = np.max(np.abs(qd)) <= self.config.goal_velocity_tolerance_rad_s
                if not at_rest:
                    self._at_rest_since_s = None
                elif self._at_rest_since_s is None:
                    self._at_rest_since_s = t
                if at_rest and error <= self.config.goal_tolerance_rad:
                    self._status = self._status_now(ExecutionState.DONE, t, error)
                    return self._status
                stalled_s = 0.0 if self._at_rest_since_s is None else t - self._at_rest_since_s
                if at_rest and error <= self.config.stall_tolerance_rad and stalled_s >= self.config.stall_dwell_s:
                    self._status = self._status_now(ExecutionState.DONE, t, error, f"held {error:.4f} rad short of the goal")
                    return self._status
                if t >= self.trajectory.duration_s + self.config.settle_timeout_s:
                    return self._halt(ExecutionState.FAILED, t, error, f"did not settle: error {error:.4f} rad")
            self._status = self._status_now(ExecutionState.RUNNING, t, error)
        return self._status

    def stop(self) -> ExecutionStatus:
        """Pre-empt the motion: hold the arm where it is now (zero velocity target). Idempotent."""
        if self._status.state is ExecutionState.RUNNING:
            self._halt(ExecutionState.STOPPED, self._status.sim_time_s, self._status.tracking_error_rad, "stopped")
        return self._status

    def _halt(
        self, state: ExecutionState, t: float, error: float, reason: str, collision: TorqueCollision | None = None
    ) -> ExecutionStatus:
        q = self.robot.joint_positions()
        self.robot.command_joints(q, np.zeros_like(q))
        self._status = self._status_now(state, t, error, reason, collision)
        return self._status

    def _status_now(
        self, state: ExecutionState, t: float, error: float, reason: str | None = None, collision: TorqueCollision | None = None
    ) -> ExecutionStatus:
        detector = self._detector
        return ExecutionStatus(state, t, error, reason, collision, detector.peak_ratio, detector.peak_contact_ratio)
