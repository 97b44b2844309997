"""`kpam-bt bench WHICH`: dispatches to the benchmark that lives beside the code it measures."""

from __future__ import annotations

import argparse
import importlib

BENCHMARKS = {
    "solver": "kpam_bt.kpam.bench",
    "ik": "kpam_bt.motion.bench",
    "cell": "kpam_bt.world.bench",
    "trial": "kpam_bt.eval.bench",
    "perception": "kpam_bt.perception.bench",
    "collision": "kpam_bt.eval.collision_bench",
    "trajectory": "kpam_bt.motion.trajectory_bench",
    "planner": "kpam_bt.motion.planner_bench",
    "path_check": "kpam_bt.motion.path_check_bench",
}


def main(args: argparse.Namespace) -> int:
    return importlib.import_module(BENCHMARKS[args.which]).main(args)
