"""Perception stages: which segmenter and detector a skill gets, bad names, the perception log and its scoring.

The learned stage's tests need the shipped networks (kpam_bt/models/*.pt) and skip, naming the
file, until they exist (`requires_models`, also used by test_trial.py).
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from py_trees.blackboard import Blackboard
from test_trees_mocks import clean_blackboard  # noqa: F401 - autouse

import kpam_bt
from kpam_bt.cli import main
from kpam_bt.errors import UserInputError
from kpam_bt.eval.trial import CaptureLog, run_trial, score_perception
from kpam_bt.perception.keypoints import KeypointEstimate
from kpam_bt.skills.base import Resources
from kpam_bt.skills.perception_stage import (
    ORACLE_GROUND_TRUTH,
    PERCEPTION_STAGE,
    GeometricSegmenter,
    PerceivedKeypoints,
    make_detector,
    make_segmenter,
    perception_stage,
)
from kpam_bt.task import load_task
from kpam_bt.transforms import make_X

SEGMENTATION_MODEL = Path(kpam_bt.__file__).parent / "models" / "segmentation.pt"
requires_models = pytest.mark.skipif(
    not SEGMENTATION_MODEL.is_file(),
    reason=f"the learned perception stage needs the shipped networks; {SEGMENTATION_MODEL} is not there yet",
)


def resources(stage: str | None, **extras) -> Resources:
    chosen = {} if stage is None else {PERCEPTION_STAGE: stage}
    return Resources(task=load_task("mug_on_rack"), extras={**chosen, **extras})


def test_the_stages_name_their_parts_and_an_unknown_stage_lists_the_choices():
    assert (perception_stage("learned").segmenter, perception_stage("learned").detector) == ("learned", "network")
    oracle = perception_stage("oracle")
    assert (oracle.segmenter, oracle.detector, oracle.reads_ground_truth) == ("geometric", "oracle", True)
    assert "READS GROUND TRUTH" in oracle.doc and not perception_stage("learned").reads_ground_truth
    with pytest.raises(UserInputError, match=r"--perception: 'lerned' is not a perception stage \(learned, oracle\)"):
        perception_stage("lerned")
    with pytest.raises(UserInputError, match=r"'lerned' is not a perception stage \(learned, oracle\)"):
        run_trial("mug_on_rack", 0, perception="lerned")


@pytest.mark.parametrize("command", [["run", "mug_on_rack"], ["eval", "mug_on_rack", "--perception", "oracle"]])
def test_a_bad_stage_on_the_command_line_exits_2_with_one_line_naming_the_choices(command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([*command, "--perception", "lerned"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "'lerned'" in err and "learned" in err and "oracle" in err


def test_a_bad_stage_in_a_campaign_keeps_the_earlier_results(tmp_path):
    from kpam_bt.eval.campaign import run_campaign

    earlier = tmp_path / "oracle" / "mug_on_rack" / "trials.jsonl"
    earlier.parent.mkdir(parents=True)
    earlier.write_text('{"seed": 0}\n')
    with pytest.raises(UserInputError, match="not a perception stage"):
        run_campaign("mug_on_rack", trials=1, perception=["oracle", "lerned"], out_dir=tmp_path)
    assert earlier.read_text() == '{"seed": 0}\n'


def test_the_oracle_stage_gives_the_geometric_segmenter_and_the_oracle_detector():
    extras = {ORACLE_GROUND_TRUTH: lambda: {"top_center": np.zeros(3)}}
    assert isinstance(make_segmenter("stage", resources("oracle"), "Perceive"), GeometricSegmenter)
    detector = make_detector("stage", resources("oracle", **extras), "Perceive")
    assert detector.source == "oracle"


def test_a_skill_may_name_the_fallback_segmenter_and_bad_config_values_list_the_choices():
    # On the learned stage, 'geometric' needs no network.
    assert isinstance(make_segmenter("geometric", resources("learned"), "Perceive"), GeometricSegmenter)
    with pytest.raises(UserInputError, match=r"skill 'Perceive' config segmenter: 'magic' is not one \(geometric, learned, stage\)"):
        make_segmenter("magic", resources("oracle"), "Perceive")
    with pytest.raises(UserInputError, match=r"config detector: 'magic' is not one \(network, oracle, stage\)"):
        make_detector("magic", resources("oracle"), "Perceive")


def test_the_skills_show_their_stage_fields():
    from kpam_bt import registry

    for skill in ("Perceive", "RePerceive"):
        lines = registry.load("skill", skill).describe().lines()
        assert "config  segmenter: str = 'stage'" in lines and "config  detector: str = 'stage'" in lines
    assert any(line.startswith("config  min_confidence: float") for line in registry.load("skill", "SolveKpam").describe().lines())
    assert any(line.startswith("config  min_confidence: float") for line in registry.load("skill", "PlanGrasp").describe().lines())


@requires_models
def test_the_learned_stage_is_the_default_and_loads_its_networks_once():
    from kpam_bt.perception.learned.detector import NetworkKeypointDetector

    segmenter = make_segmenter("stage", resources(None), "Perceive")
    detector = make_detector("stage", resources(None), "Perceive")
    assert segmenter.source == "learned" and isinstance(detector, NetworkKeypointDetector)
    assert make_segmenter("stage", resources("learned"), "RePerceive").model is segmenter.model
    assert make_detector("stage", resources("learned"), "RePerceive") is detector


def record(moment: str, keypoints_W: dict, sim_time_s: float) -> PerceivedKeypoints:
    return PerceivedKeypoints(moment, "skill", keypoints_W, {name: 0.9 for name in keypoints_W}, sim_time_s)


def test_perception_is_scored_against_the_truth_at_the_latest_capture_before_it_was_acted_on():
    keypoints_O = {"top_center": np.array([0.0, 0.0, 0.1]), "handle_center": np.array([0.05, 0.0, 0.05])}
    poses = iter([make_X(p=[0.5, 0.0, 0.0]), make_X(p=[0.5, 0.0, 0.0]), make_X(p=[0.3, 0.2, 0.4])])
    captures = CaptureLog(SimpleNamespace(X_WO=lambda: next(poses)))
    for time_s in (1.0, 2.0, 9.0):  # two wrist views on the table, then the object in the hand
        captures(SimpleNamespace(sim_time_s=time_s))
    first = record("first", {"top_center": np.array([0.503, 0.0, 0.1]), "handle_center": np.full(3, np.nan)}, 2.5)
    in_hand = record("reperceived", {"top_center": np.array([0.3, 0.2, 0.5])}, 9.0)
    later = record("first", {"top_center": np.zeros(3)}, 20.0)  # a regrasp round: the first one is reported
    scored = score_perception("learned", [first, in_hand, later], captures, keypoints_O)
    assert scored["stage"] == "learned"
    assert scored["first"]["keypoint_error_mm"] == {"top_center": pytest.approx(3.0), "handle_center": None}
    assert scored["reperceived"]["keypoint_error_mm"] == {"top_center": pytest.approx(0.0)}
    assert scored["first"]["confidence"] == {"top_center": 0.9, "handle_center": 0.9}
    assert score_perception("oracle", [], captures, keypoints_O) == {"stage": "oracle", "first": None, "reperceived": None}


def test_campaign_summaries_give_the_median_keypoint_error_at_each_moment():
    from kpam_bt.eval.campaign import median_keypoint_errors

    def trial(first: dict | None, reperceived: dict | None) -> dict:
        wrap = lambda errors: None if errors is None else {"keypoint_error_mm": errors}  # noqa: E731
        return {"perception": {"stage": "learned", "first": wrap(first), "reperceived": wrap(reperceived)}}

    results = [trial({"a": 1.0, "b": 5.0}, None), trial({"a": 3.0, "b": None}, None)]
    assert median_keypoint_errors(results) == {"first": {"all": 3.0, "a": 2.0, "b": 5.0}, "reperceived": None}


class CovarianceOracle:
    """A stand-in for the keypoint network, built on the oracle: a covariance per keypoint and diagnostics."""

    source = "network"

    def __init__(self, oracle, sigma_m: float):
        self.oracle, self.sigma_m = oracle, sigma_m
        self.last_diagnostics = None

    def detect(self, observation, object_mask):
        estimate = self.oracle.detect(observation, object_mask)
        count = len(estimate.names)
        self.last_diagnostics = SimpleNamespace(
            crop_rgb=observation.rgb[:32, :32], crop_mask=object_mask[:32, :32], heatmaps=np.ones((count, 32, 32)),
            box=(0.0, 0.0, 32.0, 32.0), names=estimate.names, confidence=estimate.confidence,
        )
        covariance_W = np.tile(np.eye(3) * self.sigma_m**2, (count, 1, 1))
        return KeypointEstimate(estimate.names, estimate.p_W, estimate.confidence, self.source, estimate.camera,
                                estimate.X_WC, covariance_W)


def test_the_learned_stage_wires_its_segmenter_and_detector_into_perceive_fuse_and_the_recording(monkeypatch, tmp_path):
    """The networks replaced by stand-ins (the geometric segmenter, the oracle with a covariance): Perceive and
    FuseKeypoints run the learned stage's path end to end, fuse by covariance and record the network's view."""
    import py_trees

    from kpam_bt import registry
    from kpam_bt.eval.trial import ground_truth_keypoints, trial_asset, trial_cell
    from kpam_bt.perception.oracle import OracleDetectorConfig, OracleKeypointDetector
    from kpam_bt.skills import perception_stage as stage
    from kpam_bt.skills import dataflow as keys
    from kpam_bt.viz.recorder import Recorder
    from kpam_bt.viz.rrd import contents, verify
    from kpam_bt.manipulation.toolbox import Toolbox
    from kpam_bt.registry import category_keypoints
    from kpam_bt.world.sim_robot import SimRobot

    task = load_task("mug_on_rack")
    with trial_cell(task, trial_asset(task, 2, None, tmp_path), 2) as cell:
        oracle = OracleKeypointDetector(ground_truth_keypoints(cell), OracleDetectorConfig.for_category("mug"))
        monkeypatch.setattr(stage, "_learned_segmenter", lambda: SimpleNamespace(segment=_geometric_segment))
        monkeypatch.setattr(stage, "_network_detector", lambda category: CovarianceOracle(oracle, 0.01))
        captured = []
        path = tmp_path / "look.rrd"
        with Recorder(path, category_keypoints()) as recorder:
            robot = SimRobot(cell, on_capture=captured.append)
            resources = Resources(task=task, robot=robot, recorder=recorder,
                                  extras={PERCEPTION_STAGE: "learned", "toolbox": Toolbox(robot)})
            look = py_trees.composites.Sequence(
                "look", memory=True, children=[registry.load("skill", name)() for name in ("Perceive", "FuseKeypoints")]
            )
            py_trees.trees.setup(look, resources=resources)
            recorder.set_time(0, 0.0)
            look.tick_once()
            assert look.status.name == "SUCCESS"
        fused = Blackboard.get(Blackboard.absolute_name("/", keys.KEYPOINTS))
    assert [observation.camera for observation in captured] == ["wrist"]
    assert fused.covariance_W is not None and fused.source == "fused"
    seen = fused.confidence > 0
    # One view: the fused covariance is its regularised covariance over its confidence, (c (S + s^2 I)^-1)^-1.
    expected = np.eye(3) * (0.01**2 + 0.002**2) / fused.confidence[seen][:, None, None]
    assert np.allclose(fused.covariance_W[seen], expected)
    verify(path)
    found = contents(path)
    assert {"perception/wrist_view/crop", "world/cameras/wrist/mask", "world/cameras/wrist/crop_box"} <= set(found)


def _geometric_segment(observation, category, expected_W=None, layout=None, fixtures=(), robot_parts=()):
    """LearnedSegmenter.segment's signature, answered by the geometric segmenter."""
    from kpam_bt.perception.segmentation import segment_object

    return segment_object(observation, expected_W, layout=layout, fixtures=fixtures, robot_parts=robot_parts)


