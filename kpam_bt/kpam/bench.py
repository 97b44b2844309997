"""`kpam-bt bench solver [--json] [--count N] [--seed S]`: our SQP against SLSQP (and Drake) on the same problems.

Per shipped task, N random keypoint sets (`kpam_bt.kpam.sampling`); each is solved by our solver
on a problem built once, then by SciPy SLSQP from the same start twice: with SciPy's default
finite-difference gradients (`slsqp`, the baseline `speedup_vs_slsqp` and `cost_gap_vs_slsqp`
refer to) and with analytic gradients (`slsqp_analytic`, a stronger baseline); each SLSQP time
includes building its reference problem and that start. Then by Drake's default solver from that
start when pydrake is installed (the `bench` extra; `speedup_vs_drake` and `cost_gap_vs_drake` in
details). Solvers alternate problem by problem, so machine load hits all alike, in orders from a
Williams design (`_orders`): each runs first and right after each of the others equally often (a
solver is slower right after another has filled the caches with its own code and data; a fixed
order, or one rotated by a solver per problem, put ours right after Drake on most problems). A
progress bar goes to stderr. A solve succeeds when it reports success and violates no constraint
by more than 1e-6. Costs are compared with the reference's own formulas. With --json the last
line is {"tasks": {TASK: {"ours": {"median_ms",
"p99_ms", "success_rate"}, "slsqp": {...}, "drake": {...} or null, "speedup_vs_slsqp",
"cost_gap_vs_slsqp"}}, "slsqp_gradients": ..., "details": {TASK: {"slsqp_analytic": {...},
"speedup_vs_slsqp_analytic", "cost_gap_vs_slsqp_analytic", "max_cost_gap_vs_slsqp",
"speedup_vs_drake", "cost_gap_vs_drake", "max_violation"}}}: the issue's keys per task, the rest
beside them. A gap is our cost minus the other solver's, averaged over problems both solved
(negative: ours is lower).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from kpam_bt.errors import UserInputError
from kpam_bt.kpam.problem import build_problem
from kpam_bt.kpam.sampling import random_keypoints_W
from kpam_bt.kpam.slsqp import reference_problem, solve_slsqp
from kpam_bt.world.layout import fixture_frames
from kpam_bt.kpam.solver import initial_guess, solve_problem
from kpam_bt.task import load_task, shipped_tasks

DEFAULT_COUNT = 1000
SLSQP_GRADIENTS = ("'slsqp' (and speedup_vs_slsqp, cost_gap_vs_slsqp): SciPy's default finite-difference "
                   "gradients; 'slsqp_analytic' in details: given analytic gradients")
_CONTRACT = ("ours", "slsqp", "drake", "speedup_vs_slsqp", "cost_gap_vs_slsqp")
VIOLATION_TOL = 1e-6


@dataclass
class _Series:
    """Times, successes and costs of one solver over a task's problems."""

    times_s: list[float] = field(default_factory=list)
    ok: list[bool] = field(default_factory=list)
    costs: list[float] = field(default_factory=list)

    def add(self, time_s: float, ok: bool, cost: float) -> None:
        self.times_s.append(time_s)
        self.ok.append(ok)
        self.costs.append(cost)

    def summary(self) -> dict[str, float]:
        times_ms = 1e3 * np.array(self.times_s)
        return {
            "median_ms": float(np.median(times_ms)),
            "p99_ms": float(np.percentile(times_ms, 99)),
            "success_rate": float(np.mean(self.ok)),
        }


def _drake_solver():
    """Drake's solve function when pydrake is installed (the optional `bench` extra), else None."""
    if importlib.util.find_spec("pydrake") is None:
        return None
    from kpam_bt.kpam.drake_reference import solve_drake

    return solve_drake


