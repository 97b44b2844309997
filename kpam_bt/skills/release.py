"""Release: open the gripper a little wider than what it holds (fully for a mug), check that it did, and
leave the object in the planning scene where the hand put it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from py_trees.common import Status
from py_trees.ports import NoDataAvailable, PortInformation

from kpam_bt.skills.codes import ErrorCode
from kpam_bt.skills.grasp import ExecutedGrasp
from kpam_bt.skills.motion_skill import MotionSkill
from kpam_bt.skills import dataflow as keys


class Release(MotionSkill):
    """Open the gripper (kpam_bt.manipulation.carry.release), then check the fingers really opened.

    The opening is `width_m` when given; else fully for the categories in `full_open_categories`
    (a mug's rim pinch has the whole inside of the mug for the inner finger, and a mug hung on its
    peg needs room to settle), else what the hand holds plus `clearance_m` on each side (a finger
    inside a shoe opened fully would slide under the upper). Fingers that stop more than
    `blocked_margin_m` short of ``min(opening, held + 2 clearance_m)`` did not let go (wedged, or
    glued by contact friction): the skill fails COLLISION at once, instead of the retreat dragging
    the object along and finding no path home tens of seconds later. (A full opening may stop early
    where the inner finger meets the mug's far wall: that is released.) Once released, the planning
    scene's object is the held proxy where the hand let go of it (kpam_bt.manipulation.scene.set_down),
    so the retreat and the way home plan around it. Only a hand that held something when it began to
    open (the grasp check) let go of it here: after a failed grasp, or a grasp lost on the way (the
    object fell elsewhere), the planning scene's object stays where the round saw it, until the next
    look sees it again.
    """

    @dataclass(frozen=True)
    class Config(MotionSkill.Config):
        width_m: float | None = None  # the opening [m]; None: by category (see the class docstring)
        clearance_m: float = 0.02  # on each side of what the hand holds, when not opening fully
        full_open_categories: tuple[str, ...] = ("mug",)  # categories released with the hand fully open
        blocked_margin_m: float = 0.004  # fingers this much short of the opening did not let go

    INPUT_PORTS = {
        keys.GRASP: PortInformation(
            ExecutedGrasp, required=False, description="the executed grasp and the held object (none when a grasp failed)"
        )
    }
    errors = frozenset({ErrorCode.COLLISION, ErrorCode.TIMEOUT})

    def start(self) -> Any:
        from kpam_bt.manipulation.carry import release
        from kpam_bt.world.robot import FINGER_MAX_OPENING_M

        held_m = self.toolbox.gripper.width_m()
        clear_m = min(2 * FINGER_MAX_OPENING_M, held_m + 2 * self.config.clearance_m)
        if self.config.width_m is not None:
            self.width_m = self.config.width_m
        elif self.task is not None and self.task.category in self.config.full_open_categories:
            self.width_m = 2 * FINGER_MAX_OPENING_M
        else:
            self.width_m = clear_m
        self.required_m = min(self.width_m, clear_m) - self.config.blocked_margin_m
        self.holding = self.toolbox.gripper.grasp_check().held
        return release(self.toolbox, self.width_m)

    def done(self) -> Status:
        from kpam_bt.manipulation.scene import set_down
        from kpam_bt.manipulation.stages import tool_pose_now

        opened_m = self.toolbox.gripper.width_m()
        force_N = self.robot.gripper_force()
        if opened_m < self.required_m:
            message = (
                f"the fingers stopped at {1000 * opened_m:.1f} mm of the {1000 * self.width_m:.1f} mm commanded, "
                f"pushing with {force_N:.0f} N: something holds them"
            )
            return self.fail(ErrorCode.COLLISION, message)
        try:
            held = self.get_input(keys.GRASP).held
        except NoDataAvailable:
            held = None  # letting go after a failed grasp: the object stays where the round saw it
        if held is not None and self.holding:
            set_down(self.toolbox, held, tool_pose_now(self.toolbox))
        self.feedback_message = f"open at {1000 * opened_m:.1f} mm" + ("" if self.holding else " (the hand held nothing)")
        return Status.SUCCESS
