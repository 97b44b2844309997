"""`kpam-bt eval TASK [--trials N] [--workers K] [--tree NAME ...] [--perception STAGE ...] [--start-pose POSE] [--objects DIR] [--out DIR] [--resume] [--trial-timeout-s S] [--record MODE] [--fault NAME[:PARAM]] [--json]`,
and `kpam-bt eval --protocol paper [--dry-run] [--tree NAME ...] [--perception STAGE ...] [--out DIR] ...`.

Every (tree, perception stage) runs on the same seeds and objects, from the same kind of start pose
(default: the task's own); the table has one row for each. A progress bar on stderr when it is a
terminal, else one line per trial. At the end the campaign folder's report.html is written
(kpam_bt/eval/report.py) and its path printed. Ctrl-C keeps the finished trials, prints the
command that resumes the campaign and exits 130.

With ``--protocol paper`` the paper's evaluation runs (kpam_bt/eval/protocol.py): one campaign
folder per task under --out (default runs/PROTOCOL), the trials fixed by the protocol (so no TASK,
--trials, --objects or --start-pose), one report for all of them. ``--dry-run`` prints its trial
plan and runs nothing.

``--backend ray [--address HOST:PORT]`` runs the workers as Ray actors (kpam_bt/eval/ray_pool.py),
on a local Ray instance or on the cluster at the address; the files, the report, the resume line
and exit codes are the same as with the local pool (``--backend local``, the default).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys

from kpam_bt.errors import UserInputError
from kpam_bt.eval.campaign import (
    CRASH,
    DEFAULT_RECORD,
    DEFAULT_TRIAL_TIMEOUT_S,
    TRIAL_TIMEOUT,
    CampaignInterrupted,
    check_workers,
    run_campaign,
)

DEFAULT_TRIALS = 20
DEFAULT_OUT = "runs/eval"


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
    """The command line that continues the campaign (or protocol) `args` started."""
    words = ["kpam-bt", "eval"]
    if args.protocol:
        words += ["--protocol", args.protocol]
    else:
        words += [args.task, "--trials", str(_trials(args))]
    for tree in args.trees or ():
        words += ["--tree", tree]
    for stage in args.perception or ():
        words += ["--perception", stage]
    if args.start_pose:
        words += ["--start-pose", args.start_pose]
    if args.objects_dir:
        words += ["--objects", args.objects_dir]
    if args.fault:
        words += ["--fault", args.fault]
    words += ["--out", _out_dir(args)]
    if args.workers != 1:
        words += ["--workers", str(args.workers)]
    if args.trial_timeout_s != DEFAULT_TRIAL_TIMEOUT_S:
        words += ["--trial-timeout-s", format(args.trial_timeout_s, "g")]
    if args.record != DEFAULT_RECORD:
        words += ["--record", args.record]
    if args.backend != "local":
        words += ["--backend", args.backend]
    if args.address:
        words += ["--address", args.address]
    return shlex.join([*words, "--resume"])


def _trials(args: argparse.Namespace) -> int:
    return DEFAULT_TRIALS if args.trials is None else args.trials


def _out_dir(args: argparse.Namespace) -> str:
    return args.out_dir or (f"runs/{args.protocol}" if args.protocol else DEFAULT_OUT)


def check_arguments(args: argparse.Namespace) -> None:
    """The options that do not go together (every problem at once, a UserInputError)."""
    problems = []
    if args.protocol:
        fixed = f"--protocol {args.protocol} fixes the tasks, objects, starts and trials (see --dry-run)"
        if args.task:
            problems.append(f"TASK {args.task}: {fixed}; give no TASK")
        fixed_options = (("--trials", args.trials), ("--objects", args.objects_dir), ("--start-pose", args.start_pose),
                         ("--fault", args.fault))
        for option, given in fixed_options:
            if given is not None:
                problems.append(f"{option}: {fixed}; leave {option} out")
    else:
        if not args.task:
            problems.append("TASK: missing (a shipped task name or a task file), unless --protocol is given")
        if args.dry_run:
            problems.append("--dry-run: only with --protocol (a plain campaign's trial i is seed i on test object i)")
    if problems:
        raise UserInputError(problems)


def _dry_run(args: argparse.Namespace) -> int:
    from kpam_bt.eval.protocol import PROTOCOLS, format_plan, trees_by_task

    protocol = PROTOCOLS[args.protocol]
    trees = trees_by_task(protocol, args.trees)
    print("\n".join(format_plan(protocol, trees, _out_dir(args))))
    print(f"perception: {', '.join(args.perception or ['learned'])} (each stage runs every trial)")
    if args.json:
        plan = [
            {"task": part.task, "start_pose": part.start_pose, "trees": trees[part.task] or [part.task],
             "trials": [{"seed": trial.seed, "object_index": trial.object_index} for trial in part.planned()]}
            for part in protocol.parts
        ]
        print(json.dumps({"protocol": protocol.name, "parts": plan}))
    return 0


def _campaigns(args: argparse.Namespace, progress: bool) -> list[dict]:
    """Run the campaign, or every campaign of the protocol; their summaries."""
    on_result = None if progress else _progress
    common = dict(
        trees=args.trees, perception=args.perception, workers=args.workers, resume=args.resume,
        trial_timeout_s=args.trial_timeout_s, record=args.record, backend=args.backend, address=args.address,
    )
    if not args.protocol:
        return [run_campaign(
            args.task, trials=_trials(args), objects_dir=args.objects_dir, out_dir=_out_dir(args),
            object_pose=args.start_pose, on_result=on_result, progress=progress, fault=args.fault, **common,
        )]
    from kpam_bt.eval.protocol import PROTOCOLS, plan_protocol, run_protocol

    protocol = PROTOCOLS[args.protocol]
    plans = plan_protocol(protocol, out_dir=_out_dir(args), **common)
    return run_protocol(protocol, plans, _out_dir(args), on_result=on_result, progress=progress)


def _print_summary(summary: dict, out_dir: str) -> tuple[int, int]:
    """The campaign's table; (trials the runner stopped, recordings)."""
    print(
        f"\n{summary['task']}, {summary['start_pose']} start: {summary['trials']} trials per tree and perception stage "
        f"(results in {out_dir})"
    )
    print(
        "| tree | perception | success [Wilson 95 %] | by tag | recoveries fired (trials with any) "
        "| median keypoint error at perception [mm] | median trial [s] |\n|---|---|---|---|---|---|---|"
    )
    stopped, recordings = 0, 0
    for stage, runs in summary["perception"].items():
        label = f"{stage} (reads ground truth)" if runs["reads_ground_truth"] else stage
        for tree, s in runs["trees"].items():
            tags = ", ".join(f"{tag} {v['successes']}/{v['trials']}" for tag, v in s["by_tag"].items()) or "-"
            recoveries = ", ".join(f"{name} x{count}" for name, count in s["recoveries"].items()) or "none"
            median_s = "-" if s["median_trial_s"] is None else format(s["median_trial_s"], ".1f")
            print(
                f"| {tree} | {label} | {s['successes']}/{s['trials']}{_interval(s['success_interval_95'])} | {tags} "
                f"| {recoveries} ({s['trials_with_recovery']}) | {_errors(s['median_keypoint_error_mm'])} | {median_s} |"
            )
            stopped += s["failures"].get(CRASH, 0) + s["failures"].get(TRIAL_TIMEOUT, 0)
            recordings += len(s["recordings"])
    return stopped, recordings


