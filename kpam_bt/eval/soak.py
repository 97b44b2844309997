"""`kpam-bt soak DIR [--against DIR2] [--json]`: the reliability figures of a protocol run (issue 11 §4).

A soak is ``kpam-bt eval --protocol soak --out DIR`` (kpam_bt/eval/protocol.py: 500 trials over the
three tasks, all in one pool of worker processes). This reads what it wrote and checks:

- **crashes**: trials the runner recorded as CRASH (a trial raised, or its worker died);
- **hangs**: trials recorded as TRIAL_TIMEOUT, and the longest trial against the limit;
- **completeness**: every planned trial has a result;
- **memory**: each worker process's resident memory (the ``worker`` field of every trial's JSON,
  kpam_bt/eval/campaign.py) from the trial a tenth of the way through its trials (trial 50 of
  500 with one worker) to its last; growth must stay under `MEMORY_GROWTH_LIMIT`;
- with ``--against DIR2`` (the same protocol run again): the same seeds give the same results,
  compared field by field (success, failure code and skill, recoveries, every judge metric).

Prints one line per figure, and with --json a last line ``{"trials", "planned", "crashes", "hangs",
"longest_trial_s", "trial_timeout_s", "workers": [{"pid", "trials", "rss_from_mb", "rss_to_mb",
"growth"}], "max_memory_growth", "rerun": {"compared", "same", "different": [...]} | null, "passed"}``,
also written to DIR/soak.json. Exit 0 when every check passes, 1 when one fails, 2 for a folder
that holds no protocol run.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from kpam_bt.errors import UserInputError
from kpam_bt.eval.campaign import CRASH, TRIAL_TIMEOUT, write_json_atomically
from kpam_bt.eval.protocol import PROTOCOL_FILE
from kpam_bt.eval.report import read_log

MEMORY_GROWTH_LIMIT = 0.10
"""The issue's bound on a worker's memory growth over a soak."""
WARMUP_FRACTION = 0.1
"""A worker's memory is followed from the trial this far through its trials (imports and caches settle first)."""
SOAK_FILE = "soak.json"


@dataclass(frozen=True)
class TrialKey:
    """Which trial of a protocol run: its campaign folder (relative), stage, tree and seed."""

    folder: str
    stage: str
    tree: str
    seed: int


def protocol_results(folder: str | Path) -> tuple[dict[TrialKey, dict[str, Any]], int, float, list[str]]:
    """A protocol run's results by trial, how many trials it planned, its trial time limit and the read warnings."""
    root = Path(folder)
    described = root / PROTOCOL_FILE
    if not described.is_file():
        raise UserInputError(f"{root}: holds no protocol run ({PROTOCOL_FILE} missing; see kpam-bt eval --protocol)")
    try:
        parts = json.loads(described.read_text(encoding="utf-8"))["parts"]
    except (ValueError, KeyError, TypeError, UnicodeDecodeError):
        raise UserInputError(f"{described}: not a protocol description kpam-bt eval wrote") from None
    results: dict[TrialKey, dict[str, Any]] = {}
    planned, timeout_s, warnings = 0, math.inf, []
    for part in parts:
        campaign = root / part["folder"]
        suffix, config = _config(campaign, part["start_pose"])
        timeout_s = min(timeout_s, float(config.get("trial_timeout_s", math.inf)))
        for stage in part["perception"]:
            for tree in part["trees"]:
                planned += len(part["trials"])
                log = campaign / stage / f"{tree}{suffix}" / "trials.jsonl"
                for result in read_log(log, warnings):
                    results[TrialKey(part["folder"], stage, f"{tree}{suffix}", int(result["seed"]))] = result
    return results, planned, timeout_s, warnings


def _config(campaign: Path, start_pose: str) -> tuple[str, dict[str, Any]]:
    """The folders' suffix (``@<pose>`` for a start other than the task's own) and config of `campaign`'s campaign
    from `start_pose` ("" and {} before it has begun)."""
    for path in sorted(campaign.glob("config*.json")):
        try:
            config = json.loads(path.read_text(encoding="utf-8"))
        except (ValueError, UnicodeDecodeError):
            raise UserInputError(f"{path}: not a campaign configuration kpam-bt eval wrote") from None
        if isinstance(config, dict) and config.get("start_pose") == start_pose:
            return path.name[len("config"):-len(".json")], config
    return "", {}


