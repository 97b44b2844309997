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
class Robot:
    """Stands in for the robot interface: the finger force Release reports."""

    force_N: float = 70.0

    def gripper_force(self) -> float:
        return self.force_N


class Move(MotionSkill):
    """Run the motion the test hands in."""

    errors = frozenset({ErrorCode.COLLISION, ErrorCode.TIMEOUT})

    def start(self):
        return self.resources.extras["motion"]


def move(motion: Motion, **config) -> tuple[Move, Robot]:
    skill = Move(config=Move.Config(**config))
    robot = Robot()
    skill.setup(resources=Resources(robot=robot, extras={"toolbox": object(), "motion": motion}))
    return skill, robot


def test_a_motion_advances_a_bounded_number_of_steps_per_tick():
    motion = Countdown(60)
    skill, _ = move(motion, steps_per_tick=24)
    statuses = []
    for _ in range(3):
        skill.tick_once()
        statuses.append(skill.status)
    assert statuses == [Status.RUNNING, Status.RUNNING, Status.SUCCESS]
    assert motion.calls == [24, 24, 24] and motion.steps_taken == 60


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


class Fingers:
    """A gripper whose opening the test sets: `width_m` before the release, `opened_m` after it."""

    def __init__(self, width_m: float, opened_m: float):
        self.width, self.opened_m = width_m, opened_m

    def width_m(self) -> float:
        return self.width

    def grasp_check(self):
        from types import SimpleNamespace

        return SimpleNamespace(held=True)  # it holds what it is about to release


@pytest.mark.parametrize(
    ("category", "held_m", "opened_m", "ok"),
    [
        ("shoe", 0.009, 0.048, True),  # held + 2 x 2 cm
        ("shoe", 0.009, 0.012, False),  # barely opened: the fingers are still held
        ("mug", 0.003, 0.080, True),  # fully open
        ("mug", 0.003, 0.065, True),  # stopped by the mug's far wall: released all the same
        ("mug", 0.003, 0.020, False),
    ],
)
def test_release_fails_at_once_when_the_fingers_do_not_let_go(monkeypatch, category, held_m, opened_m, ok):
    from types import SimpleNamespace

    import kpam_bt.manipulation.carry as carry
    from kpam_bt.skills.release import Release

    fingers = Fingers(held_m, opened_m)
    commanded = []

    def release(toolbox, width_m):
        commanded.append(width_m)
        fingers.width = fingers.opened_m
        return Countdown(30)  # two ticks of 24 steps

    monkeypatch.setattr(carry, "release", release)
    skill = Release()
    task = SimpleNamespace(category=category)
    skill.setup(resources=Resources(task=task, robot=Robot(), extras={"toolbox": SimpleNamespace(gripper=fingers)}))
    assert skill.tick_once() is None and skill.status == Status.RUNNING
    skill.tick_once()
    assert commanded == [pytest.approx(0.08 if category == "mug" else held_m + 0.04)]
    if ok:
        assert skill.status == Status.SUCCESS
    else:
        assert skill.status == Status.FAILURE
        error = Blackboard.get("/error")
        assert error.code is ErrorCode.COLLISION and "pushing with 70 N: something holds them" in error.message


@pytest.mark.parametrize(("steps", "code"), [(0, ErrorCode.UNREACHABLE), (5, ErrorCode.COLLISION)])
def test_a_carry_plan_that_collides_before_moving_is_unreachable_and_one_that_collides_moving_is_a_collision(steps, code):
    from kpam_bt.skills.approach import Approach

    skill = Approach()
    skill.motion = Countdown(steps)
    skill.motion.steps = steps
    failure = MotionStatus(MotionState.FAILED, ErrorCode.COLLISION, "no collision-free motion")
    outcome = skill.retry(failure)
    if code is ErrorCode.COLLISION:
        assert outcome is None  # the motion's own COLLISION stands
    else:
        assert outcome == Status.FAILURE
        error = Blackboard.get("/error")
        assert error.code is ErrorCode.UNREACHABLE and "no collision-free motion" in error.message


class Holding:
    """A gripper that senses a held object (the grasp check)."""

    def grasp_check(self):
        from types import SimpleNamespace

        return SimpleNamespace(held=True, reason=None)


