"""Retreat: back the hand out of the released object (along its exit axis, else the approach axis), then go home."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from py_trees.ports import NoDataAvailable, PortInformation

from kpam_bt.skills.codes import ErrorCode
from kpam_bt.skills.grasp import ExecutedGrasp
from kpam_bt.skills.motion_skill import MotionSkill
from kpam_bt.skills import dataflow as keys

# The axis a category's grasps pinch a wall along (a mug's rim): after the release the fingers slide out
# along it, parallel to the wall, whatever the grasp's tilt. Other categories back off along the tool's
# approach axis.
EXIT_AXES: tuple[tuple[str, str, str], ...] = (("mug", "bottom_center", "top_center"),)


def exit_lines(
    category: str,
    keypoints_W: Mapping[str, np.ndarray],
    X_WT_place: np.ndarray,
    out_m: float,
    up_m: float,
    exit_axes: tuple[tuple[str, str, str], ...] = EXIT_AXES,
) -> tuple[np.ndarray, ...]:
    """The retreat from the place pose X_WT_place as world displacements [m]: `out_m` along the exit
    axis of the placed object's keypoints (`exit_axes`: (category, from keypoint, to keypoint)), then
    `up_m` straight up; without an exit axis for the category, `out_m` back along the tool's approach axis."""
    axis = next(((start, end) for name, start, end in exit_axes if name == category), None)
    if axis is None or not all(name in keypoints_W for name in axis):
        return (-out_m * X_WT_place[:3, 2],)
    axis_W = np.asarray(keypoints_W[axis[1]], float) - np.asarray(keypoints_W[axis[0]], float)
    return out_m * axis_W / np.linalg.norm(axis_W), np.array([0.0, 0.0, up_m])


class Retreat(MotionSkill):
    """Back off in straight lines out of the released object, then move home collision-free.

    With the held object's keypoints (``grasp``) and an exit axis for its category (`exit_lines`: a
    mug's rim pinch slides out along the mug's axis, then up), the hand leaves that way; otherwise
    (or when the arm cannot follow those lines) it backs off along the tool's approach axis (-z of
    the tool), then shorter lines (``fallback_fractions`` of the distance; the fingers only need to
    clear what they held), then straight up and half-way between. Each line is followed by the move
    home; the run's recovery record names the line used (``feedback_message``). At home the wrist
    camera looks down at the start area, ready for the next look.
    """

    @dataclass(frozen=True)
    class Config(MotionSkill.Config):
        distance_m: float = 0.10  # straight back along the approach axis
        fallback_fractions: tuple[float, ...] = (0.6, 0.4)  # of distance_m, along the approach axis
        exit_out_m: float = 0.06  # along the exit axis
        exit_up_m: float = 0.06  # then straight up

    INPUT_PORTS = {
        keys.GRASP: PortInformation(
            ExecutedGrasp, required=False, description="the released grasp: where the object's keypoints are (exit axis)"
        ),
    }
    errors = frozenset({ErrorCode.UNREACHABLE, ErrorCode.COLLISION, ErrorCode.TIMEOUT})

    def start(self) -> Any:
        from kpam_bt.manipulation.stages import tool_pose_now

        X_WT = tool_pose_now(self.toolbox)
        back_W = -X_WT[:3, 2]
        up_W = np.array([0.0, 0.0, 1.0])
        distance_m = self.config.distance_m
        plans: list[tuple[str, tuple[np.ndarray, ...]]] = []
        try:
            held = self.get_input(keys.GRASP).held
        except NoDataAvailable:
            held = None
        category = self.task.category if self.task is not None else ""
        if held is not None and any(name == category for name, _, _ in EXIT_AXES):
            lines = exit_lines(category, held.keypoints_W(X_WT), X_WT, self.config.exit_out_m, self.config.exit_up_m)
            plans.append(("out along the exit axis, then up", lines))
        plans.append(("back along the approach axis", (distance_m * back_W,)))
        plans += [(f"back {f:g} of the way", (f * distance_m * back_W,)) for f in self.config.fallback_fractions]
        plans += [("straight up", (distance_m * up_W,)), ("back and up", (distance_m * (back_W + up_W),))]
        self.plans = iter(plans)
        self.tried: list[str] = []
        return self._next_motion()

    def _next_motion(self) -> Any:
        from kpam_bt.manipulation.carry import retreat
        from kpam_bt.manipulation.motion import MotionSequence
        from kpam_bt.manipulation.stages import free_motion
        from kpam_bt.world.robot import HOME_Q

        plan = next(self.plans, None)
        if plan is None:
            return None
        name, lines = plan
        self.tried.append(name)
        self.feedback_message = "retreat: " + " -> ".join(self.tried)
        stages = [
            (f"back off {i + 1}", lambda d=d: retreat(self.toolbox, d, float(np.linalg.norm(d)))) for i, d in enumerate(lines)
        ]
        return MotionSequence("retreat", (*stages, ("home", lambda: free_motion(self.toolbox, np.array(HOME_Q), "home"))))

    def retry(self, failure: Any) -> Any:
        # UNREACHABLE is a line that could not be planned (nothing moved in that stage): the next plan
        # starts from wherever the lines before it left the hand. A plan whose first line the path check
        # finds colliding (COLLISION before anything moved, mug_on_shelf keypoint_swap seed 8: the elbow
        # near the table) gives way to the next plan too.
        unplanned = failure.code is ErrorCode.COLLISION and self.motion.steps_taken == 0
        if failure.code is ErrorCode.UNREACHABLE or unplanned:
            return self._next_motion()
        return None

    def done(self) -> Any:
        from py_trees.common import Status

        self.feedback_message = f"home after: {self.tried[-1]}" + (f" (tried {', '.join(self.tried[:-1])})" if len(self.tried) > 1 else "")
        return Status.SUCCESS
