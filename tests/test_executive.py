"""The executive: setup with resources, tick budget and timeout as TIMEOUT results, clean shutdown, the result."""

from __future__ import annotations

import json

import py_trees
import pytest
from py_trees.common import Status
from test_trees_mocks import BUILDERS, MOCK_SKILLS, TASKS, Scripted, clean_blackboard, resources  # noqa: F401

from kpam_bt.executive import EXECUTIVE, TickSnapshot, run_tree
from kpam_bt.skills.codes import ErrorCode as E

R = Status.RUNNING


def mug_on_rack():
    return BUILDERS["mug_on_rack"](TASKS["mug_on_rack"], skills=MOCK_SKILLS)


class Exploding(Scripted):
    """Raises from update: a bug, not a task failure."""

    def update(self) -> Status:
        raise ZeroDivisionError("a bug in a skill")


def test_a_successful_run_reports_ticks_timings_and_a_json_ready_result():
    log: list = []
    result = run_tree(mug_on_rack(), resources({"Grasp": [R, R]}, log), tick_budget=50, timeout_s=5.0)
    assert result.success and result.failure_reason is None
    assert result.ticks == 3
    assert result.wall_time_s > 0 and result.setup_s > 0
    timings = dict(result.skill_timings_s)
    assert {"Perceive", "Grasp", "Retreat"} <= set(timings)
    assert "Note regrasp" not in timings and "Forget earlier views" not in timings
    as_json = json.loads(json.dumps(result.as_dict()))
    assert as_json["success"] is True and as_json["failure_reason"] is None and as_json["recoveries"] == []
    assert set(as_json["timings"]) == {"setup_s", "ticking_s", "skills_s"}
    assert ("Perceive", "setup") in log and ("Perceive", "shutdown") in log


def test_a_failed_run_reports_the_reason_and_the_recoveries_as_json():
    result = run_tree(
        mug_on_rack(), resources({"Grasp": [E.GRASP_FAILED], "SolveKpam": [Status.SUCCESS, E.INFEASIBLE]}), tick_budget=50, timeout_s=5.0
    )
    as_json = result.as_dict()
    assert as_json["success"] is False
    assert as_json["failure_reason"] == {"code": "INFEASIBLE", "message": "scripted INFEASIBLE", "skill": "SolveKpam"}
    assert as_json["recoveries"] == [
        {"name": "regrasp", "code": "GRASP_FAILED", "skill": "Grasp", "message": "scripted GRASP_FAILED"}
    ]


def test_on_tick_gets_every_tick_with_a_status_snapshot():
    snapshots: list[TickSnapshot] = []
    run_tree(mug_on_rack(), resources({"Approach": [R, R]}), tick_budget=50, timeout_s=5.0, on_tick=snapshots.append)
    assert [s.tick for s in snapshots] == [1, 2, 3]
    assert [s.status for s in snapshots] == [R, R, Status.SUCCESS]
    assert snapshots[0].tip == "Approach"
    assert ("Approach", "RUNNING") in snapshots[0].nodes and ("Retreat", "SUCCESS") in snapshots[-1].nodes
    assert "Approach [*]" in snapshots[0].text


def test_the_tick_budget_ends_the_run_with_timeout_and_terminates_the_running_motion():
    log: list = []
    result = run_tree(mug_on_rack(), resources({"Approach": [R] * 100}, log), tick_budget=10, timeout_s=5.0)
    assert not result.success
    assert result.ticks == 10
    assert result.failure_reason.code == E.TIMEOUT and result.failure_reason.skill == EXECUTIVE
    assert "tick budget of 10 ran out after 10 ticks, in Approach" == result.failure_reason.message
    assert log.count(("Approach", "terminate INVALID")) == 1
    assert log.index(("Approach", "terminate INVALID")) < log.index(("Approach", "shutdown"))


def test_the_wall_clock_timeout_ends_the_run_with_timeout():
    result = run_tree(mug_on_rack(), resources({"Place": [R] * 10**6}), tick_budget=10**6, timeout_s=0.05)
    assert result.failure_reason.code == E.TIMEOUT
    assert "timeout of 0.05 s ran out" in result.failure_reason.message
    assert 0.05 <= result.wall_time_s < 1.0


def test_a_tree_that_fails_without_a_report_gets_an_unreported_reason():
    root = py_trees.composites.Sequence("Plain", memory=True, children=[py_trees.behaviours.Failure("Nope")])
    result = run_tree(root, resources(), tick_budget=5, timeout_s=1.0)
    assert result.failure_reason.code == E.UNREPORTED
    assert result.failure_reason.message == "Nope failed"


def test_an_exception_in_a_skill_propagates_after_the_tree_is_shut_down():
    log: list = []
    motion = MOCK_SKILLS["Retreat"]("Motion")
    root = py_trees.composites.Parallel(
        "Both",
        policy=py_trees.common.ParallelPolicy.SuccessOnAll(),
        children=[motion, Exploding("Bug")],
    )
    with pytest.raises(ZeroDivisionError, match="a bug in a skill"):
        run_tree(root, resources({"Motion": [R] * 5}, log), tick_budget=5, timeout_s=1.0)
    assert log.index(("Motion", "terminate INVALID")) < log.index(("Motion", "shutdown"))


def test_runs_do_not_leak_into_each_other():
    first = run_tree(mug_on_rack(), resources({"Grasp": [E.GRASP_FAILED]}), tick_budget=50, timeout_s=5.0)
    second = run_tree(mug_on_rack(), resources(), tick_budget=50, timeout_s=5.0)
    assert len(first.recoveries) == 1
    assert second.recoveries == () and second.success


def test_budgets_must_be_positive():
    with pytest.raises(ValueError, match="tick_budget"):
        run_tree(mug_on_rack(), resources(), tick_budget=0, timeout_s=1.0)
