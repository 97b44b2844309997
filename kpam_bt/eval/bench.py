"""`kpam-bt bench trial [--count N] [--seed S] [--json]`: where a trial's wall time goes, per shipped task.

Runs N seeds (default 3) of each shipped task with its own tree and start pose, one after
another in this process, on the learned perception stage (run_trial's default: the shipped
networks, kpam_bt/models/*.pt, so skill times include their inference on one torch thread; a
missing checkpoint exits 2 at the first trial, before its cell is built), and reports medians:
total wall time, cell build, ticking, simulated time, the real-time factor (simulated / wall)
and each skill's time. With --json the last line is
``{"tasks": {TASK: {"trials", "successes", "median_total_s", "median_build_s", "median_ticking_s",
"median_sim_time_s", "real_time_factor", "median_skill_s": {SKILL: s}}}}``.
"""

from __future__ import annotations

import argparse
import json
import statistics

from kpam_bt.errors import UserInputError
from kpam_bt.task import shipped_tasks

DEFAULT_COUNT = 3


def _median(values: list[float]) -> float:
    return statistics.median(values) if values else 0.0


def main(args: argparse.Namespace) -> int:
    from kpam_bt.eval.trial import run_trial

    count = DEFAULT_COUNT if args.count is None else args.count
    if count < 1:
        raise UserInputError(f"--count {count}: must be at least 1")
    report = {}
    for task in shipped_tasks():
        results = [run_trial(task, args.seed + i) for i in range(count)]
        timings = [r.timings for r in results]
        skills = sorted({name for t in timings for name in t["skills_s"]})
        sim = _median([t["sim_time_s"] for t in timings])
        total = _median([t["total_s"] for t in timings])
        report[task] = {
            "trials": count,
            "successes": sum(r.success for r in results),
            "median_total_s": total,
            "median_build_s": _median([t["build_s"] for t in timings]),
            "median_ticking_s": _median([t["ticking_s"] for t in timings]),
            "median_sim_time_s": sim,
            "real_time_factor": sim / total if total else 0.0,
            "median_skill_s": {s: _median([t["skills_s"].get(s, 0.0) for t in timings]) for s in skills},
        }
    print("| task | trials | successes | median trial [s] | build [s] | ticking [s] | simulated [s] | sim / wall |")
    print("|---|---|---|---|---|---|---|---|")
    for task, r in report.items():
        print(
            f"| {task} | {r['trials']} | {r['successes']} | {r['median_total_s']:.1f} | {r['median_build_s']:.2f} | "
            f"{r['median_ticking_s']:.1f} | {r['median_sim_time_s']:.1f} | {r['real_time_factor']:.2f} |"
        )
    for task, r in report.items():
        slowest = sorted(r["median_skill_s"].items(), key=lambda item: -item[1])[:4]
        print(f"{task}: slowest skills " + ", ".join(f"{name} {s:.2f} s" for name, s in slowest))
    if args.json:
        print(json.dumps({"tasks": report}))
    return 0
