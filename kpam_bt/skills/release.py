"""Release: open the gripper a little wider than what it holds."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from kpam_bt.skills.codes import ErrorCode
from kpam_bt.skills.motion_skill import MotionSkill


class Release(MotionSkill):
    """Open the gripper to the configured width, or a little wider than it holds now (kpam_bt.manipulation.carry.release)."""

    @dataclass(frozen=True)
    class Config(MotionSkill.Config):
        width_m: float | None = None  # the opening [m]; None: what it holds plus a clearance on each side

    errors = frozenset({ErrorCode.TIMEOUT})

    def start(self) -> Any:
        from kpam_bt.manipulation.carry import release

        return release(self.toolbox, self.cell, self.config.width_m)
