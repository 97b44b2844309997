"""Steppable motions: the contract between motion primitives, behaviour-tree skills and scripts.

A `Motion` is advanced a bounded number of control steps of the robot at a time (`advance(max_steps)`
never blocks longer) and can be halted where it is (`stop()`). A skill advances one per tick;
a script runs it to the end with `run_to_end`. Every motion reports a `MotionStatus`: RUNNING,
DONE, FAILED with an `ErrorCode` and a reason, or STOPPED.

`MotionSequence` chains stages. Each stage is a factory called lazily, when the stage before is
done, so its planning (IK, collision-free paths) uses the state of the cell at that moment. A
factory that cannot plan raises a `PlanningError` (or one of the motion layer's own planning
errors, mapped here: a failed IK or straight line -> UNREACHABLE, no collision-free path ->
COLLISION), and the sequence fails with that code.
"""

from __future__ import annotations

import abc
import enum
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from kpam_bt.errors import KpamBtError
from kpam_bt.motion.cartesian import CartesianPathError
from kpam_bt.motion.execution import ExecutionState, TrajectoryExecution
from kpam_bt.motion.gripper import Gripper
from kpam_bt.motion.path_check import PathInCollision
from kpam_bt.motion.planner import NoPathFound
from kpam_bt.robot_interface import RobotInterface
from kpam_bt.skills.codes import ErrorCode


class MotionState(enum.Enum):
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"
    STOPPED = "stopped"  # halted by stop(); the arm holds where it was


@dataclass(frozen=True)
class MotionStatus:
    state: MotionState
    code: ErrorCode | None = None  # why it failed (FAILED only)
    reason: str | None = None  # a message a person can act on (FAILED and STOPPED)

    @property
    def finished(self) -> bool:
        return self.state is not MotionState.RUNNING


RUNNING = MotionStatus(MotionState.RUNNING)
DONE = MotionStatus(MotionState.DONE)


class PlanningError(KpamBtError):
    """A stage could not be planned; `code` says which kind of recovery may help."""

    def __init__(self, code: ErrorCode, message: str):
        self.code = code
        super().__init__(message)


def planning_failure(error: Exception) -> MotionStatus | None:
    """The FAILED status for a planning error raised by a stage factory (None: not a planning error)."""
    if isinstance(error, PlanningError):
        return MotionStatus(MotionState.FAILED, error.code, str(error))
    if isinstance(error, CartesianPathError):
        return MotionStatus(MotionState.FAILED, ErrorCode.UNREACHABLE, str(error))
    if isinstance(error, (NoPathFound, PathInCollision)):
        return MotionStatus(MotionState.FAILED, ErrorCode.COLLISION, str(error))
    return None


class Motion(abc.ABC):
    """Something the cell does over many simulation steps."""

    @abc.abstractmethod
    def advance(self, max_steps: int) -> MotionStatus:
        """Step the cell at most max_steps simulation steps (all of them unless it finishes first)."""

    @abc.abstractmethod
    def stop(self) -> MotionStatus:
        """Halt cleanly where it is now (idempotent; a finished motion keeps its status)."""

    @property
    @abc.abstractmethod
    def steps_taken(self) -> int:
        """Simulation steps this motion has stepped so far."""


StageFactory = Callable[[], Motion]


class MotionSequence(Motion):
    """Named stages run one after the other; a stage's factory runs when the stage before is done."""

    def __init__(self, name: str, stages: Sequence[tuple[str, StageFactory]]):
        self.name = name
        self.stages = tuple(stages)
        self._index = 0
        self._current: Motion | None = None
        self._status = RUNNING
        self._steps_before_current = 0

    @property
    def stage(self) -> str | None:
        """The name of the stage running now (or the one that failed or stopped); None when done."""
        return self.stages[self._index][0] if self._index < len(self.stages) else None

    @property
    def status(self) -> MotionStatus:
        return self._status

    @property
    def steps_taken(self) -> int:
        return self._steps_before_current + (self._current.steps_taken if self._current is not None else 0)

    def advance(self, max_steps: int) -> MotionStatus:
        budget = max_steps
        while self._status.state is MotionState.RUNNING:
            if self._index == len(self.stages):
                self._status = DONE
                break
            if self._current is None:
                try:
                    self._current = self.stages[self._index][1]()
                except Exception as error:
                    failure = planning_failure(error)
                    if failure is None:
                        raise
                    self._status = self._tagged(failure)
                    break
            before = self._current.steps_taken
            status = self._current.advance(budget)
            budget -= self._current.steps_taken - before
            if status.state is MotionState.DONE:
                self._steps_before_current += self._current.steps_taken
                self._index += 1
                self._current = None
            elif status.state is not MotionState.RUNNING:
                self._status = self._tagged(status)
            if status.state is MotionState.RUNNING or budget <= 0:
                break
        return self._status

    def stop(self) -> MotionStatus:
        if self._status.state is MotionState.RUNNING:
            if self._current is not None:
                self._current.stop()
            self._status = MotionStatus(MotionState.STOPPED, None, f"{self.name}: stopped during '{self.stage}'")
        return self._status

    def _tagged(self, status: MotionStatus) -> MotionStatus:
        return MotionStatus(status.state, status.code, f"{self.name}/{self.stage}: {status.reason}")


