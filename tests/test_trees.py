"""Trees ticked with scripted mock skills: statuses per tick, each recovery on its error code only, bounds."""

from __future__ import annotations

import py_trees
import pytest
from py_trees.blackboard import Blackboard
from py_trees.common import Status
from test_trees_mocks import BUILDERS, MOCK_SKILLS, TASKS, Scripted, Task, clean_blackboard, resources  # noqa: F401

from kpam_bt.errors import RegistryError
from kpam_bt.executive import ExecutionResult, preorder, run_tree
from kpam_bt.skills.codes import ErrorCode as E
from kpam_bt.skills import dataflow as keys
from kpam_bt.trees.compose import SkillSource
from kpam_bt.trees.idioms import RecoveryNode, recovery, with_recoveries
from kpam_bt.trees.wiring import TreeWiringError, check_wiring

S, R, F = Status.SUCCESS, Status.RUNNING, Status.FAILURE


def make(skill: str, name: str | None = None, **kwargs) -> Scripted:
    return MOCK_SKILLS[skill](name, **kwargs)


def run(tree: str, script: dict, log: list | None = None, **options) -> ExecutionResult:
    root = BUILDERS[tree](TASKS[BUILDERS[tree].default_task], skills=MOCK_SKILLS, **options)
    return run_tree(root, resources(script, log), tick_budget=200, timeout_s=10.0)


def updates(log: list, name: str) -> int:
    return log.count((name, "update"))


def fired(result: ExecutionResult) -> list[tuple[str, E]]:
    return [(record.name, record.code) for record in result.recoveries]


def test_a_sequence_of_skills_reports_the_scripted_status_after_each_tick():
    perceive, fuse, check = make("Perceive"), make("FuseKeypoints"), make("CheckKeypointConfidence")
    root = py_trees.composites.Sequence("Look", memory=True, children=[perceive, fuse, check])
    py_trees.trees.setup(root, resources=resources({"Perceive": [R, R], "CheckKeypointConfidence": [R]}))
    seen = []
    for _ in range(4):
        root.tick_once()
        seen.append((root.status, perceive.status, fuse.status, check.status))
    invalid = Status.INVALID
    assert seen == [(R, R, invalid, invalid), (R, R, invalid, invalid), (R, S, S, R), (S, S, S, S)]


def test_a_recovery_node_recovers_then_ticks_main_again_on_the_next_tick():
    look = py_trees.composites.Sequence(
        "Look", memory=True, children=[make("Perceive"), make("FuseKeypoints"), make("CheckKeypointConfidence")]
    )
    move = make("MoveToViewpoint")
    root = with_recoveries("Perception", look, [recovery("next viewpoint", {E.LOW_CONFIDENCE}, [move])], 3)
    log: list = []
    py_trees.trees.setup(root, resources=resources({"CheckKeypointConfidence": [E.LOW_CONFIDENCE], "MoveToViewpoint": [R]}, log))
    seen = []
    for _ in range(3):
        root.tick_once()
        seen.append((root.status, look.status, move.status))
    assert seen == [(R, F, R), (R, F, S), (S, S, S)]
    assert updates(log, "Perceive") == 2
    assert root.recoveries_used == 1


def test_a_recovery_node_escalates_at_once_when_no_recovery_applies():
    solve = make("SolveKpam")
    root = with_recoveries("Solve", solve, [recovery("next", {E.UNREACHABLE})], 5)
    Blackboard.set("/keypoints", MOCK_SKILLS["SolveKpam"].INPUT_PORTS["keypoints"].data_type())
    py_trees.trees.setup(root, resources=resources({"SolveKpam": [E.INFEASIBLE]}))
    root.tick_once()
    assert root.status == F
    assert "escalating" in root.feedback_message


def test_recovery_bounds_are_checked_and_zero_means_no_recovery_node():
    main = make("Release")
    assert with_recoveries("Release", main, [], 0) is main
    with pytest.raises(ValueError, match="at least 1"):
        RecoveryNode("Release", make("Release"), make("Retreat"), 0)