@pytest.mark.parametrize(("anywhere_lowest_m", "lowest_m", "found"), [(0.03, 0.01, True), (0.03, 0.33, False), (None, 0.01, False)])
def test_a_look_that_misses_the_expected_place_searches_the_whole_table_for_an_object_standing_on_it(
    anywhere_lowest_m, lowest_m, found
):
    """A failed grasp may push the object away: Perceive's look searches the same image over the whole table, for
    something standing on it (not an occluder floating near the lens, mug_on_shelf occlusion seed 9)."""
    from kpam_bt.perception.segmentation import ObjectNotFoundError
    from kpam_bt.skills.perception_stage import Perception

    asked = []

    class Segmenter:
        source = "scripted"

        def segment(self, observation, expected_W, layout, fixtures, robot_parts):
            asked.append(None if expected_W is None else tuple(expected_W))
            if expected_W is not None:
                raise ObjectNotFoundError("no mug within 0.2 m")
            points_W = np.array([[0.5, 0.3, lowest_m], [0.5, 0.3, lowest_m + 0.1]])
            return SimpleNamespace(mask=np.ones((2, 2), bool), points_W=points_W)

    class Detector:
        source = "scripted"

        def detect(self, observation, mask):
            return "keypoints"

    captures = []
    robot = SimpleNamespace(
        capture=lambda camera: captures.append(camera) or SimpleNamespace(camera=camera),
        scene=SimpleNamespace(layout=None),
        link_boxes=lambda: [],
    )
    look = Perception(Segmenter(), Detector()).look
    expected_W = np.array([0.5, 0.05, 0.05])
    if found:
        assert look(robot, "wrist", expected_W, (), anywhere_lowest_m=anywhere_lowest_m).keypoints == "keypoints"
    else:
        with pytest.raises(ObjectNotFoundError, match="no mug within 0.2 m"):
            look(robot, "wrist", expected_W, (), anywhere_lowest_m=anywhere_lowest_m)
    assert asked == [(0.5, 0.05, 0.05)] + ([] if anywhere_lowest_m is None else [None])
    assert captures == ["wrist"]  # one image, searched twice
