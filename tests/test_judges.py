"""The physics judges, measured in pybullet DIRECT with the cell's real fixtures and generated objects.

Each test builds floor, table, the task's fixture and the Panda (at home, away from the object),
spawns a test-split mug or shoe at a pose, lets the judge settle it and checks the verdict.
`execution_error`, a pure function, is checked on hand-made poses and keypoints.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pybullet as p
import pytest
from scipy.spatial.transform import Rotation

from kpam_bt import registry
from kpam_bt.eval.judges import (
    EXECUTION_ERROR_GOAL_M,
    JudgeConfig,
    JudgeInputError,
    execution_error,
    judge_mug_on_rack,
    judge_mug_on_shelf,
    judge_shoe_on_rack,
)
from kpam_bt.transforms import make_X, transform_points
from kpam_bt.world.fixtures import create_fixture, create_floor, create_table
from kpam_bt.world.layout import DEFAULT_LAYOUT, fixture_frames
from kpam_bt.world.objects.asset import ObjectAsset, load_asset
from kpam_bt.world.objects.spawn import object_pose, spawn_object
from kpam_bt.world.robot import Robot

FRAMES = fixture_frames(DEFAULT_LAYOUT)
FLOOR_Z_M = -DEFAULT_LAYOUT.table.height_m
PEG_BASE_W, PEG_TIP_W = FRAMES["rack/peg_base"][:3, 3], FRAMES["rack/peg_tip"][:3, 3]


@pytest.fixture(scope="module")
def mug(tmp_path_factory) -> ObjectAsset:
    return load_asset(registry.load("category", "mug").generate("test", 0, Path(tmp_path_factory.mktemp("mug"))))


@pytest.fixture(scope="module")
def shoe(tmp_path_factory) -> ObjectAsset:
    return load_asset(registry.load("category", "shoe").generate("test", 0, Path(tmp_path_factory.mktemp("shoe"))))


def world(fixture: str, asset: ObjectAsset, X_WO: np.ndarray):
    """A DIRECT client with floor, table, one fixture, the robot at home and the object at X_WO."""
    client = p.connect(p.DIRECT)
    p.setGravity(0, 0, -9.81, physicsClientId=client)
    bodies = {
        "floor": create_floor(client, DEFAULT_LAYOUT),
        "table": create_table(client, DEFAULT_LAYOUT),
        fixture: create_fixture(client, fixture, DEFAULT_LAYOUT),
        "robot": Robot.load(client).body,
        "object": spawn_object(client, asset, X_WO),
    }
    return client, bodies


@pytest.fixture
def disconnect():
    clients = []
    yield clients.append
    for client in clients:
        p.disconnect(client)


def on_shelf(offset_xy=(0.0, 0.0), R=np.eye(3), lift_m=0.001) -> np.ndarray:
    return make_X(R, FRAMES["shelf/surface"][:3, 3] + [*offset_xy, lift_m])


def test_an_upright_mug_on_the_shelf_at_its_target_passes(mug, disconnect):
    client, bodies = world("shelf", mug, on_shelf(offset_xy=(0.03, 0.0)))
    disconnect(client)
    target_W = FRAMES["shelf/surface"][:3, 3]  # 3 cm from where the mug stands

    verdict = judge_mug_on_shelf(client, bodies, mug.keypoints_O, bottom_center_target_W=target_W)

    assert verdict.success, verdict.reason
    assert verdict.reason is None
    assert verdict.metrics["bottom_center_error_m"] == pytest.approx(0.03, abs=0.005)
    # The 3 cm are horizontal: the mug stands on the surface its target lies on.
    horizontal_m, vertical_m = (verdict.metrics[f"bottom_center_error_{c}_m"] for c in ("horizontal", "vertical"))
    assert horizontal_m == pytest.approx(0.03, abs=0.005)
    assert abs(vertical_m) < 0.003
    assert np.hypot(horizontal_m, vertical_m) == pytest.approx(verdict.metrics["bottom_center_error_m"])
    assert verdict.metrics["tilt_rad"] < np.deg2rad(2.0)
    assert verdict.metrics["touches_shelf"] == 1.0 and verdict.metrics["touches_table"] == 0.0


def test_a_mug_lying_on_the_shelf_fails_as_not_upright(mug, disconnect):
    radius_m = mug.bounds_O[1, 1]
    X_WO = on_shelf(R=Rotation.from_euler("x", 90, degrees=True).as_matrix(), lift_m=radius_m + 0.002)
    client, bodies = world("shelf", mug, X_WO)
    disconnect(client)

    verdict = judge_mug_on_shelf(client, bodies, mug.keypoints_O, bottom_center_target_W=X_WO[:3, 3])

    assert not verdict.success
    assert "not upright" in verdict.reason
    assert verdict.metrics["tilt_rad"] > np.deg2rad(60.0)


def test_a_mug_far_from_its_target_fails(mug, disconnect):
    client, bodies = world("shelf", mug, on_shelf(offset_xy=(0.08, 0.0)))
    disconnect(client)

    verdict = judge_mug_on_shelf(
        client, bodies, mug.keypoints_O, bottom_center_target_W=FRAMES["shelf/surface"][:3, 3]
    )

    assert not verdict.success
    assert "from its target" in verdict.reason
    assert verdict.metrics["bottom_center_error_m"] == pytest.approx(0.08, abs=0.005)


def test_a_mug_released_over_the_shelf_edge_falls_off_while_the_judge_settles_it(mug, disconnect):
    edge_x_m = DEFAULT_LAYOUT.shelf.size_m[0] / 2
    X_WO = on_shelf(offset_xy=(edge_x_m + 0.02, 0.0), lift_m=0.01)  # the mug's centre 2 cm past the edge
    client, bodies = world("shelf", mug, X_WO)
    disconnect(client)

    verdict = judge_mug_on_shelf(client, bodies, mug.keypoints_O, bottom_center_target_W=X_WO[:3, 3])

    assert not verdict.success
    assert "touches the table" in verdict.reason and "not upright" in verdict.reason


def test_an_upright_mug_on_the_table_fails(mug, disconnect):
    X_WO = make_X(p=[0.5, 0.05, 0.001])
    client, bodies = world("shelf", mug, X_WO)
    disconnect(client)

    verdict = judge_mug_on_shelf(client, bodies, mug.keypoints_O, bottom_center_target_W=X_WO[:3, 3])

    assert not verdict.success
    assert "not on the shelf" in verdict.reason and "touches the table" in verdict.reason


def test_a_mug_the_robot_still_touches_fails(mug, disconnect):
    client, bodies = world("shelf", mug, on_shelf())
    disconnect(client)
    # A stand-in for a gripper that did not let go: a static block against the mug's wall.
    X_WO = object_pose(client, bodies["object"])
    wall_W = X_WO[:3, 3] + [0.0, -mug.bounds_O[1, 1] - 0.01, 0.05]
    block = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.02, 0.01, 0.02], physicsClientId=client)
    bodies["robot"] = p.createMultiBody(0.0, block, basePosition=wall_W.tolist(), physicsClientId=client)

    verdict = judge_mug_on_shelf(client, bodies, mug.keypoints_O, bottom_center_target_W=X_WO[:3, 3])

    assert not verdict.success
    assert "robot still touches" in verdict.reason
    assert verdict.metrics["robot_contact"] == 1.0


def hanging_pose(asset: ObjectAsset) -> np.ndarray:
    """X_WO with handle_center on the peg axis 60 % out, the handle's hole axis (y_O) along the peg."""
    y = (PEG_TIP_W - PEG_BASE_W) / np.linalg.norm(PEG_TIP_W - PEG_BASE_W)
    x = np.array([0.0, 0.0, 1.0]) - y[2] * y
    x /= np.linalg.norm(x)
    R_WO = np.column_stack([x, y, np.cross(x, y)])
    handle_W = PEG_BASE_W + 0.6 * (PEG_TIP_W - PEG_BASE_W)
    return make_X(R_WO, handle_W - R_WO @ asset.keypoints_O["handle_center"])


