"""`kpam-bt solve` and `kpam-bt bench solver`, run in-process through the CLI entry point."""

from __future__ import annotations

import importlib.util
import json
from collections import Counter

import numpy as np
import pytest

from kpam_bt.cli import main
from kpam_bt.kpam.bench import _orders
from kpam_bt.task import load_task
from kpam_bt.kpam.sampling import random_keypoints_W
from kpam_bt.transforms import transform_points
from kpam_bt.world.layout import fixture_frames


def write_keypoints(path, keypoints) -> str:
    path.write_text(json.dumps({name: np.asarray(p).tolist() for name, p in keypoints.items()}))
    return str(path)


def last_json(output: str) -> dict:
    return json.loads(output.strip().splitlines()[-1])


def test_solve_task_file_prints_json_last(tmp_path, capsys):
    keypoints = random_keypoints_W("mug", np.random.default_rng(0))
    keypoints_path = write_keypoints(tmp_path / "kp.json", keypoints)
    assert main(["solve", "mug_on_rack", "--keypoints", keypoints_path, "--json"]) == 0
    out = capsys.readouterr().out
    assert "T_approach:" in out and "constraints[0] (point_to_point handle_center)" in out
    result = last_json(out)
    assert set(result) == {"status", "T_action", "cost", "max_violation", "iterations", "solve_ms"}
    assert result["status"] == "optimal" and result["max_violation"] <= 1e-6 and result["solve_ms"] > 0
    T = np.array(result["T_action"])
    peg = load_task("mug_on_rack").kpam.constraints[0]  # handle_center on the peg, in rack/peg_base
    expected = transform_points(fixture_frames()[peg.frame], peg.target)
    np.testing.assert_allclose(transform_points(T, keypoints["handle_center"]), expected, atol=1e-8)


def test_fixtures_file_moves_the_target(tmp_path, capsys):
    keypoints = random_keypoints_W("mug", np.random.default_rng(1))
    fixtures = tmp_path / "fixtures.yaml"
    fixtures.write_text("shelf/surface: {position: [0.2, 0.3, 0.5], rpy_rad: [0.0, 0.0, 1.0]}\n")
    code = main(["solve", "mug_on_shelf", "--keypoints", write_keypoints(tmp_path / "kp.json", keypoints),
                 "--fixtures", str(fixtures), "--json"])
    assert code == 0
    T = np.array(last_json(capsys.readouterr().out)["T_action"])
    np.testing.assert_allclose(transform_points(T, keypoints["bottom_center"]), [0.2, 0.3, 0.503], atol=1e-9)


def test_bare_spec_reports_infeasible_as_a_result(tmp_path, capsys):
    spec = tmp_path / "spec.yaml"
    spec.write_text(
        "category: mug\n"
        "keypoints: [handle_center]\n"
        "constraints:\n"
        "  - {type: point_to_point, keypoint: handle_center, target: [0.3, 0.0, 0.3]}\n"
        "  - {type: half_space, keypoints: [handle_center], normal: [0, 0, -1], offset_m: -0.4}\n"
    )
    keypoints = write_keypoints(tmp_path / "kp.json", {"handle_center": [0.5, 0.1, 0.05]})
    assert main(["solve", str(spec), "--keypoints", keypoints, "--json"]) == 0
    out = capsys.readouterr().out
    assert "infeasible: constraints[0] (point_to_point handle_center) conflicts with constraints[1]" in out
    assert last_json(out)["status"] == "infeasible"


@pytest.mark.parametrize("keypoints_text, message", [
    ('{"top_center": [0, 0, 0.1], "bottom_center": [0, 0, 0]}', "kp.json: keypoints: missing handle_center"),
    ("[1, 2, 3]", "kp.json: must map keypoint names to world [x, y, z]"),
    ("{not json", "kp.json: not valid JSON"),
])
def test_bad_keypoints_file_exits_2(tmp_path, capsys, keypoints_text, message):
    path = tmp_path / "kp.json"
    path.write_text(keypoints_text)
    assert main(["solve", "mug_on_rack", "--keypoints", str(path)]) == 2
    assert message in capsys.readouterr().err


def test_bad_spec_and_fixtures_exit_2_listing_every_problem(tmp_path, capsys):
    spec = tmp_path / "bad.yaml"
    spec.write_text(
        "category: mug\n"
        "keypoints: [handle_center]\n"
        "costs:\n"
        "  - {type: point_to_point, keypoint: handel_center, target: [0, 0, 0]}\n"
        "  - {type: point_to_point, keypoint: handle_center, target: [0, 0, 0], frame: rack/peg_tipp}\n"
    )
    keypoints = write_keypoints(tmp_path / "kp.json", {"handle_center": [0.5, 0.1, 0.05]})
    assert main(["solve", str(spec), "--keypoints", keypoints]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2
    assert err[0] == ("kpam-bt solve: error: bad.yaml: costs[0].keypoint: 'handel_center' is not a keypoint of mug "
                      "(bottom_center, handle_center, top_center)")
    assert "costs[1].frame: 'rack/peg_tipp' is not a frame of the cell" in err[1]

    fixtures = tmp_path / "fixtures.json"
    fixtures.write_text('{"rack/peg_base": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}')
    assert main(["solve", "mug_on_rack", "--keypoints", keypoints, "--fixtures", str(fixtures)]) == 2
    assert "fixtures.json: rack/peg_base: the 4x4 matrix is not a rigid transform" in capsys.readouterr().err


def test_bench_solver_json(capsys):
    assert main(["bench", "solver", "--count", "3", "--seed", "1", "--json"]) == 0
    out = capsys.readouterr().out
    assert "| mug_on_rack |" in out
    result = last_json(out)
    assert set(result["tasks"]) == {"mug_on_rack", "mug_on_shelf", "shoe_on_rack"}
    for entry in result["tasks"].values():
        assert set(entry) == {"ours", "slsqp", "drake", "speedup_vs_slsqp", "cost_gap_vs_slsqp"}
        assert set(entry["ours"]) == {"median_ms", "p99_ms", "success_rate"}
        assert entry["ours"]["success_rate"] == 1.0 and entry["speedup_vs_slsqp"] > 0.0  # timed in the bench, not here
        assert abs(entry["cost_gap_vs_slsqp"]) < 1e-6
    if importlib.util.find_spec("pydrake") is None:
        assert all(entry["drake"] is None for entry in result["tasks"].values())


def test_bench_rejects_a_bad_count(capsys):
    assert main(["bench", "solver", "--count", "0"]) == 2
    assert "--count: 0 must be at least 1" in capsys.readouterr().err


@pytest.mark.parametrize("n", [2, 3, 4, 5])
def test_bench_orders_balance_first_and_predecessor(n):
    """The bench's solver orders: every solver comes first equally often and right after each other
    solver equally often (a rotated order kept ours right after Drake on three problems in four)."""
    orders = _orders(n)
    assert all(sorted(order) == list(range(n)) for order in orders)
    firsts = Counter(order[0] for order in orders)
    pairs = Counter((order[i], order[i + 1]) for order in orders for i in range(n - 1))
    assert len(firsts) == n and len(set(firsts.values())) == 1
    assert len(pairs) == n * (n - 1) and len(set(pairs.values())) == 1
