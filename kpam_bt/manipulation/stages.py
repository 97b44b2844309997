"""The planning steps the primitives are made of: IK to a tool pose, a checked free-space motion,
a checked straight line of the tool, and the gripper's commands, each returning a `Motion`.

Each runs when its stage starts (see `MotionSequence`), from the arm's configuration at that
moment, and raises a `PlanningError` when it cannot plan: UNREACHABLE for a pose without IK or a
line IK cannot follow, COLLISION for a path the checker refuses.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from kpam_bt.manipulation.motion import Check, ExecutionMotion, GripperMotion, Motion, PlanningError
from kpam_bt.manipulation.toolbox import Toolbox
from kpam_bt.motion.cartesian import CartesianPathError, plan_cartesian_line
from kpam_bt.motion.execution import TrajectoryExecution
from kpam_bt.motion.ik import solve_ik
from kpam_bt.motion.kinematics import TOOL_FRAME
from kpam_bt.motion.path_check import Allowance, AttachedBody
from kpam_bt.motion.planner import NoPathFound
from kpam_bt.motion.trajectory import trajectory_along_path
from kpam_bt.skills.codes import ErrorCode


def tool_pose_now(toolbox: Toolbox) -> np.ndarray:
    """X_WT of the arm's configuration now, by the same kinematics the planners use."""
    return toolbox.panda.fk(toolbox.robot.joint_positions(), TOOL_FRAME)


def ik_or_raise(toolbox: Toolbox, X_WT: np.ndarray, what: str, q_seed: np.ndarray | None = None) -> np.ndarray:
    """Arm angles putting the tool at X_WT (nearest the seed, default: now), or PlanningError UNREACHABLE."""
    seed = toolbox.robot.joint_positions() if q_seed is None else q_seed
    result = solve_ik(X_WT, frame=TOOL_FRAME, q_seed=seed, config=toolbox.config.ik)
    if not result.success:
        raise PlanningError(ErrorCode.UNREACHABLE, f"{what}: no IK solution for the tool at {np.round(X_WT[:3, 3], 3).tolist()}")
    return result.q


def expected_contact(allowances: Sequence[Allowance]) -> tuple[float, float] | None:
    """The part of a motion (fractions of its length) where the plan expects contact: where its
    path check tolerates any; the execution's collision detector does not fire there."""
    if not allowances:
        return None
    return min(a.from_fraction for a in allowances), max(a.until_fraction for a in allowances)


def _execution(
    toolbox: Toolbox, trajectory, allowances: Sequence[Allowance], holding: bool, ends_in_contact: bool = False
) -> ExecutionMotion:
    execution = TrajectoryExecution(
        toolbox.robot,
        trajectory,
        toolbox.config.contact_execution if ends_in_contact else toolbox.config.execution,
        expected_contact=expected_contact(allowances),
        holding=holding,
    )
    return ExecutionMotion(execution, toolbox.gripper if holding else None, ends_in_contact)


def free_motion(
    toolbox: Toolbox,
    q_goal: np.ndarray,
    what: str,
    *,
    finger_width_m: float | None = None,
    attached: AttachedBody | None = None,
    allowances: Sequence[Allowance] = (),
) -> Motion:
    """A checked collision-free joint motion to q_goal (direct, lift-move-descend or RRT-Connect);
    with `attached`, the hand holds that object and the motion watches the grasp."""
    try:
        plan = toolbox.plan_motion(
            toolbox.robot.joint_positions(),
            q_goal,
            toolbox.checker,
            toolbox.limits,
            toolbox.rng,
            toolbox.config.planner,
            finger_width_m=finger_width_m,
            allowances=allowances,
            attached=attached,
        )
    except NoPathFound as error:
        raise PlanningError(ErrorCode.COLLISION, f"{what}: {error}") from error
    return _execution(toolbox, plan.trajectory, allowances, attached is not None)


def line_motion(
    toolbox: Toolbox,
    X_WT_goal: np.ndarray,
    what: str,
    *,
    finger_width_m: float | None = None,
    attached: AttachedBody | None = None,
    allowances: Sequence[Allowance] = (),
    ends_in_contact: bool = False,
    speed_fraction: float | None = None,
) -> Motion:
    """A checked straight line of the tool from where it is now to X_WT_goal (`ends_in_contact`:
    the arm may stop a little short, against what it touches, see ToolboxConfig.contact_execution;
    speed_fraction defaults to ToolboxConfig.line_speed_fraction); with `attached`, the hand holds that object."""
    q_start = toolbox.robot.joint_positions()
    try:
        path = plan_cartesian_line(tool_pose_now(toolbox), X_WT_goal, q_start, TOOL_FRAME, toolbox.config.planner.cartesian)
    except CartesianPathError as error:
        raise PlanningError(ErrorCode.UNREACHABLE, f"{what}: {error}") from error
    speed = toolbox.config.line_speed_fraction if speed_fraction is None else speed_fraction
    trajectory = trajectory_along_path(path.q, toolbox.limits, speed)
    executed = trajectory.path_samples(toolbox.checker.config.max_step_rad)
    result = toolbox.checker.check(executed, finger_width_m, allowances, attached)
    if not result.collision_free:
        raise PlanningError(ErrorCode.COLLISION, f"{what}: {result.describe()}")
    return _execution(toolbox, trajectory, allowances, attached is not None, ends_in_contact)


def open_gripper(toolbox: Toolbox, width_m: float, force_N: float | None = None) -> Motion:
    return GripperMotion(toolbox.gripper, lambda gripper: gripper.open(width_m, force_N))


def close_gripper(toolbox: Toolbox) -> Motion:
    return GripperMotion(toolbox.gripper, lambda gripper: gripper.close(toolbox.config.grip_force_N))


def check_held(toolbox: Toolbox, code: ErrorCode) -> Motion:
    """DONE if the gripper holds something now (fingers stopped short and pressing), else FAILED with
    `code` (GRASP_FAILED, GRASP_LOST)."""

    def test() -> str | None:
        check = toolbox.gripper.grasp_check()
        return None if check.held else f"not held: {check.reason}"

    return Check(code, test)
