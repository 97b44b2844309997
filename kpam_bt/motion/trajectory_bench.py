"""`kpam-bt bench trajectory`: the trajectory timings side by side on the same paths.

Two kinds of path, as the motion layer makes them (seeded, `--count` of each, `--seed`):

- **lines**: the joint paths of 10 cm straight tool lines (`plan_cartesian_line`, IK every 5 mm)
  from configurations drawn within the joint limits, in random directions; timed at the speed
  fractions the lines run at (0.25 near contact, 0.5 retreating). One trapezoid over the whole
  spline (what every line got before) against TOPP-RA (toppra, `kpam_bt.motion.time_optimal`).
  ruckig's community version times state to state; a path through waypoints goes through its
  cloud API, so it has no row here.
- **moves**: straight joint-space moves between two configurations drawn within the limits, at
  rest at both ends (direct moves), at speed fraction 0.8: the trapezoid, TOPP-RA on the same
  segment, and ruckig with phase synchronisation (every joint on the straight line) under the
  same velocity and acceleration limits and the Panda datasheet's jerk limits.

Per timing: the median duration, the median compute time per path (the process's CPU time, so
that other processes on the cores do not count) [ms], and the worst ratio of
a joint's measured velocity and acceleration (sampled at 1 ms, acceleration by finite
differences of the velocity) to its limit (at most 1 means the limits hold).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from kpam_bt.errors import UserInputError
from kpam_bt.motion.cartesian import CartesianPathError, plan_cartesian_line
from kpam_bt.motion.kinematics import TOOL_FRAME, panda_model
from kpam_bt.motion.trajectory import (
    JointSpeedLimits,
    panda_speed_limits,
    trajectory_along_path,
    trajectory_through_waypoints,
)

DEFAULT_COUNT = 30
LINE_LENGTH_M = 0.10
LINE_SPEED_FRACTIONS = (0.25, 0.5)
MOVE_SPEED_FRACTION = 0.8
PANDA_JERK_LIMITS_RAD_S3 = (7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0)  # Franka's datasheet
SAMPLE_DT_S = 1e-3

# A timing maps (path (N, 7), limits, speed fraction) to sample(t) -> (q, qd) and its duration.
Timed = tuple[Callable[[float], tuple[np.ndarray, np.ndarray]], float]


@dataclass(frozen=True)
class TimingRow:
    paths: int
    median_duration_s: float
    median_compute_ms: float
    worst_velocity_ratio: float  # max over paths, joints and samples of |qd| / limit
    worst_acceleration_ratio: float


def random_lines(count: int, seed: int) -> list[np.ndarray]:
    """Joint paths of `count` 10 cm tool lines that IK can follow, from random configurations in random directions."""
    panda, rng = panda_model(), np.random.default_rng(seed)
    lines: list[np.ndarray] = []
    while len(lines) < count:
        q = panda.arm_limits.sample(rng, 1)[0]
        X_start = panda.fk(q, TOOL_FRAME)
        X_goal = X_start.copy()
        direction = rng.normal(size=3)
        X_goal[:3, 3] += LINE_LENGTH_M * direction / np.linalg.norm(direction)
        try:
            lines.append(plan_cartesian_line(X_start, X_goal, q, TOOL_FRAME).q)
        except CartesianPathError:
            continue
    return lines


def random_moves(count: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    limits = panda_model().arm_limits
    return [limits.sample(rng, 2) for _ in range(count)]


def _ruckig(path: np.ndarray, limits: JointSpeedLimits) -> Timed:
    import ruckig

    planner = ruckig.Ruckig(7)
    problem = ruckig.InputParameter(7)
    problem.current_position, problem.target_position = path[0].tolist(), path[-1].tolist()
    problem.max_velocity, problem.max_acceleration = list(limits.velocity_rad_s), list(limits.acceleration_rad_s2)
    problem.max_jerk = list(PANDA_JERK_LIMITS_RAD_S3)
    problem.synchronization = ruckig.Synchronization.Phase
    trajectory = ruckig.Trajectory(7)
    planner.calculate(problem, trajectory)

    def sample(t: float) -> tuple[np.ndarray, np.ndarray]:
        q, qd, _ = trajectory.at_time(min(t, trajectory.duration))
        return np.array(q), np.array(qd)

    return sample, trajectory.duration


def _ours(build: Callable[..., object]) -> Callable[[np.ndarray, JointSpeedLimits, float], Timed]:
    def timed(path: np.ndarray, limits: JointSpeedLimits, speed_fraction: float) -> Timed:
        trajectory = build(path, limits, speed_fraction)
        return trajectory.sample, trajectory.duration_s

    return timed


TIMINGS: dict[str, dict[str, Callable[[np.ndarray, JointSpeedLimits, float], Timed]]] = {
    "lines": {
        "one trapezoid (before)": _ours(lambda q, lim, f: trajectory_along_path(q, lim, f, timing="trapezoid")),
        "TOPP-RA (toppra)": _ours(trajectory_along_path),
    },
    "moves": {
        "trapezoid": _ours(trajectory_through_waypoints),
        "TOPP-RA (toppra)": _ours(lambda q, lim, f: trajectory_along_path(np.linspace(q[0], q[-1], 5), lim, f)),
        "ruckig (phase-synchronised, jerk-limited)": lambda q, lim, f: _ruckig(q, lim.scaled(f)),
    },
}


def measure(paths: list[np.ndarray], timing: Callable, limits: JointSpeedLimits, speed_fraction: float) -> TimingRow:
    scaled = limits.scaled(speed_fraction)
    v_lim, a_lim = np.array(scaled.velocity_rad_s), np.array(scaled.acceleration_rad_s2)
    durations, compute_ms, v_ratio, a_ratio = [], [], 0.0, 0.0
    for path in paths:
        start = time.process_time()
        sample, duration = timing(path, limits, speed_fraction)
        compute_ms.append(1e3 * (time.process_time() - start))
        durations.append(duration)
        qd = np.array([sample(t)[1] for t in np.arange(0.0, duration + SAMPLE_DT_S, SAMPLE_DT_S)])
        v_ratio = max(v_ratio, float(np.max(np.abs(qd) / v_lim)))
        a_ratio = max(a_ratio, float(np.max(np.abs(np.diff(qd, axis=0)) / SAMPLE_DT_S / a_lim)))
    return TimingRow(len(paths), float(np.median(durations)), float(np.median(compute_ms)), v_ratio, a_ratio)


def main(args: argparse.Namespace) -> int:
    count = DEFAULT_COUNT if args.count is None else args.count
    if count < 1:
        raise UserInputError(f"--count: must be at least 1 for the trajectory benchmark (got {count})")
    limits = panda_speed_limits()
    cases = [("lines", f, random_lines(count, args.seed)) for f in LINE_SPEED_FRACTIONS]
    cases.append(("moves", MOVE_SPEED_FRACTION, random_moves(count, args.seed)))
    report = []
    print("| paths | speed fraction | timing | median duration [s] | median CPU [ms] | max v / limit | max a / limit |")
    print("|---|---|---|---|---|---|---|")
    for kind, fraction, paths in cases:
        for name, timing in TIMINGS[kind].items():
            row = measure(paths, timing, limits, fraction)
            report.append({"paths": kind, "speed_fraction": fraction, "timing": name, **asdict(row)})
            print(
                f"| {count} {kind} | {fraction:g} | {name} | {row.median_duration_s:.2f} | {row.median_compute_ms:.2f} | "
                f"{row.worst_velocity_ratio:.3f} | {row.worst_acceleration_ratio:.3f} |"
            )
    if args.json:
        print(json.dumps({"rows": report}))
    return 0