def test_a_mug_hung_on_the_peg_passes(mug, disconnect):
    client, bodies = world("rack", mug, hanging_pose(mug))
    disconnect(client)
    start_z = object_pose(client, bodies["object"])[2, 3]

    verdict = judge_mug_on_rack(
        client, bodies, mug.keypoints_O, peg_base_W=PEG_BASE_W, peg_tip_W=PEG_TIP_W
    )

    assert verdict.success, verdict.reason
    assert verdict.metrics["touches_rack"] == 1.0
    # It hangs by the handle: the peg stays inside the handle's hole, the mug has not dropped.
    assert verdict.metrics["handle_to_peg_axis_m"] < 0.02
    assert object_pose(client, bodies["object"])[2, 3] > start_z - 0.05


def test_a_mug_on_the_floor_is_not_on_the_rack(mug, disconnect):
    client, bodies = world("rack", mug, make_X(p=[1.3, 0.0, FLOOR_Z_M + 0.001]))
    disconnect(client)

    verdict = judge_mug_on_rack(
        client, bodies, mug.keypoints_O, peg_base_W=PEG_BASE_W, peg_tip_W=PEG_TIP_W
    )

    assert not verdict.success
    assert "not on the rack" in verdict.reason and "touches the floor" in verdict.reason
    assert verdict.metrics["handle_to_peg_axis_m"] > 0.5


