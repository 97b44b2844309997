"""Moving with (or without) a held object, placing it along a straight line, letting go, backing off.

- `move_tool_to`: a collision-free motion of the tool to a pose (viewpoints, the holding pose for
  re-perception, the pre-place pose); with a `HeldObject` its proxy is carried in the path check
  and the grasp is watched (GRASP_LOST).
- `place_along`: the straight line from the pre-place pose to the place pose (the paper's
  T_approach -> T_action), the held object allowed to touch the target fixture.
- `release`: open the gripper and let the released object settle.
- `retreat`: a straight line of the tool, e.g. back along its approach axis after release.
- `placeable`: the grasp planner's filter that also asks that the place, pre-place and retreat
  poses a grasp would lead to are reachable (a grasp is only worth making if it can be placed).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from kpam_bt.manipulation.held import HeldObject
from kpam_bt.manipulation.motion import MotionSequence, PlanningError, Wait
from kpam_bt.manipulation.pick import HAND_LINKS, reachable
from kpam_bt.manipulation.stages import check_held, free_motion, ik_or_raise, line_motion, open_gripper, tool_pose_now
from kpam_bt.manipulation.toolbox import Toolbox
from kpam_bt.motion.cartesian import CartesianPathError, plan_cartesian_line
from kpam_bt.motion.ik import solve_ik
from kpam_bt.motion.kinematics import TOOL_FRAME
from kpam_bt.motion.path_check import ATTACHED, Allowance
from kpam_bt.skills.codes import ErrorCode

RELEASE_CLEARANCE_M = 0.02  # by default the fingers open this much wider than the held object on each side
RELEASE_FORCE_N = 70.0  # per finger, the Panda hand's continuous force: a wall the pads pinched (or sank into) lets go
RELEASE_SETTLE_S = 0.6  # after opening, the released object settles (a mug turning on its peg) before the retreat


def move_tool_to(
    toolbox: Toolbox,
    X_WT_goal: np.ndarray,
    *,
    held: HeldObject | None = None,
    q_seed: np.ndarray | None = None,
) -> MotionSequence:
    """A collision-free motion putting the tool at X_WT_goal, carrying `held` if given; the goal
    configuration is the IK solution nearest q_seed (default: the arm's configuration then)."""

    def move():
        q = ik_or_raise(toolbox, X_WT_goal, "move", q_seed)
        if held is None:
            return free_motion(toolbox, q, "move")
        return free_motion(toolbox, q, "move", attached=held.attached())

    stages = [("move", move)]
    if held is not None:
        stages.append(("verify", lambda: check_held(toolbox, ErrorCode.GRASP_LOST)))
    return MotionSequence("move_tool_to", stages)


def place_along(
    toolbox: Toolbox,
    X_WT_preplace: np.ndarray,
    X_WT_place: np.ndarray,
    *,
    held: HeldObject,
    targets: Sequence[str] | None = None,
    max_offset_m: float = 0.01,
) -> MotionSequence:
    """The straight line from the pre-place pose (where the tool must be, within max_offset_m) to
    the place pose; the held object may touch the target fixtures (default: every fixture of the known scene)."""
    fixtures = toolbox.robot.scene.fixtures if targets is None else tuple(targets)

    def place():
        offset_m = float(np.linalg.norm(tool_pose_now(toolbox)[:3, 3] - X_WT_preplace[:3, 3]))
        if offset_m > max_offset_m:
            raise PlanningError(ErrorCode.UNREACHABLE, f"place: the tool is {100 * offset_m:.1f} cm from the pre-place pose")
        touch = tuple(Allowance(name, (ATTACHED,)) for name in fixtures)
        return line_motion(
            toolbox,
            X_WT_place,
            "place",
            attached=held.attached(),
            allowances=touch,
            ends_in_contact=True,
        )

    return MotionSequence("place_along", (("place", place),))


def preplace_configuration(
    toolbox: Toolbox, X_WT_preplace: np.ndarray, X_WT_place: np.ndarray, q_seeds: Sequence[np.ndarray]
) -> np.ndarray:
    """A configuration at the pre-place pose from which the arm can follow the place line: the IK
    solution nearest the first of q_seeds that leads along the line (`placeable` checks the same
    with its seed). PlanningError UNREACHABLE when none does."""
    failure = "no IK solution"
    for q_seed in q_seeds:
        result = solve_ik(X_WT_preplace, frame=TOOL_FRAME, q_seed=q_seed, config=toolbox.config.ik)
        if not result.success:
            continue
        try:
            plan_cartesian_line(X_WT_preplace, X_WT_place, result.q, TOOL_FRAME, toolbox.config.planner.cartesian)
        except CartesianPathError as error:
            failure = str(error)
            continue
        return result.q
    raise PlanningError(ErrorCode.UNREACHABLE, f"pre-place: {failure}")


def release(toolbox: Toolbox, width_m: float | None = None, settle_s: float = RELEASE_SETTLE_S) -> MotionSequence:
    """Open the gripper to width_m (default: RELEASE_CLEARANCE_M wider than it holds now, each
    side), then let the released object settle for settle_s.

    The wider the fingers open, the more room a released object has to settle (a mug hung on a peg
    slides down it and turns about it); backing off while it still moves drags it along.
    """

    def open_hand():
        width = toolbox.gripper.width_m() + 2 * RELEASE_CLEARANCE_M if width_m is None else width_m
        return open_gripper(toolbox, width, RELEASE_FORCE_N)

    return MotionSequence(
        "release",
        (("open", open_hand), ("settle", lambda: Wait(toolbox.robot, int(round(settle_s / toolbox.robot.control_period_s))))),
    )


def lift_off(toolbox: Toolbox, up_m: float, *, held: HeldObject, until_fraction: float = 0.5) -> MotionSequence:
    """A straight line of the tool up_m straight up, carrying `held`, which may touch the table and every
    fixture of the known scene over the first `until_fraction` of it: out of a contact the carry ran into."""

    def up():
        X_WT_goal = tool_pose_now(toolbox)
        X_WT_goal[2, 3] += up_m
        bodies = ("table", *toolbox.robot.scene.fixtures)
        touch = tuple(Allowance(name, (ATTACHED,), until_fraction=until_fraction) for name in bodies)
        return line_motion(toolbox, X_WT_goal, "lift off", attached=held.attached(), allowances=touch)

    return MotionSequence("lift_off", (("lift off", up),))


def retreat(toolbox: Toolbox, direction_W: np.ndarray, distance_m: float, *, body: str = "object") -> MotionSequence:
    """A straight line of the tool distance_m along direction_W; the hand may brush the released `body`."""

    def back_off():
        X_WT_goal = tool_pose_now(toolbox)
        X_WT_goal[:3, 3] += distance_m * np.asarray(direction_W, float) / np.linalg.norm(direction_W)
        brush = Allowance(body, HAND_LINKS)
        return line_motion(toolbox, X_WT_goal, "retreat", allowances=(brush,), speed_fraction=toolbox.config.retreat_speed_fraction)

    return MotionSequence("retreat", (("retreat", back_off),))


def placeable(
    toolbox: Toolbox,
    q_seed: np.ndarray,
    T_action: np.ndarray,
    T_approach: np.ndarray,
    retreats_W: Callable[[np.ndarray], Sequence[np.ndarray]] = lambda X_WT_place: (),
) -> Callable[[np.ndarray], bool]:
    """The grasp planner's filter for a pick that is to be placed: IK (seeded at q_seed) reaches the
    grasp X_WG and the pre-place pose T_approach X_WG, and the arm can follow the straight lines from
    there to the place pose T_action X_WG and on by each displacement `retreats_W(X_WT_place)`
    gives (world vectors [m]) -- the lines `place_along` and `retreat` will move along -- with the arm clear of
    the cell along those lines, at their waypoints (an elbow can dip to the table midway along a line
    whose ends are clear), and clear of the fixtures at X_WG itself, the hand allowed near the table
    (a lying mug's grasp next to the shelf put the wrist in it: no motion could reach the pregrasp)."""
    cartesian = toolbox.config.planner.cartesian
    _ignore_object = (Allowance("object"),)  # it will be in the hand, not where it stands now
    # At the grasp the hand is at the object and may be near the table (the grasp planner checked it
    # against the cloud and the table plane); the rest of the arm must clear the fixtures.
    reached_clear = reachable(toolbox, q_seed, clear=True)

    def test(X_WG: np.ndarray) -> bool:
        if not reached_clear(X_WG):
            return False
        X_WT = T_approach @ X_WG
        q = solve_ik(X_WT, frame=TOOL_FRAME, q_seed=q_seed, config=toolbox.config.ik).q
        if q is None:
            return False
        goals = [T_action @ X_WG]
        for displacement_W in retreats_W(goals[0]):
            goals.append(goals[-1].copy())
            goals[-1][:3, 3] += displacement_W
        lines = [q[None, :]]
        try:
            for X_WT_next in goals:
                lines.append(plan_cartesian_line(X_WT, X_WT_next, lines[-1][-1], TOOL_FRAME, cartesian).q)
                X_WT = X_WT_next
        except CartesianPathError:
            return False
        # The arm alone (the object's proxy is not known before the grasp) must clear the cell along
        # those lines, screened at their waypoints (every `max_translation_step_m` of tool travel);
        # the lines planned for real are checked densely before they run.
        return toolbox.checker.check(np.vstack(lines), allowances=_ignore_object, max_step_rad=np.inf).collision_free

    return test