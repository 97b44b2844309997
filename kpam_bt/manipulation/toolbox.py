"""What every motion primitive of one robot shares: models, checker, limits and configs, built once.

Everything here acts through the robot interface (kpam_bt/robot_interface.py): the path checker
knows the static scene the robot was told about and what perception adds to it (its planning
scene, `checker.set_obstacle`), never the simulator's bodies. Close the toolbox (or use it as a
context manager) to disconnect the checker's mirror client.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kpam_bt.motion.execution import ExecutionConfig
from kpam_bt.motion.grasp import GraspPlannerConfig
from kpam_bt.motion.gripper import Gripper, GripperConfig
from kpam_bt.motion.ik import IkConfig
from kpam_bt.motion.kinematics import PandaModel, panda_model
from kpam_bt.motion.path_check import PathCheckConfig, PathChecker
from kpam_bt.motion.planner import PlannerConfig, plan_motion
from kpam_bt.motion.trajectory import JointSpeedLimits, panda_speed_limits
from kpam_bt.robot_interface import RobotInterface


@dataclass(frozen=True)
class ToolboxConfig:
    """Speeds, tolerances and planner settings of the primitives (SI units)."""

    line_speed_fraction: float = 0.4  # of the Panda's joint limits: straight lines near contact (approach, place, set down)
    lift_speed_fraction: float = 0.5  # pick's lift of a grasped object off the table
    retreat_speed_fraction: float = 0.8  # backing off a released object: faster than it can swing or settle onto a finger
    ik: IkConfig = IkConfig()
    planner: PlannerConfig = PlannerConfig()
    path_check: PathCheckConfig = PathCheckConfig()
    execution: ExecutionConfig = ExecutionConfig()
    # Lines that end in contact (approach to a grasp, placing): the arm may stop a little short, held by what it touches.
    contact_execution: ExecutionConfig = ExecutionConfig(
        goal_tolerance_rad=0.01, goal_velocity_tolerance_rad_s=0.05, stall_tolerance_rad=0.04
    )
    gripper: GripperConfig = GripperConfig()
    # Grasps a plan hands on: the trees try at most 1 + TreeOptions.max_next_grasps (3) of them before
    # planning anew; each is checked placeable first, the costliest part of PlanGrasp (20 before: 1 s a rack trial).
    grasp_planner: GraspPlannerConfig = field(default_factory=lambda: GraspPlannerConfig(max_grasps=5))
    grip_force_N: float = 40.0  # per finger
    seed: int = 0  # the sampling planner's random stream


class Toolbox:
    """The shared resources of the primitives acting on one robot."""

    def __init__(self, robot: RobotInterface, config: ToolboxConfig = ToolboxConfig()):
        self.robot = robot
        self.config = config
        self.panda: PandaModel = panda_model()
        self.checker = PathChecker(robot, config.path_check)
        self.limits: JointSpeedLimits = panda_speed_limits()
        self.gripper = Gripper(robot, config.gripper)
        self.rng = np.random.default_rng(config.seed)
        self.plan_motion = plan_motion  # the free-space planner the primitives call (a runner's injected fault wraps it)

    def close(self) -> None:
        self.checker.close()

    def __enter__(self) -> Toolbox:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
