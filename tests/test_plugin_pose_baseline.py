"""The pose-baseline plugin (plugins/kpam_bt_pose_baseline): its registration, its fit, its action, its trees.

The paper's comparison (Sec. 5, "Keypoint Target vs Pose Target"): on the reference mug itself
the pose target is exact; on a small mug the reference's pose puts the handle off the peg by
more than the hole's clearance around it, while kPAM's solution puts it on.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from py_trees.blackboard import Blackboard
from py_trees.common import Status
from py_trees.ports import PortInformation
from scipy.spatial.transform import Rotation

from kpam_bt import registry
from kpam_bt.kpam.problem import build_problem
from kpam_bt.kpam.solver import KpamSolution, solve_problem
from kpam_bt.kpam.spec import PointToPoint
from kpam_bt.perception.keypoints import KeypointEstimate
from kpam_bt.skills.base import Resources, Skill
from kpam_bt.skills.codes import ErrorCode
from kpam_bt.task import load_task
from kpam_bt.transforms import make_X, transform_points
from kpam_bt.world.layout import DEFAULT_LAYOUT, fixture_frames
from kpam_bt.world.objects.asset import load_asset
from kpam_bt_pose_baseline.fit import DegenerateFitError, fit_pose
from kpam_bt_pose_baseline.reference import reference_instance
from kpam_bt_pose_baseline.skill import PoseBaselineAction, PoseBaselineActionScaled
from kpam_bt_pose_baseline.solution import PoseBaselineSolution, evaluate_action
from kpam_bt_pose_baseline.trees import SkillSwapTree

DISTRIBUTION = "kpam-bt-pose-baseline"
SKILLS = ("PoseBaselineAction", "PoseBaselineActionScaled")
TREES = tuple(f"{task}_pose{suffix}" for task in ("mug_on_rack", "mug_on_shelf", "shoe_on_rack") for suffix in ("", "_scaled"))
PEG_TARGET_P = np.array(  # mug_on_rack.yaml: handle_center's target in rack/peg_base
    next(t.target for t in load_task("mug_on_rack").kpam.terms if isinstance(t, PointToPoint) and t.keypoint == "handle_center"),
    dtype=float,
)


@pytest.fixture(autouse=True)
def clean_blackboard():
    Blackboard.clear()
    yield
    Blackboard.clear()


@pytest.fixture(scope="module")
def rack_task():
    return load_task("mug_on_rack")


@pytest.fixture(scope="module")
def mugs(tmp_path_factory) -> dict[tuple[str, int], dict[str, np.ndarray]]:
    """Ground-truth keypoints (frame O) of the mugs the tests use, generated through the category's entry point."""
    folder = tmp_path_factory.mktemp("mugs")
    category = registry.load("category", "mug")
    return {key: load_asset(category.generate(*key, Path(folder))).keypoints_O for key in [("train", 0), ("test", 4), ("test", 9)]}


