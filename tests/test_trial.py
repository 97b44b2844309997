"""`kpam-bt run` and the trial runner: bad input exits 2 with one line; the start-pose override; whole trials
end to end (slow).

The end-to-end trials run the real trees in the simulator and are judged in physics; each one
takes 10 to 30 s on one core. Those that assert what the oracle stage measures (a hidden handle's
visibility) run on it; those on the learned stage skip until the shipped networks exist.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_perception_stage import requires_models
from test_trees_mocks import clean_blackboard  # noqa: F401 - autouse

from kpam_bt import registry
from kpam_bt.cli import START_POSES, main
from kpam_bt.errors import UserInputError
from kpam_bt.eval.campaign import run_campaign
from kpam_bt.eval.trial import run_trial
from kpam_bt.world.cell import OBJECT_POSES, Cell

RUN_KEYS = {"task", "seed", "tree", "object", "start_pose", "success", "failure_reason", "metrics", "timings", "recoveries", "perception"}


@pytest.mark.parametrize(
    "argv, message",
    [
        (["run", "mug_on_moon"], "task 'mug_on_moon' is neither a shipped task (mug_on_rack, mug_on_shelf, shoe_on_rack)"),
        (["run", "mug_on_rack", "--tree", "mug_on_mars"], "unknown tree 'mug_on_mars'"),
        (["run", "mug_on_rack", "--tree", "shoe_on_rack"], "tree 'shoe_on_rack' handles shoe tasks"),
    ],
)
def test_bad_input_exits_2_with_one_line_naming_it(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err


def test_an_object_of_another_category_exits_2(tmp_path, capsys):
    shoe = registry.load("category", "shoe").generate("test", 0, tmp_path)
    assert main(["run", "mug_on_shelf", "--object", str(shoe)]) == 2
    err = capsys.readouterr().err
    assert "category: 'shoe' does not fit task 'mug_on_shelf', whose category is 'mug'" in err


@pytest.mark.parametrize("command", [["run", "mug_on_shelf"], ["eval", "mug_on_shelf"]])
def test_a_bad_start_pose_exits_2_with_one_line_naming_the_choices(command, capsys):
    assert START_POSES == OBJECT_POSES  # the command line's choices are the cell's
    with pytest.raises(SystemExit) as exit_info:
        main([*command, "--start-pose", "sideways"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "'sideways'" in err and all(f"'{pose}'" in err for pose in OBJECT_POSES)


def test_a_bad_start_pose_is_one_user_error_before_anything_is_built_or_written(tmp_path):
    with pytest.raises(UserInputError, match=r"--start-pose: 'sideways' is not a start pose \(any, lying, upright\)") as info:
        run_trial("mug_on_shelf", 0, perception="oracle", object_pose="sideways")
    assert len(info.value.problems) == 1
    with pytest.raises(UserInputError, match="'sideways' is not a start pose"):
        run_campaign("mug_on_shelf", trials=1, perception=["oracle"], object_pose="sideways", out_dir=tmp_path)
    assert not list(tmp_path.iterdir())


def scripted_trial(spec):
    """Stands in for run_trial (module level: a worker process imports it): what the campaign hands a trial comes back."""
    return {
        "object": Path(spec.object_dir).name, "start_pose": spec.object_pose, "success": True, "failure_reason": None, "metrics": {},
        "recoveries": [], "perception": {"stage": spec.perception, "first": None, "reperceived": None},
        "timings": {"total_s": 1.0, "sim_time_s": 2.0},
    }


def test_a_campaign_from_another_start_pose_is_written_beside_the_tasks_own(tmp_path, monkeypatch):
    from kpam_bt.eval import campaign

    monkeypatch.setattr(campaign, "_run", scripted_trial)
    for pose in (None, "lying"):
        run_campaign("mug_on_shelf", trials=1, perception=["oracle"], object_pose=pose, out_dir=tmp_path)
    for pose, suffix in (("upright", ""), ("lying", "@lying")):
        assert json.loads((tmp_path / f"summary{suffix}.json").read_text())["start_pose"] == pose
        log = (tmp_path / "oracle" / f"mug_on_shelf{suffix}" / "trials.jsonl").read_text().splitlines()
        assert [json.loads(line)["start_pose"] for line in log] == [pose]


RECORDED = [
    "world/robot/panda_hand", "world/objects/mug_test_0002", "world/cameras/wrist", "world/cameras/fixed/rgb",
    "world/cameras/wrist/mask", "world/cameras/fixed/mask", "world/perception/wrist_view", "world/perception/fixed_in_hand",
    "world/kpam/targets", "world/kpam/T_action", "world/plan/grasp", "world/plan/pregrasp", "world/plan/approach",
    "bt/status", "metrics/kpam/cost",
]
NETWORK_VIEW = ["perception/wrist_view/crop", "perception/wrist_view/crop_mask", "perception/fixed_in_hand/crop"]


def run_json_and_recording(stage: str, tmp_path, capsys) -> tuple[dict, dict]:
    """`kpam-bt run mug_on_shelf --seed 2 --perception STAGE --rerun ... --json`: the run JSON and the recording's
    entities, after checking what every successful trial must show."""
    from kpam_bt.viz.rrd import contents, verify

    path = tmp_path / "trial.rrd"
    assert main(["run", "mug_on_shelf", "--seed", "2", "--perception", stage, "--rerun", str(path), "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert RUN_KEYS <= set(result)
    assert result["success"] is True and result["failure_reason"] is None, result["failure_reason"]
    assert result["object"] == "mug_test_0002" and result["tree"] == "mug_on_shelf"
    assert result["start_pose"] == "upright"  # the task's own
    assert result["metrics"]["bottom_center_error_m"] < 0.05 and result["timings"]["sim_time_s"] > 5.0
    perception = result["perception"]
    assert perception["stage"] == stage
    assert perception["first"]["skill"] == "SolveKpam" and perception["reperceived"]["skill"] == "RePerceive"
    assert set(perception["first"]["keypoint_error_mm"]) == {"top_center", "bottom_center", "handle_center"}
    verify(path)
    entities = contents(path)
    missing = [entity for entity in RECORDED if entity not in entities]
    assert not missing, f"missing {missing}; has {sorted(entities)}"
    assert any(entity.startswith("world/plan/") and "LineStrips3D" in " ".join(entities[entity]) for entity in entities)
    assert not list(tmp_path.glob(".*partial"))
    return perception, entities


@pytest.mark.slow
def test_run_json_and_the_recording_of_a_successful_oracle_trial(tmp_path, capsys):
    perception, entities = run_json_and_recording("oracle", tmp_path, capsys)
    # The oracle reads the true keypoints (no noise configured): scored at the capture they came from, the first
    # detection and the in-hand fit are exact; a wrong capture time would show the object's motion (centimetres).
    for moment in ("first", "reperceived"):
        errors = perception[moment]["keypoint_error_mm"]
        assert all(mm is not None and mm < 1.0 for mm in errors.values()), (moment, errors)
    assert not [entity for entity in NETWORK_VIEW if entity in entities]


@pytest.mark.slow
@requires_models
def test_run_json_and_the_recording_of_a_successful_learned_trial(tmp_path, capsys):
    perception, entities = run_json_and_recording("learned", tmp_path, capsys)
    errors = perception["first"]["keypoint_error_mm"]
    assert all(mm is not None and mm < 30.0 for mm in errors.values()), errors
    assert all(0.0 <= c <= 1.0 for c in perception["first"]["confidence"].values())
    missing = [entity for entity in NETWORK_VIEW if entity not in entities]
    assert not missing, f"missing {missing}; has {sorted(e for e in entities if e.startswith('perception'))}"
    assert "perception/wrist_view/heatmaps/handle_center" in entities


@pytest.mark.slow
@pytest.mark.parametrize("seed", [4, 5])
def test_the_mug_on_shelf_tree_succeeds(seed):
    result = run_trial("mug_on_shelf", seed, perception="oracle")
    assert result.success, (result.failure_reason, result.recoveries)
    assert result.metrics["robot_contact"] == 0.0 and result.metrics["tilt_rad"] < 0.1


@pytest.mark.slow
def test_a_mug_on_shelf_trial_from_a_lying_start_starts_lying_records_it_and_stands_the_mug_on_the_shelf(monkeypatch):
    drop_object, starts_X_WO = Cell.drop_object, []

    def noted_drop(cell, *args, **kwargs):  # the resting pose the simulator settled the dropped mug in
        starts_X_WO.append(drop_object(cell, *args, **kwargs))
        return starts_X_WO[-1]

    monkeypatch.setattr(Cell, "drop_object", noted_drop)
    result = run_trial("mug_on_shelf", 2, perception="oracle", object_pose="lying")
    (X_WO,) = starts_X_WO
    assert abs(X_WO[2, 2]) < 0.3, X_WO  # the mug's axis (its z) within 17 deg of horizontal after the drop
    assert result.start_pose == "lying" and result.as_dict()["start_pose"] == "lying"
    assert result.success, (result.failure_reason, result.recoveries)
    assert result.metrics["tilt_rad"] < 0.1  # ... and upright on the shelf at the end


@pytest.mark.slow
def test_a_hidden_handle_triggers_the_viewpoint_recovery_and_the_trial_still_succeeds():
    # Seen from home, mug 0's handle is behind its body (confidence 0.2); the shelf task needs it
    # too, for the grasp planner to keep the fingers off the handle.
    result = run_trial("mug_on_shelf", 0, perception="oracle")
    fired = [(record["name"], record["code"]) for record in result.recoveries]
    assert fired and fired[0] == ("next viewpoint", "LOW_CONFIDENCE")
    assert "handle_center" in result.recoveries[0]["message"]
    assert result.success, (result.failure_reason, result.recoveries)


@pytest.mark.slow
def test_the_mug_on_rack_tree_hangs_a_mug_after_looking_again():
    # Mug 1's handle is hidden from home (confidence 0.35); a second view finds it, and the mug is hung on the peg.
    result = run_trial("mug_on_rack", 1, perception="oracle")
    assert [record["name"] for record in result.recoveries][:1] == ["next viewpoint"]
    assert result.success, (result.failure_reason, result.recoveries)
    assert result.metrics["handle_to_peg_axis_m"] < 0.04


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 3])
def test_the_shoe_on_rack_tree_puts_a_shoe_on_the_rack(seed):
    # From home the wrist camera sees heel_top on the heel counter's edge (confidence about 0.9): no recovery needed.
    result = run_trial("shoe_on_rack", seed, perception="oracle")
    assert result.success, (result.failure_reason, result.recoveries)
    assert result.recoveries == []
    assert result.metrics["touches_shoe_rack"] == 1.0 and result.metrics["robot_contact"] == 0.0


@pytest.mark.slow
def test_a_shoe_whose_heel_is_out_of_view_from_home_is_looked_at_again_and_placed():
    # From home, boot 2's heel_top projects outside the wrist image (confidence 0): the viewpoint
    # recovery finds it, and the recoveries that follow (regrasps) still end on the rack.
    result = run_trial("shoe_on_rack", 2, perception="oracle")
    fired = [(record["name"], record["code"]) for record in result.recoveries]
    assert fired[0] == ("next viewpoint", "LOW_CONFIDENCE") and "heel_top 0.00" in result.recoveries[0]["message"]
    assert result.success, (result.failure_reason, result.recoveries)


@pytest.mark.slow
@requires_models
@pytest.mark.parametrize(("task", "seed"), [("mug_on_shelf", 4), ("mug_on_rack", 2), ("shoe_on_rack", 0)])
def test_each_task_succeeds_on_the_learned_stage(task, seed):
    result = run_trial(task, seed)  # the default stage
    assert result.perception["stage"] == "learned"
    assert result.success, (result.failure_reason, result.recoveries)
    errors = result.perception["first"]["keypoint_error_mm"]
    assert all(mm is not None for mm in errors.values()), errors


@pytest.mark.slow
@requires_models
def test_the_network_is_unsure_of_a_hidden_handle_and_the_viewpoint_recovery_fires():
    # Mug 15, started lying on its side, shows the home camera no handle: the network's own calibrated confidence
    # in handle_center is low (0.28), so CheckKeypointConfidence fails LOW_CONFIDENCE and the wrist camera moves to
    # another viewpoint, from which the mug is put upright on the shelf. (Upright mugs' hidden handles the network
    # places within 2 cm from the body's shape, confidently and rightly: on mug_on_shelf seeds 0-49 it fired no
    # viewpoint recovery where the oracle's visibility model fired 18.)
    result = run_trial("mug_on_shelf", 15, perception="learned", object_pose="lying")
    fired = [(record["name"], record["code"]) for record in result.recoveries]
    assert fired and fired[0] == ("next viewpoint", "LOW_CONFIDENCE")
    assert "handle_center" in result.recoveries[0]["message"]
    assert result.success, (result.failure_reason, result.recoveries)


def test_a_trials_tree_leaves_no_blackboard_client_behind_and_keeps_what_it_wrote():
    from py_trees.blackboard import Blackboard

    from kpam_bt.eval.trial import release_blackboard_clients
    from kpam_bt.task import load_task

    task = load_task("mug_on_shelf")
    root = registry.load("tree", task.tree)(task)
    assert Blackboard.clients
    writer = next(client for node in root.iterate() for client in node.blackboards if client.write)
    key = next(iter(writer.write))
    Blackboard.set(key, "written")
    release_blackboard_clients(root)
    assert not Blackboard.clients and Blackboard.get(key) == "written"
