"""The cell in the simulator: fixtures match their frames, the robot's home view, gripper drive, dropping objects."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from kpam_bt.errors import UserInputError
from kpam_bt.perception.pointcloud import project
from kpam_bt.registry import load
from kpam_bt.world.camera import CameraConfig, CameraIntrinsics
from kpam_bt.world.cell import Cell
from kpam_bt.world.fixtures import FIXTURE_PARTS
from kpam_bt.world.layout import DEFAULT_LAYOUT, FIXTURE_NAMES, fixture_frames
from kpam_bt.world.objects.asset import load_asset
from kpam_bt.world.robot import HOME_Q

SMALL = CameraConfig(intrinsics=CameraIntrinsics.from_fov(160, 120, 42.5), noise=None)
FRAMES = fixture_frames(DEFAULT_LAYOUT)


@pytest.fixture(scope="module")
def all_fixtures():
    with Cell.build(fixtures=FIXTURE_NAMES, camera_configs={"wrist": SMALL, "fixed": SMALL}) as cell:
        yield cell


@pytest.fixture(scope="module")
def mug(tmp_path_factory):
    return load_asset(load("category", "mug").generate("test", 0, tmp_path_factory.mktemp("mug")))


def _ray(cell: Cell, start_W, end_W) -> tuple[int, np.ndarray]:
    hit = p.rayTest(list(start_W), list(end_W), physicsClientId=cell.client)[0]
    return hit[0], np.array(hit[3])


def test_every_fixture_has_parts():
    assert set(FIXTURE_PARTS) == set(FIXTURE_NAMES)


@pytest.mark.parametrize("fixtures", [(), ("shelf",), ("rack",), ("shoe_rack",)])
def test_cell_builds_each_fixture_set(fixtures):
    with Cell.build(fixtures=fixtures, camera_configs={"wrist": SMALL, "fixed": SMALL}) as cell:
        assert set(cell.bodies) == {"floor", "table", "robot", *fixtures}
        assert set(cell.cameras) == {"wrist", "fixed"}
        client = cell.client
        assert p.getNumBodies(physicsClientId=client) == 3 + len(fixtures)
    assert not p.getConnectionInfo(physicsClientId=client)["isConnected"]


def test_unknown_fixture_is_a_user_error():
    with pytest.raises(UserInputError, match="shelf, shoe_rack"):
        Cell.build(fixtures=("bookcase",))


def test_two_cells_coexist(all_fixtures):
    with Cell.build(camera_configs={"wrist": SMALL, "fixed": SMALL}) as other:
        assert other.client != all_fixtures.client
        other.robot.set_q(np.zeros(7))
        assert np.allclose(all_fixtures.robot.q(), HOME_Q)


def test_peg_matches_its_frames(all_fixtures):
    cell = all_fixtures
    rack = cell.bodies["rack"]
    tip, base = FRAMES["rack/peg_tip"][:3, 3], FRAMES["rack/peg_base"][:3, 3]
    axis = FRAMES["rack/peg_tip"][:3, 0]
    radius = DEFAULT_LAYOUT.rack.peg_radius_m
    body, hit = _ray(cell, tip + 0.05 * axis, tip - 0.01 * axis)  # along the axis onto the tip's end cap
    assert body == rack and np.linalg.norm(hit - tip) < 2e-4
    side = np.cross(axis, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    for s in (0.1, 0.5, 0.95):  # from the side onto the peg's surface along its length
        on_axis = base + s * (tip - base)
        body, hit = _ray(cell, on_axis + 0.05 * side, on_axis)
        assert body == rack and np.linalg.norm(hit - on_axis) == pytest.approx(radius, abs=2e-4)
    # The peg base sits on the post's surface: just outside the post, beside the peg, there is nothing.
    post_top_W = np.array([*DEFAULT_LAYOUT.rack.post_xy, DEFAULT_LAYOUT.rack.peg_height_m])
    assert np.linalg.norm((base - post_top_W)[:2]) == pytest.approx(DEFAULT_LAYOUT.rack.post_radius_m)
    tilt = np.degrees(np.arcsin(axis[2]))
    assert 15 <= tilt <= 30 and 0.010 <= 2 * radius <= 0.015


@pytest.mark.parametrize("fixture", ["shelf", "shoe_rack"])
def test_surface_frames_lie_on_top_faces(fixture):
    # Built alone: in the default layout the shelf and the shoe rack share a spot (no task uses both).
    with Cell.build(fixtures=(fixture,), camera_configs={"wrist": SMALL, "fixed": SMALL}) as cell:
        X_WF = FRAMES[f"{fixture}/surface"]
        for corner in ([0.0, 0.0], [0.12, 0.09], [-0.12, -0.09]):  # inside the top face, in its frame
            point = X_WF[:3, 3] + X_WF[:3, :2] @ corner
            body, hit = _ray(cell, point + [0.0, 0.0, 0.2], point - [0.0, 0.0, 0.01])
            assert body == cell.bodies[fixture] and abs(hit[2] - X_WF[2, 3]) < 1e-4


def test_home_wrist_camera_sees_the_start_area_from_above(all_fixtures):
    cell = all_fixtures
    cell.robot.set_q(np.array(HOME_Q))
    observation = cell.capture("wrist")
    start = np.array([*cell.layout.object_start.center_xy, 0.0])
    uv, z = project(start, observation.K, observation.X_WC)
    assert np.linalg.norm(uv[0] - [79.5, 59.5]) < 2 and 0.40 < z[0] < 0.50
    assert observation.X_WC[2, 2] < -0.99  # looking straight down
    assert not np.any(observation.segmentation == cell.bodies["robot"])  # the fingers stay out of view


def test_fixed_camera_looks_at_the_holding_point(all_fixtures):
    observation = all_fixtures.capture("fixed")
    uv, z = project(np.array(all_fixtures.layout.holding_point_W), observation.K, observation.X_WC)
    assert np.linalg.norm(uv[0] - [79.5, 59.5]) < 1 and 0.5 < z[0] < 1.0


def test_home_is_free_of_self_collision(all_fixtures):
    cell = all_fixtures
    p.performCollisionDetection(physicsClientId=cell.client)
    assert not p.getContactPoints(cell.bodies["robot"], cell.bodies["robot"], physicsClientId=cell.client)


def test_gripper_closes_under_its_motors():
    with Cell.build(camera_configs={"wrist": SMALL, "fixed": SMALL}) as cell:
        robot = cell.robot
        assert robot.gripper_width() == pytest.approx(0.08)
        robot.command_gripper(0.02)
        cell.step(240)
        assert robot.gripper_width() == pytest.approx(0.02, abs=1e-3)
        assert np.allclose(robot.q(), HOME_Q, atol=2e-3)  # the arm holds its pose under gravity
        assert p.getDynamicsInfo(robot.body, 9, physicsClientId=cell.client)[1] >= 1.0  # finger friction


def test_set_q_moves_the_hand():
    with Cell.build(camera_configs={"wrist": SMALL, "fixed": SMALL}) as cell:
        before = cell.robot.X_WHand()
        q = np.array(HOME_Q)
        q[0] += 0.3
        cell.robot.set_q(q)
        after = cell.robot.X_WHand()
        assert np.allclose(cell.robot.q(), q)
        # Joint 1 turns about the world z axis through the base: the hand's height and radius stay.
        assert after[2, 3] == pytest.approx(before[2, 3]) and np.linalg.norm(after[:2, 3]) == pytest.approx(np.linalg.norm(before[:2, 3]))


@pytest.mark.parametrize("pose", ["upright", "lying"])
def test_dropped_mug_settles_in_the_start_area(mug, pose):
    with Cell.build(fixtures=("rack",), camera_configs={"wrist": SMALL, "fixed": SMALL}) as cell:
        X_WO = cell.drop_object(mug, np.random.default_rng(4), pose=pose)
        linear, angular = p.getBaseVelocity(cell.bodies["object"], physicsClientId=cell.client)
        assert np.linalg.norm(linear) < 0.005 and np.linalg.norm(angular) < 0.05
        assert np.allclose(X_WO, cell.X_WO())
        center_W = X_WO[:3, :3] @ mug.bounds_O.mean(axis=0) + X_WO[:3, 3]
        start = cell.layout.object_start
        rolled_m = 0.03 if pose == "upright" else 0.12  # a mug on its side rolls until its handle stops it
        assert np.linalg.norm(center_W[:2] - start.center_xy) < start.jitter_xy_m + rolled_m
        up = X_WO[2, 2]
        assert up > 0.99 if pose == "upright" else abs(up) < 0.5
        observation = cell.capture("wrist")
        assert np.count_nonzero(observation.segmentation == cell.bodies["object"]) > 200


def test_drop_is_deterministic_by_seed(mug):
    poses = []
    for _ in range(2):
        with Cell.build(camera_configs={"wrist": SMALL, "fixed": SMALL}) as cell:
            poses.append(cell.drop_object(mug, np.random.default_rng(11), pose="any"))
    assert np.allclose(poses[0], poses[1], atol=1e-9)


def test_bad_start_pose_is_a_user_error(mug):
    with Cell.build(camera_configs={"wrist": SMALL, "fixed": SMALL}) as cell:
        with pytest.raises(UserInputError, match="upright"):
            cell.drop_object(mug, np.random.default_rng(0), pose="sideways")
