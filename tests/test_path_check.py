"""Collision checking of joint paths against what the robot knows: refusals name the obstacle, free
paths pass, the known scene matches the cell's fixtures, set obstacles block until removed, the
live simulation is neither disturbed nor read, allowances and held proxies count."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

import kpam_bt.motion.path_check as path_check
import kpam_bt.world.fixtures as fixtures
import kpam_bt.world.robot as world_robot
from kpam_bt.motion.ik import solve_ik
from kpam_bt.motion.path_check import (
    ATTACHED,
    Allowance,
    AttachedBody,
    PathCheckConfig,
    PathChecker,
    PathInCollision,
    UnknownObstacle,
)
from kpam_bt.transforms import inv, make_X, to_pos_quat, transform_points
from kpam_bt.world.cell import Cell
from kpam_bt.world.robot import HAND_LINK
from kpam_bt.world.sim_robot import SimRobot

# The hand pointing down, the tool 0.39 m (Q_LOW) and 0.72 m (Q_HIGH) above the table at (0.45..0.48, 0.03).
Q_LOW = np.array([0.0523, -0.2563, 0.0174, -2.1855, 0.0063, 1.9268, 0.8546])
Q_HIGH = np.array([0.0523, 0.0242, 0.0174, -0.9518, 0.0063, 0.9762, 0.8546])
SWING = np.array([-1.6, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # joint 1 swings the hand round to -y, past the pillar
Q_LOW_SWUNG, Q_HIGH_SWUNG = Q_LOW + SWING, Q_HIGH + SWING
PILLAR_X_WB = make_X(p=[0.32, -0.32, 0.25])  # radius 0.45 m from the base, 50 cm tall
PILLAR_HALF_EXTENTS_M = (0.05, 0.05, 0.25)
R_DOWN = np.diag([1.0, -1.0, -1.0])  # the tool's approach axis pointing down


def box_corners_W(X_WB: np.ndarray, half_extents_m) -> np.ndarray:
    """The 8 corners (8, 3) of a box posed at X_WB."""
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    return transform_points(X_WB, signs * np.asarray(half_extents_m))


def live_box(cell: Cell, X_WB: np.ndarray, half_extents_m, mass_kg: float = 0.0) -> int:
    shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(half_extents_m), physicsClientId=cell.client)
    position, quat = to_pos_quat(X_WB)
    return p.createMultiBody(mass_kg, shape, basePosition=position, baseOrientation=quat, physicsClientId=cell.client)


@pytest.fixture
def cell():
    with Cell.build(fixtures=("shelf",)) as built:
        yield built


@pytest.fixture
def checker(cell):
    """The checker of the shelf cell, told of a 50 cm tall pillar (a shelf stand-in) in the hand's sweep."""
    with PathChecker(SimRobot(cell)) as built:
        built.set_obstacle("pillar", box_corners_W(PILLAR_X_WB, PILLAR_HALF_EXTENTS_M))
        yield built


def test_the_known_scene_and_set_obstacles_are_named(cell, checker):
    assert checker.obstacle_names() == ("floor", "table", "shelf", "pillar")
    with Cell.build(fixtures=("rack", "shoe_rack")) as other, PathChecker(SimRobot(other)) as bare:
        assert bare.obstacle_names() == ("floor", "table", "rack", "shoe_rack")
    with pytest.raises(UnknownObstacle, match="floor, table, shelf, pillar"):
        checker.remove_obstacle("mug")


def test_a_path_through_the_pillar_is_refused_naming_it_and_one_above_passes(cell, checker):
    pillar_top_m = 2 * PILLAR_HALF_EXTENTS_M[2]
    for q in (Q_LOW, Q_HIGH):
        cell.robot.set_q(q)
        tool_z = cell.robot.X_WT()[2, 3]
        assert (tool_z < pillar_top_m - 0.05) if q is Q_LOW else (tool_z > pillar_top_m + 0.15)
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


def test_a_set_obstacle_blocks_until_removed_and_is_replaced_by_name(checker):
    assert not checker.check([Q_LOW, Q_LOW_SWUNG]).collision_free
    checker.remove_obstacle("pillar")
    assert checker.check([Q_LOW, Q_LOW_SWUNG]).collision_free
    assert "pillar" not in checker.obstacle_names()
    elsewhere = make_X(p=[0.32, 0.32, 0.25])  # mirrored to +y: out of the swing to -y
    checker.set_obstacle("pillar", box_corners_W(PILLAR_X_WB, PILLAR_HALF_EXTENTS_M))
    checker.set_obstacle("pillar", box_corners_W(elsewhere, PILLAR_HALF_EXTENTS_M))  # replaces it
    assert checker.obstacle_names().count("pillar") == 1
    assert checker.check([Q_LOW, Q_LOW_SWUNG]).collision_free
    checker.set_obstacle("pillar", box_corners_W(PILLAR_X_WB, PILLAR_HALF_EXTENTS_M))  # cached shape, new body
    assert {c.body for c in checker.check([Q_LOW, Q_LOW_SWUNG]).collisions} == {"pillar"}


