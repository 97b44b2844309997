"""The pose baseline's template: a category's reference instance, its keypoints, and its target pose for a task.

A pose-based pipeline states a task as the pose of one known object (paper, Sec. 5, "Keypoint
Target vs Pose Target"): here the reference instance of the category (by default the train
split's instance 0, or any asset directory) with its keypoints p_O in its own frame O, and the
pose X_WO_goal at which that instance does the task. The goal pose is made once per run, at
skill setup, and never for the object being manipulated: the task's kPAM spec is solved for the
reference's keypoints at the known pose X_WO = I (so T_action = X_WO_goal), with the
least rotation among equal-cost solutions (`MinimalRotation`: where the spec leaves the yaw free,
the template keeps its canonical heading). This is the paper's "manually specified" template
target, produced by a reproducible computation instead of by hand.
"""

from __future__ import annotations

import tempfile
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from types import MappingProxyType

import numpy as np

from kpam_bt import registry
from kpam_bt.errors import UserInputError

SPLITS = ("train", "test")


class ReferenceTargetError(UserInputError):
    """The reference instance cannot serve as the template: the task's spec has no solution for it."""


@dataclass(frozen=True)
class ReferenceSource:
    """Which instance is the template: an asset directory (`object_dir`) or the category's generated `split`/`index`."""

    split: str = "train"
    index: int = 0
    object_dir: str = ""  # an asset directory (object.yaml); overrides split and index when set

    def __post_init__(self) -> None:
        if self.split not in SPLITS:
            raise UserInputError(f"reference split: {self.split!r} is not a split ({', '.join(SPLITS)})")
        if self.index < 0:
            raise UserInputError(f"reference index: {self.index} must be >= 0")


@dataclass(frozen=True, eq=False)
class ReferenceInstance:
    """The template: its name, keypoints p_O [m] (frame O), and X_WO_goal (4x4), where it does the task.

    `goal_cost` and `goal_violation` are the spec's cost and largest constraint violation at the
    goal (the kPAM solve that defined it), so a reader can see the template meets the task.
    """

    category: str
    name: str
    keypoints_O: Mapping[str, np.ndarray]
    X_WO_goal: np.ndarray
    goal_cost: float
    goal_violation: float

    def points_O(self, names: tuple[str, ...]) -> np.ndarray:
        """(N, 3) reference keypoints in frame O, in the order of `names`."""
        return np.array([self.keypoints_O[name] for name in names])


@cache
def reference_keypoints(category: str, source: ReferenceSource) -> tuple[str, Mapping[str, np.ndarray]]:
    """The reference instance's name and keypoints (frame O, read-only), read once per process.

    A generated instance is written to a temporary folder and read back through the asset loader,
    exactly as any instance a trial spawns.
    """
    from kpam_bt.world.objects.asset import load_asset

    if source.object_dir:
        asset = load_asset(source.object_dir)
    else:
        with tempfile.TemporaryDirectory(prefix="kpam_bt_reference_") as folder:
            directory = registry.load("category", category).generate(source.split, source.index, Path(folder))
            asset = load_asset(directory)
    if asset.category != category:
        raise UserInputError(f"{asset.directory / 'object.yaml'}: category: the reference is a {asset.category}, "
                             f"the task needs a {category}")
    keypoints = {}
    for name, p_O in asset.keypoints_O.items():
        frozen = np.array(p_O, dtype=float)
        frozen.flags.writeable = False
        keypoints[name] = frozen
    return asset.name, MappingProxyType(keypoints)


def reference_instance(task, frames: Mapping[str, np.ndarray], source: ReferenceSource = ReferenceSource()) -> ReferenceInstance:
    """The template for `task` (a `kpam_bt.task.Task`) in a cell with fixture frames `frames` (name -> X_WF).

    Raises `ReferenceTargetError` when the spec has no solution for the reference's keypoints.
    """
    from kpam_bt.kpam.preference import MinimalRotation
    from kpam_bt.kpam.solver import solve_kpam

    name, keypoints_O = reference_keypoints(task.category, source)
    solution = solve_kpam(task.kpam, keypoints_O, frames=frames, preference=MinimalRotation())
    if solution.status != "optimal":
        raise ReferenceTargetError(
            f"task {task.name}: the kPAM spec gives no target pose for the reference instance {name} "
            f"({solution.message}); choose another reference instance"
        )
    X_WO_goal = solution.T_action.copy()  # the reference starts at X_WO = I
    X_WO_goal.flags.writeable = False
    return ReferenceInstance(task.category, name, keypoints_O, X_WO_goal, solution.cost, solution.max_violation)
