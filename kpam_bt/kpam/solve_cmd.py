"""`kpam-bt solve SPEC --keypoints KP.json [--fixtures FILE] [--json]`: T_action for your own keypoints.

SPEC is a task file (its kpam part is used) or a bare kPAM spec; KP.json maps keypoint names to
world-frame [x, y, z] in metres. With --json the last line is one JSON object:
{"status", "T_action" (4x4 nested list), "cost", "max_violation", "iterations", "solve_ms"}.
An infeasible spec is a result (exit 0, status "infeasible"); bad input exits 2.

Every input is checked before the solve, and the problems of all three files are reported
together. KP.json names only keypoints of the spec's category, each a list of 3 numbers within
`MAX_DISTANCE_M` of the robot's base, and gives every keypoint the spec uses. Those keypoints must
span an object's size, `OBJECT_SIZE_RANGE_M` (1 cm to 1 m): all at one point, or in millimetres,
they are an error, not a problem to solve. A result with a non-finite number is an error too.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable
from itertools import combinations
from pathlib import Path
from typing import Any

import numpy as np

from kpam_bt import registry
from kpam_bt.errors import UserInputError, choices
from kpam_bt.inputs import OBJECT_SIZE_RANGE_M, read_json, shown, vector_problem
from kpam_bt.kpam.frames import MAX_DISTANCE_M, read_fixture_poses, unused_frames
from kpam_bt.kpam.problem import KeypointsError, approach_transform, build_problem
from kpam_bt.kpam.spec import KpamSpec
from kpam_bt.task import load_kpam_spec
from kpam_bt.world.layout import fixture_frames


def _collect(problems: list[str], read: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
    """`read(*args, **kwargs)`, or None with its problems added to `problems`."""
    try:
        return read(*args, **kwargs)
    except UserInputError as error:
        problems.extend(error.problems)
        return None


def read_keypoints(path: Path, spec: KpamSpec | None) -> dict[str, np.ndarray]:
    """World keypoints from a JSON file, checked against the spec (when it loaded); raises KeypointsError."""
    name = path.name
    data = read_json(path, KeypointsError, name)
    if not isinstance(data, dict):
        raise KeypointsError(f"{name}: must map keypoint names to world [x, y, z]")
    valid = tuple(registry.load("category", spec.category).keypoint_names) if spec is not None else None
    problems, keypoints = [], {}
    for key, value in data.items():
        if valid is not None and key not in valid:
            problems.append(f"{name}: {shown(key)}: not a keypoint of {spec.category} {choices(valid)}")
            continue
        problem = vector_problem(f"{name}: {key}", value)
        if problem is None and math.dist(value, (0.0, 0.0, 0.0)) > MAX_DISTANCE_M:
            problem = f"{name}: {key}: {shown(value)} is more than {MAX_DISTANCE_M:g} m from the robot's base (world [x, y, z] in metres)"
        if problem:
            problems.append(problem)
        else:
            keypoints[key] = np.asarray(value, dtype=float)
    if spec is not None and not problems:
        missing = [k for k in spec.keypoints if k not in keypoints]
        if missing:
            problems.append(f"{name}: keypoints: missing {', '.join(missing)} (the spec uses {', '.join(spec.keypoints)})")
        else:
            problems.extend(_extent_problems(name, spec, keypoints))
    if problems:
        raise KeypointsError(problems)
    return keypoints


def _extent_problems(name: str, spec: KpamSpec, keypoints: dict[str, np.ndarray]) -> list[str]:
    """A problem when the spec's keypoints do not span a plausible object (all at one point, or millimetres)."""
    if len(spec.keypoints) < 2:
        return []
    spread_m = max(float(np.linalg.norm(keypoints[a] - keypoints[b])) for a, b in combinations(spec.keypoints, 2))
    smallest, largest = OBJECT_SIZE_RANGE_M
    if spread_m < smallest:
        return [f"{name}: keypoints: {', '.join(spec.keypoints)} lie within {1e3 * spread_m:.3g} mm of one another: "
                f"degenerate, no {spec.category} is smaller than {1e2 * smallest:g} cm"]
    if spread_m > largest:
        return [f"{name}: keypoints: {', '.join(spec.keypoints)} span {spread_m:.4g} m: no {spec.category} is larger "
                f"than {largest:g} m (keypoints are world [x, y, z] in metres, not millimetres)"]
    return []


def _matrix_text(X: np.ndarray) -> str:
    return "\n".join("  [" + ", ".join(f"{v: .6f}" for v in row) + "]" for row in X)


def main(args: argparse.Namespace) -> int:
    problems: list[str] = []
    poses = _collect(problems, read_fixture_poses, args.fixtures) if args.fixtures else {}
    frames = {**fixture_frames(), **(poses or {})}
    spec = _collect(problems, load_kpam_spec, args.spec, frame_names=frames.keys())
    if spec is not None and poses:
        problems.extend(unused_frames(poses, spec, Path(args.fixtures).name))
    keypoints_path = Path(args.keypoints)
    keypoints = _collect(problems, read_keypoints, keypoints_path, spec)
    if problems:
        raise UserInputError(problems)
    problem = build_problem(spec, frames)
    from kpam_bt.kpam.solver import solve_problem  # proxsuite: only once the inputs are known good

    try:
        solution = solve_problem(problem, keypoints)
    except KeypointsError as error:
        raise KeypointsError([f"{keypoints_path.name}: {problem}" for problem in error.problems]) from error
    numbers = [solution.cost, solution.max_violation, *solution.residuals.values(), *solution.T_action.ravel()]
    if not all(math.isfinite(number) for number in numbers):
        raise UserInputError(f"{Path(args.spec).name}, {keypoints_path.name}: the solve gave non-finite numbers "
                             f"(cost {solution.cost}, max_violation {solution.max_violation}): the inputs are "
                             f"numerically degenerate")
    print(f"status: {solution.message}")
    print(f"T_action:\n{_matrix_text(solution.T_action)}")
    if problem.approach_offset_W is not None:
        print(f"T_approach:\n{_matrix_text(approach_transform(problem, solution.T_action))}")
    print(f"cost: {solution.cost:.6g}  max_violation: {solution.max_violation:.3g}  "
          f"iterations: {solution.iterations}  solve_ms: {1e3 * solution.solve_time_s:.3f}")
    for term in problem.terms:
        print(f"  {term.describe()}: {solution.residuals[term.where]:.3g}")
    if args.json:
        print(json.dumps({
            "status": solution.status,
            "T_action": solution.T_action.tolist(),
            "cost": solution.cost,
            "max_violation": solution.max_violation,
            "iterations": solution.iterations,
            "solve_ms": 1e3 * solution.solve_time_s,
        }, allow_nan=False))
    return 0
