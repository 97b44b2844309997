"""`kpam-bt eval TASK [--trials N] [--workers K] [--tree NAME ...] [--objects DIR] [--out DIR] [--json]`."""

from __future__ import annotations

import argparse
import json

from kpam_bt.eval.campaign import run_campaign


def _progress(result: dict) -> None:
    outcome = "ok" if result["success"] else f"FAILED {result['failure_reason']['code']}: {result['failure_reason']['message'][:100]}"
    recoveries = f" (recoveries: {', '.join(r['name'] for r in result['recoveries'])})" if result["recoveries"] else ""
    print(f"  {result['tree']} seed {result['seed']} {result['object']}: {outcome}{recoveries}", flush=True)


def main(args: argparse.Namespace) -> int:
    summary = run_campaign(
        args.task, trials=args.trials, trees=args.trees, workers=args.workers,
        objects_dir=args.objects_dir, out_dir=args.out_dir, on_result=_progress,
    )
    print(f"\n{summary['task']}: {summary['trials']} trials per tree (results in {args.out_dir})")
    print(f"| tree | success | by tag | recoveries fired | median trial [s] |\n|---|---|---|---|---|")
    for tree, s in summary["trees"].items():
        tags = ", ".join(f"{tag} {v['successes']}/{v['trials']}" for tag, v in s["by_tag"].items()) or "-"
        recoveries = ", ".join(f"{name} x{count}" for name, count in s["recoveries"].items()) or "none"
        print(f"| {tree} | {s['successes']}/{s['trials']} | {tags} | {recoveries} | {s['median_trial_s']:.1f} |")
    if args.json:
        print(json.dumps(summary))
    return 0
