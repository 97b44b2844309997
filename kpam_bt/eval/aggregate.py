"""Statistics over many run JSONs: the judges' errors as the paper reports them, and success intervals.

    stats = judge_statistics([json.loads(line) for line in open("runs/eval/learned/shoe_on_rack/trials.jsonl")])
    stats["metrics"]["toe_error_horizontal_m"]["successful"]   # {"count", "mean", "std", "median", "p95"}
    stats["below"]["bottom_center_error_m"]["of_trials"]       # Fig. 5e: the share of trials under 3 cm

Pure functions of the run JSON (`kpam_bt.eval.trial.TrialResult.as_dict()`): each result needs
``success`` (bool) and ``metrics`` ({name: float}, SI units, empty when the tree failed and no judge
ran). Every number returned is a Python float or int, or None where there is no data, so the output
is JSON (no NaN). The paper's figures are the model: Fig. 5d gives the shoes' horizontal toe and heel
errors as mean and standard deviation over the trials that ended on the rack, Fig. 5e the mugs'
bottom_center error as a distribution and the share under 3 cm.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from kpam_bt.eval.judges import EXECUTION_ERROR_GOAL_M

JUDGE_METRICS = (
    "toe_error_horizontal_m",
    "heel_error_horizontal_m",
    "bottom_center_error_m",
    "bottom_center_error_horizontal_m",
    "bottom_center_error_vertical_m",
    "handle_to_peg_axis_m",
    "execution_error_max_m",
)
"""The metrics `judge_statistics` describes, in this order, followed by every other ``execution_error_*_m``."""

SHELF_ERROR_GOAL_M = 0.03
"""[m] Fig. 5e: the paper counts the mug-on-shelf trials whose bottom_center error is under 3 cm."""
THRESHOLDS_M = {"bottom_center_error_m": SHELF_ERROR_GOAL_M, "execution_error_max_m": EXECUTION_ERROR_GOAL_M}
"""metric -> bound [m]: `judge_statistics` counts the trials strictly below it."""


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a success rate, `successes` of `n` trials (z = 1.96: 95 %).

    With p = successes / n: (p + z^2/2n -+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n). Unlike the normal
    approximation it stays inside [0, 1] and is not empty at 0 or n successes (then low = 0 or high = 1).
    """
    if n < 1 or not 0 <= successes <= n:
        raise ValueError(f"wilson_interval: successes={successes} of n={n}; need n >= 1 and 0 <= successes <= n")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return low, high


def describe(values: Sequence[float]) -> dict[str, float | int | None]:
    """``{"count", "mean", "std", "median", "p95"}`` of `values`.

    `std` is the sample standard deviation (ddof = 1), None for fewer than two values; `p95` is the 95th
    percentile interpolated linearly between order statistics (numpy's default). All None but `count`
    when `values` is empty.
    """
    if not values:
        return {"count": 0, "mean": None, "std": None, "median": None, "p95": None}
    x = np.asarray(values, float)
    return {
        "count": len(x),
        "mean": float(x.mean()),
        "std": float(x.std(ddof=1)) if len(x) > 1 else None,
        "median": float(np.median(x)),
        "p95": float(np.percentile(x, 95)),
    }


def _metric_names(results: Sequence[Mapping[str, Any]]) -> list[str]:
    present = {name for result in results for name in result["metrics"]}
    per_keypoint = (n for n in present if n.startswith("execution_error_") and n.endswith("_m"))
    others = sorted(n for n in per_keypoint if n not in JUDGE_METRICS)
    return [name for name in JUDGE_METRICS if name in present] + others


def _values(results: Sequence[Mapping[str, Any]], name: str) -> list[float]:
    """The finite values of metric `name` over `results` (a trial without it, or with NaN, adds nothing)."""
    values = (result["metrics"].get(name) for result in results)
    return [float(v) for v in values if v is not None and math.isfinite(v)]


def _share(count: int, of: int) -> float | None:
    return count / of if of else None


def judge_statistics(results: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The judges' errors over `results` (run JSON dicts of one task and run), as the paper reports them.

    Returns::

        {"trials": N, "finished": F, "successes": S,
         "success_interval_95": [low, high] | None,      # wilson_interval(S, N); None when N = 0
         "metrics": {name: {"finished": describe(...), "successful": describe(...)}},
         "below": {name: {"threshold_m", "count", "of_trials", "of_finished"}}}

    A trial is *finished* when the tree succeeded and the judge ran (its ``metrics`` are not empty),
    whether or not the judge passed it; *successful* trials are those with ``success``. `metrics` has an
    entry for each of `JUDGE_METRICS` and each ``execution_error_*_m`` found in any result, first those in
    `JUDGE_METRICS`' order, then the rest by name. `below` has an entry for each metric of `THRESHOLDS_M`
    found: ``count`` finished trials strictly under ``threshold_m``, as a share of all trials
    (``of_trials``: a trial that never reached the judge is not under, as in the paper's Fig. 5e) and of
    the finished ones; a share is None when its denominator is 0.
    """
    finished = [r for r in results if r["metrics"]]
    successful = [r for r in finished if r["success"]]
    successes = sum(bool(r["success"]) for r in results)
    names = _metric_names(finished)
    below = {}
    for name in names:
        if name in THRESHOLDS_M:
            count = sum(v < THRESHOLDS_M[name] for v in _values(finished, name))
            below[name] = {
                "threshold_m": THRESHOLDS_M[name],
                "count": count,
                "of_trials": _share(count, len(results)),
                "of_finished": _share(count, len(finished)),
            }
    return {
        "trials": len(results),
        "finished": len(finished),
        "successes": successes,
        "success_interval_95": list(wilson_interval(successes, len(results))) if results else None,
        "metrics": {
            name: {"finished": describe(_values(finished, name)), "successful": describe(_values(successful, name))}
            for name in names
        },
        "below": below,
    }