def _interval(interval: list[float] | None) -> str:
    return "" if interval is None else f" [{100 * interval[0]:.0f}, {100 * interval[1]:.0f}] %"


def main(args: argparse.Namespace) -> int:
    check_arguments(args)
    if args.dry_run:
        return _dry_run(args)
    warning = check_workers(args.workers, on_this_machine=args.address is None)
    if warning:
        print(f"kpam-bt eval: warning: {warning}", file=sys.stderr)
    out_dir = _out_dir(args)
    try:
        summaries = _campaigns(args, progress=sys.stderr.isatty())
    except KeyboardInterrupt as stop:
        done = f" after {stop.finished} of {stop.total} trials" if isinstance(stop, CampaignInterrupted) else ""
        print(
            f"kpam-bt eval: interrupted{done}; the finished trials are kept in {out_dir}. "
            f"Continue with: {resume_command(args)}",
            file=sys.stderr,
        )
        return 130
    stopped, recordings = 0, 0
    for summary in summaries:
        campaign_stopped, campaign_recordings = _print_summary(summary, out_dir)
        stopped, recordings = stopped + campaign_stopped, recordings + campaign_recordings
    if stopped:
        print(f"{stopped} trials crashed or ran past --trial-timeout-s: their tracebacks are in the trials.jsonl files")
    if recordings:
        print(f"{recordings} recordings (.rrd): listed per tree in the summary in {out_dir}")
    from kpam_bt.eval.report import write_report

    print(f"report: {write_report(out_dir)}")
    if args.json:
        print(json.dumps(summaries[0] if not args.protocol else {"protocol": args.protocol, "campaigns": summaries}))
    return 0
