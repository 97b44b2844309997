"""Segmentation, the oracle detector and fusion on rendered views of a real cell with a generated mug.

The tests score segmentation against the simulator's segmentation image (ground truth); the code
under test never sees it.
"""

from dataclasses import replace

import numpy as np
import pybullet as p
import pytest

from kpam_bt import registry
from kpam_bt.perception.fusion import fuse
from kpam_bt.perception.oracle import OracleDetectorConfig, OracleKeypointDetector
from kpam_bt.perception.pointcloud import project
from kpam_bt.perception.segmentation import ObjectNotFoundError, box_part, segment_object
from kpam_bt.transforms import look_at, transform_points
from kpam_bt.world.camera import Camera, CameraConfig, CameraIntrinsics, DepthNoise
from kpam_bt.world.cell import Cell
from kpam_bt.world.objects.asset import load_asset

SMALL = CameraConfig(intrinsics=CameraIntrinsics.from_fov(160, 120, 42.5))
EXPECTED_W = np.array([0.50, 0.05, 0.05])  # a few cm above layout.object_start's centre


class Scene:
    """A cell with the shelf and the rack, one mug settled in the start area, and views of it."""

    def __init__(self, cell: Cell, asset):
        self.cell, self.asset = cell, asset
        X_WO = cell.X_WO()
        self.center_W = X_WO[:3, 3] + np.array([0.0, 0.0, 0.05])
        handle = X_WO[:3, 0] * np.array([1.0, 1.0, 0.0])
        self.handle_dir_W = handle / np.linalg.norm(handle)
        self.detector = OracleKeypointDetector(self.keypoints_W, OracleDetectorConfig.for_category("mug"))

    def keypoints_W(self) -> dict[str, np.ndarray]:
        X_WO = self.cell.X_WO()
        return {name: transform_points(X_WO, p_O) for name, p_O in self.asset.keypoints_O.items()}

    def eye(self, direction_W, elevation_deg=30.0, distance_m=0.4) -> np.ndarray:
        e = np.deg2rad(elevation_deg)
        return self.center_W + distance_m * (np.cos(e) * np.asarray(direction_W) + np.array([0.0, 0.0, np.sin(e)]))

    def capture(self, X_WC, config=SMALL, seed=0):
        return Camera("test", config, lambda: X_WC).capture(self.cell.client, np.random.default_rng(seed))

    def look(self, direction_W, elevation_deg=30.0, distance_m=0.4, config=SMALL, seed=0):
        return self.capture(look_at(self.eye(direction_W, elevation_deg, distance_m), self.center_W), config, seed)

    def object_truth(self, observation) -> np.ndarray:
        return observation.segmentation == self.cell.bodies["object"]


def iou(a, b) -> float:
    return float((a & b).sum() / (a | b).sum())


@pytest.fixture(scope="module", params=[0, 4], ids=["mug0", "small_mug4"])
def scene(request, tmp_path_factory):
    directory = registry.load("category", "mug").generate("test", request.param, tmp_path_factory.mktemp("mug"))
    asset = load_asset(directory)
    with Cell.build(fixtures=("shelf", "rack")) as cell:
        cell.drop_object(asset, np.random.default_rng(request.param))
        yield Scene(cell, asset)


def test_segmentation_recovers_the_mug_from_several_sides(scene):
    for direction in (scene.handle_dir_W, -scene.handle_dir_W, np.array([0.0, -1.0, 0.0])):
        observation = scene.look(direction)
        segmentation = segment_object(observation, EXPECTED_W)
        assert iou(segmentation.mask, scene.object_truth(observation)) > 0.8
        assert np.linalg.norm(segmentation.centroid_W[:2] - scene.center_W[:2]) < 0.03
        assert np.all(segmentation.points_W[:, 2] > 0.0)


def test_segmentation_survives_heavy_depth_noise_and_dropouts(scene):
    heavy = DepthNoise(sigma_base_m=0.003, sigma_quadratic_per_m=0.0, disparity_step_px=0.0, random_dropout=0.05)
    noisy = replace(SMALL, noise=heavy)
    observation = scene.look(-scene.handle_dir_W, config=noisy, seed=3)
    assert np.mean(observation.depth[scene.object_truth(observation)] == 0) > 0.03  # dropouts are there
    segmentation = segment_object(observation, EXPECTED_W)
    assert iou(segmentation.mask, scene.object_truth(observation) & (observation.depth > 0)) > 0.8


