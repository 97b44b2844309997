"""`kpam-bt eval TASK [--trials N] [--workers K] [--tree NAME ...] [--perception STAGE ...] [--start-pose POSE] [--objects DIR] [--out DIR] [--resume] [--trial-timeout-s S] [--record MODE] [--json]`.

Every (tree, perception stage) runs on the same seeds and objects, from the same kind of start pose
(default: the task's own); the table has one row for each. A progress bar on stderr when it is a
terminal, else one line per trial. Ctrl-C keeps the finished trials, prints the command that
resumes the campaign and exits 130.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys

from kpam_bt.eval.campaign import (
    CRASH,
    DEFAULT_RECORD,
    DEFAULT_TRIAL_TIMEOUT_S,
    TRIAL_TIMEOUT,
    CampaignInterrupted,
    check_workers,
    run_campaign,
)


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


def resume_command(args: argparse.Namespace) -> str:
    """The command line that continues the campaign `args` started."""
    words = ["kpam-bt", "eval", args.task, "--trials", str(args.trials)]
    for tree in args.trees or ():
        words += ["--tree", tree]
    for stage in args.perception or ():
        words += ["--perception", stage]
    if args.start_pose:
        words += ["--start-pose", args.start_pose]
    if args.objects_dir:
        words += ["--objects", args.objects_dir]
    words += ["--out", args.out_dir]
    if args.workers != 1:
        words += ["--workers", str(args.workers)]
    if args.trial_timeout_s != DEFAULT_TRIAL_TIMEOUT_S:
        words += ["--trial-timeout-s", format(args.trial_timeout_s, "g")]
    if args.record != DEFAULT_RECORD:
        words += ["--record", args.record]
    return shlex.join([*words, "--resume"])


def main(args: argparse.Namespace) -> int:
    warning = check_workers(args.workers)
    if warning:
        print(f"kpam-bt eval: warning: {warning}", file=sys.stderr)
    progress = sys.stderr.isatty()
    try:
        summary = run_campaign(
            args.task, trials=args.trials, trees=args.trees, perception=args.perception, workers=args.workers,
            objects_dir=args.objects_dir, out_dir=args.out_dir, on_result=None if progress else _progress,
            object_pose=args.start_pose, resume=args.resume, trial_timeout_s=args.trial_timeout_s, record=args.record,
            progress=progress,
        )
    except KeyboardInterrupt as stop:
        done = f" after {stop.finished} of {stop.total} trials" if isinstance(stop, CampaignInterrupted) else ""
        print(
            f"kpam-bt eval: interrupted{done}; the finished trials are kept in {args.out_dir}. "
            f"Continue with: {resume_command(args)}",
            file=sys.stderr,
        )
        return 130
    print(
        f"\n{summary['task']}, {summary['start_pose']} start: {summary['trials']} trials per tree and perception stage "
        f"(results in {args.out_dir})"
    )
    print(
        "| tree | perception | success | by tag | recoveries fired (trials with any) "
        "| median keypoint error at perception [mm] | median trial [s] |\n|---|---|---|---|---|---|---|"
    )
    stopped, recordings = 0, 0
    for stage, runs in summary["perception"].items():
        label = f"{stage} (reads ground truth)" if runs["reads_ground_truth"] else stage
        for tree, s in runs["trees"].items():
            tags = ", ".join(f"{tag} {v['successes']}/{v['trials']}" for tag, v in s["by_tag"].items()) or "-"
            recoveries = ", ".join(f"{name} x{count}" for name, count in s["recoveries"].items()) or "none"
            print(
                f"| {tree} | {label} | {s['successes']}/{s['trials']} | {tags} | {recoveries} "
                f"({s['trials_with_recovery']}) | {_errors(s['median_keypoint_error_mm'])} | {s['median_trial_s']:.1f} |"
            )
            stopped += s["failures"].get(CRASH, 0) + s["failures"].get(TRIAL_TIMEOUT, 0)
            recordings += len(s["recordings"])
    if stopped:
        print(f"{stopped} trials crashed or ran past --trial-timeout-s: their tracebacks are in the trials.jsonl files")
    if recordings:
        print(f"{recordings} recordings (.rrd): listed per tree in the summary in {args.out_dir}")
    if args.json:
        print(json.dumps(summary))
    return 0
