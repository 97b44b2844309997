"""A campaign: many judged trials of one task, per tree, in worker processes, summarised.

    summary = run_campaign("mug_on_rack", trials=20, trees=["mug_on_rack", "mug_on_rack_pose"], workers=2)

Trial i of a campaign uses seed i and object i: the category's test-split instance i (generated
once into ``<out>/objects``), or the i-th asset directory of ``objects_dir`` (cycled). Every tree
sees the same objects and seeds, so trees are compared side by side. Each trial's run JSON is
appended to ``<out>/<tree>/trials.jsonl`` as it ends; ``<out>/summary.json`` is written atomically
at the end. Workers are separate processes (py_trees' blackboard is global to a process).
"""

from __future__ import annotations

import json
import os
import statistics
from collections import Counter
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from kpam_bt import registry
from kpam_bt.errors import UserInputError
from kpam_bt.task import load_task
from kpam_bt.world.objects.asset import ObjectAsset, load_asset


@dataclass(frozen=True)
class TrialSpec:
    task: str
    tree: str
    seed: int
    object_dir: str


def campaign_objects(task_name: str, trials: int, out_dir: Path, objects_dir: str | Path | None) -> list[ObjectAsset]:
    """The object of each trial: generated test instances, or the asset directories given (cycled)."""
    task = load_task(task_name)
    if objects_dir is None:
        category = registry.load("category", task.category)
        generated = out_dir / "objects"
        return [load_asset(_generated(category, index, generated)) for index in range(trials)]
    folder = Path(objects_dir)
    directories = sorted(d for d in folder.iterdir() if d.is_dir() and not d.name.startswith(".")) if folder.is_dir() else []
    if not directories:
        raise UserInputError(f"--objects {folder}: no asset directories (folders holding object.yaml) found there")
    assets = [load_asset(d) for d in directories]
    wrong = [a.name for a in assets if a.category != task.category]
    if wrong:
        raise UserInputError(f"--objects {folder}: {', '.join(wrong)} are not of category '{task.category}' (task {task.name})")
    return [assets[i % len(assets)] for i in range(trials)]


def _generated(category: Any, index: int, out_dir: Path) -> Path:
    from kpam_bt.world.objects.instance import instance_name

    existing = out_dir / instance_name(category.name, "test", index)
    return existing if (existing / "object.yaml").is_file() else category.generate("test", index, out_dir)


def _run(spec: TrialSpec) -> dict[str, Any]:
    from kpam_bt.eval.trial import run_trial

    return run_trial(spec.task, spec.seed, tree=spec.tree, object_dir=spec.object_dir).as_dict()


def _results(specs: Sequence[TrialSpec], workers: int) -> Iterator[tuple[TrialSpec, dict[str, Any]]]:
    if workers == 1:
        for spec in specs:
            yield spec, _run(spec)
        return
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # inherited by the workers
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        yield from zip(specs, pool.map(_run, specs))


def summarise(results: Sequence[dict[str, Any]], tags: dict[str, tuple[str, ...]]) -> dict[str, Any]:
    """Success counts (overall and per object tag), failure codes, recoveries fired and median trial time."""
    by_tag: dict[str, list[bool]] = {}
    for result in results:
        for tag in tags.get(result["object"], ()):
            by_tag.setdefault(tag, []).append(result["success"])
    successes = sum(r["success"] for r in results)
    return {
        "trials": len(results),
        "successes": successes,
        "success_rate": successes / len(results) if results else 0.0,
        "by_tag": {tag: {"trials": len(v), "successes": sum(v)} for tag, v in sorted(by_tag.items())},
        "failures": dict(Counter(r["failure_reason"]["code"] for r in results if r["failure_reason"])),
        "recoveries": dict(Counter(record["name"] for r in results for record in r["recoveries"])),
        "trials_with_recovery": sum(bool(r["recoveries"]) for r in results),
        "median_trial_s": statistics.median(r["timings"]["total_s"] for r in results) if results else None,
        "median_sim_time_s": statistics.median(r["timings"]["sim_time_s"] for r in results) if results else None,
    }


def run_campaign(
    task_name: str,
    *,
    trials: int,
    trees: Sequence[str] | None = None,
    workers: int = 1,
    objects_dir: str | Path | None = None,
    out_dir: str | Path = "runs/eval",
    on_result=None,
) -> dict[str, Any]:
    """Run `trials` trials per tree; returns ``{"task", "trials", "trees": {tree: summary}}`` (also written to summary.json)."""
    if trials < 1:
        raise UserInputError(f"--trials {trials}: must be at least 1")
    if workers < 1:
        raise UserInputError(f"--workers {workers}: must be at least 1")
    task = load_task(task_name)
    trees = list(trees or [task.tree])
    for tree in trees:
        registry.load("tree", tree)  # an unknown tree is a user error before anything runs
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    assets = campaign_objects(task_name, trials, out, objects_dir)
    specs = [TrialSpec(task_name, tree, seed, str(assets[seed].directory)) for tree in trees for seed in range(trials)]
    logs = {}
    for tree in trees:
        (out / tree).mkdir(exist_ok=True)
        logs[tree] = (out / tree / "trials.jsonl").open("w")
    results: dict[str, list[dict[str, Any]]] = {tree: [] for tree in trees}
    try:
        for spec, result in _results(specs, workers):
            results[spec.tree].append(result)
            logs[spec.tree].write(json.dumps(result) + "\n")
            logs[spec.tree].flush()
            if on_result is not None:
                on_result(result)
    finally:
        for log in logs.values():
            log.close()
    tags = {asset.name: tuple(asset.tags) for asset in assets}
    summary = {"task": task.name, "trials": trials, "trees": {tree: summarise(results[tree], tags) for tree in trees}}
    staging = out / ".summary.json.tmp"
    staging.write_text(json.dumps(summary, indent=2))
    staging.replace(out / "summary.json")
    return summary
