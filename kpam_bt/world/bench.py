"""`kpam-bt bench cell [--count N] [--seed S] [--json]`: building the cell and rendering, medians.

Per repetition: build the cell for mug_on_rack with one test mug added (the cost every trial pays
first), then one 640x480 RGB-D capture of each camera with depth noise, and one 320x240 wrist
capture (the resolution trials grasp from). With --json the last line is
``{"build_with_object_ms", "render_640x480_ms": {CAMERA: ms}, "render_320x240_wrist_ms", "count"}``
(medians).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from kpam_bt import registry
from kpam_bt.errors import UserInputError

DEFAULT_COUNT = 9


def _ms(start_s: float) -> float:
    return 1000.0 * (time.perf_counter() - start_s)


def main(args: argparse.Namespace) -> int:
    from kpam_bt.world.camera import CameraConfig, CameraIntrinsics
    from kpam_bt.world.cell import Cell
    from kpam_bt.world.objects.asset import load_asset

    count = DEFAULT_COUNT if args.count is None else args.count
    if count < 1:
        raise UserInputError(f"--count {count}: must be at least 1")
    small = {"wrist": CameraConfig(intrinsics=CameraIntrinsics.from_fov(320, 240, 42.5))}
    build, render, render_small = [], {"wrist": [], "fixed": []}, []
    with tempfile.TemporaryDirectory(prefix="kpam_bt_bench_") as scratch:
        asset = load_asset(registry.load("category", "mug").generate("test", args.seed, Path(scratch)))
        X_WO = np.eye(4)
        X_WO[:3, 3] = [0.5, 0.05, 0.001]
        for i in range(count):
            start_s = time.perf_counter()
            with Cell.build(fixtures=("rack",), noise_seed=i) as cell:
                cell.add_object(asset, X_WO)
                build.append(_ms(start_s))
                for camera in render:
                    start_s = time.perf_counter()
                    cell.capture(camera)
                    render[camera].append(_ms(start_s))
            with Cell.build(fixtures=("rack",), camera_configs=small, noise_seed=i) as cell:
                cell.add_object(asset, X_WO)
                start_s = time.perf_counter()
                cell.capture("wrist")
                render_small.append(_ms(start_s))
    report = {
        "build_with_object_ms": statistics.median(build),
        "render_640x480_ms": {camera: statistics.median(v) for camera, v in render.items()},
        "render_320x240_wrist_ms": statistics.median(render_small),
        "count": count,
    }
    print(f"cell build with one mug: {report['build_with_object_ms']:.0f} ms (median of {count})")
    for camera, ms in report["render_640x480_ms"].items():
        print(f"one 640x480 RGB-D capture, {camera} camera (with depth noise): {ms:.0f} ms")
    print(f"one 320x240 RGB-D capture, wrist camera: {report['render_320x240_wrist_ms']:.0f} ms")
    if args.json:
        print(json.dumps(report))
    return 0
