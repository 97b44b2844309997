"""A campaign: many judged trials of one task, per tree and perception stage, in worker processes, summarised.

    summary = run_campaign("mug_on_rack", trials=20, trees=["mug_on_rack", "mug_on_rack_pose"],
                           perception=["learned", "oracle"], workers=2)
    summary = run_campaign("mug_on_shelf", trials=20, object_pose="lying")   # the task's mugs, started on their side

Trial i of a campaign uses seed i and object i: the category's test-split instance i (generated
once into ``<out>/objects``), or the i-th asset directory of ``objects_dir`` (cycled). Every
(tree, stage) sees the same objects and seeds, so they are compared side by side. Each trial's
run JSON is appended to ``<out>/<stage>/<tree>/trials.jsonl`` as it ends (those files are opened,
and truncated, only once every input is validated and the stage's networks load);
``<out>/summary.json`` is written atomically at the end.

`object_pose` overrides the task's start pose for every trial (kpam_bt.eval.trial.with_start_pose).
The summary records the pose used (``start_pose``); a pose other than the task's own adds
``@<pose>`` to the run folders and the summary (``<out>/<stage>/<tree>@lying/trials.jsonl``,
``<out>/summary@lying.json``), so campaigns of one task from different starts share an out
folder (and its generated objects) without overwriting each other. Workers are separate processes (py_trees'
blackboard is global to a process).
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
    perception: str
    seed: int
    object_dir: str
    object_pose: str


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

    return run_trial(
        spec.task, spec.seed, tree=spec.tree, object_dir=spec.object_dir, perception=spec.perception,
        object_pose=spec.object_pose,
    ).as_dict()


def _results(specs: Sequence[TrialSpec], workers: int) -> Iterator[tuple[TrialSpec, dict[str, Any]]]:
    if workers == 1:
        for spec in specs:
            yield spec, _run(spec)
        return
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # inherited by the workers
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        yield from zip(specs, pool.map(_run, specs))


def median_keypoint_errors(results: Sequence[dict[str, Any]]) -> dict[str, dict[str, float] | None]:
    """Per moment (``first``, ``reperceived``): the median keypoint error [mm] over every keypoint of every trial
    (``all``) and per keypoint; None when no trial got there. A keypoint without a position is left out."""
    medians: dict[str, dict[str, float] | None] = {}
    for moment in ("first", "reperceived"):
        by_keypoint: dict[str, list[float]] = {}
        for result in results:
            detection = result["perception"][moment]
            for name, mm in (detection or {}).get("keypoint_error_mm", {}).items():
                if mm is not None:
                    by_keypoint.setdefault(name, []).append(mm)
        pooled = [mm for errors in by_keypoint.values() for mm in errors]
        medians[moment] = (
            {"all": statistics.median(pooled), **{k: statistics.median(v) for k, v in sorted(by_keypoint.items())}}
            if pooled
            else None
        )
    return medians


def summarise(results: Sequence[dict[str, Any]], tags: dict[str, tuple[str, ...]]) -> dict[str, Any]:
    """Success counts (overall and per object tag), failure codes, recoveries fired, median keypoint errors at
    perception time (`median_keypoint_errors`) and median trial time."""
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
        "median_keypoint_error_mm": median_keypoint_errors(results),
        "median_trial_s": statistics.median(r["timings"]["total_s"] for r in results) if results else None,
        "median_sim_time_s": statistics.median(r["timings"]["sim_time_s"] for r in results) if results else None,
    }


def run_campaign(
    task_name: str,
    *,
    trials: int,
    trees: Sequence[str] | None = None,
    perception: Sequence[str] | None = None,
    workers: int = 1,
    objects_dir: str | Path | None = None,
    out_dir: str | Path = "runs/eval",
    on_result=None,
    object_pose: str | None = None,
) -> dict[str, Any]:
    """Run `trials` trials per (tree, perception stage; default ``learned``), from `object_pose` (default: the
    task's own); returns ``{"task", "start_pose", "trials", "perception": {stage: {"reads_ground_truth",
    "trees": {tree: summary}}}}`` (also written to summary.json, or summary@<pose>.json; see the module)."""
    from kpam_bt.eval.trial import with_start_pose
    from kpam_bt.skills.perception_stage import DEFAULT_STAGE, load_networks, perception_stage

    if trials < 1:
        raise UserInputError(f"--trials {trials}: must be at least 1")
    if workers < 1:
        raise UserInputError(f"--workers {workers}: must be at least 1")
    own = load_task(task_name)
    task = with_start_pose(own, object_pose)
    start_pose = task.scene.object_pose
    suffix = "" if start_pose == own.scene.object_pose else f"@{start_pose}"
    trees = list(dict.fromkeys(trees or [task.tree]))
    stages = [perception_stage(name) for name in dict.fromkeys(perception or [DEFAULT_STAGE])]
    for tree in trees:
        registry.load("tree", tree)  # an unknown tree is a user error before anything runs
    if any(stage.uses_networks for stage in stages):
        load_networks(task.category)  # a missing or corrupt checkpoint too (ModelError)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    assets = campaign_objects(task_name, trials, out, objects_dir)
    runs = [(stage.name, tree) for stage in stages for tree in trees]
    specs = [
        TrialSpec(task_name, tree, stage, seed, str(assets[seed].directory), start_pose)
        for stage, tree in runs
        for seed in range(trials)
    ]
    logs = {}
    for stage, tree in runs:
        folder = out / stage / f"{tree}{suffix}"
        folder.mkdir(parents=True, exist_ok=True)
        logs[stage, tree] = (folder / "trials.jsonl").open("w")
    results: dict[tuple[str, str], list[dict[str, Any]]] = {run: [] for run in runs}
    try:
        for spec, result in _results(specs, workers):
            results[spec.perception, spec.tree].append(result)
            logs[spec.perception, spec.tree].write(json.dumps(result) + "\n")
            logs[spec.perception, spec.tree].flush()
            if on_result is not None:
                on_result(result)
    finally:
        for log in logs.values():
            log.close()
    tags = {asset.name: tuple(asset.tags) for asset in assets}
    summary = {
        "task": task.name,
        "start_pose": start_pose,
        "trials": trials,
        "perception": {
            stage.name: {
                "reads_ground_truth": stage.reads_ground_truth,
                "trees": {tree: summarise(results[stage.name, tree], tags) for tree in trees},
            }
            for stage in stages
        },
    }
    staging = out / f".summary{suffix}.json.tmp"
    staging.write_text(json.dumps(summary, indent=2))
    staging.replace(out / f"summary{suffix}.json")
    return summary
