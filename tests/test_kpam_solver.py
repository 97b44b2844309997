"""The SE(3) SQP solver: analytic cases, infeasibility, equivariance, preferences, the shipped tasks."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest
from scipy.spatial.transform import Rotation

from kpam_bt.kpam.preference import MinimalRotation, ResidualPreference, twist_about
from kpam_bt.kpam.problem import KeypointsError, approach_transform, build_problem
from kpam_bt.kpam.sampling import mug_keypoints_O, random_keypoints_W, shoe_keypoints_O
from kpam_bt.kpam import slsqp
from kpam_bt.kpam.problem import keypoint_matrix
from kpam_bt.kpam.slsqp import reference_problem, solve_slsqp
from kpam_bt.kpam.solver import SolverSettings, _best_guess, _Model, _start, initial_guess, solve_kpam, solve_problem
from kpam_bt.kpam.spec import (
    AxisAlignment,
    AxisOrthogonal,
    AxisParallel,
    HalfSpace,
    KpamSpec,
    PointToPlane,
    PointToPoint,
    RelativePosition,
)
from kpam_bt.task import load_task
from kpam_bt.transforms import inv, make_X, transform_points
from kpam_bt.world.layout import CellLayout, RackLayout, fixture_frames

WORLD = {"world": np.eye(4)}  # the frames of the world-frame specs below

MUG = ("top_center", "bottom_center", "handle_center")


def spec(costs=(), constraints=(), keypoints=MUG) -> KpamSpec:
    return KpamSpec("mug", keypoints, tuple(costs), tuple(constraints))


def mug_W(rng: np.random.Generator | None = None, X_WO: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """A fixed mug (10 cm tall, handle 5.5 cm out) at pose X_WO, or at a random pose."""
    keypoints_O = {"bottom_center": np.zeros(3), "top_center": np.array([0, 0, 0.10]),
                   "handle_center": np.array([0.055, 0, 0.05])}
    if X_WO is None:
        X_WO = make_X(Rotation.random(random_state=rng).as_matrix(), rng.uniform(-0.5, 0.5, 3))
    return {name: transform_points(X_WO, p) for name, p in keypoints_O.items()}


def moved(T: np.ndarray, keypoints: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {name: transform_points(T, p) for name, p in keypoints.items()}


def test_one_point_constraint_gives_a_pure_translation():
    keypoints = mug_W(np.random.default_rng(1))
    target = np.array([0.4, -0.2, 0.3])
    problem = build_problem(spec(constraints=[PointToPoint("constraints[0]", "handle_center", tuple(target))]), WORLD)
    solution = solve_problem(problem, keypoints)
    assert solution.status == "optimal"
    np.testing.assert_allclose(solution.T_action[:3, :3], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(solution.T_action[:3, 3], target - keypoints["handle_center"], atol=1e-12)


def test_axis_alignment_gives_the_known_rotation():
    """From the identity, the SQP finds the axis-aligning rotation; the minimal-rotation preference
    then picks, among all of them, the smallest: about u x t by the angle between u and t. The
    paper's axis cost (1 - <t, R a>)^2 is quartic in the angle at its zero, so the cost reaches
    1e-12 while the angle is still ~1e-4 rad off: the rotation is checked to 1e-3."""
    keypoints = mug_W(np.random.default_rng(2))
    u = keypoints["top_center"] - keypoints["bottom_center"]
    u /= np.linalg.norm(u)
    target_axis = np.array([1.0, 0.0, 0.0])
    problem = build_problem(spec(
        costs=[AxisAlignment("costs[0]", ("bottom_center", "top_center"), tuple(target_axis))],
        constraints=[PointToPoint("constraints[0]", "bottom_center", tuple(keypoints["bottom_center"]))],
    ), WORLD)
    solution = solve_problem(problem, keypoints, initial_T=np.eye(4), preference=MinimalRotation())
    assert solution.status == "optimal" and solution.cost < 1e-12
    axis = np.cross(u, target_axis)
    expected = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.arccos(u @ target_axis)).as_matrix()
    np.testing.assert_allclose(solution.T_action[:3, :3], expected, atol=1e-3)
    np.testing.assert_allclose(transform_points(solution.T_action, keypoints["bottom_center"]),
                               keypoints["bottom_center"], atol=1e-9)


def test_inactive_half_space_changes_nothing_and_an_active_one_holds_with_equality():
    keypoints = mug_W(np.random.default_rng(3))
    costs = [PointToPoint("costs[0]", "bottom_center", (0.5, 0.0, 0.0)),
             PointToPoint("costs[1]", "top_center", (0.5, 0.0, 0.1)),
             PointToPoint("costs[2]", "handle_center", (0.555, 0.0, 0.05))]
    free = solve_problem(build_problem(spec(costs), WORLD), keypoints)
    assert free.cost < 1e-20  # the targets are the mug itself, moved

    far = HalfSpace("constraints[0]", MUG, (0.0, 0.0, -1.0), 1.0)  # z >= -1: inactive
    inactive = solve_problem(build_problem(spec(costs, [far]), WORLD), keypoints)
    np.testing.assert_allclose(inactive.T_action, free.T_action, atol=1e-9)
    assert inactive.cost == pytest.approx(free.cost, abs=1e-15)

    floor = HalfSpace("constraints[0]", MUG, (0.0, 0.0, -1.0), -0.02)  # z >= 0.02 cuts the optimum
    active = solve_problem(build_problem(spec(costs, [floor]), WORLD), keypoints)
    assert active.status == "optimal" and active.cost > 1e-6
    lowest = min(transform_points(active.T_action, p)[2] for p in keypoints.values())
    assert lowest == pytest.approx(0.02, abs=1e-8)
    reference = solve_slsqp(reference_problem(spec(costs, [floor]), keypoints, WORLD), initial_guess(build_problem(
        spec(costs, [floor]), WORLD), keypoints))
    assert active.cost == pytest.approx(reference.cost, abs=1e-9)


@pytest.mark.parametrize("second", [
    PointToPoint("constraints[1]", "handle_center", (0.3, 0.1, 0.2)),
    HalfSpace("constraints[1]", ("handle_center",), (0.0, 0.0, -1.0), -0.35),  # z >= 0.35
])
def test_contradictory_constraints_are_infeasible_naming_both(second):
    first = PointToPoint("constraints[0]", "handle_center", (0.3, 0.1, 0.3))
    problem = build_problem(spec(costs=[PointToPoint("costs[0]", "top_center", (0.3, 0.1, 0.4))],
                                 constraints=[first, second]), WORLD)
    solution = solve_problem(problem, mug_W(np.random.default_rng(4)))
    assert solution.status == "infeasible"
    assert solution.conflicting == (first.describe(), second.describe())
    assert solution.max_violation > 1e-3
    assert "constraints[0] (point_to_point handle_center) conflicts with constraints[1]" in solution.message


def test_equivariance_moving_keypoints_and_fixtures_moves_T_action():
    """Object moved by X_1 and every fixture frame by X_2: T_action' = X_2 T_action X_1^-1."""
    rng = np.random.default_rng(5)
    task = load_task("mug_on_rack")
    frames = fixture_frames()
    keypoints = random_keypoints_W("mug", rng)
    base = solve_kpam(task.kpam, keypoints, frames=frames)
    for _ in range(5):
        X_1 = make_X(Rotation.random(random_state=rng).as_matrix(), rng.uniform(-0.3, 0.3, 3))
        X_2 = make_X(Rotation.random(random_state=rng).as_matrix(), rng.uniform(-0.3, 0.3, 3))
        frames_2 = {name: X_2 @ X for name, X in frames.items()}
        solution = solve_kpam(task.kpam, moved(X_1, keypoints), frames=frames_2)
        assert solution.status == "optimal"
        assert solution.cost == pytest.approx(base.cost, rel=1e-9, abs=1e-14)
        np.testing.assert_allclose(solution.T_action, X_2 @ base.T_action @ inv(X_1), atol=1e-8)


