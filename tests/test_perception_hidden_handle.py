"""The shipped keypoint network on never-seen lying mugs: a hidden handle comes out unsure, not confidently wrong."""

import numpy as np
import pytest

from kpam_bt.perception.learned.checkpoint import shipped_model_path

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not shipped_model_path("segmentation").is_file(), reason="the shipped models are not built"),
]


def test_a_hidden_handle_is_low_confidence_or_right():
    import torch

    from kpam_bt.perception.bench import _expected_W
    from kpam_bt.perception.data.scenes import SceneConfig, scene_frames
    from kpam_bt.perception.learned.detector import NetworkKeypointDetector
    from kpam_bt.perception.learned.segmenter import LearnedSegmenter
    from kpam_bt.perception.oracle import OracleDetectorConfig, OracleKeypointDetector
    from kpam_bt.perception.segmentation import ObjectNotFoundError

    torch.set_num_threads(1)
    segmenter, network = LearnedSegmenter.load(), NetworkKeypointDetector.load("mug")
    lying = SceneConfig(
        domain_randomisation=False,
        pose_weights={"mug": (0.0, 1.0, 0.0), "shoe": (1.0, 0.0, 0.0)},
        views=("wrist_perceive", "wrist_viewpoint", "wrist_viewpoint", "wrist_viewpoint"),
    )
    hidden = []
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as scratch:
        for scene in range(5):
            for frame in scene_frames("mug", "test", scene, 0, Path(scratch), lying):
                truth = dict(zip(frame.keypoint_names, frame.keypoints_W))
                # How much of the handle the camera really shows (the oracle's visibility, from ground truth).
                oracle = OracleKeypointDetector(lambda: truth, OracleDetectorConfig.for_category("mug"))
                if oracle.detect(frame.observation, frame.target).confidence_of()["handle_center"] >= 0.2:
                    continue
                try:
                    mask = segmenter.segment(
                        frame.observation, "mug", _expected_W(frame), layout=frame.layout, fixtures=frame.fixtures,
                        robot_parts=frame.robot_parts,
                    ).mask
                except ObjectNotFoundError:
                    continue
                estimate = network.detect(frame.observation, mask)
                k = estimate.index("handle_center")
                hidden.append((float(estimate.confidence[k]), float(np.linalg.norm(estimate.p_W[k] - truth["handle_center"]))))
    assert len(hidden) >= 3, hidden
    confidently_wrong = [(c, e) for c, e in hidden if c >= 0.5 and e > 0.02]
    assert not confidently_wrong, hidden
    assert min(c for c, _ in hidden) < 0.5  # some hidden handle is flagged, so the viewpoint recovery would fire
