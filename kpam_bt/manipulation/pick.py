"""Picking an object with a planned grasp: open, reach the pregrasp, approach, close, lift, verify.

    pick = pick(toolbox, grasp)                # a MotionSequence; advance it tick by tick
    run_to_end(pick, max_steps_total=5000)     # or, in a script, to the end

The stages (named as in failure reasons): ``open`` to grasp.opening_m; ``pregrasp``, a
collision-free motion to the pregrasp pose (fingers open, the object an obstacle); ``approach``,
the straight line to the grasp, the fingers allowed near the object only over the last
`touch_from_fraction` of it; ``close`` with the toolbox's grip force; ``closed``: the grasp check
(finger opening and force) before anything is lifted, FAILED with GRASP_FAILED when the hand did not
close on something (the fingers stopped where they started, or closed on nothing): what the hand
cannot tell it holds it does not lift, so it opens where the object stands (mug_on_shelf keypoint_swap
seed 1: a mug pinched across its body at the stroke's end read "fingers still open" after the lift,
was let go 10 cm up and wedged in the open fingers); ``lift`` straight up (each of
`lift_fallback_fractions` of the height in turn where the arm cannot follow the full line); and
``verify``: the grasp check again, GRASP_FAILED when the object did not come along.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from kpam_bt.manipulation.motion import MotionSequence, PlanningError
from kpam_bt.manipulation.stages import (
    check_held,
    close_gripper,
    free_motion,
    ik_or_raise,
    line_motion,
    open_gripper,
    tool_pose_now,
)
from kpam_bt.manipulation.toolbox import Toolbox
from kpam_bt.motion.grasp import Grasp
from kpam_bt.motion.ik import solve_ik
from kpam_bt.motion.kinematics import TOOL_FRAME
from kpam_bt.motion.path_check import Allowance
from kpam_bt.skills.codes import ErrorCode

HAND_LINKS = ("panda_hand", "panda_leftfinger", "panda_rightfinger")


def pick(
    toolbox: Toolbox,
    grasp: Grasp,
    *,
    lift_m: float = 0.10,
    lift_fallback_fractions: Sequence[float] = (0.5,),
    body: str = "object",
    touch_from_fraction: float = 0.4,
) -> MotionSequence:
    """The pick of the planning scene's obstacle `body` (the perceived object) with `grasp` (X_WG is the tool pose T at the grasp)."""

    def to_pregrasp():
        q = ik_or_raise(toolbox, grasp.X_WGpregrasp, "pregrasp")
        return free_motion(toolbox, q, "pregrasp", finger_width_m=grasp.opening_m)

    def approach():
        touch = Allowance(body, HAND_LINKS, from_fraction=touch_from_fraction)
        return line_motion(
            toolbox,
            grasp.X_WG,
            "approach",
            finger_width_m=grasp.opening_m,
            allowances=(touch,),
            ends_in_contact=True,
        )

    def lift():
        # The object rises with the hand; until it is verified held it may still rest on the table.
        # Where the arm cannot follow the full line (a joint limit on the way), a part of it will do.
        for height_m in (lift_m, *(f * lift_m for f in lift_fallback_fractions)):
            X_WT_up = tool_pose_now(toolbox)
            X_WT_up[2, 3] += height_m
            try:
                allowances = (Allowance(body), Allowance("table"))
                speed = toolbox.config.lift_speed_fraction
                return line_motion(toolbox, X_WT_up, "lift", allowances=allowances, speed_fraction=speed)
            except PlanningError as error:
                failure = error
        raise failure

    return MotionSequence(
        "pick",
        (
            ("open", lambda: open_gripper(toolbox, grasp.opening_m)),
            ("pregrasp", to_pregrasp),
            ("approach", approach),
            ("close", lambda: close_gripper(toolbox)),
            ("closed", lambda: check_held(toolbox, ErrorCode.GRASP_FAILED)),
            ("lift", lift),
            ("verify", lambda: check_held(toolbox, ErrorCode.GRASP_FAILED)),
        ),
    )


def reachable(toolbox: Toolbox, q_seed: np.ndarray, *, clear: bool = False) -> Callable[[np.ndarray], bool]:
    """The grasp planner's filter: does IK (seeded at q_seed) reach the tool pose X_WG? With `clear`, the arm
    there must also clear the cell (the object ignored, the hand allowed near the table): a pregrasp
    with the wrist in a fixture is one no motion reaches."""
    near_the_object = (Allowance("object"), Allowance("table", HAND_LINKS))

    def test(X_WG: np.ndarray) -> bool:
        q = solve_ik(X_WG, frame=TOOL_FRAME, q_seed=q_seed, config=toolbox.config.ik).q
        if q is None:
            return False
        return not clear or toolbox.checker.check(q[None, :], allowances=near_the_object).collision_free

    return test
