"""`kpam-bt bench trial [--count N] [--seed S] [--json]`: where a trial's wall time goes, per shipped task.

Runs N seeds (default 3) of each shipped task with its own tree and start pose, one after
another in this process, on the learned perception stage (run_trial's default: the shipped
networks, kpam_bt/models/*.pt, so skill times include their inference on one torch thread; a
missing checkpoint exits 2 at the first trial, before its cell is built), and reports medians:
total wall time, cell build, ticking, simulated time, the real-time factor (simulated / wall)
each skill's time, and where the time went by kind of work (`kpam_bt.eval.probes`: CPU timers
around physics steps, the external-torque estimator, renders, perception inference, path checks,
planning (IK, lines, planners, grasp planning, trajectory timing), the collision detector and the
judge; `other` is the rest of the trial's CPU time: the executive, the skills' and the execution
loop's own Python, cell building). The trial's CPU time is reported beside its wall time: where it
is much lower, other processes shared the cores, and the CPU times are the ones to compare.
With --json the last line is
``{"tasks": {TASK: {"trials", "successes", "median_total_s", "median_cpu_s", "median_build_s",
"median_ticking_s", "median_sim_time_s", "real_time_factor", "median_skill_s": {SKILL: s},
"median_kind_s": {KIND: s}}}}``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

from kpam_bt.errors import UserInputError
from kpam_bt.eval.probes import KINDS, TimeByKind
from kpam_bt.task import shipped_tasks

DEFAULT_COUNT = 3


def _median(values: list[float]) -> float:
    return statistics.median(values) if values else 0.0


def _summary(results: list, kinds: list[dict[str, float]], cpu_s: list[float]) -> dict:
    timings = [r.timings for r in results]
    skills = sorted({name for t in timings for name in t["skills_s"]})
    sim = _median([t["sim_time_s"] for t in timings])
    total = _median([t["total_s"] for t in timings])
    return {
        "trials": len(results),
        "successes": sum(r.success for r in results),
        "median_total_s": total,
        "median_cpu_s": _median(cpu_s),
        "median_build_s": _median([t["build_s"] for t in timings]),
        "median_ticking_s": _median([t["ticking_s"] for t in timings]),
        "median_sim_time_s": sim,
        "real_time_factor": sim / total if total else 0.0,
        "median_skill_s": {s: _median([t["skills_s"].get(s, 0.0) for t in timings]) for s in skills},
        "median_kind_s": {kind: _median([k[kind] for k in kinds]) for kind in (*KINDS, "other")},
    }


def main(args: argparse.Namespace) -> int:
    from kpam_bt.eval.trial import run_trial

    count = DEFAULT_COUNT if args.count is None else args.count
    if count < 1:
        raise UserInputError(f"--count {count}: must be at least 1")
    report = {}
    with TimeByKind() as timers:
        for task in shipped_tasks():
            results, kinds, cpu = [], [], []
            for i in range(count):
                timers.reset()
                cpu_start = time.process_time()
                results.append(run_trial(task, args.seed + i))
                cpu.append(time.process_time() - cpu_start)
                kinds.append({**timers.seconds, "other": cpu[-1] - sum(timers.seconds.values())})
            report[task] = _summary(results, kinds, cpu)
    print("| task | trials | successes | median trial [s] | CPU [s] | build [s] | ticking [s] | simulated [s] | sim / wall |")
    print("|---|---|---|---|---|---|---|---|---|")
    for task, r in report.items():
        print(
            f"| {task} | {r['trials']} | {r['successes']} | {r['median_total_s']:.1f} | {r['median_cpu_s']:.1f} | "
            f"{r['median_build_s']:.2f} | {r['median_ticking_s']:.1f} | {r['median_sim_time_s']:.1f} | {r['real_time_factor']:.2f} |"
        )
    kinds = (*KINDS, "other")
    print("\n| task (median CPU s) | " + " | ".join(kinds) + " |")
    print("|---|" + "---|" * len(kinds))
    for task, r in report.items():
        print(f"| {task} | " + " | ".join(f"{r['median_kind_s'][kind]:.2f}" for kind in kinds) + " |")
    for task, r in report.items():
        slowest = sorted(r["median_skill_s"].items(), key=lambda item: -item[1])[:4]
        print(f"{task}: slowest skills " + ", ".join(f"{name} {s:.2f} s" for name, s in slowest))
    if args.json:
        print(json.dumps({"tasks": report}))
    return 0
