"""The rerun recorder: atomic files that `rerun rrd verify` accepts, with the entity layout of docs/architecture.md."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from kpam_bt.transforms import make_X
from kpam_bt.viz.recorder import Recorder
from kpam_bt.viz.rrd import RecordingCheckError, contents, verify
from kpam_bt.world.camera import CameraConfig, CameraIntrinsics
from kpam_bt.world.cell import Cell

CATEGORIES = {"mug": ("top_center", "bottom_center", "handle_center")}
SMALL = CameraConfig(intrinsics=CameraIntrinsics.from_fov(80, 60, 42.5))
DIAGNOSTICS = SimpleNamespace(  # what kpam_bt.perception.learned.detector.DetectionDiagnostics holds
    crop_rgb=np.full((16, 12, 3), 120, np.uint8),
    crop_mask=np.eye(16, 12, dtype=bool),
    heatmaps=np.random.default_rng(0).random((2, 16, 12)).astype(np.float32),
    box=(10, 5, 22, 21),
    names=("handle_center", "top_center"),
    confidence=np.array([0.3, 0.9]),
)


def test_recording_holds_every_kind_of_entity(tmp_path):
    path = tmp_path / "nested" / "trial.rrd"
    with Cell.build(fixtures=("shelf",), camera_configs={"wrist": SMALL, "fixed": SMALL}) as cell:
        with Recorder(path, CATEGORIES) as recorder:
            for tick in range(3):
                recorder.set_time(tick, cell.sim_time_s)
                recorder.log_robot(cell.robot)
                observation = cell.capture("wrist")
                recorder.log_observation(observation)
                recorder.log_mask("wrist", "mug", observation.depth > 0.5)
                recorder.log_detection("wrist_view", "mug", "wrist", DIAGNOSTICS)
                recorder.log_points("wrist", np.zeros((5, 3)), np.full((5, 3), 200, np.uint8))
                recorder.log_keypoints("estimate", "mug", ["handle_center", "top_center"], np.eye(3)[:2], np.array([0.2, 0.9]))
                recorder.log_kpam({"top_center": np.ones(3)}, make_X(p=[0.1, 0, 0]), {"top_center": np.zeros(3)})
                recorder.log_pose("grasp", make_X(p=[0.5, 0, 0.1]))
                recorder.log_trajectory("approach", np.linspace([0, 0, 0], [0.3, 0.1, 0.2], 10))
                recorder.log_status(f"tick {tick}: RUNNING")
                recorder.log_scalar("solver_cost", 0.5 / (tick + 1))
                cell.step(10)
            recorder.log_fixture("shelf", cell.client, cell.bodies["shelf"])
            assert not path.exists()  # written beside it until closed
    assert sorted(path.parent.iterdir()) == [path]
    verify(path)
    found = contents(path)
    assert {"AnnotationContext:context", "ViewCoordinates:xyz"} <= found[""]
    assert {"Mesh3D:vertex_positions", "Transform3D:translation"} <= found["world/robot/panda_hand"]
    assert {"Pinhole:image_from_camera", "Transform3D:mat3x3"} <= found["world/cameras/wrist"]
    assert "Image:buffer" in found["world/cameras/wrist/rgb"]
    assert "DepthImage:meter" in found["world/cameras/wrist/depth"]
    assert "SegmentationImage:buffer" in found["world/cameras/wrist/mask"]
    assert "Boxes2D:half_sizes" in found["world/cameras/wrist/crop_box"]
    assert "Image:buffer" in found["perception/wrist_view/crop"]
    assert "SegmentationImage:buffer" in found["perception/wrist_view/crop_mask"]
    assert {"perception/wrist_view/heatmaps/handle_center", "perception/wrist_view/heatmaps/top_center"} <= set(found)
    assert "Scalars:scalars" in found["perception/wrist_view/confidence/handle_center"]
    assert "Points3D:keypoint_ids" in found["world/perception/estimate"]
    assert "Points3D:positions" in found["world/points/wrist"]
    assert {"world/kpam/targets", "world/kpam/T_action", "world/kpam/moved", "world/plan/grasp", "world/plan/approach"} <= set(found)
    assert "LineStrips3D:strips" in found["world/plan/approach"]
    assert "TextLog:text" in found["bt/status"]
    assert "Scalars:scalars" in found["metrics/solver_cost"]
    assert "Mesh3D:triangle_indices" in found["world/fixtures/shelf"]


def test_a_failure_leaves_no_file(tmp_path):
    path = tmp_path / "broken.rrd"
    with pytest.raises(RuntimeError):
        with Recorder(path, CATEGORIES) as recorder:
            recorder.log_status("about to fail")
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_verify_rejects_a_file_that_is_not_a_recording(tmp_path):
    junk = tmp_path / "junk.rrd"
    junk.write_bytes(b"not a recording at all")
    with pytest.raises(RecordingCheckError):
        verify(junk)