def memory_growth(results: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Per worker process (by pid, in its own trial order): resident memory at the trial `WARMUP_FRACTION` through its
    trials and at its last, and the growth between them (None for a worker with a single trial)."""
    by_pid: dict[int, list[tuple[int, float]]] = {}
    for result in results:
        worker = result.get("worker")
        if isinstance(worker, Mapping):
            by_pid.setdefault(int(worker["pid"]), []).append((int(worker["trial"]), float(worker["rss_mb"])))
    rows = []
    for pid, series in sorted(by_pid.items()):
        series.sort()
        start = series[min(len(series) - 1, int(WARMUP_FRACTION * len(series)))]
        end = series[-1]
        growth = (end[1] - start[1]) / start[1] if len(series) > 1 else None
        rows.append({
            "pid": pid, "trials": len(series), "from_trial": start[0], "to_trial": end[0],
            "rss_from_mb": start[1], "rss_to_mb": end[1], "growth": growth,
        })
    return rows


def outcome(result: Mapping[str, Any]) -> dict[str, Any]:
    """What must be the same for the same seed: success, failure code and skill, recoveries, judge metrics."""
    failure = result.get("failure_reason") or {}
    return {
        "success": result["success"],
        "failure": [failure.get("code"), failure.get("skill")] if failure else None,
        "recoveries": [[r.get("name"), r.get("skill")] for r in result.get("recoveries", [])],
        "metrics": result.get("metrics", {}),
    }


def compare_runs(
    first: Mapping[TrialKey, Mapping[str, Any]], second: Mapping[TrialKey, Mapping[str, Any]]
) -> dict[str, Any]:
    """The trials both runs hold, how many of them had the same outcome, and the differing ones (key and both
    outcomes)."""
    common = sorted(set(first) & set(second), key=lambda k: (k.folder, k.stage, k.tree, k.seed))
    different = [
        {"trial": vars(key), "first": outcome(first[key]), "second": outcome(second[key])}
        for key in common
        if outcome(first[key]) != outcome(second[key])
    ]
    return {"compared": len(common), "same": len(common) - len(different), "different": different}


def soak_figures(folder: str | Path, against: str | Path | None = None) -> tuple[dict[str, Any], list[str]]:
    """The figures of the module docstring, and the warnings reading the logs gave."""
    results, planned, timeout_s, warnings = protocol_results(folder)
    codes = [(r.get("failure_reason") or {}).get("code") for r in results.values()]
    longest = max((float(r["timings"]["total_s"]) for r in results.values() if r["timings"].get("total_s") is not None), default=0.0)
    workers = memory_growth(list(results.values()))
    growths = [w["growth"] for w in workers if w["growth"] is not None]
    rerun = None
    if against is not None:
        again, _, _, more = protocol_results(against)
        warnings += more
        rerun = compare_runs(results, again)
    figures = {
        "trials": len(results),
        "planned": planned,
        "successes": sum(bool(r["success"]) for r in results.values()),
        "crashes": codes.count(CRASH),
        "hangs": codes.count(TRIAL_TIMEOUT),
        "longest_trial_s": longest,
        "trial_timeout_s": timeout_s,
        "workers": workers,
        "max_memory_growth": max(growths, default=None),
        "rerun": rerun,
    }
    figures["passed"] = bool(
        figures["trials"] == planned and figures["crashes"] == 0 and figures["hangs"] == 0
        and all(g < MEMORY_GROWTH_LIMIT for g in growths)
        and (rerun is None or (not rerun["different"] and rerun["compared"] == planned))
    )
    return figures, warnings


def _lines(figures: Mapping[str, Any]) -> list[str]:
    lines = [
        f"trials: {figures['trials']} of {figures['planned']} planned, {figures['successes']} succeeded",
        f"crashes: {figures['crashes']}; hangs (past the {figures['trial_timeout_s']:g} s limit): {figures['hangs']}; "
        f"longest trial {figures['longest_trial_s']:.1f} s",
    ]
    for w in figures["workers"]:
        growth = "n/a" if w["growth"] is None else f"{100 * w['growth']:+.1f} %"
        lines.append(
            f"worker {w['pid']}: {w['trials']} trials, resident memory {w['rss_from_mb']:.0f} MiB at its trial "
            f"{w['from_trial']} -> {w['rss_to_mb']:.0f} MiB at its trial {w['to_trial']} ({growth}; limit "
            f"{100 * MEMORY_GROWTH_LIMIT:g} %)"
        )
    rerun = figures["rerun"]
    if rerun is not None:
        lines.append(f"rerun: {rerun['same']} of {rerun['compared']} compared trials gave the same outcome")
        lines += [f"  differs: {d['trial']}: {d['first']} vs {d['second']}" for d in rerun["different"][:10]]
    lines.append("soak: " + ("passed" if figures["passed"] else "FAILED"))
    return lines


def main(args: argparse.Namespace) -> int:
    figures, warnings = soak_figures(args.folder, args.against)
    for warning in warnings:
        print(f"warning: {warning}")
    print("\n".join(_lines(figures)))
    write_json_atomically(Path(args.folder) / SOAK_FILE, figures)
    if args.json:
        print(json.dumps(figures))
    return 0 if figures["passed"] else 1
