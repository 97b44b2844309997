"""SetDown: put what the hand still holds back on the table where it was picked, before a recovery opens the hand."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from py_trees.common import Status
from py_trees.ports import NoDataAvailable, PortInformation

from kpam_bt.skills.codes import ErrorCode
from kpam_bt.skills.grasp import ExecutedGrasp
from kpam_bt.skills.motion_skill import MotionSkill
from kpam_bt.skills import dataflow as keys


class SetDown(MotionSkill):
    """Carry a held object back low over where it was picked and lower it onto the table, so that opening drops nothing.

    Whether the hand holds something is what it senses (`Gripper.grasp_check`: the fingers stopped short,
    pressing). Holding, the tool goes collision-free to `above_m` over its pose at the grasp (where the
    object stood when it was picked, `ExecutedGrasp.X_WT_grasp`) and down the straight line to `clearance_m`
    over it, the object allowed to touch the table: the reverse of the lift. With nothing in the hand (a grasp
    that failed, an object that was lost) it succeeds at once. A set-down that cannot be planned or
    carried out fails, and the hand stays closed on the object (safe: nothing is dropped).
    """

    @dataclass(frozen=True)
    class Config(MotionSkill.Config):
        above_m: float = 0.03  # the carry back ends this far above the set-down pose
        clearance_m: float = 0.003  # the line down ends this far above the tool pose at the grasp

    INPUT_PORTS = {
        keys.GRASP: PortInformation(
            ExecutedGrasp, required=False, description="the executed grasp (none when a grasp failed): where it was picked"
        )
    }
    errors = frozenset({ErrorCode.UNREACHABLE, ErrorCode.COLLISION, ErrorCode.GRASP_LOST, ErrorCode.TIMEOUT})

    def start(self) -> Any:
        from kpam_bt.manipulation.carry import move_tool_to, place_along
        from kpam_bt.manipulation.motion import MotionSequence

        try:
            grasp = self.get_input(keys.GRASP)
        except NoDataAvailable:
            grasp = None
        check = self.toolbox.gripper.grasp_check()
        if grasp is None or not check.held:
            self.feedback_message = "nothing in the hand" + ("" if check.held else f" ({check.reason})")
            return Status.SUCCESS
        X_WT_down = grasp.X_WT_grasp.copy()
        X_WT_down[2, 3] += self.config.clearance_m
        X_WT_above = X_WT_down.copy()
        X_WT_above[2, 3] += self.config.above_m
        self.feedback_message = "setting the object down where it was picked"
        return MotionSequence(
            "set_down",
            (
                ("back over the table", lambda: move_tool_to(self.toolbox, X_WT_above, held=grasp.held)),
                ("down", lambda: place_along(self.toolbox, X_WT_above, X_WT_down, held=grasp.held, targets=("table",))),
            ),
        )

    def done(self) -> Status:
        self.feedback_message = "set down on the table"
        return Status.SUCCESS
