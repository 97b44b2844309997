"""Statistics over run JSONs, on hand-made results whose numbers are worked out in the comments."""

from __future__ import annotations

import json
import math

import pytest
from scipy.stats import binomtest, norm

from kpam_bt.eval.aggregate import describe, judge_statistics, wilson_interval
from kpam_bt.eval.judges import EXECUTION_ERROR_GOAL_M


def run(success: bool, **metrics: float) -> dict:
    """A run JSON as far as the statistics read it (the rest of TrialResult.as_dict() is ignored)."""
    failure = None if success else {"code": "JUDGE" if metrics else "NO_GRASP", "message": "", "skill": "judge"}
    return {"task": "shoe_on_rack", "success": success, "failure_reason": failure, "metrics": metrics}


SHOES = [
    run(True, toe_error_horizontal_m=0.01, heel_error_horizontal_m=0.02, execution_error_max_m=0.005,
        execution_error_toe_bottom_m=0.005, execution_error_heel_bottom_m=0.004),
    run(True, toe_error_horizontal_m=0.03, heel_error_horizontal_m=0.04, execution_error_max_m=0.02,
        execution_error_toe_bottom_m=0.02, execution_error_heel_bottom_m=0.015),
    run(False, toe_error_horizontal_m=0.08, heel_error_horizontal_m=0.01, execution_error_max_m=0.08,
        execution_error_toe_bottom_m=0.08, execution_error_heel_bottom_m=0.01),  # the judge failed it
    run(True, toe_error_horizontal_m=0.02, heel_error_horizontal_m=0.03, execution_error_max_m=0.008,
        execution_error_toe_bottom_m=0.008, execution_error_heel_bottom_m=0.007),
    run(False),  # the tree failed: no judge, no metrics
]


def test_the_shoe_errors_over_finished_and_over_successful_trials():
    stats = judge_statistics(SHOES)

    assert (stats["trials"], stats["finished"], stats["successes"]) == (5, 4, 3)
    toe = stats["metrics"]["toe_error_horizontal_m"]
    # Finished: 0.01, 0.03, 0.08, 0.02. Mean 0.035; squared deviations 6.25, 0.25, 20.25, 2.25 (x 1e-4)
    # sum to 29e-4, / 3 -> std 0.031091; median (0.02 + 0.03) / 2; p95 at rank 0.95 * 3 = 2.85 of the
    # sorted values: 0.03 + 0.85 * (0.08 - 0.03) = 0.0725.
    assert toe["finished"] == pytest.approx(
        {"count": 4, "mean": 0.035, "std": math.sqrt(29e-4 / 3), "median": 0.025, "p95": 0.0725}
    )
    # Successful: 0.01, 0.03, 0.02. Mean 0.02, std 0.01, median 0.02, p95 at rank 1.9: 0.02 + 0.9 * 0.01.
    assert toe["successful"] == pytest.approx({"count": 3, "mean": 0.02, "std": 0.01, "median": 0.02, "p95": 0.029})
    heel = stats["metrics"]["heel_error_horizontal_m"]["successful"]
    assert (heel["mean"], heel["std"]) == pytest.approx((0.03, 0.01))
    # Every metric of interest found, the fixed ones first, then the per-keypoint execution errors by name.
    assert list(stats["metrics"]) == [
        "toe_error_horizontal_m",
        "heel_error_horizontal_m",
        "execution_error_max_m",
        "execution_error_heel_bottom_m",
        "execution_error_toe_bottom_m",
    ]
    assert stats["metrics"]["execution_error_heel_bottom_m"]["finished"]["median"] == pytest.approx(0.0085)


def test_the_share_of_trials_within_the_execution_goal():
    below = judge_statistics(SHOES)["below"]

    # 0.005 and 0.008 are under 1 cm; 0.02 and 0.08 are not; the fifth trial never reached the judge.
    assert below == {
        "execution_error_max_m": {
            "threshold_m": EXECUTION_ERROR_GOAL_M, "count": 2, "of_trials": 2 / 5, "of_finished": 2 / 4,
        }
    }


def test_the_mug_on_shelf_share_under_3_cm_and_its_components():
    def mug(success: bool, horizontal_m: float, vertical_m: float) -> dict:
        return run(
            success,
            bottom_center_error_m=math.hypot(horizontal_m, vertical_m),
            bottom_center_error_horizontal_m=horizontal_m,
            bottom_center_error_vertical_m=vertical_m,
        )

    # Errors 0.01 (8 mm across, 6 mm up), 0.025, 0.03 and 0.06; the last failed by the judge, then a tree failure.
    shelf = [mug(True, 0.008, 0.006), mug(True, 0.025, 0.0), mug(True, 0.03, 0.0), mug(False, 0.06, 0.0), run(False)]

    stats = judge_statistics(shelf)

    # Strictly under 3 cm: 0.01 and 0.025 (0.03 is not), of 5 trials and of the 4 the judge saw.
    expected = {"threshold_m": 0.03, "count": 2, "of_trials": 0.4, "of_finished": 0.5}
    assert stats["below"]["bottom_center_error_m"] == expected
    assert stats["metrics"]["bottom_center_error_m"]["successful"]["mean"] == pytest.approx(0.065 / 3)
    assert stats["metrics"]["bottom_center_error_horizontal_m"]["finished"]["median"] == pytest.approx(0.0275)
    assert stats["metrics"]["bottom_center_error_vertical_m"]["finished"]["mean"] == pytest.approx(0.0015)
    assert "execution_error_max_m" not in stats["below"]


def test_missing_data_is_none_and_the_output_is_strict_json():
    one = judge_statistics([run(True, handle_to_peg_axis_m=0.012), run(False, handle_to_peg_axis_m=float("nan"))])
    nothing = judge_statistics([])

    hang = one["metrics"]["handle_to_peg_axis_m"]
    assert hang["finished"] == {"count": 1, "mean": 0.012, "std": None, "median": 0.012, "p95": 0.012}  # NaN skipped
    assert nothing == {
        "trials": 0, "finished": 0, "successes": 0, "success_interval_95": None, "metrics": {}, "below": {}
    }
    failed = judge_statistics([run(False, toe_error_horizontal_m=0.09)])
    assert failed["metrics"]["toe_error_horizontal_m"]["successful"] == describe([])
    assert describe([]) == {"count": 0, "mean": None, "std": None, "median": None, "p95": None}
    for stats in (one, nothing, failed, judge_statistics(SHOES)):
        assert json.loads(json.dumps(stats, allow_nan=False)) == stats


def test_wilson_interval_matches_scipy_and_known_values():
    z = float(norm.ppf(0.975))
    for successes, n in ((42, 50), (47, 50), (1, 3), (0, 10), (10, 10)):
        expected = binomtest(successes, n).proportion_ci(confidence_level=0.95, method="wilson")
        assert wilson_interval(successes, n, z=z) == pytest.approx((expected.low, expected.high), abs=1e-12)
    # 0 of 10 at z = 1.96: high = (z^2 / n) / (1 + z^2 / n) = 0.38416 / 1.38416; 10 of 10 mirrors it.
    assert wilson_interval(0, 10) == (0.0, pytest.approx(0.38416 / 1.38416))
    assert wilson_interval(10, 10) == (pytest.approx(1.0 / 1.38416), 1.0)
    assert judge_statistics(SHOES)["success_interval_95"] == pytest.approx(list(wilson_interval(3, 5)))
    for successes, n in ((1, 0), (-1, 5), (6, 5)):
        with pytest.raises(ValueError, match="need n >= 1"):
            wilson_interval(successes, n)
