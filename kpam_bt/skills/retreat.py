"""Retreat: back the hand out along its approach axis, then return to the home configuration."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from kpam_bt.skills.codes import ErrorCode
from kpam_bt.skills.motion_skill import MotionSkill


class Retreat(MotionSkill):
    """Back off in a straight line along the tool's approach axis (-z of the tool), then move home collision-free.

    When the arm cannot follow that line (IK jumps branch), shorter lines (``fallback_fractions``
    of the distance; the fingers only need to clear what they held), then straight up and
    half-way between are tried. At home the wrist camera looks down at the start area, ready for the next look.
    """

    @dataclass(frozen=True)
    class Config(MotionSkill.Config):
        distance_m: float = 0.10  # straight back along the approach axis
        fallback_fractions: tuple[float, ...] = (0.6, 0.4)  # of distance_m, along the approach axis

    errors = frozenset({ErrorCode.UNREACHABLE, ErrorCode.COLLISION, ErrorCode.TIMEOUT})

    def start(self) -> Any:
        from kpam_bt.manipulation.stages import tool_pose_now

        back_W = -tool_pose_now(self.toolbox)[:3, 2]
        up_W = np.array([0.0, 0.0, 1.0])
        distance_m = self.config.distance_m
        lines = [(back_W, distance_m), *((back_W, f * distance_m) for f in self.config.fallback_fractions)]
        self.lines = iter([*lines, (up_W, distance_m), (back_W + up_W, distance_m)])
        return self._next_motion()

    def _next_motion(self) -> Any:
        from kpam_bt.manipulation.carry import retreat
        from kpam_bt.manipulation.motion import MotionSequence
        from kpam_bt.manipulation.stages import free_motion
        from kpam_bt.world.robot import HOME_Q

        line = next(self.lines, None)
        if line is None:
            return None
        direction_W, distance_m = line
        return MotionSequence(
            "retreat",
            (
                ("back off", lambda: retreat(self.toolbox, self.cell, direction_W, distance_m)),
                ("home", lambda: free_motion(self.toolbox, np.array(HOME_Q), "home")),
            ),
        )

    def retry(self, failure: Any) -> Any:
        if self.motion.steps_taken > 0 or failure.code is not ErrorCode.UNREACHABLE:
            return None
        return self._next_motion()
