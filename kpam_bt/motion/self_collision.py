"""Self-collision of the Panda, checked with coal on the URDF's collision meshes through Pinocchio.

Each link's collision mesh is replaced by its convex hull -- the shape pybullet collides a mesh
link with, so the checker and the simulator agree -- which also makes a check cheap (GJK, tens of
microseconds for every pair). Pairs that never tell anything are left out:

- adjacent links (a joint between them, or fixed to the same joint, such as link 7 and the hand):
  their hulls overlap at the joint by construction;
- pairs already in contact at the home configuration with the fingers closed (the two fingers).

Both lists are gathered first and removed afterwards (removing while iterating the live pair list
would skip and remove the wrong pairs). Loading the meshes takes about a second;
`self_collision_checker()` builds the checker once per process.
"""

from __future__ import annotations

import functools

import numpy as np
import pinocchio as pin

from kpam_bt.motion.kinematics import Q_HOME, PandaModel, panda_model


class SelfCollisionChecker:
    """Which of the Panda's link pairs overlap at a configuration (7 arm angles and a finger width)."""

    def __init__(self, panda: PandaModel):
        self.panda = panda
        urdf = panda.urdf_path
        self.geometry_model = pin.buildGeomFromUrdf(
            panda.model, str(urdf), pin.GeometryType.COLLISION, package_dirs=str(urdf.parent)
        )
        for geometry in self.geometry_model.geometryObjects:
            geometry.geometry.buildConvexHull(True, "Qt")  # buildConvexRepresentation keeps every vertex of a non-convex mesh: wrong supports
            geometry.geometry = geometry.geometry.convex
        self.geometry_model.addAllCollisionPairs()
        # (first, second) index pairs, copied out: the live list's elements move as pairs are removed
        adjacent = [pair for pair in self._pair_indices() if self._adjacent(pair)]
        self._remove(adjacent)
        self.geometry_data = pin.GeometryData(self.geometry_model)
        self._compute(Q_HOME, 0.0, stop_at_first=False)
        results = self.geometry_data.collisionResults
        touching_at_home = [pair for index, pair in enumerate(self._pair_indices()) if results[index].isCollision()]
        self._remove(touching_at_home)
        self.geometry_data = pin.GeometryData(self.geometry_model)
        self.ignored_pairs: tuple[tuple[str, str], ...] = tuple(self._names(pair) for pair in adjacent + touching_at_home)
        self.checked_pairs: tuple[tuple[str, str], ...] = tuple(self._names(pair) for pair in self._pair_indices())

    def _pair_indices(self) -> list[tuple[int, int]]:
        return [(pair.first, pair.second) for pair in self.geometry_model.collisionPairs]

    def _adjacent(self, pair: tuple[int, int]) -> bool:
        objects, parents = self.geometry_model.geometryObjects, self.panda.model.parents
        a, b = objects[pair[0]].parentJoint, objects[pair[1]].parentJoint
        return a == b or parents[a] == b or parents[b] == a

    def _remove(self, pairs: list[tuple[int, int]]) -> None:
        for first, second in pairs:
            self.geometry_model.removeCollisionPair(pin.CollisionPair(first, second))

    def _names(self, pair: tuple[int, int]) -> tuple[str, str]:
        frames, objects = self.panda.model.frames, self.geometry_model.geometryObjects
        return frames[objects[pair[0]].parentFrame].name, frames[objects[pair[1]].parentFrame].name

    def _compute(self, q_arm: np.ndarray, finger_width_m: float, stop_at_first: bool) -> bool:
        q = self.panda.full_configuration(q_arm, finger_width_m)
        return bool(
            pin.computeCollisions(
                self.panda.model, self.panda.data, self.geometry_model, self.geometry_data, q, stop_at_first
            )
        )

    def colliding_pairs(self, q_arm: np.ndarray, finger_width_m: float = 0.0) -> list[tuple[str, str]]:
        """Every checked link pair that overlaps at this configuration, as (link, link) names."""
        self._compute(q_arm, finger_width_m, stop_at_first=False)
        results = self.geometry_data.collisionResults
        return [name for index, name in enumerate(self.checked_pairs) if results[index].isCollision()]

    def in_collision(self, q_arm: np.ndarray, finger_width_m: float = 0.0) -> bool:
        """Whether any checked pair overlaps (stops at the first)."""
        return self._compute(q_arm, finger_width_m, stop_at_first=True)


@functools.cache
def self_collision_checker() -> SelfCollisionChecker:
    """The process-wide checker for the Panda model (built on first use)."""
    return SelfCollisionChecker(panda_model())