def test_a_mug_standing_on_the_rack_base_plate_is_not_hanging(mug, disconnect):
    rack = DEFAULT_LAYOUT.rack
    # On the plate, diagonally beside the post and clear of it: touching the rack, not the table.
    offset_m = (rack.post_radius_m + mug.bounds_O[1, 1] + 0.005) / np.sqrt(2.0)
    corner_xy = np.array(rack.post_xy) + offset_m * np.array([-1.0, 1.0])
    client, bodies = world("rack", mug, make_X(p=[*corner_xy, rack.base_size_m[2] + 0.001]))
    disconnect(client)

    verdict = judge_mug_on_rack(client, bodies, mug.keypoints_O, peg_base_W=PEG_BASE_W, peg_tip_W=PEG_TIP_W)

    assert not verdict.success
    assert verdict.metrics["touches_rack"] == 1.0 and verdict.metrics["touches_table"] == 0.0
    assert "not hanging by the handle" in verdict.reason


def on_shoe_rack(asset: ObjectAsset, R=np.eye(3), lift_m=0.001) -> np.ndarray:
    """The shoe centred on the shoe rack along its length, heel_bottom (O's origin) at the back."""
    length_m = asset.keypoints_O["toe_bottom"][0]
    return make_X(R, FRAMES["shoe_rack/surface"][:3, 3] + [-length_m / 2, 0.0, lift_m])


def shoe_targets(asset: ObjectAsset, X_WO: np.ndarray, toe_shift_W=(0.0, 0.0, 0.0), heel_shift_W=(0.0, 0.0, 0.0)):
    """The judge's toe and heel targets: where those keypoints are at X_WO, each moved by its shift."""
    return {
        f"{name}_target_W": transform_points(X_WO, asset.keypoints_O[name]) + np.asarray(shift_W, float)
        for name, shift_W in (("toe_bottom", toe_shift_W), ("heel_bottom", heel_shift_W))
    }


def test_a_shoe_on_the_rack_passes_and_reports_toe_and_heel_errors(shoe, disconnect):
    X_WO = on_shoe_rack(shoe)
    client, bodies = world("shoe_rack", shoe, X_WO)
    disconnect(client)

    shift_W = [0.02, 0.0, 0.1]
    verdict = judge_shoe_on_rack(client, bodies, shoe.keypoints_O, **shoe_targets(shoe, X_WO, shift_W, shift_W))

    assert verdict.success, verdict.reason
    # The targets are 2 cm ahead (and 10 cm up, which a horizontal error ignores).
    assert verdict.metrics["toe_error_horizontal_m"] == pytest.approx(0.02, abs=0.005)
    assert verdict.metrics["heel_error_horizontal_m"] == pytest.approx(0.02, abs=0.005)
    assert verdict.metrics["sole_tilt_rad"] < np.deg2rad(10.0)


@pytest.mark.parametrize(
    "shifted, metric, other_metric",
    [
        ("toe", "toe_error_horizontal_m", "heel_error_horizontal_m"),
        ("heel", "heel_error_horizontal_m", "toe_error_horizontal_m"),
    ],
)
def test_a_shoe_sole_down_on_the_rack_8_cm_from_one_target_fails_naming_that_keypoint(
    shoe, disconnect, shifted, metric, other_metric
):
    X_WO = on_shoe_rack(shoe)
    client, bodies = world("shoe_rack", shoe, X_WO)
    disconnect(client)
    targets = shoe_targets(shoe, X_WO, **{f"{shifted}_shift_W": [0.08, 0.0, 0.0]})  # 8 cm along the rack

    verdict = judge_shoe_on_rack(client, bodies, shoe.keypoints_O, **targets)

    assert not verdict.success
    # Resting sole down on the rack: the placement is the only criterion that fails.
    assert verdict.metrics["touches_shoe_rack"] == 1.0 and verdict.metrics["sole_tilt_rad"] < np.deg2rad(10.0)
    assert verdict.reason.startswith(f"{shifted}_bottom 8.")
    assert verdict.reason.endswith("cm from its target horizontally (> 5)")
    assert ";" not in verdict.reason, verdict.reason
    assert verdict.metrics[metric] == pytest.approx(0.08, abs=0.005)
    assert verdict.metrics[other_metric] < 0.005