def test_moving_a_fixture_moves_the_target():
    task = load_task("mug_on_rack")
    keypoints = random_keypoints_W("mug", np.random.default_rng(6))
    layout = CellLayout(rack=RackLayout(post_xy=(0.30, 0.50), yaw_rad=-2.0))
    frames = fixture_frames(layout)
    solution = solve_kpam(task.kpam, keypoints, frames=frames)
    peg = task.kpam.constraints[0]  # handle_center on the peg
    expected = transform_points(frames[peg.frame], np.array(peg.target))
    np.testing.assert_allclose(transform_points(solution.T_action, keypoints["handle_center"]), expected, atol=1e-9)


def every_kind_spec() -> KpamSpec:
    return spec(
        costs=[PointToPoint("costs[0]", "bottom_center", (0.5, 0.0, 0.10), weight=2.0),
               PointToPlane("costs[1]", ("top_center", "handle_center"), (0.0, 1.0, 0.0), 0.02),
               AxisAlignment("costs[2]", ("bottom_center", "top_center"), (0.0, 0.6, 0.8), weight=0.5)],
        constraints=[PointToPoint("constraints[0]", "handle_center", (0.52, 0.0, 0.15), tolerance_m=0.03),
                     HalfSpace("constraints[1]", MUG, (0.0, 0.0, -1.0), -0.12),
                     RelativePosition("constraints[2]", "handle_center", "bottom_center", (0.0, 0.0, -1.0), -0.03),
                     AxisAlignment("constraints[3]", ("bottom_center", "top_center"), (0.0, 0.0, 1.0), tolerance=0.2),
                     AxisParallel("constraints[4]", ("bottom_center", "handle_center"), (0.0, 0.0, 1.0), 0.8),
                     AxisOrthogonal("constraints[5]", ("bottom_center", "top_center"), (1.0, 0.0, 0.0), 0.05)],
    )


