"""`kpam-bt bench path_check`: today's checker (its own pybullet client) against coal through Pinocchio's
GeometryModel, on the same configurations.

The scene is the cell's known scene with every fixture (floor, table, rack, shelf, shoe rack).
The question asked of both, per configuration: is any link of the arm or the hand (panda_link0,
which stands on the table, excluded) closer than the checker's margin (5 mm) to an obstacle?
(Self-collision and held objects are left out of both.)

- **pybullet**: `PathChecker.check(q[None])` with `check_self_collision=False`: getClosestPoints
  against each obstacle body on the checker's client.
- **coal**: the Panda URDF's collision meshes loaded by `pin.buildGeomFromUrdf`, each replaced by
  its convex hull (what pybullet collides for a URDF mesh), the fixtures' boxes and cylinders
  from `kpam_bt.world.fixtures` (the same parts the checker's bodies are made of), one collision
  pair per (link, obstacle) with the margin as security margin, `pin.computeCollisions` stopping at
  the first pair in collision.

Configurations: `--count` (default 2000), ten evenly spaced along each of `--count` / 10 straight
joint segments between configurations drawn within the limits (so that many lie near an obstacle's
surface, where the two could differ), with the fingers 4 cm open. Reported: agreement (the same verdict), the disagreements either way, and the median time
per configuration [us]; the median over the configurations both call free, too (a free
configuration is the expensive one: every pair is checked).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass

import numpy as np

from kpam_bt.errors import UserInputError
from kpam_bt.motion.kinematics import panda_model, panda_urdf_path
from kpam_bt.motion.path_check import PathCheckConfig, PathChecker
from kpam_bt.world.fixtures import FIXTURE_PARTS, Part, _box, table_parts

DEFAULT_COUNT = 2000
FINGER_WIDTH_M = 0.04


@dataclass(frozen=True)
class CheckRow:
    configurations: int
    in_collision: int
    median_us: float
    median_free_us: float


class CoalScene:
    """The Panda's collision meshes (convex hulls) and the known scene's parts in one Pinocchio GeometryModel."""

    def __init__(self, layout, fixtures: tuple[str, ...], margin_m: float):
        import coal
        import pinocchio as pin

        self.pin = pin
        panda = panda_model()
        self.model = panda.model
        urdf = panda_urdf_path()
        self.geometry = pin.buildGeomFromUrdf(self.model, str(urdf), pin.GeometryType.COLLISION, package_dirs=[str(urdf.parent)])
        for link in self.geometry.geometryObjects:
            link.geometry.buildConvexHull(True, "Qt")
            link.geometry = link.geometry.convex
        robot = [i for i, g in enumerate(self.geometry.geometryObjects) if not g.name.startswith("panda_link0")]
        floor = _box(np.array([0.0, 0.0, -layout.table.height_m - 0.05]), (6.0, 6.0, 0.1))
        parts = [floor, *table_parts(layout), *(part for name in fixtures for part in FIXTURE_PARTS[name](layout))]
        obstacles = [self.geometry.addGeometryObject(self._obstacle(f"obstacle_{k}", part, coal)) for k, part in enumerate(parts)]
        for i in robot:
            for j in obstacles:
                self.geometry.addCollisionPair(pin.CollisionPair(i, j))
        self.data = self.model.createData()
        self.geometry_data = pin.GeometryData(self.geometry)
        for request in self.geometry_data.collisionRequests:
            request.security_margin = margin_m
        self._q = pin.neutral(self.model)
        self._arm = np.array([self.model.idx_qs[j] for j in panda.arm_joint_ids])
        self._fingers = np.array([self.model.idx_qs[j] for j in panda.finger_joint_ids])

    def _obstacle(self, name: str, part: Part, coal):
        shape = coal.Box(*(2.0 * np.asarray(part.half_extents_m))) if part.half_extents_m else coal.Cylinder(part.cylinder_radius_m, part.cylinder_length_m)
        return self.pin.GeometryObject(name, 0, self.pin.SE3(part.X_WP), shape)

    def free(self, q_arm: np.ndarray, finger_width_m: float) -> bool:
        self._q[self._arm] = q_arm
        self._q[self._fingers] = 0.5 * finger_width_m
        return not self.pin.computeCollisions(self.model, self.data, self.geometry, self.geometry_data, self._q, True)


def _timed(check, configurations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    verdicts, times_us = [], []
    for q in configurations:
        start = time.perf_counter()
        verdicts.append(check(q))
        times_us.append(1e6 * (time.perf_counter() - start))
    return np.array(verdicts), np.array(times_us)


def main(args: argparse.Namespace) -> int:
    from kpam_bt.world.cell import Cell
    from kpam_bt.world.layout import FIXTURE_NAMES
    from kpam_bt.world.sim_robot import SimRobot

    count = DEFAULT_COUNT if args.count is None else args.count
    if count < 1:
        raise UserInputError(f"--count: must be at least 1 for the path_check benchmark (got {count})")
    ends = panda_model().arm_limits.sample(np.random.default_rng(args.seed), 2 * max(1, count // 10))
    configurations = np.concatenate([np.linspace(a, b, 10) for a, b in zip(ends[0::2], ends[1::2])])[:count]
    config = PathCheckConfig(check_self_collision=False)
    with Cell.build(fixtures=FIXTURE_NAMES) as cell, PathChecker(SimRobot(cell), config) as checker:
        coal_scene = CoalScene(cell.layout, FIXTURE_NAMES, config.margin_m)
        ours, ours_us = _timed(lambda q: checker.check(q[None], FINGER_WIDTH_M).collision_free, configurations)
    theirs, theirs_us = _timed(lambda q: coal_scene.free(q, FINGER_WIDTH_M), configurations)
    both_free = ours & theirs
    count = len(configurations)
    rows = {
        "pybullet (PathChecker, today)": CheckRow(count, int((~ours).sum()), float(np.median(ours_us)), float(np.median(ours_us[both_free]))),
        "coal (Pinocchio GeometryModel)": CheckRow(count, int((~theirs).sum()), float(np.median(theirs_us)), float(np.median(theirs_us[both_free]))),
    }
    agreement = {
        "agree": int((ours == theirs).sum()),
        "only_pybullet_collides": int((~ours & theirs).sum()),
        "only_coal_collides": int((ours & ~theirs).sum()),
    }
    print(f"| checker ({count} configurations, 5 mm margin) | in collision | median per configuration [us] | median, free ones [us] |")
    print("|---|---|---|---|")
    for name, row in rows.items():
        print(f"| {name} | {row.in_collision} | {row.median_us:.0f} | {row.median_free_us:.0f} |")
    print(
        f"agreement: {agreement['agree']}/{count}; only pybullet collides: {agreement['only_pybullet_collides']}, "
        f"only coal collides: {agreement['only_coal_collides']}"
    )
    if args.json:
        print(json.dumps({"rows": {name: asdict(row) for name, row in rows.items()}, "agreement": agreement}))
    return 0
