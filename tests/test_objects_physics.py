"""Generated objects in pybullet (DIRECT): measured in the simulator, in a tiny world built here.

The world is a plane at z = 0 and, for hanging, a post and a tilted peg sized as RackLayout.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kpam_bt.transforms import make_X, transform_points
from kpam_bt.world.layout import DEFAULT_LAYOUT, fixture_frames
from kpam_bt.world.objects import mug, shoe
from kpam_bt.world.objects.asset import ObjectAsset, load_asset
from kpam_bt.world.objects.pieces import read_obj_pieces
from kpam_bt.world.objects.spawn import combined_collision_file, object_pose, spawn_object

p = pytest.importorskip("pybullet")
STEP_HZ = 240


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("KPAM_BT_CACHE", str(tmp_path / "cache"))


@pytest.fixture
def world():
    client = p.connect(p.DIRECT)
    p.setGravity(0, 0, -9.81, physicsClientId=client)
    p.setTimeStep(1.0 / STEP_HZ, physicsClientId=client)
    plane = p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE, physicsClientId=client), physicsClientId=client)
    p.changeDynamics(plane, -1, lateralFriction=0.8, physicsClientId=client)
    yield client
    p.disconnect(client)


def _asset(module, split: str, index: int, tmp_path) -> ObjectAsset:
    return load_asset(module.generate(split, index, tmp_path))


def _step(client: int, seconds: float) -> None:
    for _ in range(int(seconds * STEP_HZ)):
        p.stepSimulation(physicsClientId=client)


def _keypoints_W(client: int, body: int, asset: ObjectAsset) -> dict[str, np.ndarray]:
    X_WO = object_pose(client, body)
    return {name: transform_points(X_WO, p_O) for name, p_O in asset.keypoints_O.items()}


def _static_cylinder(client: int, radius: float, length: float, X_WC: np.ndarray) -> int:
    """A static cylinder whose axis is the z-axis of X_WC, centred at its origin."""
    shape = p.createCollisionShape(p.GEOM_CYLINDER, radius=radius, height=length, physicsClientId=client)
    position = X_WC[:3, 3].tolist()
    orientation = Rotation.from_matrix(X_WC[:3, :3]).as_quat().tolist()
    return p.createMultiBody(0, shape, basePosition=position, baseOrientation=orientation, physicsClientId=client)


def test_spawn_keeps_every_convex_piece(world, tmp_path):
    asset = _asset(shoe, "test", 0, tmp_path)
    body = spawn_object(world, asset, make_X(p=[0, 0, 0.05]))
    in_file = len(read_obj_pieces(combined_collision_file(asset)))
    assert in_file == asset.collision_piece_count > 16
    assert len(p.getCollisionShapeData(body, -1, physicsClientId=world)) == in_file
    mass, *_ = p.getDynamicsInfo(body, -1, physicsClientId=world)
    inertia = p.getDynamicsInfo(body, -1, physicsClientId=world)[2]
    assert mass == pytest.approx(asset.mass_kg) and np.allclose(inertia, asset.inertia_diag_kgm2)
    assert np.allclose(object_pose(world, body), make_X(p=[0, 0, 0.05]), atol=1e-9)


@pytest.mark.parametrize("index", [0, 2, 4])  # square, ring, and a small ring handle
def test_mug_dropped_on_the_table_settles_upright(world, tmp_path, index):
    asset = _asset(mug, "test", index, tmp_path)
    height = mug.sample_params("test", index).height_m
    tilt = Rotation.from_euler("xz", [4.0, 70.0 * index], degrees=True).as_matrix()
    body = spawn_object(world, asset, make_X(tilt, [0.0, 0.0, 0.02]))
    _step(world, 1.5)
    X_WO = object_pose(world, body)
    k = _keypoints_W(world, body, asset)
    assert X_WO[2, 2] > np.cos(np.deg2rad(1.0))  # upright
    assert abs(k["bottom_center"][2]) < 0.002
    assert k["top_center"][2] == pytest.approx(height, abs=0.002)
    assert np.linalg.norm(p.getBaseVelocity(body, physicsClientId=world)[0]) < 1e-3


def test_a_ball_dropped_into_a_mug_stays_inside(world, tmp_path):
    asset = _asset(mug, "test", 1, tmp_path)
    params = mug.sample_params("test", 1)
    body = spawn_object(world, asset, np.eye(4))
    _step(world, 0.3)
    radius = 0.005  # a 1 cm ball
    ball = p.createMultiBody(
        0.005,
        p.createCollisionShape(p.GEOM_SPHERE, radius=radius, physicsClientId=world),
        basePosition=[0.01, 0.005, params.height_m + 0.05],
        physicsClientId=world,
    )
    _step(world, 2.0)
    position = np.array(p.getBasePositionAndOrientation(ball, physicsClientId=world)[0])
    p_O = transform_points(np.linalg.inv(object_pose(world, body)), position)
    inner_radius = params.outer_radius(p_O[2]) - params.wall_m
    assert np.hypot(p_O[0], p_O[1]) < inner_radius - radius + 1e-3
    assert p_O[2] == pytest.approx(params.bottom_m + radius, abs=0.0015)  # resting on the inside bottom


@pytest.mark.parametrize("index", [0, 2, 6])  # square, ring and D handles
def test_handle_loop_encloses_handle_center(world, tmp_path, index):
    asset = _asset(mug, "test", index, tmp_path)
    params = mug.sample_params("test", index)
    body = spawn_object(world, asset, np.eye(4))
    center = asset.keypoints_O["handle_center"]
    rod_radius = 0.002
    X_rod = make_X(Rotation.from_euler("x", 90, degrees=True).as_matrix(), center)  # the rod's axis along y
    rod = _static_cylinder(world, rod_radius, 0.2, X_rod)
    assert not p.getClosestPoints(rod, body, 0.0, physicsClientId=world)
    through_handle = make_X(X_rod[:3, :3], center + [params.hole_width_m / 2 + params.handle_thickness_m / 2, 0, 0])
    p.resetBasePositionAndOrientation(rod, through_handle[:3, 3], Rotation.from_matrix(through_handle[:3, :3]).as_quat(), physicsClientId=world)
    assert p.getClosestPoints(rod, body, 0.0, physicsClientId=world)  # the same check sees the handle itself
    p.removeBody(rod, physicsClientId=world)
    # closed: every ray from handle_center within the loop's plane hits the mug within 6 cm
    angles = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    ends = center + 0.06 * np.column_stack([np.cos(angles), np.zeros_like(angles), np.sin(angles)])
    hits = p.rayTestBatch([center.tolist()] * len(ends), ends.tolist(), physicsClientId=world)
    assert all(hit[0] == body for hit in hits)


def _rack(client: int) -> tuple[int, np.ndarray, np.ndarray]:
    """The post and tilted peg of RackLayout; returns the peg's body id, base point and unit axis in W."""
    rack = DEFAULT_LAYOUT.rack
    frames = fixture_frames(DEFAULT_LAYOUT)
    post_height = rack.peg_height_m + 0.06
    _static_cylinder(client, rack.post_radius_m, post_height, make_X(p=[*rack.post_xy, post_height / 2]))
    X_WB = frames["rack/peg_base"]
    axis_W = X_WB[:3, 0]
    R_WC = X_WB[:3, :3] @ Rotation.from_euler("y", 90, degrees=True).as_matrix()  # cylinder z along the peg
    peg = _static_cylinder(client, rack.peg_radius_m, rack.peg_length_m, make_X(R_WC, X_WB[:3, 3] + axis_W * rack.peg_length_m / 2))
    return peg, X_WB[:3, 3], axis_W


