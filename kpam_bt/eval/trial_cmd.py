"""`kpam-bt run TASK [--seed N] [--tree NAME] [--object DIR] [--perception {learned,oracle}] [--start-pose {upright,lying,any}] [--rerun FILE.rrd] [--fault NAME[:PARAM]] [--json]`.

One trial end to end, with the perception stage named (default learned; oracle reads ground truth)
and the object's start pose (default: the task's own ``scene.object_pose``).

Prints what ran and how it ended; with --json the last line is the run JSON (docs/architecture.md). A task
failure exits 0 (it is a result); bad input exits 2 (kpam_bt.cli turns the UserInputError into
one line per problem). The flags are checked before any work: --seed from 0 to 2^32 - 1, and a
--rerun path that can be written (not a folder, in a folder that exists or can be made).
"""

from __future__ import annotations

import argparse
import json

from kpam_bt.errors import UserInputError
from kpam_bt.eval.trial import run_trial
from kpam_bt.inputs import output_file_problem, seed_problem


def check_flags(args: argparse.Namespace) -> None:
    """Raise UserInputError for a bad --seed or an unwritable --rerun path, before any work starts."""
    problems = [seed_problem(args.seed)]
    if args.rerun_path is not None:
        problems.append(output_file_problem(args.rerun_path, "--rerun"))
    if any(problems):
        raise UserInputError([problem for problem in problems if problem])


def main(args: argparse.Namespace) -> int:
    check_flags(args)
    result = run_trial(
        args.task, args.seed, tree=args.tree, object_dir=args.object_dir, rerun_path=args.rerun_path,
        perception=args.perception, object_pose=args.start_pose, fault=args.fault,
    )
    reason = result.failure_reason
    outcome = "success" if reason is None else f"FAILED: {reason['code']} from {reason['skill']}: {reason['message']}"
    print(f"kpam-bt run: {result.task} seed {result.seed}, tree {result.tree}, object {result.object}, {result.start_pose} start: {outcome}")
    if result.fault is not None:
        events = "; ".join(f"{e['what']} at {e['sim_time_s']:.2f} s" for e in result.fault["events"]) or "never triggered"
        print(f"  fault {result.fault['spec']}: {events}")
    for record in result.recoveries:
        print(f"  recovery '{record['name']}' on {record['code']} from {record['skill']}: {record['message']}")
    print(
        f"  {result.ticks} ticks, {result.timings['sim_time_s']:.1f} s simulated, {result.timings['total_s']:.1f} s wall"
        + "".join(f"; {name} {value:.4g}" for name, value in result.metrics.items())
    )
    for moment, detection in result.perception.items():
        if moment != "stage" and detection is not None:
            errors = ", ".join(
                f"{name} {'-' if mm is None else f'{mm:.1f}'}" for name, mm in detection["keypoint_error_mm"].items()
            )
            print(f"  {result.perception['stage']} perception, {moment} ({detection['skill']}): error [mm] {errors}")
    if args.rerun_path:
        print(f"  recording: {args.rerun_path}")
    if args.json:
        print(json.dumps(result.as_dict()))
    return 0