class ExecutionMotion(Motion):
    """A joint trajectory being executed (`TrajectoryExecution`); optionally watching a held object.

    With `held` (the gripper holding it), the grasp is checked after every step chunk
    (`Gripper.grasp_check`: finger opening and force) and a lost object stops the arm and fails the
    motion with GRASP_LOST. With `relax_when_done`, the arm is held where it arrived rather than
    driven on to the trajectory's end: a motion that ends in contact (the place line) stops short
    against what it touches, and pressing on towards the goal would keep the object squeezed
    against it. An external torque over its threshold fails the motion with COLLISION.
    """

    def __init__(self, execution: TrajectoryExecution, held: Gripper | None = None, relax_when_done: bool = False):
        self.execution = execution
        self.held = held
        self.relax_when_done = relax_when_done
        self._status = self._from_execution()

    @property
    def steps_taken(self) -> int:
        return self.execution.steps_taken

    def advance(self, max_steps: int) -> MotionStatus:
        if self._status.finished:
            return self._status
        self.execution.advance(max_steps)
        self._status = self._from_execution()
        if self._status.state is MotionState.DONE and self.relax_when_done:
            robot = self.execution.robot
            robot.command_joints(robot.joint_positions())
        if self.held is not None and self._status.state in (MotionState.RUNNING, MotionState.DONE):
            check = self.held.grasp_check()
            if not check.held:
                self.execution.stop()
                self._status = MotionStatus(MotionState.FAILED, ErrorCode.GRASP_LOST, f"the object left the gripper: {check.reason}")
        return self._status

    def stop(self) -> MotionStatus:
        if not self._status.finished:
            self.execution.stop()
            self._status = MotionStatus(MotionState.STOPPED, None, "stopped")
        return self._status

    def _from_execution(self) -> MotionStatus:
        status = self.execution.status
        if status.state is ExecutionState.RUNNING:
            return RUNNING
        if status.state is ExecutionState.DONE:
            return DONE
        if status.state is ExecutionState.STOPPED:
            return MotionStatus(MotionState.STOPPED, None, status.reason)
        code = ErrorCode.TIMEOUT if status.reason and "settle" in status.reason else ErrorCode.COLLISION
        return MotionStatus(MotionState.FAILED, code, status.reason)


class GripperMotion(Motion):
    """Opening or closing the hand: `start(gripper)` commands it, then the fingers run until they stop."""

    def __init__(self, gripper: Gripper, start: Callable[[Gripper], None]):
        self.gripper = gripper
        start(gripper)
        self._status = RUNNING

    @property
    def steps_taken(self) -> int:
        return self.gripper.steps_taken

    def advance(self, max_steps: int) -> MotionStatus:
        if self._status.finished:
            return self._status
        status = self.gripper.advance(max_steps)
        if status.state is ExecutionState.DONE:
            self._status = DONE
        elif status.state is ExecutionState.FAILED:
            self._status = MotionStatus(MotionState.FAILED, ErrorCode.TIMEOUT, status.reason)
        return self._status

    def stop(self) -> MotionStatus:
        if not self._status.finished:
            self.gripper.hold()
            self._status = MotionStatus(MotionState.STOPPED, None, "stopped")
        return self._status


class Wait(Motion):
    """Let the robot run for `steps` control steps (a released object settles), commanding nothing new."""

    def __init__(self, robot: RobotInterface, steps: int):
        self.robot = robot
        self.steps = steps
        self._taken = 0
        self._stopped = False

    @property
    def steps_taken(self) -> int:
        return self._taken

    def advance(self, max_steps: int) -> MotionStatus:
        if not self._stopped:
            for _ in range(min(max_steps, self.steps - self._taken)):
                self.robot.step()
                self._taken += 1
        return self._current()

    def stop(self) -> MotionStatus:
        self._stopped = self._stopped or self._taken < self.steps
        return self._current()

    def _current(self) -> MotionStatus:
        if self._stopped:
            return MotionStatus(MotionState.STOPPED, None, "stopped")
        return DONE if self._taken >= self.steps else RUNNING


class Check(Motion):
    """A test of the cell's state that takes no simulation step: DONE, or FAILED with `code`.

    `test()` returns None when it passes, else the reason it fails.
    """

    steps_taken = 0

    def __init__(self, code: ErrorCode, test: Callable[[], str | None]):
        reason = test()
        self._status = DONE if reason is None else MotionStatus(MotionState.FAILED, code, reason)

    def advance(self, max_steps: int) -> MotionStatus:
        return self._status

    def stop(self) -> MotionStatus:
        return self._status


def run_to_end(motion: Motion, max_steps_total: int, chunk_steps: int = 240) -> MotionStatus:
    """Advance `motion` until it finishes; past max_steps_total steps it is stopped and fails with TIMEOUT."""
    start = motion.steps_taken
    while (taken := motion.steps_taken - start) < max_steps_total:
        status = motion.advance(min(chunk_steps, max_steps_total - taken))
        if status.finished:
            return status
        if motion.steps_taken - start == taken:
            raise KpamBtError(f"{type(motion).__name__}.advance returned RUNNING without stepping")
    motion.stop()
    return MotionStatus(MotionState.FAILED, ErrorCode.TIMEOUT, f"still running after {max_steps_total} steps")
