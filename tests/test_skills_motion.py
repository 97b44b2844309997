"""The motion skills' shared base with a scripted motion: bounded steps per tick, outcomes, pre-emption, budget."""

from __future__ import annotations

from dataclasses import dataclass

import pytest
from py_trees.blackboard import Blackboard
from py_trees.common import Status
from test_trees_mocks import clean_blackboard  # noqa: F401 - autouse

from kpam_bt.manipulation.motion import Motion, MotionState, MotionStatus
from kpam_bt.skills.base import Resources
from kpam_bt.skills.codes import ErrorCode
from kpam_bt.skills.motion_skill import MotionSkill, entity_name


class Countdown(Motion):
    """Done after `length` steps, or FAILED with `code` there; records how it was advanced and stopped."""

    def __init__(self, length: int, code: ErrorCode | None = None):
        self.length, self.code, self.steps, self.calls, self.stopped = length, code, 0, [], False

    @property
    def steps_taken(self) -> int:
        return self.steps

    def advance(self, max_steps: int) -> MotionStatus:
        self.calls.append(max_steps)
        self.steps = min(self.length, self.steps + max_steps)
        if self.steps < self.length:
            return MotionStatus(MotionState.RUNNING)
        if self.code is None:
            return MotionStatus(MotionState.DONE)
        return MotionStatus(MotionState.FAILED, self.code, "scripted failure")

    def stop(self) -> MotionStatus:
        self.stopped = True
        return MotionStatus(MotionState.STOPPED)


@dataclass
class Clock:
    steps: int = 0


class Move(MotionSkill):
    """Run the motion the test hands in."""

    errors = frozenset({ErrorCode.COLLISION, ErrorCode.TIMEOUT})

    def start(self):
        return self.resources.extras["motion"]


def move(motion: Motion, **config) -> tuple[Move, Clock]:
    skill = Move(config=Move.Config(**config))
    clock = Clock()
    skill.setup(resources=Resources(cell=clock, extras={"toolbox": object(), "motion": motion}))
    return skill, clock


def test_a_motion_advances_a_bounded_number_of_steps_per_tick_and_keeps_the_cell_clock():
    motion = Countdown(60)
    skill, clock = move(motion, steps_per_tick=24)
    statuses = []
    for _ in range(3):
        skill.tick_once()
        statuses.append(skill.status)
    assert statuses == [Status.RUNNING, Status.RUNNING, Status.SUCCESS]
    assert motion.calls == [24, 24, 24] and clock.steps == 60


def test_a_failed_motion_is_the_skills_typed_failure():
    skill, _ = move(Countdown(10, ErrorCode.COLLISION))
    skill.tick_once()
    assert skill.status == Status.FAILURE
    error = Blackboard.get("/error")
    assert error.code == ErrorCode.COLLISION and error.message == "scripted failure" and error.skill == "Move"


def test_preemption_stops_the_motion_where_it_is():
    motion = Countdown(100)
    skill, _ = move(motion)
    skill.tick_once()
    skill.stop(Status.INVALID)
    assert motion.stopped and motion.steps == 24


def test_a_motion_past_its_step_budget_times_out():
    motion = Countdown(1000)
    skill, _ = move(motion, steps_per_tick=24, max_steps=48)
    skill.tick_once()
    skill.tick_once()
    assert skill.status == Status.FAILURE and Blackboard.get("/error").code == ErrorCode.TIMEOUT
    assert motion.stopped


@pytest.mark.parametrize(
    "name, entity", [("Open gripper", "open_gripper"), ("SolveKpam (next solution)", "solvekpam_next_solution")]
)
def test_node_names_become_entity_path_parts(name, entity):
    assert entity_name(name) == entity