@pytest.mark.parametrize(
    ("lift_off", "down", "outcome", "stages"),
    [
        (Countdown(10), Countdown(10), Status.SUCCESS, ["lift off", "back over the table", "down"]),
        # the line up cannot be planned (nothing moved): the set-down goes on without it
        (Countdown(0, ErrorCode.UNREACHABLE), Countdown(10), Status.SUCCESS, ["lift off", "back over the table", "down"]),
        (Countdown(0, ErrorCode.COLLISION), Countdown(10), Status.SUCCESS, ["lift off", "back over the table", "down"]),
        # struck something on the way up: that stands
        (Countdown(10, ErrorCode.COLLISION), Countdown(10), Status.FAILURE, ["lift off"]),
        # the arm stops short of the line's end, held up by the object on the table: set down
        (Countdown(10), Countdown(10, ErrorCode.TIMEOUT), Status.SUCCESS, ["lift off", "back over the table", "down"]),
        (Countdown(10), Countdown(10, ErrorCode.COLLISION), Status.FAILURE, ["lift off", "back over the table", "down"]),
    ],
)
def test_set_down_lifts_off_what_it_struck_first_and_counts_a_line_down_stopped_short_as_set_down(
    monkeypatch, lift_off, down, outcome, stages
):
    assert set_down(monkeypatch, Holding(), lift_off, down) == (outcome, stages)


def set_down(monkeypatch, gripper, lift_off, down):
    """Tick a SetDown whose stages are the given motions, with a grasp on the blackboard: (status, stages started)."""
    from types import SimpleNamespace

    import numpy as np

    import kpam_bt.manipulation.carry as carry
    from kpam_bt.skills.grasp import ExecutedGrasp
    from kpam_bt.skills.set_down import SetDown

    started = []

    def stage(name, motion):
        def factory(*args, **kwargs):
            started.append(name)
            return motion

        return factory

    monkeypatch.setattr(carry, "lift_off", stage("lift off", lift_off))
    monkeypatch.setattr(carry, "move_tool_to", stage("back over the table", Countdown(10)))
    monkeypatch.setattr(carry, "place_along", stage("down", down))
    Blackboard.set("/grasp", ExecutedGrasp(candidate=None, index=0, X_WT_grasp=np.eye(4), held=SimpleNamespace()))
    skill = SetDown(config=SetDown.Config(steps_per_tick=1000))
    skill.setup(resources=Resources(robot=Robot(), extras={"toolbox": SimpleNamespace(gripper=gripper)}))
    skill.tick_once()
    return skill.status, started


@pytest.mark.parametrize(("moved", "next_plan"), [(0, True), (5, False)])
def test_a_retreat_whose_first_line_collides_before_moving_tries_the_next_line(monkeypatch, moved, next_plan):
    from types import SimpleNamespace

    import numpy as np

    import kpam_bt.manipulation.carry as carry
    import kpam_bt.manipulation.stages as stages
    from kpam_bt.skills.retreat import Retreat

    lines = []

    def retreat(toolbox, direction_W, distance_m):
        lines.append(distance_m)
        return Countdown(moved, ErrorCode.COLLISION) if len(lines) == 1 else Countdown(10)

    monkeypatch.setattr(carry, "retreat", retreat)
    monkeypatch.setattr(stages, "tool_pose_now", lambda toolbox: np.eye(4))
    monkeypatch.setattr(stages, "free_motion", lambda toolbox, q, what: Countdown(10))
    skill = Retreat(config=Retreat.Config(steps_per_tick=1000))
    skill.setup(resources=Resources(robot=Robot(), extras={"toolbox": SimpleNamespace()}))
    skill.tick_once()
    if next_plan:
        assert skill.status == Status.SUCCESS and lines == [pytest.approx(0.10), pytest.approx(0.06)]
    else:
        assert skill.status == Status.FAILURE and Blackboard.get("/error").code is ErrorCode.COLLISION and len(lines) == 1


class Reading:
    """A gripper whose grasp check reads as given."""

    def __init__(self, *readings):
        self.readings = list(readings)

    def grasp_check(self):
        from types import SimpleNamespace

        held, apart = self.readings.pop(0) if len(self.readings) > 1 else self.readings[0]
        return SimpleNamespace(held=held, closed_apart=apart, reason=None if held else "fingers still open (76.0 mm)")


@pytest.mark.parametrize(
    ("readings", "lift_off", "outcome", "stages"),
    [
        # a pinch near the full stroke reads as open, but the fingers were told to close and stopped apart: set down
        ([(False, True)], Countdown(10), Status.SUCCESS, ["lift off", "back over the table", "down"]),
        # fingers closed on nothing: nothing to set down
        ([(False, False)], Countdown(10), Status.SUCCESS, []),
        # still closing at the start, closed on nothing during the lift off (knock_off): nothing left to set down
        ([(False, True), (False, False)], Countdown(3, ErrorCode.GRASP_LOST), Status.SUCCESS, ["lift off"]),
        # read as lost with the fingers still apart: fail with the hand closed rather than open it up there
        ([(False, True)], Countdown(3, ErrorCode.GRASP_LOST), Status.FAILURE, ["lift off"]),
    ],
)
def test_set_down_sets_down_what_fingers_stopped_apart_may_hold_and_nothing_once_they_closed_on_nothing(
    monkeypatch, readings, lift_off, outcome, stages
):
    assert set_down(monkeypatch, Reading(*readings), lift_off, Countdown(10)) == (outcome, stages)
