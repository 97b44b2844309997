"""`kpam-bt eval TASK [--trials N] [--workers K] [--tree NAME ...] [--perception STAGE ...] [--start-pose POSE] [--objects DIR] [--out DIR] [--json]`.

Every (tree, perception stage) runs on the same seeds and objects, from the same kind of start pose
(default: the task's own); the table has one row for each.
"""

from __future__ import annotations

import argparse
import json

from kpam_bt.eval.campaign import run_campaign


def _progress(result: dict) -> None:
    outcome = "ok" if result["success"] else f"FAILED {result['failure_reason']['code']}: {result['failure_reason']['message'][:100]}"
    recoveries = f" (recoveries: {', '.join(r['name'] for r in result['recoveries'])})" if result["recoveries"] else ""
    where = f"{result['tree']} ({result['perception']['stage']})"
    print(f"  {where} seed {result['seed']} {result['object']}: {outcome}{recoveries}", flush=True)


def _errors(medians: dict) -> str:
    """``first 4.2 / reperceived 3.1``: the pooled median keypoint errors [mm], '-' where none."""
    return " / ".join(
        f"{moment} {'-' if medians[moment] is None else format(medians[moment]['all'], '.1f')}"
        for moment in ("first", "reperceived")
    )


def main(args: argparse.Namespace) -> int:
    summary = run_campaign(
        args.task, trials=args.trials, trees=args.trees, perception=args.perception, workers=args.workers,
        objects_dir=args.objects_dir, out_dir=args.out_dir, on_result=_progress, object_pose=args.start_pose,
    )
    print(
        f"\n{summary['task']}, {summary['start_pose']} start: {summary['trials']} trials per tree and perception stage "
        f"(results in {args.out_dir})"
    )
    print(
        "| tree | perception | success | by tag | recoveries fired (trials with any) "
        "| median keypoint error at perception [mm] | median trial [s] |\n|---|---|---|---|---|---|---|"
    )
    for stage, runs in summary["perception"].items():
        label = f"{stage} (reads ground truth)" if runs["reads_ground_truth"] else stage
        for tree, s in runs["trees"].items():
            tags = ", ".join(f"{tag} {v['successes']}/{v['trials']}" for tag, v in s["by_tag"].items()) or "-"
            recoveries = ", ".join(f"{name} x{count}" for name, count in s["recoveries"].items()) or "none"
            print(
                f"| {tree} | {label} | {s['successes']}/{s['trials']} | {tags} | {recoveries} "
                f"({s['trials_with_recovery']}) | {_errors(s['median_keypoint_error_mm'])} | {s['median_trial_s']:.1f} |"
            )
    if args.json:
        print(json.dumps(summary))
    return 0