def test_every_constraint_kind_agrees_with_slsqp():
    """A spec using every term kind, on random mugs: feasible, and the same optimum as SLSQP.

    Several curved constraints active at once (a tolerance ball, axis cones) can slow the SQP to
    tens of iterations, so this test allows 200."""
    full = every_kind_spec()
    problem = build_problem(full, fixture_frames())
    rng = np.random.default_rng(7)
    for _ in range(20):
        keypoints = random_keypoints_W("mug", rng)
        ours = solve_problem(problem, keypoints, settings=SolverSettings(max_iterations=200))
        reference_spec = reference_problem(full, keypoints, fixture_frames())
        reference = solve_slsqp(reference_spec, initial_guess(problem, keypoints))
        assert ours.status == "optimal" and ours.max_violation <= 1e-6
        assert reference_spec.cost(ours.T_action[:3, :3], ours.T_action[:3, 3]) == pytest.approx(ours.cost, abs=1e-12)
        if reference.success and reference.max_violation <= 1e-6:
            assert ours.cost <= reference.cost + 1e-6


@pytest.mark.parametrize("name", ["mug_on_shelf", "mug_on_rack", "shoe_on_rack"])
def test_agrees_with_slsqp_on_200_random_instances(name):
    task = load_task(name)
    problem = build_problem(task.kpam, fixture_frames())
    rng = np.random.default_rng(8)
    for _ in range(200):
        keypoints = random_keypoints_W(task.category, rng)
        ours = solve_problem(problem, keypoints)
        reference_spec = reference_problem(task.kpam, keypoints, fixture_frames())
        reference = solve_slsqp(reference_spec, initial_guess(problem, keypoints))
        assert ours.status == "optimal" and ours.max_violation <= 1e-6
        ours_cost = reference_spec.cost(ours.T_action[:3, :3], ours.T_action[:3, 3])
        assert ours_cost == pytest.approx(ours.cost, abs=1e-12)  # our reported cost is the spec's cost
        if reference.success and reference.max_violation <= 1e-6:
            assert abs(ours_cost - reference.cost) <= 1e-6


