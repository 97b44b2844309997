"""``python -m kpam_bt_pose_baseline.compare [TASK] [--count N]``: where kPAM and the pose baseline put test instances.

For each of the first N test instances of the task's category (generated, exact keypoints), the
distance [mm] from every keypoint the spec gives a point target to that target after T_action,
for kPAM (`solve_problem`), the rigid and the scaled pose baseline. The instance starts at the
identity pose: both methods commute with a rigid motion of the start, so the pose is immaterial.
No simulator: this isolates the target representation (the paper, Sec. 5) from grasping and motion.
"""

from __future__ import annotations

import argparse
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kpam_bt import registry
from kpam_bt.kpam.problem import build_problem
from kpam_bt.kpam.solver import solve_problem
from kpam_bt.kpam.spec import PointToPoint
from kpam_bt.task import load_task
from kpam_bt.transforms import transform_points
from kpam_bt.world.layout import fixture_frames
from kpam_bt.world.objects.asset import load_asset
from kpam_bt_pose_baseline.reference import reference_instance
from kpam_bt_pose_baseline.solution import pose_baseline_action

METHODS = ("kpam", "pose", "pose_scaled")


@dataclass(frozen=True)
class Placement:
    """One instance placed by one method: each point-targeted keypoint's distance to its target [m]."""

    instance: str
    tags: tuple[str, ...]
    method: str  # one of METHODS
    off_target_m: dict[str, float]
    scale: float  # the baseline's fitted scale (1.0 for kPAM and the rigid fit)


def compare(task_name: str, count: int) -> list[Placement]:
    """Every method on the first `count` test instances of `task_name`'s category."""
    task = load_task(task_name)
    frames = fixture_frames()
    problem = build_problem(task.kpam, frames)
    reference = reference_instance(task, frames)
    targets_W = {
        f"{term.where} {term.keypoint}": (term.keypoint, transform_points(frames[term.frame], term.target))
        for term in task.kpam.terms
        if isinstance(term, PointToPoint)
    }
    placements = []
    with tempfile.TemporaryDirectory() as folder:
        category = registry.load("category", task.category)
        for index in range(count):
            asset = load_asset(category.generate("test", index, Path(folder)))
            keypoints_W = asset.keypoints_O  # at X_WO = I
            weights = {name: 1.0 for name in keypoints_W if name in reference.keypoints_O}
            solutions = {
                "kpam": solve_problem(problem, keypoints_W),
                "pose": pose_baseline_action(reference, problem, keypoints_W, weights),
                "pose_scaled": pose_baseline_action(reference, problem, keypoints_W, weights, with_scale=True),
            }
            for method, solution in solutions.items():
                off = {
                    label: float(np.linalg.norm(transform_points(solution.T_action, keypoints_W[name]) - target_W))
                    for label, (name, target_W) in targets_W.items()
                }
                placements.append(Placement(asset.name, asset.tags, method, off, getattr(solution, "scale", 1.0)))
    return placements


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m kpam_bt_pose_baseline.compare", description=__doc__.splitlines()[0])
    parser.add_argument("task", nargs="?", default="mug_on_rack", help="a shipped task name or a task YAML file")
    parser.add_argument("--count", type=int, default=10, help="test instances to place")
    args = parser.parse_args(argv)
    placements = compare(args.task, args.count)
    labels = list(placements[0].off_target_m)
    print(f"{args.task}: distance to target after T_action [mm]")
    print(" | ".join(["instance", "tags", "method", *labels, "scale"]))
    for placement in placements:
        distances = [f"{1000 * placement.off_target_m[label]:.1f}" for label in labels]
        print(" | ".join([placement.instance, ",".join(placement.tags), placement.method, *distances, f"{placement.scale:.3f}"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
