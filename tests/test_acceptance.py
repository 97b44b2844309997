"""Issue 4's acceptance, measured in physics: the scripted pick-and-place (ground-truth keypoints,
the kPAM solver, grasps planned on the wrist camera's cloud) on 10 fixed test-split instances per
task, each judged by the task's physics judge. At least 9 of 10 must succeed per task, and a shoe
the judge accepts must also lie where the hand put it: its keypoints less than SHOE_SHIFT_M from
the place pose after release, retreat and settling (a shoe dragged round on the rack by fingers
that did not let go still rests on it, sole down, and the judge has no tolerance on where)."""

from __future__ import annotations

import pytest

from kpam_bt.manipulation.scripted import scripted_pick_and_place

SEEDS = tuple(range(10))
REQUIRED_SUCCESSES = 9
SHOE_SHIFT_M = 0.05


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
    if task == "shoe_on_rack":
        shifts_m = {o.seed: o.metrics["release_shift_m"] for o in outcomes if o.success}
        moved = [(seed, round(shift_m, 3)) for seed, shift_m in shifts_m.items() if shift_m >= SHOE_SHIFT_M]
        assert not moved, f"shoes moved off the place pose after release (seed, m): {moved}"