@pytest.mark.parametrize("index", [0, 2, 6])
def test_regular_mug_hangs_on_the_tilted_peg(world, tmp_path, index):
    asset = _asset(mug, "test", index, tmp_path)
    assert "regular" in asset.tags
    peg, base_W, axis_W = _rack(world)
    # the loop's hole axis (y of O) along the peg, the mug as upright as that allows, handle_center on the peg axis
    z = np.array([0.0, 0.0, 1.0]) - axis_W[2] * axis_W
    z /= np.linalg.norm(z)
    R_WO = np.column_stack([np.cross(axis_W, z), axis_W, z])
    handle_W = base_W + 0.075 * axis_W
    X_WO = make_X(R_WO, handle_W - R_WO @ asset.keypoints_O["handle_center"])
    body = spawn_object(world, asset, X_WO)
    assert not p.getContactPoints(body, physicsClientId=world)
    for _ in range(8):  # 2 s, checked every 0.25 s: it may swing, it must not fall
        _step(world, 0.25)
        k = _keypoints_W(world, body, asset)
        lowest_z = p.getAABB(body, physicsClientId=world)[0][2]
        along = float(np.dot(k["handle_center"] - base_W, axis_W))
        off_axis = np.linalg.norm(k["handle_center"] - base_W - along * axis_W)
        assert lowest_z > 0.05  # hanging, not on the ground
        assert 0.0 < along < DEFAULT_LAYOUT.rack.peg_length_m and off_axis < 0.03  # still on the peg
    assert p.getContactPoints(body, peg, physicsClientId=world)  # held by the peg through the handle