def test_segmentation_removes_the_robot_when_told_where_it_is(scene):
    # From in front of the table, looking at the mug and the hand above it: the arm is the largest cluster.
    X_WC = look_at(scene.center_W + np.array([0.40, 0.0, 0.30]), scene.center_W + np.array([-0.05, 0.0, 0.17]))
    observation = scene.capture(X_WC, replace(SMALL, intrinsics=CameraIntrinsics.from_fov(160, 120, 60.0)))
    robot = scene.cell.bodies["robot"]
    robot_pixels = (observation.segmentation & ((1 << 24) - 1)) == robot
    assert robot_pixels.sum() > scene.object_truth(observation).sum()
    anywhere = segment_object(observation, expected_W=None)
    assert iou(anywhere.mask, scene.object_truth(observation)) < 0.2  # without robot geometry it takes the arm
    links = range(-1, p.getNumJoints(robot, physicsClientId=scene.cell.client))
    robot_parts = [box_part(*p.getAABB(robot, link, physicsClientId=scene.cell.client)) for link in links]
    segmentation = segment_object(observation, expected_W=None, robot_parts=robot_parts)
    assert iou(segmentation.mask, scene.object_truth(observation)) > 0.8


def test_a_view_that_misses_the_object_is_a_typed_failure(scene):
    away = look_at(np.array([0.5, 0.05, 0.4]), np.array([0.5, 0.6, 0.0]))
    with pytest.raises(ObjectNotFoundError, match="camera 'test'"):
        segment_object(scene.capture(away), EXPECTED_W)


@pytest.mark.parametrize("elevation_deg", [30.0, 45.0])
def test_handle_confidence_is_high_facing_it_and_low_behind_the_body(scene, elevation_deg):
    # At 30 degrees the body stands well in front of the handle; at 45 the ray reaches it over the rim
    # and only the handle's top may peek out, which the outline test has to catch.
    confidences = {}
    for side, direction in (("facing", scene.handle_dir_W), ("behind", -scene.handle_dir_W)):
        observation = scene.look(direction, elevation_deg)
        estimate = scene.detector.detect(observation, segment_object(observation, EXPECTED_W).mask)
        confidences[side] = estimate.confidence_of()
        assert estimate.source == "oracle" and estimate.camera == "test"
        assert np.allclose(estimate.X_WC, observation.X_WC)
    assert confidences["facing"]["handle_center"] > 0.5
    assert confidences["behind"]["handle_center"] < 0.25
    for side in ("facing", "behind"):  # the body-inferred keypoints are seen from both sides
        assert confidences[side]["top_center"] > 0.6 and confidences[side]["bottom_center"] > 0.6


def test_out_of_view_keypoints_get_zero_and_the_rest_do_not(scene):
    X_WC = look_at(scene.eye(scene.handle_dir_W), scene.center_W)
    X_WC[:3, 3] += 0.15 * X_WC[:3, 1]  # move the camera down in its image: the mug slides to the top edge
    observation = scene.capture(X_WC)
    estimate = scene.detector.detect(observation, segment_object(observation, EXPECTED_W).mask)
    uv, _ = project(estimate.p_W, observation.K, observation.X_WC)
    uv_true, _ = project(np.array(list(scene.keypoints_W().values())), observation.K, observation.X_WC)
    outside = uv_true[:, 1] < -0.5
    assert outside.any() and not outside.all()
    assert np.all(estimate.confidence[outside] == 0) and np.all(np.isnan(estimate.p_W[outside]))
    assert np.all(estimate.confidence[~outside] > 0.3)
    assert np.all(np.isfinite(uv[~outside]))


def test_confidence_falls_with_viewing_distance(scene):
    near = scene.look(-scene.handle_dir_W, distance_m=0.4)
    telephoto = replace(SMALL, intrinsics=CameraIntrinsics.from_fov(160, 120, 12.0))
    far = scene.look(-scene.handle_dir_W, distance_m=2.1, config=telephoto)
    c_near = scene.detector.detect(near, segment_object(near, EXPECTED_W).mask).confidence_of()["top_center"]
    c_far = scene.detector.detect(far, segment_object(far, EXPECTED_W).mask).confidence_of()["top_center"]
    assert c_near > 0.8 and c_far < 0.5


def test_an_occluder_in_front_of_the_handle_hides_it(scene):
    eye = scene.eye(scene.handle_dir_W)
    observation = scene.look(scene.handle_dir_W)
    handle_W = scene.keypoints_W()["handle_center"]
    client = scene.cell.client
    shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.012, 0.012, 0.012], physicsClientId=client)
    visual = p.createVisualShape(p.GEOM_BOX, halfExtents=[0.012, 0.012, 0.012], physicsClientId=client)
    position = handle_W + 0.3 * (eye - handle_W)  # a 2.4 cm cube on the line of sight, 12 cm in front of the handle
    occluder = p.createMultiBody(0.0, shape, visual, position.tolist(), physicsClientId=client)
    try:
        blocked = scene.capture(observation.X_WC)
        segmentation = segment_object(blocked, EXPECTED_W)
        assert not segmentation.mask[blocked.segmentation == occluder].any()
        clear = scene.detector.detect(observation, segment_object(observation, EXPECTED_W).mask)
        hidden = scene.detector.detect(blocked, segmentation.mask)
    finally:
        p.removeBody(occluder, physicsClientId=client)
    assert clear.confidence_of()["handle_center"] > 0.5
    assert hidden.confidence_of()["handle_center"] < 0.2


