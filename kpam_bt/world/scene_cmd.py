"""`kpam-bt scene TASK --seed N --rerun FILE.rrd [--object DIR]`: build a task's cell with one object and record it.

The object is the asset directory given, or else the seed's test-split instance of the task's
category, generated into a temporary folder. It is dropped in the start area in the task's start
pose and settles; then both cameras render (with depth noise), the wrist depth is back-projected
to a world point cloud, and everything goes into the recording (see kpam_bt/viz/recorder.py).
--seed and --rerun are checked before any work, as for `kpam-bt run`.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from kpam_bt.eval.trial import trial_asset
from kpam_bt.eval.trial_cmd import check_flags
from kpam_bt.perception.pointcloud import backproject
from kpam_bt.registry import category_keypoints
from kpam_bt.task import Task, load_task
from kpam_bt.viz.recorder import Recorder
from kpam_bt.world.cell import CAMERA_NAMES, Cell
from kpam_bt.world.objects.asset import ObjectAsset


def record_scene(task: Task, asset: ObjectAsset, seed: int, rerun_path: Path) -> None:
    """Build the cell for task with asset dropped in it (seeded), render both cameras, write the recording."""
    with Cell.build(fixtures=task.scene.fixtures, noise_seed=seed) as cell, Recorder(rerun_path, category_keypoints()) as recorder:
        X_WO = cell.drop_object(asset, np.random.default_rng(seed), pose=task.scene.object_pose)
        recorder.set_time(tick=0, sim_time_s=cell.sim_time_s)
        for name in task.scene.fixtures:
            recorder.log_fixture(name, cell.client, cell.bodies[name])
        recorder.log_fixture("table", cell.client, cell.bodies["table"])
        recorder.log_robot(cell.robot)
        recorder.log_object(asset.name, cell.client, cell.bodies["object"], X_WO, asset.category, asset.keypoints_O)
        observations = {camera: cell.capture(camera) for camera in CAMERA_NAMES}
        for observation in observations.values():
            recorder.log_observation(observation)
        wrist = observations["wrist"]
        valid = wrist.depth > 0
        recorder.log_points("wrist", backproject(wrist.depth, wrist.K, wrist.X_WC, valid), wrist.rgb[valid])


def main(args: argparse.Namespace) -> int:
    check_flags(args)
    task = load_task(args.task)
    rerun_path = Path(args.rerun_path)
    with tempfile.TemporaryDirectory(prefix="kpam_bt_scene_") as scratch:
        asset = trial_asset(task, args.seed, args.object_dir or None, Path(scratch))
        record_scene(task, asset, args.seed, rerun_path)
    print(f"kpam-bt scene: wrote {rerun_path} ({task.name}, {asset.name}, seed {args.seed})")
    return 0
