"""The real skills: their contracts, the trees they make, and the ones that do not move the robot, on real data.

Perceive runs on a real cell (a generated mug dropped in the start area, seen from home); the
kPAM, fusion and confidence skills run on keypoints built from a generated instance's ground
truth, which is the point of those tests (the tree itself never reads it).
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import py_trees
import pytest
from py_trees.blackboard import Blackboard
from py_trees.common import Status
from test_trees_mocks import clean_blackboard  # noqa: F401 - autouse

from kpam_bt import registry
from kpam_bt.cli import main
from kpam_bt.perception.keypoints import KeypointEstimate
from kpam_bt.skills.base import Resources, Skill
from kpam_bt.skills.codes import ErrorCode
from kpam_bt.task import load_task
from kpam_bt.skills import dataflow as keys
from kpam_bt.transforms import make_X, rot_z, transform_points

SKILLS = (
    "Perceive", "CheckKeypointConfidence", "MoveToViewpoint", "FuseKeypoints", "SolveKpam", "PlanGrasp",
    "Grasp", "RePerceive", "Approach", "Place", "Release", "Retreat",
)
MUG_O = {"bottom_center": [0.0, 0.0, 0.0], "top_center": [0.0, 0.0, 0.095], "handle_center": [0.058, 0.0, 0.05]}


def put(key: str, value: object) -> None:
    Blackboard.set(Blackboard.absolute_name("/", key), value)


def get(key: str) -> object:
    return Blackboard.get(Blackboard.absolute_name("/", key))


def estimate(keypoints_W: dict, confidence: dict | None = None, camera: str = "wrist") -> KeypointEstimate:
    names = tuple(keypoints_W)
    c = [1.0 if confidence is None else confidence.get(name, 1.0) for name in names]
    return KeypointEstimate(names, [keypoints_W[name] for name in names], c, "test", camera, np.eye(4))


def mug_at(X_WO: np.ndarray) -> dict[str, np.ndarray]:
    return {name: transform_points(X_WO, np.array(p_O)) for name, p_O in MUG_O.items()}


def tick(skill: Skill, resources: Resources) -> Status:
    skill.setup(resources=resources)
    skill.tick_once()
    return skill.status


def test_every_builtin_skill_is_registered_with_a_full_contract(capsys):
    found = registry.registrations("skill")
    assert set(SKILLS) <= set(found)
    for name in SKILLS:
        cls = registry.load("skill", name)
        assert issubclass(cls, Skill) and cls.__name__ == name
        description = cls.describe()
        assert description.doc and all(port.doc for port in (*description.inputs, *description.outputs))
        assert cls.Config.__dataclass_params__.frozen
    assert main(["skills"]) == 0
    listing = capsys.readouterr().out
    for name in SKILLS:
        line = next(line for line in listing.splitlines() if line.startswith(f"{name} "))
        assert line.split()[1] == found[name].distribution
    assert "fails   EXHAUSTED, INFEASIBLE, LOW_CONFIDENCE" in listing[listing.index("\nSolveKpam ") :]


def test_every_builtin_tree_wires_with_the_real_skills_and_draws_without_the_simulator():
    code = (
        "import sys\n"
        "from kpam_bt import registry\n"
        "from kpam_bt.task import load_task\n"
        "for name, reg in registry.registrations('tree').items():\n"
        "    builder = reg.load()\n"
        "    if hasattr(builder, 'default_task'):\n"
        "        builder(load_task(builder.default_task))\n"
        "heavy = sorted({m.split('.')[0] for m in sys.modules} & {'pybullet', 'pinocchio', 'torch', 'proxsuite'})\n"
        "print(heavy)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_fuse_accumulates_the_round_and_check_names_the_low_keypoints():
    task = load_task("mug_on_rack")
    resources = Resources(task=task)
    truth = mug_at(make_X(p=[0.5, 0.05, 0.0]))
    fuse = registry.load("skill", "FuseKeypoints")()
    check = registry.load("skill", "CheckKeypointConfidence")()
    put(keys.KEYPOINTS_VIEW, estimate(truth, {"handle_center": 0.3}))
    assert tick(fuse, resources) == Status.SUCCESS
    assert tick(check, resources) == Status.FAILURE
    error = get("error")
    assert error.code == ErrorCode.LOW_CONFIDENCE and "handle_center 0.30" in error.message
    put(keys.KEYPOINTS_VIEW, estimate(truth, {"handle_center": 0.4}))
    fuse.tick_once()
    assert len(get(keys.KEYPOINT_VIEWS)) == 2
    assert get(keys.KEYPOINTS).confidence_of()["handle_center"] == pytest.approx(1 - 0.7 * 0.6)
    check.tick_once()
    assert check.status == Status.SUCCESS


def test_solve_kpam_on_ground_truth_keypoints_hangs_the_handle_on_the_peg():
    from kpam_bt.world.layout import fixture_frames

    task = load_task("mug_on_rack")
    put(keys.KEYPOINTS, estimate(mug_at(make_X(rot_z(0.7), [0.5, 0.05, 0.0]))))
    solve = registry.load("skill", "SolveKpam")()
    assert tick(solve, Resources(task=task)) == Status.SUCCESS
    solution = get(keys.KPAM_SOLUTION)
    assert solution.status == "optimal"
    handle_W = transform_points(solution.T_action, get(keys.KEYPOINTS).as_dict()["handle_center"])
    from kpam_bt.kpam.spec import PointToPoint

    on_peg = next(t for t in task.kpam.terms if isinstance(t, PointToPoint) and t.keypoint == "handle_center")
    target_W = transform_points(fixture_frames()[on_peg.frame], np.asarray(on_peg.target, float))
    assert np.linalg.norm(handle_W - target_W) < 1e-4
    put(keys.KPAM_SOLUTION_INDEX, 1)  # the rack fixes every degree of freedom: no other solution
    solve.tick_once()
    assert solve.status == Status.FAILURE and get("error").code == ErrorCode.EXHAUSTED


def test_solve_kpam_turns_to_the_next_yaw_where_the_spec_leaves_it_free():
    task = load_task("mug_on_shelf")
    put(keys.KEYPOINTS, estimate(mug_at(make_X(p=[0.5, 0.05, 0.0]))))
    solve = registry.load("skill", "SolveKpam")()
    assert tick(solve, Resources(task=task)) == Status.SUCCESS
    R_0 = get(keys.KPAM_SOLUTION).T_action[:3, :3]
    put(keys.KPAM_SOLUTION_INDEX, 1)
    solve.tick_once()
    R_1 = get(keys.KPAM_SOLUTION).T_action[:3, :3]
    assert np.allclose(R_0, np.eye(3), atol=1e-3)
    assert np.allclose(R_1, rot_z(np.pi / 2), atol=1e-3)


def test_solve_kpam_refuses_keypoints_it_never_saw():
    task = load_task("mug_on_rack")
    put(keys.KEYPOINTS, estimate(mug_at(np.eye(4)), {"handle_center": 0.0}))
    solve = registry.load("skill", "SolveKpam")()
    assert tick(solve, Resources(task=task)) == Status.FAILURE
    assert get("error").code == ErrorCode.LOW_CONFIDENCE and "handle_center" in get("error").message


def test_solve_kpam_refuses_keypoints_below_its_threshold_and_notes_what_it_acted_on():
    task = load_task("mug_on_rack")
    truth = mug_at(make_X(rot_z(0.7), [0.5, 0.05, 0.0]))
    put(keys.KEYPOINTS, estimate(truth, {"handle_center": 0.2}))
    solve = registry.load("skill", "SolveKpam")()
    assert tick(solve, Resources(task=task)) == Status.FAILURE
    error = get("error")
    assert error.code == ErrorCode.LOW_CONFIDENCE and "below 0.25: handle_center 0.20" in error.message
    Blackboard.clear()
    lenient = registry.load("skill", "SolveKpam")(config=type(solve.config)(min_confidence=0.1))
    put(keys.KEYPOINTS, estimate(truth, {"handle_center": 0.2}))
    assert tick(lenient, Resources(task=task)) == Status.SUCCESS
    (noted,) = get(keys.PERCEPTION_LOG)
    assert noted.moment == "first" and noted.skill == "SolveKpam" and noted.confidence["handle_center"] == 0.2
    assert all(np.allclose(noted.keypoints_W[name], p_W) for name, p_W in truth.items())
    put(keys.KPAM_SOLUTION_INDEX, 1)  # another solution acts on the same keypoints: not a new detection
    lenient.tick_once()
    assert len(get(keys.PERCEPTION_LOG)) == 1


def test_plan_grasp_refuses_a_handle_below_its_threshold(mug_cells):
    task = load_task("mug_on_rack")
    resources = Resources(task=task, robot=mug_cells[2].resources.robot, extras={"toolbox": object()})  # refused before planning
    put(keys.KEYPOINTS, estimate(mug_at(make_X(p=[0.5, 0.05, 0.0])), {"handle_center": 0.1}))
    plan = registry.load("skill", "PlanGrasp")()
    assert tick(plan, resources) == Status.FAILURE
    error = get("error")
    assert error.code == ErrorCode.LOW_CONFIDENCE and "below 0.25: handle_center 0.10" in error.message


@pytest.fixture(scope="module")
def mug_cells(tmp_path_factory):
    """Two cells of mug_on_rack with test mugs 2 and 3 dropped as their trials drop them (seeds 2 and 3), on the
    oracle perception stage (these tests assert what the oracle measures)."""
    from types import SimpleNamespace

    from kpam_bt.eval.trial import ground_truth_keypoints, trial_asset, trial_cell
    from kpam_bt.manipulation.toolbox import Toolbox
    from kpam_bt.skills.perception_stage import ORACLE_GROUND_TRUTH, PERCEPTION_STAGE
    from kpam_bt.world.sim_robot import SimRobot

    task = load_task("mug_on_rack")
    cells = {}
    for seed in (2, 3):
        cell = trial_cell(task, trial_asset(task, seed, None, tmp_path_factory.mktemp("mug")), seed)
        robot = SimRobot(cell)
        extras = {ORACLE_GROUND_TRUTH: ground_truth_keypoints(cell), PERCEPTION_STAGE: "oracle", "toolbox": Toolbox(robot)}
        cells[seed] = SimpleNamespace(cell=cell, resources=Resources(task=task, robot=robot, extras=extras))
    yield cells
    for trial in cells.values():
        trial.resources.extras["toolbox"].close()
        trial.cell.close()


def test_perceive_sees_the_mug_from_home_and_the_handle_only_when_it_is_in_view(mug_cells):
    confidences = {}
    for seed, trial in mug_cells.items():
        resources = trial.resources
        Blackboard.clear()
        look = py_trees.composites.Sequence(
            "look", memory=True, children=[registry.load("skill", name)() for name in ("Perceive", "FuseKeypoints")]
        )
        py_trees.trees.setup(look, resources=resources)
        look.tick_once()
        assert look.status == Status.SUCCESS
        view = get(keys.KEYPOINTS_VIEW)
        assert view.source == "oracle" and view.camera == "wrist"
        truth = resources.extras["oracle_ground_truth_keypoints_W"]()
        seen = {name: float(c) for name, c in view.confidence_of().items()}
        assert seen["top_center"] > 0.9 and seen["bottom_center"] > 0.9
        assert np.linalg.norm(view.as_dict()["top_center"] - truth["top_center"]) < 1e-9
        points = get(keys.OBJECT_POINTS)
        assert len(points) > 1000 and np.linalg.norm(points.mean(axis=0)[:2] - truth["bottom_center"][:2]) < 0.05
        confidences[seed] = seen["handle_center"]
    # Mug 2's handle faces the camera; mug 3's is hidden behind its body (as the oracle measures it).
    assert confidences[2] > 0.8 and confidences[3] < 0.3
    check = registry.load("skill", "CheckKeypointConfidence")()
    assert tick(check, mug_cells[3].resources) == Status.FAILURE and get("error").code == ErrorCode.LOW_CONFIDENCE


def test_perceive_fails_typed_when_the_camera_misses_the_object(mug_cells):
    resources, cell = mug_cells[2].resources, mug_cells[2].cell
    q = cell.robot.q()
    try:
        cell.robot.set_q(q + np.array([1.2, 0, 0, 0, 0, 0, 0]))  # turn the arm away from the table centre
        perceive = registry.load("skill", "Perceive")()
        assert tick(perceive, resources) == Status.FAILURE
        assert get("error").code == ErrorCode.NO_OBJECT
    finally:
        cell.robot.set_q(q)


def test_placeable_refuses_a_grasp_whose_arm_stands_in_a_fixture_though_its_place_is_clear(mug_cells):
    from kpam_bt.manipulation.carry import placeable
    from kpam_bt.world.robot import HOME_Q

    toolbox = mug_cells[2].resources.extras["toolbox"]
    R_down = np.diag([1.0, -1.0, -1.0])  # the tool pointing down
    X_WG_in_post = make_X(R_down, [0.5, 0.4, 0.1])  # the hand in the rack's post (at (0.5, 0.4), 0.22 m tall)
    X_WG_clear = make_X(R_down, [0.5, 0.1, 0.1])
    T_aside = make_X(p=[0.0, -0.3, 0.05])  # the place and pre-place: clear of the post for both
    test = placeable(toolbox, np.array(HOME_Q), T_aside, T_aside)
    assert test(X_WG_clear)
    assert not test(X_WG_in_post)
