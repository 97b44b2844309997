"""The coal self-collision checker: the right pairs, home free, a folded arm caught, pybullet agreeing."""

from __future__ import annotations

import numpy as np
import pybullet
import pytest

from kpam_bt.motion.kinematics import ARM_JOINT_NAMES, Q_HOME, panda_model
from kpam_bt.motion.self_collision import self_collision_checker

Q_FOLDED = np.array([0.0, -0.3, 0.0, -3.05, 0.0, 0.2, 0.8])
CHAIN = [f"panda_link{i}" for i in range(8)]


def test_only_adjacent_links_and_the_touching_fingers_are_ignored():
    checker = self_collision_checker()
    adjacent = {(a, b) for a, b in zip(CHAIN, CHAIN[1:])}
    adjacent |= {("panda_link6", "panda_hand")}
    adjacent |= {(link, finger) for link in ("panda_link7", "panda_hand") for finger in ("panda_leftfinger", "panda_rightfinger")}
    assert set(checker.ignored_pairs) == adjacent | {("panda_leftfinger", "panda_rightfinger")}
    # 11 bodies, 55 pairs; link 7 and the hand share a joint (never paired), 13 ignored
    assert len(checker.checked_pairs) == 55 - 1 - 13
    assert ("panda_link2", "panda_hand") in checker.checked_pairs


@pytest.mark.parametrize("width_m", [0.0, 0.08])
def test_home_is_collision_free(width_m):
    checker = self_collision_checker()
    assert not checker.in_collision(Q_HOME, width_m)
    assert checker.colliding_pairs(Q_HOME, width_m) == []


def test_folded_arm_is_caught_and_pybullet_agrees():
    checker = self_collision_checker()
    assert checker.in_collision(Q_FOLDED)
    pairs = checker.colliding_pairs(Q_FOLDED)
    assert ("panda_link2", "panda_hand") in pairs
    client = pybullet.connect(pybullet.DIRECT)
    try:
        body = pybullet.loadURDF(str(panda_model().urdf_path), useFixedBase=True, physicsClientId=client)
        infos = [pybullet.getJointInfo(body, i, physicsClientId=client) for i in range(pybullet.getNumJoints(body, physicsClientId=client))]
        links = {info[12].decode(): info[0] for info in infos} | {"panda_link0": -1}
        joints = {info[1].decode(): info[0] for info in infos}

        def distance_m(q, link_a, link_b):
            for name, angle in zip(ARM_JOINT_NAMES, q):
                pybullet.resetJointState(body, joints[name], angle, physicsClientId=client)
            points = pybullet.getClosestPoints(
                body, body, 2.0, linkIndexA=links[link_a], linkIndexB=links[link_b], physicsClientId=client
            )
            return min(point[8] for point in points)

        for pair in pairs:
            assert distance_m(Q_FOLDED, *pair) < 0.0, pair
        assert min(distance_m(Q_HOME, *pair) for pair in checker.checked_pairs) > 0.01
    finally:
        pybullet.disconnect(physicsClientId=client)


def test_every_link_collides_as_the_convex_hull_of_its_mesh():
    """Far out along any direction, a probe is as far from a link's shape as from the plane through its
    mesh's farthest vertex (a shape made of a non-convex mesh's own triangles gets its supports wrong:
    link 6 came out 13 cm short), in the self-collision checker and the path checker (1 mm margin)."""
    import coal

    from kpam_bt.motion import path_check

    far_m = 100.0
    directions = np.random.default_rng(0).normal(size=(40, 3))
    directions /= np.linalg.norm(directions, axis=1)[:, None]
    probe = coal.Sphere(1e-3)
    for geometry_model, margin_m in ((self_collision_checker().geometry_model, 0.0), (path_check._panda_hulls(), path_check.MARGIN_M)):
        for link in geometry_model.geometryObjects:
            with open(link.meshPath) as mesh:
                vertices = np.array([[float(x) for x in line.split()[1:4]] for line in mesh if line.startswith("v ")])
            for d in directions:
                distance = coal.distance(
                    link.geometry, coal.Transform3s(), probe, coal.Transform3s(np.eye(3), far_m * d), coal.DistanceRequest(), coal.DistanceResult()
                )
                assert distance == pytest.approx(far_m - 1e-3 - np.max(vertices @ d) - margin_m, abs=1e-3), link.name
