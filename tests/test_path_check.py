"""Collision checking of joint paths against the cell: refusals name the body, free paths pass,
the mirror matches the live geometry, the live simulation is left alone, held objects count."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from kpam_bt.motion.path_check import ATTACHED, Allowance, AttachedBody, PathCheckConfig, PathChecker, PathInCollision
from kpam_bt.transforms import from_pos_quat, inv, make_X, to_pos_quat
from kpam_bt.world.cell import Cell
from kpam_bt.world.robot import HAND_LINK

# The hand pointing down, the tool 0.39 m (Q_LOW) and 0.72 m (Q_HIGH) above the table at (0.45..0.48, 0.03).
Q_LOW = np.array([0.0523, -0.2563, 0.0174, -2.1855, 0.0063, 1.9268, 0.8546])
Q_HIGH = np.array([0.0523, 0.0242, 0.0174, -0.9518, 0.0063, 0.9762, 0.8546])
SWING = np.array([-1.6, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # joint 1 swings the hand round to -y, past the pillar
Q_LOW_SWUNG, Q_HIGH_SWUNG = Q_LOW + SWING, Q_HIGH + SWING
PILLAR_HALF_EXTENTS_M = (0.05, 0.05, 0.25)  # at (0.32, -0.32): radius 0.45 m from the base, 50 cm tall


def _box(client: int, X_WB: np.ndarray, half_extents, mass_kg: float = 0.0) -> int:
    shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(half_extents), physicsClientId=client)
    position, quat = to_pos_quat(X_WB)
    return p.createMultiBody(mass_kg, shape, basePosition=position, baseOrientation=quat, physicsClientId=client)


@pytest.fixture
def cell():
    """A cell with the shelf and a 50 cm tall pillar (a shelf stand-in) in the hand's sweep."""
    with Cell.build(fixtures=("shelf",)) as built:
        built.bodies["pillar"] = _box(built.client, make_X(p=[0.32, -0.32, 0.25]), PILLAR_HALF_EXTENTS_M)
        yield built


def test_a_path_through_the_pillar_is_refused_naming_it_and_one_above_passes(cell):
    pillar_top_m = 2 * PILLAR_HALF_EXTENTS_M[2]
    for q in (Q_LOW, Q_HIGH):
        cell.robot.set_q(q)
        tool_z = cell.robot.X_WT()[2, 3]
        assert (tool_z < pillar_top_m - 0.05) if q is Q_LOW else (tool_z > pillar_top_m + 0.15)
    with PathChecker(cell.robot, cell.bodies) as checker:
        refused = checker.check([Q_LOW, Q_LOW_SWUNG])
        assert not refused.collision_free
        assert {c.body for c in refused.collisions} == {"pillar"}
        first = refused.collisions[0]
        assert first.waypoint == 0 and 0.0 < first.path_fraction < 1.0
        assert first.link.startswith("panda_") and first.distance_m < checker.config.margin_m
        assert "pillar" in refused.describe()
        with pytest.raises(PathInCollision, match="pillar"):
            checker.check_or_raise(np.array([Q_LOW, Q_LOW_SWUNG]))
        above = checker.check([Q_LOW, Q_HIGH, Q_HIGH_SWUNG])
        assert above.collision_free, above.describe()
        assert above.configurations_checked > 100  # densely interpolated, not just the waypoints
        # A screen of the rows alone checks the waypoints only: it passes over the pillar between
        # them, and stops at a waypoint inside it.
        rows = checker.check([Q_LOW, Q_LOW_SWUNG], max_step_rad=np.inf)
        assert rows.collision_free and rows.configurations_checked == 2
        inside = checker.check([Q_LOW, 0.5 * (Q_LOW + Q_LOW_SWUNG), Q_LOW_SWUNG], max_step_rad=np.inf)
        assert {c.body for c in inside.collisions} == {"pillar"} and inside.configurations_checked == 2


def test_the_reported_collision_is_real_in_the_live_simulation(cell):
    with PathChecker(cell.robot, cell.bodies) as checker:
        first = checker.check([Q_LOW, Q_LOW_SWUNG]).collisions[0]
    cell.robot.set_q(Q_LOW + first.path_fraction * (Q_LOW_SWUNG - Q_LOW))
    live = p.getClosestPoints(cell.robot.body, cell.bodies["pillar"], 0.02, physicsClientId=cell.client)
    assert min(c[8] for c in live) == pytest.approx(first.distance_m, abs=1e-4)


def test_checking_leaves_the_live_simulation_alone(cell):
    q_live = cell.robot.q()
    pillar_pose = p.getBasePositionAndOrientation(cell.bodies["pillar"], physicsClientId=cell.client)
    with PathChecker(cell.robot, cell.bodies) as checker:
        checker.check([Q_LOW, Q_LOW_SWUNG, Q_HIGH])
    np.testing.assert_array_equal(cell.robot.q(), q_live)
    assert p.getBasePositionAndOrientation(cell.bodies["pillar"], physicsClientId=cell.client) == pillar_pose
    assert p.getNumBodies(physicsClientId=cell.client) == len(cell.bodies)