@pytest.mark.parametrize("tree", sorted(BUILDERS))
def test_every_tree_succeeds_without_recovery_when_nothing_goes_wrong(tree):
    log: list = []
    result = run(tree, {}, log)
    assert result.success and result.failure_reason is None
    assert result.recoveries == ()
    for recovery_action in ("MoveToViewpoint", "Open gripper", "Back off", "SolveKpam (next solution)"):
        assert updates(log, recovery_action) == 0
    assert updates(log, "Retreat") == 1


@pytest.mark.parametrize(
    ("skill", "code", "expected"),
    [
        ("CheckKeypointConfidence", E.LOW_CONFIDENCE, "next viewpoint"),
        ("Perceive", E.NO_OBJECT, "next viewpoint"),
        ("Grasp", E.UNREACHABLE, "next grasp"),
        ("Grasp", E.GRASP_FAILED, "regrasp"),
        ("RePerceive", E.GRASP_LOST, "regrasp"),
        ("Approach", E.GRASP_LOST, "regrasp"),
        ("Place", E.GRASP_LOST, "regrasp"),
        ("Approach", E.UNREACHABLE, "other kPAM solution"),
        ("Place", E.UNREACHABLE, "other kPAM solution"),
        ("RePerceive", E.UNREACHABLE, "other kPAM solution"),
        ("PlanGrasp", E.NO_GRASP, "look again"),
        ("Grasp", E.COLLISION, "look again"),
        ("Place", E.COLLISION, "look again"),
    ],
)
def test_each_recovery_fires_on_its_error_code_and_the_trial_still_succeeds(skill, code, expected):
    result = run("mug_on_rack", {skill: [code]})
    assert result.success
    assert fired(result) == [(expected, code)]
    assert result.recoveries[0].skill == skill


@pytest.mark.parametrize(
    ("skill", "code"),
    [
        ("SolveKpam", E.INFEASIBLE), ("Grasp", E.TIMEOUT),
        ("SolveKpam", E.LOW_CONFIDENCE), ("PlanGrasp", E.LOW_CONFIDENCE),  # below their own thresholds: no view helps now
    ],
)
def test_a_code_no_recovery_handles_fails_the_trial_with_its_reason_and_no_recovery(skill, code):
    log: list = []
    result = run("mug_on_rack", {skill: [code]}, log)
    assert not result.success
    assert result.recoveries == ()
    assert (result.failure_reason.code, result.failure_reason.skill) == (code, skill)
    assert result.failure_reason.message == f"scripted {code.name}"
    assert updates(log, "Release") == updates(log, "Open gripper") == 0


def test_infeasible_kpam_fails_before_anything_moves():
    log: list = []
    result = run("mug_on_shelf", {"SolveKpam": [E.INFEASIBLE]}, log)
    assert result.failure_reason.code == E.INFEASIBLE
    assert updates(log, "PlanGrasp") == updates(log, "Grasp") == 0


def test_low_confidence_moves_to_a_new_view_perceives_and_fuses_again():
    log: list = []
    result = run("mug_on_rack", {"CheckKeypointConfidence": [E.LOW_CONFIDENCE, E.LOW_CONFIDENCE]}, log)
    assert result.success
    assert fired(result) == [("next viewpoint", E.LOW_CONFIDENCE)] * 2
    assert updates(log, "MoveToViewpoint") == 2
    assert updates(log, "Perceive") == updates(log, "FuseKeypoints") == 3
    assert Blackboard.get("/" + keys.KEYPOINT_VIEWS) == ()


def test_viewpoint_recovery_is_bounded_and_ends_with_the_low_confidence_reason():
    log: list = []
    result = run("mug_on_rack", {"CheckKeypointConfidence": [E.LOW_CONFIDENCE] * 50}, log)
    assert not result.success
    assert result.failure_reason.code == E.LOW_CONFIDENCE
    assert fired(result) == [("next viewpoint", E.LOW_CONFIDENCE)] * 3  # mug_on_rack: up to 3 new views
    assert updates(log, "SolveKpam") == 0


