"""Why a skill failed: the error codes recovery branches gate on, and the report a failing skill writes.

A skill that fails calls ``Skill.fail(code, message)``, which writes an `ErrorReport` to the
shared ``error`` blackboard key and returns FAILURE. A recovery branch runs only when the last
report's code is one it can help with (Nav2's ``WouldAPlannerRecoveryHelp error_code=...``);
the executive reports the last one as the run's ``failure_reason``. Every recovery that fires,
a tree's branch or a skill's own fallback, is appended to ``recoveries`` as a `RecoveryRecord`.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class ErrorCode(enum.Enum):
    """What went wrong, phrased so a recovery can decide whether it helps.

    The member's name is its JSON name (``failure_reason.code``); its value is its one-line meaning.
    """

    LOW_CONFIDENCE = "keypoints were detected but needed ones are below the confidence threshold (occluded, out of view)"
    NO_OBJECT = "segmentation found no object of the task's category in the view"
    UNREACHABLE = "a pose to reach (viewpoint, grasp, pre-place, place) has no IK solution or collision-free path"
    INFEASIBLE = "the kPAM program has no solution: its constraints cannot all hold for these keypoints"
    NO_GRASP = "the grasp planner found no candidate on the object's point cloud"
    GRASP_FAILED = "the object is not held after closing and lifting (missed, or the fingers closed on nothing)"
    GRASP_LOST = "the object was held after the lift but has left the gripper since (slipped, knocked out)"
    COLLISION = "the robot touched something it must not (fixture, table, the object outside the fingers)"
    TIMEOUT = "a bounded budget ran out: a motion's step budget, the executive's tick budget or wall-clock timeout"
    EXHAUSTED = "every alternative in a bounded set (viewpoints, grasp candidates, kPAM solutions) was tried"
    UNREPORTED = "the tree failed without any skill writing an error report (set by the executive)"

    @property
    def meaning(self) -> str:
        """The one-line meaning of this code."""
        return str(self.value)


@dataclass(frozen=True)
class ErrorReport:
    """One failure: its code, a message a person can act on, and the tree node (skill instance) that failed."""

    code: ErrorCode
    message: str
    skill: str

    def as_dict(self) -> dict[str, str]:
        """The run JSON's ``failure_reason``: ``{"code": ..., "message": ..., "skill": ...}``."""
        return {"code": self.code.name, "message": self.message, "skill": self.skill}

    def __str__(self) -> str:
        return f"{self.code.name} from {self.skill}: {self.message}"


RECOVERIES_KEY = "recoveries"
"""Blackboard key of the tuple of `RecoveryRecord`s fired so far in a run (the run result reports it)."""


@dataclass(frozen=True)
class RecoveryRecord:
    """One recovery that fired: its name and the error that triggered it."""

    name: str
    code: ErrorCode
    skill: str
    message: str

    def as_dict(self) -> dict[str, str]:
        """One entry of the run JSON's ``recoveries`` list."""
        return {"name": self.name, "code": self.code.name, "skill": self.skill, "message": self.message}
