"""The pick-and-place acceptance, measured in physics through the trees: each task's own tree with the
oracle perception stage (the ablation that isolates manipulation from perception) on 10 fixed
test-split instances, each judged by the task's physics judge (a shoe's toe and heel within 5 cm of
their targets). At least 9 of 10 must succeed per task."""

from __future__ import annotations

import pytest

from kpam_bt.eval.trial import run_trial

SEEDS = tuple(range(10))
REQUIRED_SUCCESSES = 9


@pytest.mark.slow
@pytest.mark.parametrize("task", ["mug_on_shelf", "mug_on_rack", "shoe_on_rack"])
def test_the_task_tree_succeeds_on_nine_of_ten_test_instances(task):
    results = [run_trial(task, seed, perception="oracle") for seed in SEEDS]
    for r in results:
        metrics = ", ".join(f"{k}={v:.3f}" for k, v in sorted(r.metrics.items()) if k.endswith(("_m", "_rad")))
        print(f"{task} seed {r.seed} {r.object}: {'ok' if r.success else r.failure_reason} [{metrics}] {r.timings['total_s']:.1f} s")
    failures = [(r.seed, r.failure_reason) for r in results if not r.success]
    assert len(SEEDS) - len(failures) >= REQUIRED_SUCCESSES, f"{task}: failures {failures}"