def test_mug_on_rack_hangs_the_mug_as_it_would_hang():
    task = load_task("mug_on_rack")
    problem = build_problem(task.kpam, fixture_frames())
    X_WP = fixture_frames()["rack/peg_base"]
    peg_W = X_WP[:3, 0]
    rng = np.random.default_rng(9)
    for _ in range(20):
        keypoints_O = mug_keypoints_O(rng)
        X_WO = make_X(Rotation.from_euler("z", rng.uniform(-np.pi, np.pi)).as_matrix(), [0.5, 0.0, 0.0])
        keypoints = moved(X_WO, keypoints_O)
        solution = solve_problem(problem, keypoints)
        placed = moved(solution.T_action, keypoints)
        np.testing.assert_allclose(placed["handle_center"], transform_points(X_WP, task.kpam.constraints[0].target), atol=1e-9)
        axis = placed["top_center"] - placed["bottom_center"]
        axis /= np.linalg.norm(axis)
        assert abs(axis[2]) < 0.35  # roughly horizontal
        assert abs(axis @ peg_W) < 0.2  # across the peg
        body_middle = (placed["top_center"] + placed["bottom_center"]) / 2
        assert body_middle[2] < placed["handle_center"][2] - 0.02  # the body hangs below the handle
        T_approach = approach_transform(problem, solution.T_action)
        handle_approach = transform_points(T_approach, keypoints["handle_center"])
        np.testing.assert_allclose(handle_approach - placed["handle_center"], 0.10 * peg_W, atol=1e-12)


def test_shoe_on_rack_puts_the_shoe_upright_on_the_surface():
    task = load_task("shoe_on_rack")
    problem = build_problem(task.kpam, fixture_frames())
    surface_z = fixture_frames()["shoe_rack/surface"][2, 3]
    rng = np.random.default_rng(10)
    for _ in range(20):
        keypoints_O = shoe_keypoints_O(rng)
        X_WO = make_X(Rotation.random(random_state=rng).as_matrix(), [0.5, 0.1, 0.1])
        placed = moved(solve_problem(problem, moved(X_WO, keypoints_O)).T_action, moved(X_WO, keypoints_O))
        assert min(p[2] for p in placed.values()) >= surface_z + 0.002 - 1e-9
        for name in ("ball_bottom", "heel_bottom"):
            assert placed[name][2] == pytest.approx(surface_z + 0.003, abs=0.002)
        assert placed["heel_top"][2] - placed["heel_bottom"][2] > 0.9 * keypoints_O["heel_top"][2]  # upright


def test_mug_on_shelf_yaw_follows_a_preference_without_changing_the_spec():
    task = load_task("mug_on_shelf")
    problem = build_problem(task.kpam, fixture_frames())
    keypoints = random_keypoints_W("mug", np.random.default_rng(11))
    keypoints["handle_center"] = keypoints["bottom_center"] + np.array([0.05, 0.02, 0.03])
    plain = solve_problem(problem, keypoints)
    handle_offset = keypoints["handle_center"] - keypoints["bottom_center"]

    def handle_towards_minus_y(T: np.ndarray) -> np.ndarray:
        direction = T[:3, :3] @ handle_offset
        return direction[:2] / np.linalg.norm(direction[:2]) - np.array([0.0, -1.0])

    preferred = solve_problem(problem, keypoints, preference=ResidualPreference(handle_towards_minus_y))
    assert preferred.status == "optimal"
    assert preferred.cost == pytest.approx(plain.cost, abs=1e-12) and preferred.max_violation < 1e-9
    direction = preferred.T_action[:3, :3] @ handle_offset
    np.testing.assert_allclose(direction[:2] / np.linalg.norm(direction[:2]), [0.0, -1.0], atol=1e-4)
    np.testing.assert_allclose(transform_points(preferred.T_action, keypoints["bottom_center"]),
                               transform_points(plain.T_action, keypoints["bottom_center"]), atol=1e-9)

    minimal = solve_problem(problem, keypoints, preference=MinimalRotation())
    angle = lambda T: np.linalg.norm(Rotation.from_matrix(T[:3, :3]).as_rotvec())  # noqa: E731
    assert minimal.cost == pytest.approx(plain.cost, abs=1e-12)
    assert angle(minimal.T_action) <= angle(plain.T_action) + 1e-9
    assert angle(minimal.T_action) <= angle(preferred.T_action) + 1e-9


def test_a_preference_cannot_move_what_the_spec_fixes():
    task = load_task("mug_on_rack")
    problem = build_problem(task.kpam, fixture_frames())
    keypoints = random_keypoints_W("mug", np.random.default_rng(12))
    plain = solve_problem(problem, keypoints)
    preferred = solve_problem(problem, keypoints, preference=MinimalRotation(weight=1.0))
    np.testing.assert_allclose(preferred.T_action, plain.T_action, atol=1e-9)


