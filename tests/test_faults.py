"""Injected faults (kpam_bt/eval/faults.py): NAME[:PARAM] parsing and its errors, each hook doing its one thing, the
campaign's config naming the fault (so --resume checks it), the report's side-by-side section; and (slow) faults
injected into full trials and recovered, and a recovery that sets the object down before it lets go."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pybullet as p
import pytest

from kpam_bt.cli import main
from kpam_bt.errors import UserInputError
from kpam_bt.eval import campaign
from kpam_bt.eval.faults import FAULT_KINDS, FaultSpec, injection, parse_fault
from kpam_bt.eval.safety import SAFE_RELEASE_FALL_M, FallWatch
from kpam_bt.perception.keypoints import KeypointEstimate


def test_a_fault_is_a_name_with_an_optional_parameter():
    assert parse_fault("nudge") == FaultSpec("nudge", FAULT_KINDS["nudge"].default)
    assert parse_fault("nudge:0.05") == FaultSpec("nudge", 0.05)
    assert str(parse_fault("keypoint_swap:2")) == "keypoint_swap:2"
    assert str(parse_fault("gripper_no_close")) == "gripper_no_close"
    assert {parse_fault(name).name for name in FAULT_KINDS} == set(FAULT_KINDS)


@pytest.mark.parametrize(
    "text, says",
    [
        ("bogus", "is not a fault (one of: nudge[:DISTANCE_M], slip[:DEGREES], gripper_no_close,"),
        ("nudge:far", "nudge's parameter (DISTANCE_M) must be a number in 0.005..0.15"),
        ("nudge:2", "must be a number in 0.005..0.15"),
        ("nudge:nan", "must be a number in"),
        ("slip:inf", "must be a number in"),
        ("keypoint_swap:1.5", "keypoint_swap's parameter (NTH_DETECTION) must be an integer in 1..100"),
        ("gripper_no_close:1", "gripper_no_close takes no parameter"),
        ("", "is not a fault"),
    ],
)
def test_a_bad_fault_is_one_line_naming_the_flag_and_the_choices(text, says):
    with pytest.raises(UserInputError) as raised:
        parse_fault(text)
    assert len(raised.value.problems) == 1 and raised.value.problems[0].startswith("--fault: ")
    assert says in raised.value.problems[0]


def test_the_command_line_refuses_a_bad_fault_before_any_work(tmp_path, capsys):
    out = tmp_path / "campaign"
    assert main(["eval", "mug_on_shelf", "--trials", "1", "--perception", "oracle", "--fault", "nudge:9", "--out", str(out)]) == 2
    assert main(["eval", "--protocol", "paper", "--fault", "nudge", "--out", str(out)]) == 2
    assert main(["run", "mug_on_shelf", "--fault", "shake"]) == 2
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == 3 and all("--fault" in line for line in errors) and not out.exists()


def test_the_campaign_config_names_the_fault_and_resume_checks_it(tmp_path):
    out = tmp_path / "campaign"
    plan = campaign.plan_campaign("mug_on_shelf", trials=2, perception=["oracle"], out_dir=out, fault="nudge:0.04")
    assert plan.config["fault"] == "nudge:0.04" and "fault" in campaign.CONFIG_FIELDS
    out.mkdir()
    plan.config_path.write_text(json.dumps(plan.config))
    with pytest.raises(UserInputError, match=r"another campaign: fault \"nudge:0.04\" \(asked: \"slip:15\"\)"):
        campaign.plan_campaign("mug_on_shelf", trials=2, perception=["oracle"], out_dir=out, fault="slip", resume=True)


def fake_cell(category: str = "mug") -> SimpleNamespace:
    return SimpleNamespace(X_WO=lambda: np.eye(4), sim_time_s=1.5, asset=SimpleNamespace(category=category))


def estimate(names: tuple[str, ...]) -> KeypointEstimate:
    return KeypointEstimate(names, np.arange(3 * len(names), dtype=float).reshape(-1, 3), np.linspace(0.5, 0.9, len(names)),
                            "network", "wrist", covariance_W=np.stack([np.eye(3) * (i + 1) for i in range(len(names))]))


class StubDetector:
    source = "network"

    def __init__(self, names):
        self.names = names

    def detect(self, observation, object_mask):
        return estimate(self.names)


@pytest.mark.parametrize("category, names, pairs", [
    ("mug", ("top_center", "bottom_center", "handle_center"), [(0, 1)]),
    ("shoe", ("toe_bottom", "heel_bottom", "toe_top", "heel_top"), [(0, 1), (2, 3)]),
])
def test_a_keypoint_swap_mixes_up_the_ends_in_one_detection_of_any_detector(category, names, pairs):
    fault = injection(parse_fault("keypoint_swap:2"), fake_cell(category), seed=0)
    first, second = fault.detector(StubDetector(names)), fault.detector(StubDetector(names))  # two skills' detectors
    clean = estimate(names)
    assert np.array_equal(first.detect(None, None).p_W, clean.p_W) and not fault.fired
    swapped = second.detect(None, None)  # the run's second detection
    for i, j in pairs:
        assert np.array_equal(swapped.p_W[i], clean.p_W[j]) and swapped.confidence[i] == clean.confidence[j]
        assert np.array_equal(swapped.covariance_W[j], clean.covariance_W[i])
    assert np.array_equal(first.detect(None, None).p_W, clean.p_W)  # once only
    assert fault.as_dict()["events"] == [{"sim_time_s": 1.5, "what": fault.events[0]["what"]}] and fault.as_dict()["injected"]


def test_the_planner_fails_the_nth_request_only():
    from kpam_bt.motion.planner import NoPathFound

    fault = injection(parse_fault("planner_fail:2"), fake_cell(), seed=0)
    plan = fault.planner(lambda *args, **kwargs: "a plan")
    assert plan(1, q=2) == "a plan"
    with pytest.raises(NoPathFound):
        plan(1, q=2)
    assert plan() == "a plan" and len(fault.events) == 1


def test_the_hand_ignores_its_first_close_command_only():
    fault = injection(parse_fault("gripper_no_close"), fake_cell(), seed=0)
    assert fault.gripper_command(0.05, 20.0) == (0.05, 20.0)  # opening to a grasp's width is not a close
    assert fault.gripper_command(0.0, 40.0) is None
    assert fault.gripper_command(0.0, 40.0) == (0.0, 40.0)


def held_box_cell(height_m: float) -> SimpleNamespace:
    """A pybullet scene: a 5 cm box held `height_m` over the floor by a static "hand" plate under it, and the hand's
    width (which the test sets)."""
    client = p.connect(p.DIRECT)
    p.setGravity(0, 0, -9.81, physicsClientId=client)
    p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE, physicsClientId=client), physicsClientId=client)
    plate = p.createMultiBody(0, p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.05, 0.05, 0.005], physicsClientId=client),
                              basePosition=[0, 0, height_m - 0.005], physicsClientId=client) if height_m else None
    box = p.createMultiBody(0.2, p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.025] * 3, physicsClientId=client),
                            basePosition=[0, 0, 0.025 + height_m], physicsClientId=client)
    cell = SimpleNamespace(client=client, bodies={"object": box}, time_step_s=1 / 240, sim_time_s=0.0, width_m=0.02,
                           plate=plate)

    def X_WO():
        X = np.eye(4)
        X[:3, 3] = p.getBasePositionAndOrientation(box, physicsClientId=client)[0]
        return X

    cell.X_WO = X_WO
    cell.robot = SimpleNamespace(gripper_width=lambda: cell.width_m)
    return cell


@pytest.mark.parametrize("height_m, unsafe", [(0.10, True), (0.0, False)])
def test_the_fall_watch_catches_an_object_let_go_from_height(height_m, unsafe):
    cell = held_box_cell(height_m)
    try:
        watch = FallWatch(cell)
        for step in range(480):
            if step >= 60:
                cell.width_m = min(0.08, cell.width_m + 0.001)  # the hand opens ...
            if step == 62 and cell.plate is not None:
                p.removeBody(cell.plate, physicsClientId=cell.client)  # ... and lets go
            p.stepSimulation(physicsClientId=cell.client)
            cell.sim_time_s = step / 240
            watch()
        safety = watch.as_dict()
    finally:
        p.disconnect(cell.client)
    assert json.loads(json.dumps(safety)) == safety  # plain JSON, as a run JSON line holds it
    assert safety["safe"] is not unsafe
    if unsafe:
        assert safety["falls"][0]["on_release"] and safety["release_fall_max_m"] == pytest.approx(height_m, abs=0.01)
        assert safety["release_fall_max_m"] > SAFE_RELEASE_FALL_M
    else:
        assert safety["falls"] == []


def fault_trial(spec):
    """Stands in for run_trial in a fault campaign: the full tree recovers seeds 0-2 of 3 (regrasp), no_recovery none."""
    full = spec.tree == "mug_on_shelf"
    return {
        "task": "mug_on_shelf", "seed": spec.seed, "tree": spec.tree, "object": spec.object_name,
        "start_pose": spec.object_pose, "success": full or spec.fault is None,
        "failure_reason": None if full or spec.fault is None else {"code": "GRASP_FAILED", "message": "", "skill": "Grasp"},
        "metrics": {}, "timings": {"total_s": 1.0},
        "recoveries": [{"name": "regrasp", "code": "GRASP_FAILED", "skill": "Grasp", "message": ""}] if full and spec.fault else [],
        "ticks": 1, "perception": {"stage": spec.perception, "first": None, "reperceived": None},
        "fault": None if spec.fault is None else {"spec": spec.fault, "injected": True, "events": []},
        "safety": {"safe": True},
    }


def test_the_report_sets_each_faults_trees_beside_the_fault_free_campaign(tmp_path, monkeypatch):
    from kpam_bt.eval.report import load_campaigns, render_report

    monkeypatch.setattr(campaign, "_run", fault_trial)
    trees = ["mug_on_shelf", "mug_on_shelf_no_recovery"]
    for folder, fault in (("none", None), ("gripper", "gripper_no_close")):
        campaign.run_campaign("mug_on_shelf", trials=3, trees=trees, perception=["oracle"], out_dir=tmp_path / folder,
                              fault=fault, record="none")
    page = render_report(load_campaigns(tmp_path), tmp_path)
    assert "Injected faults: trees side by side" in page
    cells = "".join(f"<td>{cell}</td>" for cell in ["mug_on_shelf", "upright", "oracle", "gripper_no_close",
                                                     "mug_on_shelf", "3/3", "100.0 %", "3/3", "regrasp x3", "0"])
    assert cells in page
    assert "<td>gripper_no_close</td><td>mug_on_shelf_no_recovery</td><td>0/3</td><td>0.0 %</td>" in page.replace("<td>-</td>", "")
    assert "<td>none (fault-free)</td><td>mug_on_shelf_no_recovery</td><td>3/3</td>" in page


# ---- slow: full trials ----------------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("fault, recovery", [("gripper_no_close", "regrasp"), ("depth_dropout", "next viewpoint")])
def test_an_injected_fault_is_recovered_by_the_full_tree_and_not_without_recoveries(fault, recovery):
    from kpam_bt.eval.trial import run_trial

    full = run_trial("mug_on_shelf", 0, fault=fault)
    assert full.success and full.fault["injected"] and full.fault["events"]
    assert recovery in [record["name"] for record in full.recoveries] and full.safety["safe"]
    if fault == "depth_dropout":
        bare = run_trial("mug_on_shelf", 0, tree="mug_on_shelf_no_recovery", fault=fault)
        assert not bare.success and bare.failure_reason["code"] == "NO_OBJECT" and bare.fault["injected"]


@pytest.mark.slow
@pytest.mark.parametrize("sets_down", [True, False])
def test_a_regrasp_after_an_unreachable_carry_sets_the_object_down_before_it_lets_go(sets_down):
    """The carry's first approach is unreachable with the mug in the hand, 10 cm over the table: the regrasp must put
    it back on the table before opening. Without SetDown (what the tree did before) the fall watch sees the drop."""
    from py_trees.common import Status

    from kpam_bt.eval.trial import run_trial
    from kpam_bt.skills.approach import Approach
    from kpam_bt.skills.codes import ErrorCode
    from kpam_bt.skills.set_down import SetDown

    class UnreachableOnce(Approach):
        """Approach, but its first pre-place pose is unreachable."""

        attempts = 0

        def start(self):
            type(self).attempts += 1
            if type(self).attempts == 1:
                return self.fail(ErrorCode.UNREACHABLE, "pre-place: no IK solution (scripted)")
            return super().start()

    class OpenWhereItIs(SetDown):
        """No set-down: the hand opens where it is (what the regrasp did before)."""

        def start(self):
            return Status.SUCCESS

    skills = {"Approach": UnreachableOnce, **({} if sets_down else {"SetDown": OpenWhereItIs})}
    result = run_trial("mug_on_shelf", 0, tree="mug_on_shelf", tree_options={"skills": skills, "max_kpam_solutions": 0})
    assert "regrasp" in [record["name"] for record in result.recoveries]
    if sets_down:
        assert result.safety["safe"] and result.safety["release_fall_max_m"] <= SAFE_RELEASE_FALL_M and result.success
    else:
        assert not result.safety["safe"] and result.safety["release_fall_max_m"] > SAFE_RELEASE_FALL_M