def test_when_the_viewpoints_run_out_the_low_confidence_stands():
    result = run("mug_on_rack", {"CheckKeypointConfidence": [E.LOW_CONFIDENCE] * 50, "MoveToViewpoint": [S, E.EXHAUSTED]})
    assert not result.success
    assert (result.failure_reason.code, result.failure_reason.skill) == (E.LOW_CONFIDENCE, "CheckKeypointConfidence")
    assert result.failure_reason.message.endswith("(next viewpoint: MoveToViewpoint: scripted EXHAUSTED)")
    assert fired(result) == [("next viewpoint", E.LOW_CONFIDENCE)] * 2


def test_tree_options_override_the_bounds():
    result = run("mug_on_rack", {"CheckKeypointConfidence": [E.LOW_CONFIDENCE] * 50}, max_new_views=1)
    assert fired(result) == [("next viewpoint", E.LOW_CONFIDENCE)]


def test_a_failed_grasp_reperceives_and_regrasps_with_the_next_candidate():
    log: list = []
    result = run("mug_on_rack", {"Grasp": [R, R, E.GRASP_FAILED]}, log)
    assert result.success
    assert fired(result) == [("regrasp", E.GRASP_FAILED)]
    moves = ("Set down what the hand holds", "Open gripper", "Back off", "Grasp")
    actions = [name for name, event in log if event == "update" and name in moves]
    assert actions == ["Grasp", "Grasp", "Grasp", "Set down what the hand holds", "Open gripper", "Back off", "Grasp"]
    assert updates(log, "Perceive") == updates(log, "SolveKpam") == updates(log, "PlanGrasp") == 2
    assert Blackboard.get("/" + keys.GRASP_INDEX) == 1
    assert ("Grasp", "terminate FAILURE") in log


def test_regrasp_is_bounded_per_task():
    rack = run("mug_on_rack", {"Grasp": [E.GRASP_FAILED] * 50})
    shoe = run("shoe_on_rack", {"Grasp": [E.GRASP_FAILED] * 50})
    assert not rack.success and not shoe.success
    assert rack.failure_reason.code == shoe.failure_reason.code == E.GRASP_FAILED
    assert fired(rack) == [("regrasp", E.GRASP_FAILED)] * 2
    assert fired(shoe) == [("regrasp", E.GRASP_FAILED)] * 3


def test_an_unreachable_place_uses_the_next_kpam_solution_without_regrasping():
    log: list = []
    result = run("mug_on_rack", {"Approach": [E.UNREACHABLE]}, log)
    assert result.success
    assert updates(log, "SolveKpam (next solution)") == 1
    assert updates(log, "Grasp") == 1
    assert updates(log, "RePerceive") == 2
    assert Blackboard.get("/" + keys.KPAM_SOLUTION_INDEX) == 1


def test_with_no_other_kpam_solution_the_unreachable_carry_stands_and_the_next_grasp_is_tried():
    log: list = []
    result = run("mug_on_rack", {"Approach": [E.UNREACHABLE], "SolveKpam (next solution)": [E.EXHAUSTED]}, log)
    assert result.success
    assert fired(result) == [("other kPAM solution", E.UNREACHABLE), ("regrasp", E.UNREACHABLE)]
    assert result.recoveries[1].skill == "Approach"
    assert "other kPAM solution: SolveKpam (next solution): scripted EXHAUSTED" in result.recoveries[1].message
    assert updates(log, "Open gripper") == 1
    assert Blackboard.get("/" + keys.GRASP_INDEX) == 1


def test_a_carry_that_stays_unreachable_fails_unreachable_not_exhausted():
    result = run("mug_on_rack", {"Approach": [E.UNREACHABLE] * 50, "SolveKpam (next solution)": [E.EXHAUSTED] * 50})
    assert not result.success
    assert (result.failure_reason.code, result.failure_reason.skill) == (E.UNREACHABLE, "Approach")
    assert [name for name, _ in fired(result)].count("regrasp") == 2


def test_a_recovery_action_failing_otherwise_than_exhausted_escalates_with_its_own_reason():
    result = run("mug_on_rack", {"Approach": [E.UNREACHABLE], "SolveKpam (next solution)": [E.INFEASIBLE]})
    assert not result.success
    assert (result.failure_reason.code, result.failure_reason.skill) == (E.INFEASIBLE, "SolveKpam (next solution)")