def test_a_shoe_within_5_cm_of_both_targets_passes_and_the_tolerance_is_the_configs(shoe, disconnect):
    X_WO = on_shoe_rack(shoe)
    client, bodies = world("shoe_rack", shoe, X_WO)
    disconnect(client)
    # The toe target 4 cm to the side, the heel target 3 cm ahead: both inside 5 cm.
    targets = shoe_targets(shoe, X_WO, toe_shift_W=[0.0, 0.04, 0.0], heel_shift_W=[-0.03, 0.0, 0.0])

    verdict = judge_shoe_on_rack(client, bodies, shoe.keypoints_O, **targets)

    assert verdict.success, verdict.reason
    assert verdict.metrics["toe_error_horizontal_m"] == pytest.approx(0.04, abs=0.005)
    assert verdict.metrics["heel_error_horizontal_m"] == pytest.approx(0.03, abs=0.005)
    # The same placement against a 3.5 cm toe tolerance fails, naming the toe.
    client, bodies = world("shoe_rack", shoe, X_WO)
    disconnect(client)
    strict = JudgeConfig(toe_horizontal_tolerance_m=0.035)
    verdict = judge_shoe_on_rack(client, bodies, shoe.keypoints_O, **targets, config=strict)
    assert not verdict.success
    assert verdict.reason.startswith("toe_bottom 4.") and verdict.reason.endswith("(> 4)")


def test_an_upside_down_shoe_on_the_rack_fails(shoe, disconnect):
    top_m = shoe.bounds_O[1, 2]
    X_WO = on_shoe_rack(shoe, R=Rotation.from_euler("x", 180, degrees=True).as_matrix(), lift_m=top_m + 0.002)
    client, bodies = world("shoe_rack", shoe, X_WO)
    disconnect(client)

    verdict = judge_shoe_on_rack(client, bodies, shoe.keypoints_O, **shoe_targets(shoe, X_WO))

    assert not verdict.success
    assert "sole not down" in verdict.reason


def test_a_shoe_on_the_table_fails(shoe, disconnect):
    X_WO = make_X(p=[0.45, 0.1, 0.001])
    client, bodies = world("shoe_rack", shoe, X_WO)
    disconnect(client)

    verdict = judge_shoe_on_rack(client, bodies, shoe.keypoints_O, **shoe_targets(shoe, X_WO))

    assert not verdict.success
    assert "not on the shoe_rack" in verdict.reason and "touches the table" in verdict.reason


def test_missing_bodies_or_keypoints_are_reported(mug, disconnect):
    client, bodies = world("shelf", mug, on_shelf())
    disconnect(client)
    with pytest.raises(JudgeInputError, match="bodies lacks 'rack'.*keypoints_O lacks 'handle_center'"):
        judge_mug_on_rack(client, bodies, {}, peg_base_W=np.zeros(3), peg_tip_W=np.ones(3))


def test_execution_error_is_the_distance_from_where_the_action_meant_each_keypoint_to_be():
    T_action = make_X(Rotation.from_euler("z", 90, degrees=True).as_matrix(), [0.5, 0.0, 0.2])
    at_solve_W = {"toe_bottom": np.array([0.1, 0.0, 0.0]), "heel_bottom": np.array([-0.1, 0.0, 0.0]),
                  "heel_top": np.array([-0.1, 0.0, 0.1])}
    meant_W = {name: transform_points(T_action, p_W) for name, p_W in at_solve_W.items()}
    assert meant_W["toe_bottom"] == pytest.approx([0.5, 0.1, 0.2])  # turned 90 deg about z, then moved
    final_W = {
        "toe_bottom": meant_W["toe_bottom"] + [0.0, 0.003, 0.004],  # 5 mm off
        "heel_bottom": meant_W["heel_bottom"] + [0.012, 0.0, 0.0],  # 12 mm off
        "toe_top": np.zeros(3),  # not at solve time: left out
    }

    errors = execution_error(T_action, at_solve_W, final_W)

    assert errors == pytest.approx(
        {"execution_error_toe_bottom_m": 0.005, "execution_error_heel_bottom_m": 0.012, "execution_error_max_m": 0.012}
    )
    assert errors["execution_error_toe_bottom_m"] < EXECUTION_ERROR_GOAL_M < errors["execution_error_max_m"]


def test_execution_error_of_an_exactly_applied_action_is_zero_and_of_no_shared_keypoint_empty():
    T_action = make_X(Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_matrix(), [0.1, 0.2, 0.3])
    at_solve_W = {"top_center": np.array([0.4, 0.1, 0.1]), "bottom_center": np.array([0.4, 0.1, 0.0])}
    final_W = {name: transform_points(T_action, p_W) for name, p_W in at_solve_W.items()}

    assert execution_error(T_action, at_solve_W, final_W)["execution_error_max_m"] == pytest.approx(0.0, abs=1e-12)
    assert execution_error(T_action, at_solve_W, {"handle_center": np.zeros(3)}) == {}
    with pytest.raises(JudgeInputError, match=r"T_action has shape \(3, 3\)"):
        execution_error(np.eye(3), at_solve_W, final_W)