def test_the_reported_collision_is_real_in_the_live_simulation(cell, checker):
    """The pillar obstacle (a hull of 8 corners) is as far from the arm as a real box there, less the
    1 mm collision margin pybullet gives every convex hull (the check errs on the safe side)."""
    first = checker.check([Q_LOW, Q_LOW_SWUNG]).collisions[0]
    pillar = live_box(cell, PILLAR_X_WB, PILLAR_HALF_EXTENTS_M)
    cell.robot.set_q(Q_LOW + first.path_fraction * (Q_LOW_SWUNG - Q_LOW))
    live = p.getClosestPoints(cell.robot.body, pillar, 0.02, physicsClientId=cell.client)
    assert first.distance_m < min(c[8] for c in live) < first.distance_m + 0.002


def test_the_known_scene_matches_the_cells_fixtures(cell):
    """Distances from the arm to the floor, the table and the shelf agree with the live cell's bodies."""
    rng = np.random.default_rng(3)
    with PathChecker(SimRobot(cell), PathCheckConfig(margin_m=0.5)) as checker:
        for _ in range(6):
            q = Q_LOW + rng.uniform(-0.6, 0.6, 7)
            cell.robot.set_q(q)
            for name in ("floor", "table", "shelf"):
                live = p.getClosestPoints(cell.robot.body, cell.bodies[name], 0.5, physicsClientId=cell.client)
                known = [c for c in checker.check([q]).collisions if c.body == name and not c.link.startswith("self")]
                live = [c for c in live if c[3] >= 0]  # the fixed base on the table is not checked
                if live:
                    assert min(c.distance_m for c in known) == pytest.approx(min(c[8] for c in live), abs=1e-4)


def _tool_down_at(p_WT, q_seed=None) -> np.ndarray:
    result = solve_ik(make_X(R_DOWN, p_WT), q_seed=q_seed)
    assert result.success, p_WT
    return result.q


def test_a_known_fixture_blocks_a_path_through_it():
    """The hand coming down onto the rack's post collides with the rack; without the rack it is free."""
    post_x, post_y = 0.50, 0.40  # layout.rack.post_xy
    q_above = _tool_down_at([post_x, post_y, 0.45])
    q_down = _tool_down_at([post_x, post_y, 0.12], q_above)
    for fixture_names, blocked in ((("rack",), True), ((), False)):
        with Cell.build(fixtures=fixture_names) as cell, PathChecker(SimRobot(cell)) as checker:
            result = checker.check([q_above, q_down])
            assert checker.check([q_above]).collision_free
            assert (not result.collision_free) == blocked, result.describe()
            if blocked:
                assert {c.body for c in result.collisions} == {"rack"}


class _LiveClientSpy:
    """Stands in for the pybullet module; records every call addressed to the live client (or to none)."""

    def __init__(self, live_client: int):
        self.live_client = live_client
        self.calls: list[str] = []

    def __getattr__(self, name: str):
        attribute = getattr(p, name)
        if not callable(attribute):
            return attribute

        def call(*args, **kwargs):
            client = kwargs.get("physicsClientId")
            if client == self.live_client or (client is None and name != "connect"):
                self.calls.append(name)
            return attribute(*args, **kwargs)

        return call