def _orders(n: int) -> list[list[int]]:
    """A Williams design for n solvers: sequences in which each solver comes first equally often and
    right after each other solver equally often (n sequences for even n, 2 n for odd n)."""
    first = [0]
    for i in range(1, n):
        first.append((i + 1) // 2 if i % 2 else n - i // 2)
    orders = [[(j + shift) % n for j in first] for shift in range(n)]
    return orders if n % 2 == 0 else orders + [order[::-1] for order in orders]


def bench_task(name: str, count: int, seed: int, progress: tqdm) -> dict:
    task = load_task(name)
    frames = fixture_frames()  # the shipped cell's layout
    problem = build_problem(task.kpam, frames)
    rng = np.random.default_rng([seed, shipped_tasks().index(name)])
    solve_drake = _drake_solver()
    ours, slsqp, analytic, drake = _Series(), _Series(), _Series(), _Series()
    worst_violation = 0.0
    for index in range(count):
        keypoints = random_keypoints_W(task.category, rng)
        start_T = initial_guess(problem, keypoints)  # Drake's start; each SLSQP run computes its own, timed

        def run_ours() -> None:
            nonlocal worst_violation
            solution = solve_problem(problem, keypoints)
            reference = reference_problem(task.kpam, keypoints, frames)
            ours.add(solution.solve_time_s, solution.status == "optimal" and solution.max_violation <= VIOLATION_TOL,
                     reference.cost(solution.T_action[:3, :3], solution.T_action[:3, 3]))
            worst_violation = max(worst_violation, solution.max_violation)

        def run_slsqp(series: _Series, gradients: bool) -> None:
            start_s = time.perf_counter()
            result = solve_slsqp(reference_problem(task.kpam, keypoints, frames), initial_guess(problem, keypoints),
                                 analytic=gradients)
            series.add(time.perf_counter() - start_s, result.success and result.max_violation <= VIOLATION_TOL,
                       result.cost)

        def run_drake() -> None:
            result = solve_drake(task.kpam, keypoints, start_T, frames)
            drake.add(result.solve_time_s, result.success and result.max_violation <= VIOLATION_TOL, result.cost)

        runs = [run_ours, lambda: run_slsqp(slsqp, False), lambda: run_slsqp(analytic, True)]
        if solve_drake is not None:
            runs.append(run_drake)
        orders = _orders(len(runs))
        for i in orders[index % len(orders)]:
            runs[i]()
        progress.update()
    gaps, analytic_gaps = _gaps(ours, slsqp), _gaps(ours, analytic)
    drake_gaps = _gaps(ours, drake) if solve_drake is not None else np.zeros(0)
    ours_summary, slsqp_summary, analytic_summary = ours.summary(), slsqp.summary(), analytic.summary()
    drake_summary = drake.summary() if solve_drake is not None else None
    return {
        "ours": ours_summary,
        "slsqp": slsqp_summary,
        "drake": drake_summary,
        "speedup_vs_slsqp": slsqp_summary["median_ms"] / ours_summary["median_ms"],
        "cost_gap_vs_slsqp": float(gaps.mean()) if gaps.size else None,
        # beyond the keys (reported under "details")
        "slsqp_analytic": analytic_summary,
        "speedup_vs_slsqp_analytic": analytic_summary["median_ms"] / ours_summary["median_ms"],
        "cost_gap_vs_slsqp_analytic": float(analytic_gaps.mean()) if analytic_gaps.size else None,
        "max_cost_gap_vs_slsqp": float(gaps.max()) if gaps.size else None,
        "speedup_vs_drake": drake_summary["median_ms"] / ours_summary["median_ms"] if drake_summary else None,
        "cost_gap_vs_drake": float(drake_gaps.mean()) if drake_gaps.size else None,
        "max_violation": worst_violation,
    }


def _gaps(ours: _Series, reference: _Series) -> np.ndarray:
    """Our cost minus the reference's, on the problems both solved."""
    both = np.array(ours.ok) & np.array(reference.ok)
    return np.array(ours.costs)[both] - np.array(reference.costs)[both]


def _table(results: dict[str, dict], count: int) -> str:
    lines = [
        f"kPAM solver benchmark: {count} random problems per task (SLSQP: SciPy's finite-difference gradients; "
        "SLSQP-analytic: given our analytic gradients)",
        "",
        "| task | ours median / p99 [ms] | SLSQP median / p99 [ms] | SLSQP-analytic median / p99 [ms] "
        "| Drake median / p99 [ms] | speedup vs SLSQP / SLSQP-analytic / Drake "
        "| success ours / SLSQP / SLSQP-analytic / Drake | mean (max) cost gap vs SLSQP | our max violation |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        o, s, a, d = r["ours"], r["slsqp"], r["slsqp_analytic"], r["drake"]
        drake_text = f"{d['median_ms']:.3f} / {d['p99_ms']:.3f}" if d else "not installed"
        drake_speedup = f" / {r['speedup_vs_drake']:.1f}x" if d else ""
        drake_success = f" / {d['success_rate']:.1%}" if d else ""
        gap = ("n/a" if r["cost_gap_vs_slsqp"] is None
               else f"{r['cost_gap_vs_slsqp']:.1e} ({r['max_cost_gap_vs_slsqp']:.1e})")
        lines.append(
            f"| {name} | {o['median_ms']:.3f} / {o['p99_ms']:.3f} | {s['median_ms']:.2f} / {s['p99_ms']:.2f} "
            f"| {a['median_ms']:.2f} / {a['p99_ms']:.2f} | {drake_text} "
            f"| {r['speedup_vs_slsqp']:.1f}x / {r['speedup_vs_slsqp_analytic']:.1f}x{drake_speedup} "
            f"| {o['success_rate']:.1%} / {s['success_rate']:.1%} / {a['success_rate']:.1%}{drake_success} "
            f"| {gap} | {r['max_violation']:.1e} |"
        )
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    count = DEFAULT_COUNT if args.count is None else args.count
    if count < 1:
        raise UserInputError(f"--count: {count} must be at least 1")
    names = shipped_tasks()
    with tqdm(total=count * len(names), desc="bench solver", unit="problem", file=sys.stderr,
              dynamic_ncols=True) as bar:
        results = {name: bench_task(name, count, args.seed, bar) for name in names}
    print(_table(results, count))
    if args.json:
        contract = {name: {k: r[k] for k in _CONTRACT} for name, r in results.items()}
        details = {name: {k: v for k, v in r.items() if k not in _CONTRACT} for name, r in results.items()}
        print(json.dumps({"tasks": contract, "slsqp_gradients": SLSQP_GRADIENTS, "details": details}))
    return 0