def test_bad_keypoints_are_user_errors():
    problem = build_problem(load_task("mug_on_rack").kpam, fixture_frames())
    keypoints = mug_W(np.random.default_rng(13))
    with pytest.raises(KeypointsError, match="keypoints: missing handle_center"):
        solve_problem(problem, {k: v for k, v in keypoints.items() if k != "handle_center"})
    with pytest.raises(KeypointsError, match=r"keypoints.top_center: \[1, 2\] is not a finite"):
        solve_problem(problem, {**keypoints, "top_center": [1, 2]})
    shelf = build_problem(load_task("mug_on_shelf").kpam, fixture_frames())
    with pytest.raises(KeypointsError, match="joins two keypoints at the same position"):
        solve_problem(shelf, {**keypoints, "top_center": keypoints["bottom_center"]})


def test_solution_reports_each_term():
    task = load_task("shoe_on_rack")
    solution = solve_kpam(task.kpam, random_keypoints_W("shoe", np.random.default_rng(14)), frames=fixture_frames())
    assert set(solution.residuals) == {t.where for t in task.kpam.terms}
    assert sum(solution.residuals[c.where] for c in task.kpam.costs) == pytest.approx(solution.cost, rel=1e-12)
    assert solution.residuals["constraints[0]"] == solution.max_violation
    assert 0 < solution.solve_time_s < 1.0 and solution.status == "optimal"
    with pytest.raises(AttributeError):
        solution.status = "optimal"  # frozen
    assert replace(solution, status="x").status == "x"


SPECS = {"mug_on_rack": lambda: load_task("mug_on_rack").kpam, "mug_on_shelf": lambda: load_task("mug_on_shelf").kpam,
         "shoe_on_rack": lambda: load_task("shoe_on_rack").kpam, "every_kind": every_kind_spec}


def central_differences(f, x: np.ndarray, step: float) -> np.ndarray:
    """d f / d x (rows: f's entries) by central differences."""
    columns = []
    for i in range(len(x)):
        dx = np.zeros(len(x))
        dx[i] = step
        columns.append((np.atleast_1d(f(x + dx)) - np.atleast_1d(f(x - dx))) / (2.0 * step))
    return np.stack(columns, axis=-1)


@pytest.mark.parametrize("name", SPECS)
def test_slsqp_analytic_gradients_match_differences(name):
    """The stronger benchmark baseline gets true gradients of its own formulas, at a point away from the start."""
    task_spec = SPECS[name]()
    rng = np.random.default_rng(15)
    keypoints = random_keypoints_W(task_spec.category, rng)
    reference = reference_problem(task_spec, keypoints, fixture_frames())
    T0 = initial_guess(build_problem(task_spec, fixture_frames()), keypoints)

    def pose(x):
        return slsqp._rotation(x[3:]) @ T0[:3, :3], T0[:3, 3] + x[:3]

    def at(x):
        return slsqp._Pose(*pose(x), slsqp._left_jacobian(x[3:]))

    x = rng.normal(0.0, 0.3, 6)
    np.testing.assert_allclose(reference.cost_gradient(at(x)),
                               central_differences(lambda x: reference.cost(*pose(x)), x, 1e-6)[0], atol=1e-7)
    for functions, jacobians in ((reference.equalities, reference.equality_jacobians),
                                 (reference.inequalities, reference.inequality_jacobians)):
        for f, J in zip(functions, jacobians):
            np.testing.assert_allclose(J(at(x)), central_differences(lambda x: f(*pose(x)), x, 1e-6), atol=1e-7)
    analytic = solve_slsqp(reference, T0, analytic=True)
    ours = solve_problem(build_problem(task_spec, fixture_frames()), keypoints, settings=SolverSettings(max_iterations=200))
    if analytic.success and analytic.max_violation <= 1e-6:
        assert ours.cost <= analytic.cost + 1e-6