def test_the_checker_neither_reads_nor_disturbs_the_live_cell(cell, monkeypatch):
    """Moving the cell's object into the path changes nothing: the checker only knows what it was told,
    and it makes no pybullet call at all (nor do the fixture and robot modules on its behalf)."""
    robot = SimRobot(cell)
    cell.bodies["object"] = live_box(cell, make_X(p=[0.45, 0.6, 0.05]), (0.03, 0.03, 0.05), mass_kg=0.3)
    q_live = cell.robot.q()
    bodies_live = p.getNumBodies(physicsClientId=cell.client)
    spy = _LiveClientSpy(cell.client)
    assert not hasattr(path_check, "p")
    for module in (fixtures, world_robot):
        monkeypatch.setattr(module, "p", spy)
    path = [Q_LOW, Q_LOW_SWUNG]
    with PathChecker(robot) as checker:
        before = checker.check(path, finger_width_m=0.08)
        assert before.collision_free
        X_W_in_path = make_X(p=[0.32, -0.32, 0.45])  # where the hand swings past
        p.resetBasePositionAndOrientation(cell.bodies["object"], *to_pos_quat(X_W_in_path), physicsClientId=cell.client)
        after = checker.check(path, finger_width_m=0.08)
        assert after == before
        assert checker.highest_obstacle_point_m() == pytest.approx(cell.layout.shelf.size_m[2], abs=1e-3)
        checker.set_obstacle("object", box_corners_W(X_W_in_path, (0.03, 0.03, 0.05)))
        assert {c.body for c in checker.check(path, finger_width_m=0.08).collisions} == {"object"}  # told, it refuses
    assert spy.calls == []
    monkeypatch.undo()
    np.testing.assert_array_equal(cell.robot.q(), q_live)
    assert p.getNumBodies(physicsClientId=cell.client) == bodies_live


def test_the_finger_width_defaults_to_the_robots(cell):
    """An object between the open fingers is clear of them; closed, the fingers would pass through it."""
    cell.robot.set_q(Q_LOW)
    X_WT = cell.robot.X_WT()
    with PathChecker(SimRobot(cell)) as checker:
        checker.set_obstacle("object", box_corners_W(X_WT, (0.02, 0.02, 0.02)))
        cell.robot.set_gripper_width(0.08)
        assert checker.check([Q_LOW]).collision_free
        cell.robot.set_gripper_width(0.0)
        assert {c.body for c in checker.check([Q_LOW]).collisions} == {"object"}
        assert checker.check([Q_LOW], finger_width_m=0.08).collision_free


def test_a_held_object_must_clear_the_obstacles_itself(cell, checker):
    """The hand passes above the pillar, but a 60 cm bar hanging from it does not; the bar's own
    obstacle (where it was seen) is ignored while it is held."""
    assert checker.check([Q_HIGH, Q_HIGH_SWUNG]).collision_free
    cell.robot.set_q(Q_HIGH)
    X_WT = cell.robot.X_WT()
    X_WB = make_X(X_WT[:3, :3], X_WT[:3, 3] + np.array([0.0, 0.0, -0.3]))
    X_HB = inv(cell.robot.X_WL(HAND_LINK)) @ X_WB
    bar = AttachedBody("bar", X_HB, box_corners_W(np.eye(4), (0.02, 0.02, 0.3)))
    checker.set_obstacle("bar", box_corners_W(X_WB, (0.05, 0.05, 0.3)))  # where it was seen, wider, in the hand
    held = checker.check([Q_HIGH, Q_HIGH_SWUNG], attached=bar)
    assert {(c.link, c.body) for c in held.collisions} == {(ATTACHED, "pillar")}
    assert not checker.check([Q_HIGH], attached=None).collision_free  # not held, the bar is an obstacle
    assert checker.check([Q_HIGH], attached=bar).collision_free
    # Bounds of a convex hull are its vertices' widened by the 1 mm collision margin.
    margin = path_check.MARGIN_M
    assert checker.lowest_held_point_m(Q_HIGH, attached=bar) == pytest.approx(X_WB[2, 3] - 0.3 - margin, abs=5e-4)
    assert checker.highest_obstacle_point_m(attached=bar) == pytest.approx(0.5 + margin, abs=5e-4)  # the pillar's top
    assert checker.highest_obstacle_point_m() > X_WB[2, 3]


def test_allowances_apply_only_where_they_are_given(cell, checker):
    cell.robot.set_q(Q_LOW)
    checker.set_obstacle("object", box_corners_W(cell.robot.X_WT(), (0.02, 0.035, 0.02)))  # touching both open fingers
    cell.robot.set_q(Q_HIGH)
    fingers = ("panda_leftfinger", "panda_rightfinger")
    descent = [Q_HIGH, Q_LOW]
    assert {c.body for c in checker.check(descent).collisions} == {"object"}
    at_grasp = Allowance("object", fingers, from_fraction=0.8)  # the last fifth of the descent
    assert checker.check(descent, allowances=[at_grasp]).collision_free
    through = [Q_HIGH, Q_LOW, Q_HIGH]  # the fingers touch it half-way: not allowed there
    assert not checker.check(through, allowances=[at_grasp]).collision_free