def test_position_noise_is_seeded_and_grows_as_confidence_falls(scene):
    observation = scene.look(-scene.handle_dir_W)
    mask = segment_object(observation, EXPECTED_W).mask
    config = OracleDetectorConfig.for_category("mug", position_noise_m=0.002, unseen_noise_m=0.03, seed=7)
    first = OracleKeypointDetector(scene.keypoints_W, config).detect(observation, mask)
    again = OracleKeypointDetector(scene.keypoints_W, config).detect(observation, mask)
    assert np.array_equal(first.p_W, again.p_W, equal_nan=True)
    truth = np.array(list(scene.keypoints_W().values()))
    error = np.linalg.norm(first.p_W - truth, axis=1)
    seen = first.confidence > 0.9
    assert seen.any() and np.all(error[seen] < 0.02) and np.all(error[seen] > 0)


def test_fusing_a_hidden_view_with_a_clear_one_follows_the_clear_one(scene):
    noisy = OracleDetectorConfig.for_category("mug", position_noise_m=0.002, unseen_noise_m=0.02, seed=1)
    detector = OracleKeypointDetector(scene.keypoints_W, noisy)
    views = [scene.look(-scene.handle_dir_W), scene.look(scene.handle_dir_W)]
    behind, facing = (detector.detect(v, segment_object(v, EXPECTED_W).mask) for v in views)
    fused = fuse([behind, facing])
    k = fused.index("handle_center")
    assert behind.confidence[k] < 0.2 < 0.5 < facing.confidence[k]
    assert fused.confidence[k] >= facing.confidence[k]
    truth = scene.keypoints_W()["handle_center"]
    if behind.confidence[k] > 0:
        assert np.linalg.norm(fused.p_W[k] - facing.p_W[k]) < 0.3 * np.linalg.norm(behind.p_W[k] - facing.p_W[k]) + 1e-9
    assert np.linalg.norm(fused.p_W[k] - truth) < 0.02


@pytest.fixture(scope="module", params=[0, 3], ids=["sneaker0", "kids3"])
def shoe(request, tmp_path_factory):
    """A test shoe settled in the start area, its oracle detector, and where to look from (its centre, its back)."""
    asset = load_asset(registry.load("category", "shoe").generate("test", request.param, tmp_path_factory.mktemp("shoe")))
    with Cell.build(fixtures=("shelf", "rack")) as cell:
        cell.drop_object(asset, np.random.default_rng(0))
        X_WO = cell.X_WO()
        center_W = X_WO[:3, 3] + X_WO[:3, :3] @ np.array([0.1, 0.0, 0.04])
        back_W = -X_WO[:3, 0] * np.array([1.0, 1.0, 0.0])
        detector = OracleKeypointDetector(
            lambda: {name: transform_points(cell.X_WO(), p_O) for name, p_O in asset.keypoints_O.items()},
            OracleDetectorConfig.for_category("shoe"),
        )
        yield cell, detector, center_W, back_W / np.linalg.norm(back_W)


def _shoe_confidence(shoe, direction_W, elevation_deg) -> dict[str, float]:
    cell, detector, center_W, _ = shoe
    e = np.deg2rad(elevation_deg)
    eye_W = center_W + 0.45 * (np.cos(e) * np.asarray(direction_W) + np.array([0.0, 0.0, np.sin(e)]))
    observation = Camera("test", SMALL, lambda: look_at(eye_W, center_W)).capture(cell.client, np.random.default_rng(0))
    mask = segment_object(observation, center_W, layout=cell.layout, fixtures=("shelf", "rack")).mask
    return detector.detect(observation, mask).confidence_of()


def test_heel_top_on_the_heel_counters_edge_is_seen_where_the_heel_is_and_hidden_behind_the_upper(shoe):
    # heel_top is the top edge of the heel counter: nothing of the shoe lies beyond it, so its feature
    # is the wall below it (FEATURE_TOWARD), which the camera sees from behind and from above.
    back_W = shoe[3]
    for direction, elevation_deg in ((back_W, 15.0), (back_W, 60.0), (-back_W, 30.0), (-back_W, 60.0)):
        assert _shoe_confidence(shoe, direction, elevation_deg)["heel_top"] > 0.6, (direction, elevation_deg)
    from_the_toe = _shoe_confidence(shoe, -back_W, 15.0)
    assert from_the_toe["heel_top"] < 0.25  # low in front, the upper stands in front of the heel
    assert from_the_toe["toe_top"] > 0.8
    assert _shoe_confidence(shoe, back_W, 15.0)["toe_top"] < 0.5  # and from behind, low, the heel hides the toe