@pytest.mark.parametrize("name", SPECS)
def test_newton_curvature_matches_differences(name):
    """The rows' second-order terms the SQP adds to Gauss-Newton: sum_k w_k d^2 f_k / d zeta^2."""
    problem = build_problem(SPECS[name](), fixture_frames())
    rng = np.random.default_rng(16)
    model = _Model(problem, keypoint_matrix(problem, random_keypoints_W(problem.spec.category, rng)))
    e = model.evaluate(_best_guess(problem, model))
    weights = rng.normal(size=len(problem.delta))

    def phi(zeta):  # sum_k w_k f_k along the twist; the values of cost rows carry sqrt(weight)
        return model.evaluate(model.twist(zeta, e)).E[:, 6] @ weights

    step, basis = 1e-4, np.eye(6) * 1e-4
    hessian = np.array([[(phi(basis[i] + basis[j]) - phi(basis[i] - basis[j]) - phi(basis[j] - basis[i])
                          + phi(-basis[i] - basis[j])) / (4.0 * step**2) for j in range(6)] for i in range(6)])
    np.testing.assert_allclose(model.curvature(e, weights), hessian, atol=1e-5 * np.abs(hessian).max())


def test_results_depend_on_the_input_only():
    """The problem's QP object is reused across solves (updated, without a preconditioner that
    could carry state over): a solve repeated after others gives the same bits."""
    problem = build_problem(load_task("shoe_on_rack").kpam, fixture_frames())
    rng = np.random.default_rng(17)
    keypoints = [random_keypoints_W("shoe", rng) for _ in range(4)]
    first = solve_problem(problem, keypoints[0])
    for other in keypoints[1:]:
        solve_problem(problem, other)
    again = solve_problem(problem, keypoints[0])
    fresh = solve_problem(build_problem(load_task("shoe_on_rack").kpam, fixture_frames()), keypoints[0])
    assert first.iterations >= 1
    np.testing.assert_array_equal(again.T_action, first.T_action)
    np.testing.assert_array_equal(fresh.T_action, first.T_action)


def test_the_mug_on_rack_fit_is_its_optimum():
    """Point costs about one held point: the rigid fit holding the handle on the peg is the optimum
    (orthogonal Procrustes), returned without the SQP; the SQP started there certifies it without a
    QP, and SLSQP from elsewhere agrees."""
    task = load_task("mug_on_rack")
    problem = build_problem(task.kpam, fixture_frames())
    rng = np.random.default_rng(18)
    for _ in range(10):
        keypoints = random_keypoints_W("mug", rng)
        ours = solve_problem(problem, keypoints)
        assert ours.status == "optimal" and ours.iterations == 0
        checked = solve_problem(problem, keypoints, initial_T=ours.T_action)
        assert checked.status == "optimal" and checked.iterations == 0
        np.testing.assert_array_equal(checked.T_action, ours.T_action)
        reference = solve_slsqp(reference_problem(task.kpam, keypoints, fixture_frames()), np.eye(4), analytic=True)
        if reference.success and reference.max_violation <= 1e-6:
            assert ours.cost <= reference.cost + 1e-9


def test_the_newton_start_lowers_the_merit():
    """The start's Newton steps on the cost keep only what lowers cost + violation; on the shoe (point
    targets fitted, point-to-plane costs left to the roll) they mostly leave the best candidate for a
    lower merit."""
    problem = build_problem(load_task("shoe_on_rack").kpam, fixture_frames())
    rng = np.random.default_rng(19)
    lowered = 0
    for _ in range(20):
        model = _Model(problem, keypoint_matrix(problem, random_keypoints_W("shoe", rng)))
        candidate = model.evaluate(_best_guess(problem, model))
        start = _start(problem, model, SolverSettings())
        assert start.cost + start.violation <= candidate.cost + candidate.violation
        lowered += start.cost + start.violation < candidate.cost + candidate.violation
    assert lowered >= 10


@pytest.mark.parametrize("scale", [0.0, 1e-9, 1e-5, 1e-4, 1e-2, 1.0, 3.0])
def test_twist_about_is_pinocchios_exp6_about_the_centre(scale):
    """The closed-form exp6 (Taylor series for tiny rotations) matches Pinocchio's to rounding."""
    rng = np.random.default_rng(20)
    for _ in range(20):
        xi, center = scale * rng.normal(size=6), rng.normal(size=3)
        expected = pin.exp6(xi).homogeneous
        expected[:3, 3] += center - expected[:3, :3] @ center
        np.testing.assert_allclose(twist_about(xi, center), expected, rtol=0.0, atol=1e-14)
