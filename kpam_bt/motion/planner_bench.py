"""`kpam-bt bench planner`: our RRT-Connect against OMPL's on the same queries and the same collision checker.

The scene is the cell's known scene with every fixture (floor, table, rack, shelf, shoe rack) in
a `PathChecker`. A query is two configurations drawn within the joint limits, each collision
free, whose straight joint segment collides (the queries `plan_motion` hands to RRT-Connect when
lift-move-descend fails). Both planners check with the same `PathChecker`:

- **ours**: `rrt_connect` (PlannerConfig: 0.25 rad steps, 1500 iterations) and `shortcut` (60 attempts),
  segments checked at 0.01 rad (max over joints);
- **OMPL** (2.0): `ompl.geometric.RRTConnect` (range 0.25) through `SimpleSetup`, states checked by
  the same checker, segments discretised by OMPL's motion validator at 0.01 rad (joint-space
  length, so no joint moves more than 0.01 rad between two checks either), then
  `PathSimplifier.reduceVertices` (random shortcutting, as ours), a 30 s (wall-clock) limit. (OMPL 2.0's
  bindings cannot take a Python MotionValidator: std::bad_cast.)

Every returned path is checked again densely (0.01 rad) by the checker; a path that collides
there counts as a failure. Reported: successes, median planning time (search and shortcut; the
process's CPU time, so that other processes on the cores do not count) [ms],
median joint-space length of the path (sum of segment norms) [rad], and checker calls.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from kpam_bt.errors import UserInputError
from kpam_bt.motion.kinematics import panda_model
from kpam_bt.motion.path_check import PathChecker
from kpam_bt.motion.planner import PlannerConfig, rrt_connect, shortcut

DEFAULT_COUNT = 10
OMPL_TIME_LIMIT_S = 30.0  # wall clock (OMPL's limit); generous, so that a loaded machine does not decide
SEGMENT_STEP_RAD = 0.01

Planner = Callable[[np.ndarray, np.ndarray, PathChecker, np.random.Generator], "np.ndarray | None"]


@dataclass(frozen=True)
class PlannerRow:
    queries: int
    successes: int
    median_time_ms: float
    median_length_rad: float
    median_checks: float


def queries(checker: PathChecker, count: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """`count` (q_start, q_goal) pairs: both free, the straight segment between them not."""
    rng, limits = np.random.default_rng(seed), panda_model().arm_limits
    found: list[tuple[np.ndarray, np.ndarray]] = []
    while len(found) < count:
        q_a, q_b = limits.sample(rng, 2)
        if all(checker.check(q[None], 0.04).collision_free for q in (q_a, q_b)) and not checker.check(np.stack([q_a, q_b]), 0.04).collision_free:
            found.append((q_a, q_b))
    return found


def ours(q_start: np.ndarray, q_goal: np.ndarray, free: Callable[[np.ndarray], bool], rng: np.random.Generator) -> np.ndarray | None:
    limits, config = panda_model().arm_limits, PlannerConfig()
    path = rrt_connect(q_start, q_goal, free, limits.lower, limits.upper, rng, config)
    return None if path is None else shortcut(path, free, rng, config.shortcut_attempts)


def ompl_rrt_connect(q_start: np.ndarray, q_goal: np.ndarray, free: Callable[[np.ndarray], bool], rng: np.random.Generator) -> np.ndarray | None:
    from ompl import base, geometric, util

    util.setLogLevel(util.LogLevel.LOG_WARN)
    util.RNG.setSeed(int(rng.integers(1, 2**31)))
    limits = panda_model().arm_limits
    space = base.RealVectorStateSpace(7)
    bounds = base.RealVectorBounds(7)
    for i in range(7):
        bounds.setLow(i, float(limits.lower[i]))
        bounds.setHigh(i, float(limits.upper[i]))
    space.setBounds(bounds)
    space.setLongestValidSegmentFraction(SEGMENT_STEP_RAD / space.getMaximumExtent())
    setup = geometric.SimpleSetup(space)
    setup.setStateValidityChecker(lambda state: free(np.array([[state[i] for i in range(7)]])))
    start, goal = space.allocState(), space.allocState()
    for i in range(7):
        start[i], goal[i] = float(q_start[i]), float(q_goal[i])
    setup.setStartAndGoalStates(start, goal)
    planner = geometric.RRTConnect(setup.getSpaceInformation())
    planner.setRange(PlannerConfig().rrt_step_rad)
    setup.setPlanner(planner)
    if not setup.solve(OMPL_TIME_LIMIT_S) or not setup.haveExactSolutionPath():
        return None
    path = setup.getSolutionPath()
    setup.getPathSimplifier().reduceVertices(path)
    return np.array([[path.getState(k)[i] for i in range(7)] for k in range(path.getStateCount())])


PLANNERS = {"ours (kpam_bt.motion.planner.rrt_connect + shortcut)": ours, "OMPL 2.0 RRTConnect + reduceVertices": ompl_rrt_connect}


def measure(planner: Callable, problems: list, checker: PathChecker, seed: int) -> PlannerRow:
    rng = np.random.default_rng(seed)
    times_ms, lengths, checks, successes = [], [], [], 0
    for q_start, q_goal in problems:
        calls = [0]

        def free(path: np.ndarray) -> bool:
            calls[0] += 1
            return checker.check(path, 0.04).collision_free

        start = time.process_time()
        path = planner(q_start, q_goal, free, rng)
        times_ms.append(1e3 * (time.process_time() - start))
        checks.append(calls[0])
        if path is not None and np.allclose(path[0], q_start) and np.allclose(path[-1], q_goal):
            if checker.check(path, 0.04, max_step_rad=SEGMENT_STEP_RAD).collision_free:
                successes += 1
                lengths.append(float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()))
    median_length = float(np.median(lengths)) if lengths else float("nan")
    return PlannerRow(len(problems), successes, float(np.median(times_ms)), median_length, float(np.median(checks)))


def main(args: argparse.Namespace) -> int:
    from kpam_bt.world.cell import Cell
    from kpam_bt.world.layout import FIXTURE_NAMES
    from kpam_bt.world.sim_robot import SimRobot

    count = DEFAULT_COUNT if args.count is None else args.count
    if count < 1:
        raise UserInputError(f"--count: must be at least 1 for the planner benchmark (got {count})")
    with Cell.build(fixtures=FIXTURE_NAMES) as cell, PathChecker(SimRobot(cell)) as checker:
        problems = queries(checker, count, args.seed)
        rows = {name: measure(planner, problems, checker, args.seed) for name, planner in PLANNERS.items()}
    print(f"| planner ({count} queries, the cell's fixtures) | solved | median CPU time [ms] | median length [rad] | median checker calls |")
    print("|---|---|---|---|---|")
    for name, row in rows.items():
        print(f"| {name} | {row.successes}/{row.queries} | {row.median_time_ms:.0f} | {row.median_length_rad:.2f} | {row.median_checks:.0f} |")
    if args.json:
        print(json.dumps({name: asdict(row) for name, row in rows.items()}))
    return 0
