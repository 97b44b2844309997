"""The grasp planner on synthetic point clouds: points sampled on analytic surfaces (no mesh).

An upright hollow mug (outer and inner wall, rim, bottom, a torus handle), lying mugs and a
shoe-like shape with a U-shaped heel counter, at random poses, seen from one or two cameras
(back-face culling) with 2 mm depth noise.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kpam_bt.errors import UserInputError
from kpam_bt.motion.grasp import Grasp, GraspPlannerConfig, plan_grasps
from kpam_bt.motion.grasp_hand import HandGeometry, body_boxes, box_corners
from kpam_bt.transforms import make_X, rot_z, transform_points

NOISE_M = 0.002
MAX_OPENING_M = HandGeometry().max_opening_m

@dataclass(frozen=True)
class MugShape:
    radius_m: float = 0.04  # outer
    wall_m: float = 0.005
    height_m: float = 0.10
    bottom_m: float = 0.008
    handle_major_m: float = 0.025  # torus radius of the handle loop
    handle_minor_m: float = 0.006  # tube radius


Surface = tuple[np.ndarray, np.ndarray]  # points, normals


def _cylinder(rng, n, radius, z0, z1, outward) -> Surface:
    phi = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(z0, z1, n)
    radial = np.column_stack([np.cos(phi), np.sin(phi), np.zeros(n)])
    return np.column_stack([radius * radial[:, :2], z]), radial * (1.0 if outward else -1.0)


def _annulus(rng, n, r0, r1, z, up) -> Surface:
    phi = rng.uniform(0, 2 * np.pi, n)
    r = np.sqrt(rng.uniform(r0**2, r1**2, n))
    normals = np.tile([0.0, 0.0, 1.0 if up else -1.0], (n, 1))
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), np.full(n, z)]), normals


def _combine(rng, count: int, parts: list[tuple[float, Callable]]) -> Surface:
    """`count` points over surfaces given as (area, sampler(n)), area-weighted."""
    areas = np.array([area for area, _ in parts])
    counts = rng.multinomial(count, areas / areas.sum())
    sampled = [sample(n) for n, (_, sample) in zip(counts, parts)]
    return np.concatenate([p for p, _ in sampled]), np.concatenate([n for _, n in sampled])


def mug_surface(rng: np.random.Generator, shape: MugShape = MugShape(), count: int = 6000):
    """A hollow mug: outer and inner walls, rim, outer and inner bottom, a torus handle on +x."""
    R, t, H, b = shape.radius_m, shape.wall_m, shape.height_m, shape.bottom_m
    a, s = shape.handle_major_m, shape.handle_minor_m
    centre = np.array([R + a - 2 * s, 0.0, H / 2])

    def handle(n):
        u, v = rng.uniform(0, 2 * np.pi, n), rng.uniform(0, 2 * np.pi, n)
        ring = np.column_stack([np.cos(u), np.zeros(n), np.sin(u)])
        tube = np.cos(v)[:, None] * ring + np.sin(v)[:, None] * np.array([0.0, 1.0, 0.0])
        points = centre + a * ring + s * tube
        keep = np.hypot(points[:, 0], points[:, 1]) > R
        return points[keep], tube[keep]

    points, normals = _combine(
        rng,
        count,
        [
            (2 * np.pi * R * H, lambda n: _cylinder(rng, n, R, 0.0, H, True)),
            (2 * np.pi * (R - t) * (H - b), lambda n: _cylinder(rng, n, R - t, b, H, False)),
            (np.pi * (R**2 - (R - t) ** 2), lambda n: _annulus(rng, n, R - t, R, H, True)),
            (np.pi * R**2, lambda n: _annulus(rng, n, 0.0, R, 0.0, False)),
            (np.pi * (R - t) ** 2, lambda n: _annulus(rng, n, 0.0, R - t, b, True)),
            (4 * np.pi**2 * a * s * 0.8, handle),
        ],
    )
    keypoints = {
        "bottom_center": np.zeros(3),
        "top_center": np.array([0.0, 0.0, H]),
        "handle_center": centre,
    }
    return points, normals, keypoints


@dataclass(frozen=True)
class ShoeShape:
    length_m: float = 0.26
    width_m: float = 0.09
    sole_m: float = 0.025
    counter_height_m: float = 0.08  # top of the heel counter above the sole bottom
    wall_m: float = 0.004


def shoe_surface(rng: np.random.Generator, shape: ShoeShape = ShoeShape(), count: int = 6000):
    """A sole slab, a U-shaped heel counter (outer and inner wall, open top) and low side walls.

    Frame O as the shoe generator's: +x to the toe, z up, origin at heel_bottom.
    """
    L, W, s, h, t = shape.length_m, shape.width_m, shape.sole_m, shape.counter_height_m, shape.wall_m
    rc = W / 2

    def counter(n, radius, outward):
        phi = rng.uniform(np.pi / 2, 3 * np.pi / 2, n)
        z = rng.uniform(s, h, n)
        radial = np.column_stack([np.cos(phi), np.sin(phi), np.zeros(n)])
        points = np.column_stack([rc + radius * radial[:, 0], radius * radial[:, 1], z])
        return points, radial * (1.0 if outward else -1.0)

    def side_walls(n, offset, outward):
        x = rng.uniform(rc, 0.7 * L, n)
        sign = rng.choice([-1.0, 1.0], n)
        z = s + rng.uniform(0, 1, n) * (h - s) * (1 - 0.6 * (x - rc) / (0.7 * L - rc))
        normals = np.column_stack([np.zeros(n), sign * (1.0 if outward else -1.0), np.zeros(n)])
        return np.column_stack([x, sign * offset, z]), normals

    def slab_face(n, z, up):
        x, y = rng.uniform(0, L, n), rng.uniform(-rc, rc, n)
        return np.column_stack([x, y, np.full(n, z)]), np.tile([0.0, 0.0, 1.0 if up else -1.0], (n, 1))

    def slab_sides(n):
        x, sign, z = rng.uniform(0, L, n), rng.choice([-1.0, 1.0], n), rng.uniform(0, s, n)
        return np.column_stack([x, sign * rc, z]), np.column_stack([np.zeros(n), sign, np.zeros(n)])

    counter_area = np.pi * rc * (h - s)
    points, normals = _combine(
        rng,
        count,
        [
            (counter_area, lambda n: counter(n, rc, True)),
            (counter_area, lambda n: counter(n, rc - t, False)),
            (2 * 0.6 * L * (h - s) * 0.7, lambda n: side_walls(n, rc, True)),
            (2 * 0.6 * L * (h - s) * 0.7, lambda n: side_walls(n, rc - t, False)),
            (L * W, lambda n: slab_face(n, 0.0, False)),
            (L * W * 0.7, lambda n: slab_face(n, s, True)),
            (2 * L * s, slab_sides),
        ],
    )
    keypoints = {
        "toe_bottom": np.array([L, 0.0, 0.0]),
        "heel_bottom": np.zeros(3),
        "heel_top": np.array([t / 2, 0.0, h]),
    }
    return points, normals, keypoints


def observe(
    rng: np.random.Generator,
    surface,
    X_WO: np.ndarray,
    *,
    noise_m: float = 0.002,
    cameras_W: tuple[np.ndarray, ...] = (),
):
    """World-frame cloud and keypoints: posed, culled to faces some camera sees (all if none), noisy."""
    points_O, normals_O, keypoints_O = surface
    points_W = transform_points(X_WO, points_O)
    normals_W = normals_O @ X_WO[:3, :3].T
    if cameras_W:
        seen = np.zeros(len(points_W), dtype=bool)
        for camera_W in cameras_W:
            seen |= np.einsum("ij,ij->i", normals_W, camera_W - points_W) > 0
        points_W = points_W[seen]
    points_W = points_W + rng.normal(0.0, noise_m, points_W.shape)
    keypoints_W = {name: transform_points(X_WO, p) for name, p in keypoints_O.items()}
    return points_W, keypoints_W


WRIST_CAMERA_W = np.array([0.25, 0.0, 0.55])
SIDE_CAMERA_W = np.array([0.5, 0.6, 0.45])


def lowest_hand_z_W(grasp: Grasp) -> float:
    """The lowest corner of the open fingers and the hand body, in the world."""
    return float(transform_points(grasp.X_WG, box_corners(body_boxes(HandGeometry(), grasp.opening_m)))[:, 2].min())


def random_mug(rng: np.random.Generator) -> MugShape:
    return MugShape(
        radius_m=rng.uniform(0.035, 0.05),
        wall_m=rng.uniform(0.004, 0.007),
        height_m=rng.uniform(0.08, 0.12),
        handle_major_m=rng.uniform(0.02, 0.03),
    )


def lying_pose(yaw_rad: float, handle_roll_rad: float, radius_m: float, xy=(0.5, 0.05)) -> np.ndarray:
    """A mug on its side: axis horizontal along yaw, handle rolled `handle_roll_rad` from straight up."""
    R_WO = rot_z(yaw_rad) @ Rotation.from_euler("y", 90, degrees=True).as_matrix() @ rot_z(np.pi + handle_roll_rad)
    return make_X(R_WO, [*xy, radius_m])


def mug_axis_coordinates(p_W: np.ndarray, keypoints_W: dict[str, np.ndarray]):
    """(axial coordinate from bottom_center, radial distance, unit radial direction) of p_W."""
    bottom, top = keypoints_W["bottom_center"], keypoints_W["top_center"]
    axis = (top - bottom) / np.linalg.norm(top - bottom)
    offset = p_W - bottom
    along = offset @ axis
    radial = offset - along * axis
    return along, float(np.linalg.norm(radial)), radial / np.linalg.norm(radial)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_upright_mug_grasps_pinch_the_rim_wall_away_from_the_handle(seed):
    rng = np.random.default_rng(seed)
    shape = random_mug(rng)
    X_WO = make_X(rot_z(rng.uniform(-np.pi, np.pi)), [rng.uniform(0.4, 0.6), rng.uniform(-0.1, 0.1), 0.0])
    cameras = (WRIST_CAMERA_W, SIDE_CAMERA_W) if seed != 2 else (WRIST_CAMERA_W,)  # seed 2: one view
    points_W, keypoints_W = observe(rng, mug_surface(rng, shape, 5000), X_WO, noise_m=NOISE_M, cameras_W=cameras)

    grasps = plan_grasps("mug", points_W, keypoints_W, rng=np.random.default_rng(seed))

    assert len(grasps) >= 3
    assert [g.score for g in grasps] == sorted((g.score for g in grasps), reverse=True)
    handle_along, _, handle_dir = mug_axis_coordinates(keypoints_W["handle_center"], keypoints_W)
    for grasp in grasps[:3]:
        assert grasp.kind == "rim_top_down"
        assert grasp.X_WG[2, 2] < -np.cos(np.deg2rad(50.0))  # approach from above
        along, radius, radial_dir = mug_axis_coordinates(grasp.X_WG[:3, 3], keypoints_W)
        # On the wall (inner radius .. outer radius, a few mm of noise) and just below the rim.
        assert shape.radius_m - shape.wall_m - 0.004 < radius < shape.radius_m + 0.004
        assert shape.height_m - 0.03 < along < shape.height_m
        # Closing radially across the wall: both contact normals along the closing axis.
        assert abs(grasp.X_WG[:3, 1] @ radial_dir) > np.cos(np.deg2rad(20.0))
        assert np.degrees(np.arccos(radial_dir @ handle_dir)) > 55.0
        assert 0.0 < grasp.width_m < shape.wall_m + 4 * NOISE_M
        assert grasp.opening_m <= MAX_OPENING_M
        assert lowest_hand_z_W(grasp) > 0.0
        np.testing.assert_allclose(
            grasp.X_WGpregrasp[:3, 3], grasp.X_WG[:3, 3] - grasp.pregrasp_distance_m * grasp.X_WG[:3, 2]
        )


@pytest.mark.parametrize("category", ["mug", "shoe"])
def test_keypoints_a_centimetre_off_still_give_grasps_on_the_wall(category):
    """Learned keypoints are off by about a centimetre; the local geometry, not the keypoint, places the pads."""
    rng = np.random.default_rng(7)
    surface = mug_surface(rng, MugShape(), 5000) if category == "mug" else shoe_surface(rng, ShoeShape(), 5000)
    points_W, keypoints_W = observe(rng, surface, make_X(rot_z(0.9), [0.5, 0.0, 0.0]), noise_m=NOISE_M)
    reference_W = keypoints_W["top_center" if category == "mug" else "heel_top"]
    wall_m = MugShape().wall_m if category == "mug" else ShoeShape().wall_m
    for dz_m in (-0.01, 0.01):
        noisy_W = {name: p + [*rng.uniform(-0.01, 0.01, 2), dz_m] for name, p in keypoints_W.items()}
        grasps = plan_grasps(category, points_W, noisy_W)
        assert grasps
        best = grasps[0]
        assert 0.0 < best.width_m < wall_m + 4 * NOISE_M
        # The pads sit 1 to 3 cm below the true rim / counter top, whatever the keypoint error.
        assert 0.01 < reference_W[2] - best.X_WG[2, 3] < 0.03


def test_a_lying_mug_wider_than_the_stroke_is_pinched_at_the_open_end():
    rng = np.random.default_rng(3)
    shape = MugShape(radius_m=0.045)  # 9 cm across: the fingers cannot close across the body
    X_WO = lying_pose(yaw_rad=0.4, handle_roll_rad=np.pi / 2, radius_m=shape.radius_m)
    points_W, keypoints_W = observe(
        rng, mug_surface(rng, shape, 5000), X_WO, noise_m=NOISE_M, cameras_W=(WRIST_CAMERA_W, SIDE_CAMERA_W)
    )

    grasps = plan_grasps("mug", points_W, keypoints_W)

    assert grasps
    assert all(g.kind == "rim_side" for g in grasps)
    best = grasps[0]
    along, radius, radial_dir = mug_axis_coordinates(best.X_WG[:3, 3], keypoints_W)
    assert shape.height_m - 0.03 < along < shape.height_m
    assert shape.radius_m - shape.wall_m - 0.004 < radius < shape.radius_m + 0.004
    assert abs(best.X_WG[:3, 1] @ radial_dir) > np.cos(np.deg2rad(20.0))
    assert lowest_hand_z_W(best) > 0.0


def test_a_narrow_lying_mug_is_also_grasped_across_the_body():
    rng = np.random.default_rng(4)
    # A tall mug with a small handle, lying with the handle sideways: the fingers fit across the
    # body beside the handle (straight above it the 6 cm thick hand would hit the handle).
    shape = MugShape(radius_m=0.03, height_m=0.12, handle_major_m=0.02)
    X_WO = lying_pose(yaw_rad=-0.3, handle_roll_rad=np.pi / 2, radius_m=shape.radius_m)
    points_W, keypoints_W = observe(rng, mug_surface(rng, shape, 5000), X_WO, noise_m=NOISE_M)

    grasps = plan_grasps("mug", points_W, keypoints_W)

    across = [g for g in grasps if g.kind == "body_across"]
    assert across
    for grasp in across:
        assert 2 * shape.radius_m - 0.006 < grasp.width_m < MAX_OPENING_M
        assert lowest_hand_z_W(grasp) > 0.0
        # Closing across the body, perpendicular to the mug axis.
        axis = keypoints_W["top_center"] - keypoints_W["bottom_center"]
        assert abs(grasp.X_WG[:3, 1] @ axis / np.linalg.norm(axis)) < 0.1


def test_shoe_grasps_pinch_the_heel_counter_from_above():
    rng = np.random.default_rng(5)
    shape = ShoeShape()
    X_WO = make_X(rot_z(-1.0), [0.5, 0.0, 0.0])
    points_W, keypoints_W = observe(
        rng, shoe_surface(rng, shape, 5000), X_WO, noise_m=NOISE_M, cameras_W=(WRIST_CAMERA_W, SIDE_CAMERA_W)
    )

    grasps = plan_grasps("shoe", points_W, keypoints_W)

    assert len(grasps) >= 3
    forward = keypoints_W["toe_bottom"] - keypoints_W["heel_bottom"]
    forward /= np.linalg.norm(forward)
    for grasp in grasps[:3]:
        assert grasp.kind == "heel_pinch"
        assert np.linalg.norm(grasp.X_WG[:3, 3] - keypoints_W["heel_top"]) < 0.03
        assert abs(grasp.X_WG[:3, 1] @ forward) > np.cos(np.deg2rad(35.0))
        assert grasp.X_WG[2, 2] < -np.cos(np.deg2rad(30.0))
        assert 0.0 < grasp.width_m < shape.wall_m + 4 * NOISE_M
        assert lowest_hand_z_W(grasp) > 0.0


def upright_mug_cloud(seed: int = 6):
    rng = np.random.default_rng(seed)
    X_WO = make_X(rot_z(0.5), [0.5, 0.0, 0.0])
    return observe(rng, mug_surface(rng, MugShape(), 5000), X_WO, noise_m=NOISE_M)


def test_the_reachable_filter_removes_candidates_and_turns_the_hand_when_that_helps():
    points_W, keypoints_W = upright_mug_cloud()
    unfiltered = plan_grasps("mug", points_W, keypoints_W)
    assert len(unfiltered) >= 4

    centre_y = keypoints_W["top_center"][1]
    one_side = plan_grasps("mug", points_W, keypoints_W, reachable=lambda X: X[1, 3] > centre_y)
    assert one_side and all(g.X_WG[1, 3] > centre_y for g in one_side)
    assert [g.X_WG[1, 3] > centre_y for g in unfiltered].count(False) > 0

    # A wrist that only reaches grasps whose closing axis points towards +x: the planner offers the
    # same grasp turned by pi about the approach axis instead of dropping it.
    turned = plan_grasps("mug", points_W, keypoints_W, reachable=lambda X: X[0, 1] > 0.0)
    assert len(turned) == len(unfiltered)
    assert all(g.X_WG[0, 1] > 0.0 for g in turned)
    np.testing.assert_allclose([g.score for g in turned], [g.score for g in unfiltered])

    assert plan_grasps("mug", points_W, keypoints_W, reachable=lambda X: False) == []


def test_a_rank_orders_the_grasps_before_their_score_and_stops_the_reachable_test_early():
    points_W, keypoints_W = upright_mug_cloud()
    config = GraspPlannerConfig(max_grasps=3)
    by_score = plan_grasps("mug", points_W, keypoints_W, config=replace(config, max_grasps=100))
    centre_y = keypoints_W["top_center"][1]

    def side(X_WG):  # 0 for grasps on the -y side of the mug, 1 for the +y side; a turned hand keeps its side
        return 0.0 if X_WG[1, 3] < centre_y else 1.0

    asked = []

    def reachable(X_WG):
        asked.append(X_WG)
        return True

    ranked = plan_grasps("mug", points_W, keypoints_W, reachable=reachable, rank=side, config=config)
    assert [side(g.X_WG) for g in ranked] == [0.0] * 3  # the -y side first, though not the best scores
    expected = [g for g in by_score if side(g.X_WG) == 0.0][:3]  # among one rank, by score
    np.testing.assert_allclose([g.score for g in ranked], [g.score for g in expected])
    assert len(asked) == 2 * 3  # grasp and pregrasp of each kept one, nothing further
    assert side(by_score[0].X_WG) == 1.0  # by score alone a +y grasp would come first


def test_the_pregrasp_is_checked_for_reachability_too():
    points_W, keypoints_W = upright_mug_cloud()
    rim_z = keypoints_W["top_center"][2]
    # Only poses below the rim are "reachable": every grasp's pregrasp (10 cm back, above) is not.
    assert plan_grasps("mug", points_W, keypoints_W, reachable=lambda X: X[2, 3] < rim_z) == []


def test_the_pregrasp_may_have_a_test_of_its_own():
    points_W, keypoints_W = upright_mug_cloud()
    rim_z = keypoints_W["top_center"][2]
    below_rim = lambda X: X[2, 3] < rim_z  # noqa: E731: every grasp passes, no pregrasp (10 cm back, above) does
    assert plan_grasps("mug", points_W, keypoints_W, reachable=below_rim, pregrasp_reachable=lambda X: True)
    assert plan_grasps("mug", points_W, keypoints_W, reachable=lambda X: True, pregrasp_reachable=below_rim) == []


def test_a_table_above_the_mug_leaves_no_grasp():
    points_W, keypoints_W = upright_mug_cloud()
    assert plan_grasps("mug", points_W, keypoints_W, table_z_m=keypoints_W["top_center"][2]) == []


@pytest.mark.parametrize("count", [0, 1, 10])
def test_an_empty_or_tiny_cloud_gives_no_grasps(count):
    points_W, keypoints_W = upright_mug_cloud()
    assert plan_grasps("mug", points_W[:count], keypoints_W) == []


def test_a_cloud_of_nans_gives_no_grasps():
    _, keypoints_W = upright_mug_cloud()
    assert plan_grasps("mug", np.full((500, 3), np.nan), keypoints_W) == []


def test_bad_category_or_missing_keypoints_are_user_errors():
    points_W, keypoints_W = upright_mug_cloud()
    with pytest.raises(UserInputError, match="category 'cup'.*mug, shoe"):
        plan_grasps("cup", points_W, keypoints_W)
    with pytest.raises(UserInputError, match="handle_center"):
        plan_grasps("mug", points_W, {k: v for k, v in keypoints_W.items() if k != "handle_center"})