def _mesh_object(cell: Cell, tmp_path) -> int:
    """A dynamic body of two convex pieces from one OBJ, with an offset centre of mass, on the table."""
    obj = tmp_path / "two_pieces.obj"
    lines = []
    for k, (x0, z0) in enumerate([(0.0, 0.0), (0.05, 0.04)]):
        corners = [(x0 + dx, dy, z0 + dz) for dx in (0, 0.04) for dy in (-0.02, 0.02) for dz in (0, 0.04)]
        lines += [f"o piece{k}"] + [f"v {x} {y} {z}" for x, y, z in corners]
        b = 8 * k + 1
        lines += [f"f {b + i} {b + j} {b + m}" for i, j, m in [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1)]]
    obj.write_text("\n".join(lines) + "\n")
    shape = p.createCollisionShape(p.GEOM_MESH, fileName=str(obj), physicsClientId=cell.client)
    return p.createMultiBody(
        0.2, shape, basePosition=[0.45, 0.1, 0.0], baseInertialFramePosition=[0.03, 0.0, 0.03], physicsClientId=cell.client
    )


def test_the_mirror_matches_the_live_geometry(cell, tmp_path):
    cell.bodies["object"] = _mesh_object(cell, tmp_path)
    rng = np.random.default_rng(3)
    with PathChecker(cell.robot, cell.bodies, PathCheckConfig(margin_m=0.5)) as checker:
        for _ in range(6):
            q = Q_LOW + rng.uniform(-0.6, 0.6, 7)
            cell.robot.set_q(q)
            for name in ("table", "shelf", "pillar", "object"):
                live = p.getClosestPoints(cell.robot.body, cell.bodies[name], 0.5, physicsClientId=cell.client)
                mirrored = [c for c in checker.check([q]).collisions if c.body == name and not c.link.startswith("self")]
                live = [c for c in live if c[3] >= 0]  # the fixed base on the table is not checked
                if live:
                    assert min(c.distance_m for c in mirrored) == pytest.approx(min(c[8] for c in live), abs=1e-4)


def test_a_held_object_must_clear_the_obstacles_itself(cell):
    """The hand passes above the pillar, but a 60 cm bar hanging from it does not."""
    with PathChecker(cell.robot, cell.bodies) as checker:
        assert checker.check([Q_HIGH, Q_HIGH_SWUNG]).collision_free
    cell.robot.set_q(Q_HIGH)
    X_WT = cell.robot.X_WT()
    X_WB = make_X(X_WT[:3, :3], X_WT[:3, 3] + np.array([0.0, 0.0, -0.3]))
    cell.bodies["bar"] = _box(cell.client, X_WB, (0.02, 0.02, 0.3), mass_kg=0.1)
    X_HO = inv(cell.robot.X_WL(HAND_LINK)) @ from_pos_quat(*p.getBasePositionAndOrientation(cell.bodies["bar"], physicsClientId=cell.client))
    with PathChecker(cell.robot, cell.bodies) as checker:
        held = checker.check([Q_HIGH, Q_HIGH_SWUNG], attached=AttachedBody("bar", X_HO))
    assert {(c.link, c.body) for c in held.collisions} == {(ATTACHED, "pillar")}


def test_allowances_apply_only_where_they_are_given(cell):
    cell.robot.set_q(Q_LOW)
    X_WT = cell.robot.X_WT()
    cell.bodies["object"] = _box(cell.client, X_WT, (0.02, 0.035, 0.02))  # touching both open fingers
    cell.robot.set_q(Q_HIGH)
    fingers = ("panda_leftfinger", "panda_rightfinger")
    with PathChecker(cell.robot, cell.bodies) as checker:
        descent = [Q_HIGH, Q_LOW]
        assert {c.body for c in checker.check(descent).collisions} == {"object"}
        at_grasp = Allowance("object", fingers, from_fraction=0.8)  # the last fifth of the descent
        assert checker.check(descent, allowances=[at_grasp]).collision_free
        through = [Q_HIGH, Q_LOW, Q_HIGH]  # the fingers touch it half-way: not allowed there
        assert not checker.check(through, allowances=[at_grasp]).collision_free


def test_the_checker_sees_where_bodies_are_now(cell):
    pillar = cell.bodies["pillar"]
    with PathChecker(cell.robot, cell.bodies) as checker:
        p.resetBasePositionAndOrientation(pillar, [0.32, 0.32, 0.25], [0, 0, 0, 1], physicsClientId=cell.client)
        assert checker.check([Q_LOW, Q_LOW_SWUNG]).collision_free  # moved out of the way
        p.resetBasePositionAndOrientation(pillar, [0.32, -0.32, 0.25], [0, 0, 0, 1], physicsClientId=cell.client)
        assert not checker.check([Q_LOW, Q_LOW_SWUNG]).collision_free
