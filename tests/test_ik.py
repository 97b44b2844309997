"""IK reaches reachable poses within the limits, fails cleanly on unreachable ones, avoids self-collision."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest

from kpam_bt.errors import UserInputError
from kpam_bt.motion import bench
from kpam_bt.motion.ik import IkConfig, IkFrameError, pose_error, solve_ik
from kpam_bt.motion.kinematics import HAND_FRAME, Q_HOME, TOOL_FRAME, panda_model
from kpam_bt.motion.self_collision import self_collision_checker
from kpam_bt.transforms import make_X

# Shoulder swung back and the elbow folded: the forearm (link 5) dips into the base (links 0 and 1).
# Other solutions for the same tool pose are collision-free.
Q_TUCKED = np.array([2.49, -1.77, -2.9, -2.84, -0.95, 3.36, 0.38])


@pytest.mark.parametrize("frame", [HAND_FRAME, TOOL_FRAME])
def test_reaches_random_reachable_targets_within_limits(frame):
    panda, config = panda_model(), IkConfig()
    for q_true in panda.arm_limits.sample(np.random.default_rng(11), 150):
        X_WTarget = panda.fk(q_true, frame)
        result = solve_ik(X_WTarget, frame=frame, q_seed=Q_HOME)
        assert result.success
        assert panda.arm_limits.contains(result.q)
        position_error, rotation_error = pose_error(panda.fk(result.q, frame), X_WTarget)
        assert position_error <= config.position_tolerance_m and rotation_error <= config.rotation_tolerance_rad
        assert (position_error, rotation_error) == pytest.approx((result.position_error_m, result.rotation_error_rad), abs=1e-12)


def test_seed_at_a_solution_returns_that_solution():
    panda = panda_model()
    for q_true in panda.arm_limits.sample(np.random.default_rng(12), 20):
        result = solve_ik(panda.fk(q_true, TOOL_FRAME), q_seed=q_true)
        assert result.success and result.q7_samples == 1
        np.testing.assert_allclose(result.q, q_true, atol=1e-7)


def test_small_move_stays_near_the_current_configuration():
    panda = panda_model()
    X_WT = panda.fk(Q_HOME, TOOL_FRAME)
    X_WT[:3, 3] += [0.03, -0.02, 0.05]
    result = solve_ik(X_WT, q_seed=Q_HOME)
    assert result.success
    assert np.abs(result.q - Q_HOME).max() < 0.3


def test_unreachable_target_reports_failure():
    X_WT = make_X(p=[2.0, 0.0, 0.5])
    result = solve_ik(X_WT)
    assert not result.success
    assert result.q is None and math.isinf(result.position_error_m)
    assert result.q7_samples == 1 + 6 + 2 + 16 * (2**4 - 1)


def test_self_colliding_solution_is_rejected_when_asked():
    checker = self_collision_checker()
    assert checker.in_collision(Q_TUCKED)
    X_WT = panda_model().fk(Q_TUCKED, TOOL_FRAME)
    plain = solve_ik(X_WT, q_seed=Q_TUCKED)
    np.testing.assert_allclose(plain.q, Q_TUCKED, atol=1e-7)
    avoiding = solve_ik(X_WT, q_seed=Q_TUCKED, config=IkConfig(avoid_self_collision=True))
    assert avoiding.success and avoiding.rejected >= 1
    assert not checker.in_collision(avoiding.q)
    assert avoiding.position_error_m <= 1e-5 and avoiding.rotation_error_rad <= 1e-4


def test_frame_not_fixed_to_the_last_link_is_refused():
    with pytest.raises(IkFrameError, match="panda_link7"):
        solve_ik(np.eye(4), frame="panda_leftfinger")


def test_bench_prints_the_json_contract(capsys):
    assert bench.main(argparse.Namespace(which="ik", json=True, count=25, seed=3)) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    report = json.loads(lines[-1])
    assert set(report) == {"ours", "pybullet", "drake"}
    for row in ("ours", "pybullet"):
        assert set(report[row]) == {"success_rate", "median_ms", "mean_ms"}
        assert 0.0 <= report[row]["success_rate"] <= 1.0 and report[row]["median_ms"] > 0.0
    assert report["ours"]["success_rate"] == 1.0
    assert lines[0].startswith("| IK solver (25 random reachable Panda poses")


def test_bench_refuses_a_count_below_one():
    with pytest.raises(UserInputError, match="--count"):
        bench.main(argparse.Namespace(which="ik", json=False, count=0, seed=0))
