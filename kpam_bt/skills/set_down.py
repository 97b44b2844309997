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
    pressing). Holding, the tool first lifts `lift_off_m` straight up, the object allowed to touch the
    table and the fixtures at first: a carry that stopped on a collision may have left it pressed against
    what it struck (mug_on_shelf slip seed 1: a mug turned 15 deg in the hand hangs lower than the path
    check carries it and struck the table; the free move from there struck it again). Where that line
    cannot be planned (nothing moved) the set-down goes on without it. Then the tool goes collision-free
    to `above_m` over its pose at the grasp (where the object stood when it was picked,
    `ExecutedGrasp.X_WT_grasp`) and down the straight line to `clearance_m` over it, the object allowed to
    touch the table: the reverse of the lift. The line down ends in contact: an arm that stops short of
    its end, held up by the object on the table (it does not settle at the goal: TIMEOUT), has set it
    down. Fingers told to close that stopped apart are set down too, whatever the check reads: a pinch
    near the full stroke reads as an open hand (mug_on_shelf keypoint_swap seed 8: a mug pinched across
    its body at 76 mm was read as lost in the carry, and opening dropped it from 25 cm). With nothing in
    the hand (a grasp that failed, fingers closed on nothing) it succeeds at once, and so it does where the
    fingers close on nothing during the set-down (they were still closing after the object left them). A
    set-down that cannot be planned or carried out otherwise fails, and the hand stays closed on the
    object (safe: nothing is dropped).
    """

    @dataclass(frozen=True)
    class Config(MotionSkill.Config):
        lift_off_m: float = 0.05  # first straight up, off what the carry may have struck
        above_m: float = 0.03  # the carry back ends this far above the set-down pose
        clearance_m: float = 0.003  # the line down ends this far above the tool pose at the grasp

    INPUT_PORTS = {
        keys.GRASP: PortInformation(
            ExecutedGrasp, required=False, description="the executed grasp (none when a grasp failed): where it was picked"
        )
    }
    errors = frozenset({ErrorCode.UNREACHABLE, ErrorCode.COLLISION, ErrorCode.GRASP_LOST, ErrorCode.TIMEOUT})

    def start(self) -> Any:
        try:
            grasp = self.get_input(keys.GRASP)
        except NoDataAvailable:
            grasp = None
        check = self.toolbox.gripper.grasp_check()
        if grasp is None or not (check.held or check.closed_apart):
            self.feedback_message = "nothing in the hand" + ("" if check.held else f" ({check.reason})")
            return Status.SUCCESS
        self.grasp = grasp
        self.feedback_message = "setting the object down where it was picked"
        return self._set_down(lift_off=True)

    def _set_down(self, lift_off: bool) -> Any:
        from kpam_bt.manipulation.carry import lift_off as lift_off_line, move_tool_to, place_along
        from kpam_bt.manipulation.motion import MotionSequence

        held = self.grasp.held
        X_WT_down = self.grasp.X_WT_grasp.copy()
        X_WT_down[2, 3] += self.config.clearance_m
        X_WT_above = X_WT_down.copy()
        X_WT_above[2, 3] += self.config.above_m
        stages = (
            ("back over the table", lambda: move_tool_to(self.toolbox, X_WT_above, held=held)),
            ("down", lambda: place_along(self.toolbox, X_WT_above, X_WT_down, held=held, targets=("table",))),
        )
        if lift_off:
            stages = (("lift off", lambda: lift_off_line(self.toolbox, self.config.lift_off_m, held=held)), *stages)
        return MotionSequence("set_down", stages)

    def retry(self, failure: Any) -> Any:
        stage = self.motion.stage
        if stage == "lift off" and self.motion.steps_taken == 0:
            return self._set_down(lift_off=False)
        if stage == "down" and failure.code is ErrorCode.TIMEOUT:
            return self.done()
        if failure.code is ErrorCode.GRASP_LOST and not self.toolbox.gripper.grasp_check().closed_apart:
            # fingers that were still closing after the object left them (knock_off) have closed on nothing
            self.feedback_message = "the fingers closed on nothing: nothing left to set down"
            return Status.SUCCESS
        return None

    def done(self) -> Status:
        self.feedback_message = "set down on the table"
        return Status.SUCCESS
