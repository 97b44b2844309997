"""`kpam-bt bench path_check`: the path checker (coal through Pinocchio's GeometryModel) against pybullet's
own distance query on the same scene and configurations.

The scene is the cell's known scene with every fixture (floor, table, rack, shelf, shoe rack).
The question asked of both, per configuration: is any link of the arm or the hand (panda_link0,
which stands on the table, excluded) closer than the checker's margin (5 mm) to an obstacle?
(Self-collision and held objects are left out of both.)

- **coal**: `PathChecker.check(q[None])` with `check_self_collision=False`: the Panda's collision
  meshes as convex hulls and the fixtures' boxes and cylinders, each as pybullet collides it (its
  1 mm margin), one `pin.computeCollisions` pass stopping at the first pair within the margin.
- **pybullet**: the reference, what the checker was before: its own DIRECT client with the Panda
  URDF and the fixtures' bodies from `kpam_bt.world.fixtures` (the cell's own), getClosestPoints
  against each obstacle body.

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
import pybullet as p

from kpam_bt.errors import UserInputError
from kpam_bt.motion.kinematics import panda_model
from kpam_bt.motion.path_check import PathCheckConfig, PathChecker
from kpam_bt.world.fixtures import create_fixture, create_floor, create_table
from kpam_bt.world.robot import ARM_JOINTS, Robot

DEFAULT_COUNT = 2000
FINGER_WIDTH_M = 0.04


@dataclass(frozen=True)
class CheckRow:
    configurations: int
    in_collision: int
    median_us: float
    median_free_us: float


class PybulletScene:
    """The Panda and the known scene's bodies on a pybullet DIRECT client of their own."""

    def __init__(self, layout, fixtures: tuple[str, ...], margin_m: float):
        self.client = p.connect(p.DIRECT)
        self.robot = Robot.load(self.client)
        self.obstacles = [create_floor(self.client, layout), create_table(self.client, layout)]
        self.obstacles += [create_fixture(self.client, name, layout) for name in fixtures]
        self.margin_m = margin_m

    def close(self) -> None:
        p.disconnect(physicsClientId=self.client)

    def free(self, q_arm: np.ndarray, finger_width_m: float) -> bool:
        for joint, angle in zip(ARM_JOINTS, q_arm):
            p.resetJointState(self.robot.body, joint, float(angle), 0.0, physicsClientId=self.client)
        self.robot.set_gripper_width(finger_width_m)
        return not any(
            c[3] >= 0  # the base on the table is not checked
            for body in self.obstacles
            for c in p.getClosestPoints(self.robot.body, body, self.margin_m, physicsClientId=self.client)
        )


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
        reference = PybulletScene(cell.layout, FIXTURE_NAMES, config.margin_m)
        try:
            theirs, theirs_us = _timed(lambda q: reference.free(q, FINGER_WIDTH_M), configurations)
        finally:
            reference.close()
        ours, ours_us = _timed(lambda q: checker.check(q[None], FINGER_WIDTH_M).collision_free, configurations)
    both_free = ours & theirs
    count = len(configurations)
    rows = {
        "coal (PathChecker)": CheckRow(count, int((~ours).sum()), float(np.median(ours_us)), float(np.median(ours_us[both_free]))),
        "pybullet (getClosestPoints, the reference)": CheckRow(count, int((~theirs).sum()), float(np.median(theirs_us)), float(np.median(theirs_us[both_free]))),
    }
    agreement = {
        "agree": int((ours == theirs).sum()),
        "only_pybullet_collides": int((ours & ~theirs).sum()),
        "only_coal_collides": int((~ours & theirs).sum()),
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