def test_an_unreachable_grasp_tries_the_next_candidate_without_reperceiving():
    log: list = []
    result = run("mug_on_rack", {"Grasp": [E.UNREACHABLE]}, log)
    assert result.success
    assert updates(log, "Perceive") == 1
    assert updates(log, "Grasp") == 2
    assert Blackboard.get("/" + keys.GRASP_INDEX) == 1


def test_every_recovery_bound_holds_when_everything_keeps_failing():
    script = {
        "Perceive": [E.NO_OBJECT] * 3,
        "Approach": [E.UNREACHABLE] * 10,
        "Grasp": [E.UNREACHABLE, E.GRASP_FAILED] * 10,
    }
    result = run("mug_on_rack", script)
    assert not result.success
    assert result.failure_reason.code == E.GRASP_FAILED
    assert [name for name, _ in fired(result)].count("regrasp") == 2
    assert result.ticks < 200


def test_no_reperceive_applies_the_action_as_solved_before_the_grasp():
    root = BUILDERS["mug_on_rack_no_reperceive"](TASKS["mug_on_rack"], skills=MOCK_SKILLS)
    names = [node.name for node in preorder(root)]
    assert "RePerceive" not in names
    approach = next(node for node in preorder(root) if node.name == "Approach")
    assert approach.blackboard_key("action") == "/" + keys.KPAM_SOLUTION
    assert run("mug_on_rack_no_reperceive", {}).success


def test_single_view_perceives_once_into_the_keypoints():
    root = BUILDERS["mug_on_shelf_single_view"](TASKS["mug_on_shelf"], skills=MOCK_SKILLS)
    names = {node.name for node in preorder(root)}
    assert names.isdisjoint({"MoveToViewpoint", "FuseKeypoints", "CheckKeypointConfidence", "Forget earlier views"})
    perceive = next(node for node in preorder(root) if node.name == "Perceive")
    assert perceive.blackboard_key("keypoints_view") == "/" + keys.KEYPOINTS
    result = run("mug_on_shelf_single_view", {"Perceive": [E.NO_OBJECT]})
    assert result.failure_reason.code == E.NO_OBJECT and result.recoveries == ()


def test_no_recovery_has_no_recovery_node_and_the_first_failure_ends_the_trial():
    root = BUILDERS["shoe_on_rack_no_recovery"](TASKS["shoe_on_rack"], skills=MOCK_SKILLS)
    assert not any(isinstance(node, RecoveryNode) for node in preorder(root))
    result = run("shoe_on_rack_no_recovery", {"Grasp": [E.GRASP_FAILED]})
    assert result.failure_reason.code == E.GRASP_FAILED and result.recoveries == ()


def test_a_tree_for_another_category_is_refused():
    with pytest.raises(RegistryError, match="tree 'shoe_on_rack' handles shoe tasks; task 'mug_on_rack' is a mug task"):
        BUILDERS["shoe_on_rack"](Task("mug_on_rack", "mug"), skills=MOCK_SKILLS)


def test_miswired_trees_are_refused_with_every_problem_listed():
    root = py_trees.composites.Sequence(
        "Broken",
        memory=True,
        children=[
            make("PlanGrasp"),  # nobody writes keypoints, kpam_solution nor object_points
            make("Grasp", remap={"grasp_index": keys.GRASP_CANDIDATES}),  # an int read from a tuple
        ],
    )
    with pytest.raises(TreeWiringError) as caught:
        check_wiring(root)
    problems = caught.value.problems
    unwritten = {(skill, key) for skill in ("PlanGrasp", "Grasp") for key in ("keypoints", "object_points")} | {("PlanGrasp", "kpam_solution")}
    assert len(problems) == len(unwritten) + 1
    assert all(any(p.startswith(f"{skill} reads '/{key}'") for p in problems) for skill, key in unwritten)
    assert any("PlanGrasp writes '/grasp_candidates'" in p and "reads it as <class 'int'>" in p for p in problems)


def test_an_override_that_is_not_a_skill_is_refused():
    with pytest.raises(RegistryError, match="not a kpam_bt Skill subclass"):
        SkillSource({"Perceive": dict}).make("Perceive")
