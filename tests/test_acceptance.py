"""Issue 4's acceptance, measured in physics: the scripted pick-and-place (ground-truth keypoints,
the kPAM solver, grasps planned on the wrist camera's cloud) on 10 fixed test-split instances per
task, each judged by the task's physics judge. At least 9 of 10 must succeed per task."""

from __future__ import annotations

import pytest

from kpam_bt.manipulation.scripted import scripted_pick_and_place

SEEDS = tuple(range(10))
REQUIRED_SUCCESSES = 9


@pytest.mark.slow
@pytest.mark.parametrize("task", ["mug_on_shelf", "mug_on_rack", "shoe_on_rack"])
def test_scripted_pick_and_place_succeeds_on_nine_of_ten_test_instances(task):
    outcomes = [scripted_pick_and_place(task, seed) for seed in SEEDS]
    for o in outcomes:
        metrics = ", ".join(f"{k}={v:.3f}" for k, v in sorted(o.metrics.items()) if k.endswith(("_m", "_rad")))
        print(f"{task} seed {o.seed} {o.object}: {'ok' if o.success else 'FAILED at ' + str(o.stage_failed)} "
              f"{o.reason or ''} [{metrics}] {o.timings['total_s']:.1f} s")
    successes = sum(o.success for o in outcomes)
    failures = [(o.seed, o.stage_failed, o.reason) for o in outcomes if not o.success]
    assert successes >= REQUIRED_SUCCESSES, f"{task}: {successes}/{len(SEEDS)} succeeded; failures: {failures}"