def _style_indices() -> dict[str, tuple[str, int]]:
    found: dict[str, tuple[str, int]] = {}
    for index in range(40):
        found.setdefault(shoe.sample_params("test", index).style, ("test", index))
    return found


@pytest.mark.parametrize("style", shoe.STYLES)
def test_shoe_settles_on_its_sole_with_a_pinchable_heel_counter(world, tmp_path, style):
    split, index = _style_indices()[style]
    asset = _asset(shoe, split, index, tmp_path)
    params = shoe.sample_params(split, index)
    tilt = Rotation.from_euler("xyz", [3.0, 2.0, 40.0], degrees=True).as_matrix()
    body = spawn_object(world, asset, make_X(tilt, [0.1, -0.05, 0.03]))
    _step(world, 1.5)
    X_WO = object_pose(world, body)
    k = _keypoints_W(world, body, asset)
    assert X_WO[2, 2] > np.cos(np.deg2rad(1.5))
    for name in ("heel_bottom", "arch_bottom", "ball_bottom"):
        assert abs(k[name][2]) < 0.002, name
    assert k["toe_bottom"][2] == pytest.approx(params.toe_spring_m, abs=0.002)

    # pinch at heel_top: rays along the shoe's x axis find the wall's outer and inner surfaces
    x_W, z_W = X_WO[:3, 0], np.array([0.0, 0.0, 1.0])
    probe = k["heel_top"] - 0.01 * z_W
    outer = p.rayTest((probe - 0.05 * x_W).tolist(), probe.tolist(), physicsClientId=world)[0]
    inner = p.rayTest((probe + 0.05 * x_W).tolist(), probe.tolist(), physicsClientId=world)[0]
    assert outer[0] == body and inner[0] == body
    s_outer = float(np.dot(np.array(outer[3]) - k["heel_top"], x_W))
    s_inner = float(np.dot(np.array(inner[3]) - k["heel_top"], x_W))
    assert s_outer < 0 < s_inner  # heel_top lies inside the wall
    assert 0.003 <= params.wall_m <= 0.006
    assert s_inner - s_outer == pytest.approx(params.wall_m, abs=0.0025)  # rays see each surface through a ~1 mm margin
    # room for a finger pad 1.8 cm wide on each side, reaching 2.5 cm below heel_top
    y_W = X_WO[:3, 1]
    for side, offset in (("inside", s_inner + 0.012), ("outside", s_outer - 0.012)):
        for dy in (-0.009, 0.0, 0.009):
            top = k["heel_top"] + offset * x_W + dy * y_W + 0.03 * z_W
            hit = p.rayTest(top.tolist(), (top - 0.06 * z_W).tolist(), physicsClientId=world)[0]
            depth = 0.03 + 0.06 * hit[2] if hit[0] >= 0 else 0.09
            assert depth - 0.03 > 0.025, (side, dy)
