"""The base of every skill that moves the robot: a `Motion` advanced a bounded number of steps per tick.

A motion skill plans its motion on the first tick of an attempt (`start`), then each tick
advances it at most ``steps_per_tick`` simulation steps and returns RUNNING; when it is done,
`done` writes the skill's outputs. A motion that fails is the skill's typed failure (its
`ErrorCode` and reason), unless `retry` hands over another motion (the next viewpoint, another
hand yaw, a shorter retreat line): such a fallback inside the skill is a recovery too, appended to
the run's ``recoveries`` (``<skill>: fallback``, the failure that caused it). More than ``max_steps`` steps fail with TIMEOUT. Pre-emption (``terminate(INVALID)``)
stops the motion where it is.

When the run records, the tool's path during the motion is logged at ``world/plan/<skill>``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

import numpy as np
from py_trees.common import Status

from py_trees.ports import NoDataAvailable, PortInformation

from kpam_bt.skills.base import Skill
from kpam_bt.skills.codes import RECOVERIES_KEY, ErrorCode, RecoveryRecord


def entity_name(name: str) -> str:
    """A tree node's name as one rerun entity path part: lower case, words joined by '_'."""
    return re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_")


class MotionSkill(Skill):
    """Base class: subclasses implement `start` and may override `done` and `retry`."""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        if RECOVERIES_KEY not in cls.OUTPUT_PORTS:
            port = PortInformation(tuple, description="the RecoveryRecords fired so far, with this skill's own fallbacks appended")
            cls.OUTPUT_PORTS = {**cls.OUTPUT_PORTS, RECOVERIES_KEY: port}
        super().__init_subclass__(**kwargs)

    @dataclass(frozen=True)
    class Config:
        steps_per_tick: int = 24  # simulation steps per tick (0.1 s at 240 Hz)
        max_steps: int = 14400  # a motion longer than this (60 s simulated) fails with TIMEOUT

    def setup(self, **kwargs: Any) -> None:
        super().setup(**kwargs)
        self.robot = self.resources.require("robot", self.name)
        self.toolbox = self.resources.require("toolbox", self.name)
        self.task = self.resources.task
        self.motion = None
        self._path_W: list[np.ndarray] = []

    def initialise(self) -> None:
        self.motion = None
        self._path_W = []

    def start(self) -> Any:
        """This attempt's motion (a `kpam_bt.manipulation.motion.Motion`), or a Status to end at once."""
        raise NotImplementedError

    def done(self) -> Status:
        """Called once the motion is done: write outputs, return SUCCESS (or fail)."""
        return Status.SUCCESS

    def retry(self, failure: Any) -> Any:
        """Another motion to try after `failure` (a MotionStatus), a Status to end with, or None to fail with it."""
        return None

    def update(self) -> Status:
        from kpam_bt.manipulation.motion import MotionState

        if self.motion is None:
            started = self.start()
            if isinstance(started, Status):
                return started
            self.motion = started
        while True:
            status = self.motion.advance(self.config.steps_per_tick)
            if self.resources.recorder is not None:
                self._path_W.append(self._tool_W())
            if status.state is not MotionState.FAILED:
                break
            replacement = self.retry(status)
            if replacement is None:
                self._record_path()
                return self.fail(status.code or ErrorCode.UNREACHABLE, status.reason or "the motion failed")
            if isinstance(replacement, Status):
                self._record_path()
                return replacement
            self._record_fallback(status)
            self.motion = replacement
        if status.state is MotionState.RUNNING:
            if self.motion.steps_taken >= self.config.max_steps:
                self.motion.stop()
                return self.fail(ErrorCode.TIMEOUT, f"the motion ran past {self.config.max_steps} steps")
            self.feedback_message = f"moving ({self.motion.steps_taken} steps)"
            return Status.RUNNING
        self._record_path()
        if status.state is MotionState.STOPPED:
            return self.fail(ErrorCode.TIMEOUT, status.reason or "the motion stopped")
        return self.done()

    def terminate(self, new_status: Status) -> None:
        if new_status == Status.INVALID and self.motion is not None:
            self.motion.stop()
            self._record_path()
        self.motion = None

    def _record_fallback(self, failure: Any) -> None:
        """Append this skill's fallback (another motion after `failure`) to the run's recoveries."""
        try:
            fired = self.get_last_output(RECOVERIES_KEY)
        except NoDataAvailable:
            fired = ()
        code = failure.code or ErrorCode.UNREACHABLE
        record = RecoveryRecord(f"{self.name}: fallback", code, self.name, failure.reason or code.name)
        self._set_output(RECOVERIES_KEY, (*fired, record))

    def _tool_W(self) -> np.ndarray:
        from kpam_bt.manipulation.stages import tool_pose_now

        return tool_pose_now(self.toolbox)[:3, 3]

    def _record_path(self) -> None:
        recorder = self.resources.recorder
        if recorder is not None and len(self._path_W) > 1:
            recorder.log_trajectory(entity_name(self.name), np.array(self._path_W))
        self._path_W = []