def _world_keypoints(keypoints_O: dict[str, np.ndarray], seed: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The mug at a random pose on the table (a random yaw, some tilt): X_WO and its keypoints in W."""
    rng = np.random.default_rng(seed)
    R = Rotation.from_euler("zyx", [rng.uniform(-np.pi, np.pi), rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3)])
    X_WO = make_X(R.as_matrix(), [rng.uniform(0.4, 0.6), rng.uniform(-0.2, 0.0), rng.uniform(0.0, 0.05)])
    return X_WO, {name: transform_points(X_WO, p_O) for name, p_O in keypoints_O.items()}


def _estimate(keypoints_W: dict[str, np.ndarray], confidence: dict[str, float] | None = None) -> KeypointEstimate:
    names = tuple(keypoints_W)
    c = [1.0 if confidence is None else confidence.get(name, 1.0) for name in names]
    return KeypointEstimate(names, np.array([keypoints_W[n] for n in names]), np.array(c), source="test", camera="test")


def _run_skill(skill_class: type[Skill], task, estimate: KeypointEstimate, index: int = 0):
    """Tick one skill instance on `estimate`: its status and what it wrote (the solution, or the error)."""
    skill = skill_class()
    skill.setup(resources=Resources(task=task))
    Blackboard.set("/keypoints", estimate)
    Blackboard.set("/kpam_solution_index", index)
    skill.tick_once()
    written = Blackboard.get("/kpam_solution") if skill.status == Status.SUCCESS else Blackboard.get("/error")
    return skill.status, written


def _handle_off_peg_m(T_action: np.ndarray, keypoints_W: dict[str, np.ndarray]) -> float:
    peg_W = transform_points(fixture_frames()["rack/peg_base"], PEG_TARGET_P)
    return float(np.linalg.norm(transform_points(T_action, keypoints_W["handle_center"]) - peg_W))


def test_the_entry_points_load_and_name_the_plugin_distribution():
    for name in SKILLS:
        registration = registry.registrations("skill")[name]
        assert registration.distribution == DISTRIBUTION
        assert registration.load() is {"PoseBaselineAction": PoseBaselineAction, "PoseBaselineActionScaled": PoseBaselineActionScaled}[name]
    for name in TREES:
        registration = registry.registrations("tree")[name]
        builder = registration.load()
        assert registration.distribution == DISTRIBUTION
        assert isinstance(builder, SkillSwapTree) and builder.name == name
        assert dict(builder.swaps) == {"SolveKpam": "PoseBaselineActionScaled" if name.endswith("_scaled") else "PoseBaselineAction"}
        assert builder.default_task == name.split("_pose")[0]


def test_the_skill_has_solve_kpams_ports():
    solve_kpam = registry.load("skill", "SolveKpam")
    for cls in (PoseBaselineAction, PoseBaselineActionScaled):
        assert {n: p.data_type for n, p in cls.input_ports().items()} == {n: p.data_type for n, p in solve_kpam.input_ports().items()}
        assert cls.input_ports()["kpam_solution_index"].default_value == 0
        assert set(cls.output_ports()) == set(solve_kpam.output_ports())
    assert PoseBaselineActionScaled().config.with_scale and not PoseBaselineAction().config.with_scale


def test_the_fit_recovers_a_similarity_and_refuses_collinear_points():
    rng = np.random.default_rng(3)
    p_O = rng.normal(scale=0.05, size=(5, 3))
    R = Rotation.random(random_state=4).as_matrix()
    t, s = np.array([0.3, -0.2, 0.1]), 0.7
    q_W = s * p_O @ R.T + t
    similarity = fit_pose(p_O, q_W, rng.uniform(0.5, 1.0, 5), with_scale=True)
    assert similarity.scale == pytest.approx(s, abs=1e-12)
    np.testing.assert_allclose(similarity.X_WO, make_X(R, t), atol=1e-12)
    assert similarity.rms_m < 1e-12
    rigid = fit_pose(p_O, q_W)
    assert rigid.scale == 1.0 and rigid.rms_m > 0.005  # a rigid template cannot match a 30 % smaller object
    np.testing.assert_allclose(rigid.X_WO[:3, :3], R, atol=1e-9)  # ... but its rotation is still right
    with pytest.raises(DegenerateFitError):
        fit_pose(np.outer([0.0, 1.0, 2.0], [0.0, 0.0, 0.05]), q_W[:3])


def test_the_solver_evaluates_an_action_without_moving_it(rack_task, mugs):
    problem = build_problem(rack_task.kpam, fixture_frames())
    _, keypoints_W = _world_keypoints(mugs[("test", 4)], seed=1)
    T = make_X(Rotation.from_rotvec([0.2, -0.1, 0.4]).as_matrix(), [0.1, 0.3, 0.2])
    evaluation = evaluate_action(problem, keypoints_W, T)
    assert np.array_equal(evaluation.T_action, T) and evaluation.iterations == 0
    optimum = solve_problem(problem, keypoints_W)
    assert evaluation.cost + evaluation.max_violation > optimum.cost + optimum.max_violation + 1e-3


@pytest.mark.parametrize("skill_class", [PoseBaselineAction, PoseBaselineActionScaled])
def test_on_the_reference_instance_the_action_reaches_the_reference_target_exactly(skill_class, rack_task, mugs):
    reference = reference_instance(rack_task, fixture_frames())
    assert reference.name == "mug_train_0000" and reference.goal_violation < 1e-9
    X_WO, keypoints_W = _world_keypoints(mugs[("train", 0)], seed=2)
    status, solution = _run_skill(skill_class, rack_task, _estimate(keypoints_W))
    assert status == Status.SUCCESS
    assert isinstance(solution, PoseBaselineSolution) and isinstance(solution, KpamSolution)
    np.testing.assert_allclose(solution.T_action @ X_WO, reference.X_WO_goal, atol=1e-9)
    assert solution.scale == pytest.approx(1.0, abs=1e-9) and solution.fit_rms_m < 1e-9
    assert _handle_off_peg_m(solution.T_action, keypoints_W) < 1e-9
    assert solution.status == "optimal" and solution.iterations == 0 and solution.max_violation < 1e-9
    assert set(solution.residuals) == {"costs[0]", "costs[1]", "constraints[0]"}


@pytest.mark.parametrize("mug", [("test", 4), ("test", 9)], ids=["mug_test_0004", "mug_test_0009"])
def test_on_a_small_mug_the_pose_target_misses_the_peg_and_kpam_does_not(mug, rack_task, mugs):
    """The paper's Fig. (a)-(c): the reference's pose hangs a small mug's handle off the peg."""
    from kpam_bt.world.objects.mug import sample_params

    params = sample_params(*mug)
    assert params.small
    clearance_m = params.hole_min_m / 2 - DEFAULT_LAYOUT.rack.peg_radius_m  # the most the handle may be off the peg
    _, keypoints_W = _world_keypoints(mugs[mug], seed=mug[1])
    kpam = solve_problem(build_problem(rack_task.kpam, fixture_frames()), keypoints_W)
    assert kpam.status == "optimal" and _handle_off_peg_m(kpam.T_action, keypoints_W) < 1e-6
    for skill_class in (PoseBaselineAction, PoseBaselineActionScaled):
        status, solution = _run_skill(skill_class, rack_task, _estimate(keypoints_W))
        off_m = _handle_off_peg_m(solution.T_action, keypoints_W)
        print(f"{mug}: {skill_class.__name__} handle {1000 * off_m:.1f} mm off the peg (clearance {1000 * clearance_m:.1f} mm), "
              f"scale {solution.scale:.3f}, fit rms {1000 * solution.fit_rms_m:.1f} mm; kPAM on the peg")
        assert status == Status.SUCCESS
        assert off_m > 3 * clearance_m
        assert solution.residuals["constraints[0]"] > clearance_m  # the spec, evaluated at the action, says so too
        assert (solution.scale < 0.9) if skill_class is PoseBaselineActionScaled else solution.scale == 1.0


def _scaled_reference(task, scale: float, seed: int) -> dict[str, np.ndarray]:
    """The world keypoints of a copy of the reference instance scaled by `scale` about its frame O (the paper's scaled mug)."""
    reference = reference_instance(task, fixture_frames())
    return _world_keypoints({name: scale * p_O for name, p_O in reference.keypoints_O.items()}, seed)[1]


def test_a_scaled_copy_of_the_reference_is_fitted_exactly_and_its_handle_still_misses_the_peg(rack_task):
    """The paper's Fig. (c): the pose matches the target pose exactly, yet the handle misses the rack."""
    reference = reference_instance(rack_task, fixture_frames())
    keypoints_W = _scaled_reference(rack_task, 0.7, seed=7)
    status, solution = _run_skill(PoseBaselineActionScaled, rack_task, _estimate(keypoints_W))
    assert status == Status.SUCCESS and solution.fit_rms_m < 1e-9 and solution.scale == pytest.approx(0.7, abs=1e-9)
    expected_m = 0.3 * np.linalg.norm(reference.keypoints_O["handle_center"])  # X_WO_goal (0.7 h) is (1 - 0.7)|h| from X_WO_goal h
    assert _handle_off_peg_m(solution.T_action, keypoints_W) == pytest.approx(expected_m, abs=1e-9)


def test_on_the_shelf_a_larger_copy_sinks_in_with_the_rigid_fit_and_stands_on_it_with_the_scaled_fit():
    """The paper's Fig. (d)-(f): the reference's pose puts a larger mug into the shelf (its bottom below the surface)."""
    task = load_task("mug_on_shelf")
    X_WS = fixture_frames()["shelf/surface"]
    keypoints_W = _scaled_reference(task, 1.3, seed=8)
    bottom_S = {}
    for skill_class in (PoseBaselineAction, PoseBaselineActionScaled):
        status, solution = _run_skill(skill_class, task, _estimate(keypoints_W))
        assert status == Status.SUCCESS
        bottom_S[skill_class] = transform_points(np.linalg.inv(X_WS), transform_points(solution.T_action, keypoints_W["bottom_center"]))
    assert bottom_S[PoseBaselineAction][2] < -0.005  # 5 mm and more into the shelf
    np.testing.assert_allclose(bottom_S[PoseBaselineActionScaled], [0.0, 0.0, 0.003], atol=1e-9)  # the spec's target


def test_it_fails_typed_on_unseen_or_too_few_keypoints_and_on_a_second_solution(rack_task, mugs):
    _, keypoints_W = _world_keypoints(mugs[("train", 0)], seed=6)
    status, error = _run_skill(PoseBaselineAction, rack_task, _estimate(keypoints_W), index=1)
    assert status == Status.FAILURE and error.code == ErrorCode.EXHAUSTED
    status, error = _run_skill(PoseBaselineAction, rack_task, _estimate(keypoints_W, {"handle_center": 0.0}))
    assert status == Status.FAILURE and error.code == ErrorCode.LOW_CONFIDENCE and "handle_center" in error.message
    status, error = _run_skill(PoseBaselineAction, rack_task, _estimate(keypoints_W, {"handle_center": 0.3}))
    assert status == Status.FAILURE and error.code == ErrorCode.LOW_CONFIDENCE and "three or more" in error.message


def test_the_comparison_places_test_mugs_by_each_method():
    from kpam_bt_pose_baseline.compare import METHODS, compare

    placements = compare("mug_on_rack", count=1)
    assert [p.method for p in placements] == list(METHODS) and placements[0].instance == "mug_test_0000"
    handle = {p.method: p.off_target_m["constraints[0] handle_center"] for p in placements}
    assert handle["kpam"] < 1e-6 and handle["pose"] > 0.005 and handle["pose_scaled"] > 0.005


def _typed_mocks() -> dict[str, type[Skill]]:
    """The scripted mocks of test_trees_mocks, with the real types on the ports the baseline shares with them."""
    from test_trees_mocks import MOCK_SKILLS, Keypoints, Solution

    real = {Keypoints: KeypointEstimate, Solution: object}

    def typed(ports: dict) -> dict:
        return {name: PortInformation(real.get(info.data_type, info.data_type), description=info.description,
                                      required=info.required, default_value=info.default_value) for name, info in ports.items()}

    return {name: type(name, (cls,), {"__doc__": cls.__doc__, "INPUT_PORTS": typed(cls.INPUT_PORTS),
                                      "OUTPUT_PORTS": typed(cls.OUTPUT_PORTS)}) for name, cls in MOCK_SKILLS.items()}


def _same_tree_but_the_baseline(pose, kpam, baseline: type[Skill] = PoseBaselineAction) -> int:
    """Assert `pose` has `kpam`'s nodes, names and classes, but `baseline` for SolveKpam; how many were swapped."""
    pose_nodes = [n for n in pose.iterate() if n is not pose]
    kpam_nodes = [n for n in kpam.iterate() if n is not kpam]
    assert [n.name for n in pose_nodes] == [n.name for n in kpam_nodes]
    swapped = 0
    for mine, theirs in zip(pose_nodes, kpam_nodes):
        if type(theirs).__name__ == "SolveKpam":
            assert type(mine) is baseline
            swapped += 1
        else:
            assert type(mine) is type(theirs)
    return swapped


def test_the_pose_tree_is_the_tasks_tree_with_the_baseline_in_solve_kpams_place(rack_task):
    """With mock skills for the rest (the mocks' ports carrying the real types), the tree builds and wires.

    It is the task's tree without re-perception (RePerceive would re-solve kPAM in the hand)."""
    mocks = _typed_mocks()
    pose = registry.load("tree", "mug_on_rack_pose")(rack_task, skills=mocks)
    assert pose.name == "mug_on_rack_pose"
    kpam = registry.load("tree", "mug_on_rack_no_reperceive")(rack_task, skills=mocks)
    assert _same_tree_but_the_baseline(pose, kpam) == 2
    single_view = registry.load("tree", "mug_on_rack_pose")(rack_task, skills=mocks, single_view=True)
    assert not any(type(n).__name__ == "FuseKeypoints" for n in single_view.iterate())  # the builder's options apply
    mocked = registry.load("tree", "mug_on_rack_pose")(rack_task, skills={**mocks, "PoseBaselineAction": mocks["SolveKpam"]})
    assert not any(isinstance(n, PoseBaselineAction) for n in mocked.iterate())  # a caller can mock the replacement too


def test_every_pose_tree_builds_from_the_installed_skills():
    for name in TREES:
        builder = registry.load("tree", name)
        task = load_task(builder.default_task)
        baseline = PoseBaselineActionScaled if name.endswith("_scaled") else PoseBaselineAction
        kpam = registry.load("tree", f"{builder.default_task}_no_reperceive")(task)
        assert _same_tree_but_the_baseline(builder(task), kpam, baseline) == 2
