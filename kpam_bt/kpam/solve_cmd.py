"""`kpam-bt solve SPEC --keypoints KP.json [--fixtures FILE] [--json]`: T_action for your own keypoints.

SPEC is a task file (its kpam part is used) or a bare kPAM spec; KP.json maps keypoint names to
world-frame [x, y, z] in metres. With --json the last line is one JSON object:
{"status", "T_action" (4x4 nested list), "cost", "max_violation", "iterations", "solve_ms"}.
An infeasible spec is a result (exit 0, status "infeasible"); bad input exits 2.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from kpam_bt.kpam.frames import load_fixture_frames
from kpam_bt.kpam.problem import KeypointsError, approach_transform, build_problem
from kpam_bt.kpam.solver import solve_problem
from kpam_bt.task import load_kpam_spec


def _read_keypoints(path: Path) -> dict[str, list[float]]:
    try:
        data = json.loads(path.read_text())
    except OSError as error:
        raise KeypointsError(f"{path}: cannot be read ({error.strerror})") from error
    except json.JSONDecodeError as error:
        raise KeypointsError(f"{path.name}: not valid JSON ({error})") from error
    if not isinstance(data, dict):
        raise KeypointsError(f"{path.name}: must map keypoint names to world [x, y, z]")
    return data


def _matrix_text(X: np.ndarray) -> str:
    return "\n".join("  [" + ", ".join(f"{v: .6f}" for v in row) + "]" for row in X)


def main(args: argparse.Namespace) -> int:
    frames = load_fixture_frames(args.fixtures)
    spec = load_kpam_spec(args.spec, frame_names=frames.keys())
    problem = build_problem(spec, frames)
    keypoints_path = Path(args.keypoints)
    keypoints = _read_keypoints(keypoints_path)
    try:
        solution = solve_problem(problem, keypoints)
    except KeypointsError as error:
        raise KeypointsError([f"{keypoints_path.name}: {problem}" for problem in error.problems]) from error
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
        }))
    return 0
