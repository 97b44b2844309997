"""Motion primitives in the pybullet cell: a mug picked from its point cloud, carried and released;
a grasp that closes on air fails with GRASP_FAILED; a motion stopped midway holds still; planning
errors become typed failures; the held object's proxy is what the path checker carries."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest
from scipy.spatial.transform import Rotation

from kpam_bt import registry
from kpam_bt.manipulation.carry import move_tool_to, release, retreat
from kpam_bt.manipulation.held import held_object_from_points, rigid_fit
from kpam_bt.manipulation.motion import DONE, RUNNING, Motion, MotionSequence, MotionState, MotionStatus, PlanningError, run_to_end
from kpam_bt.manipulation.pick import pick, reachable
from kpam_bt.manipulation.stages import tool_pose_now
from kpam_bt.manipulation.scene import see_object
from kpam_bt.manipulation.toolbox import Toolbox
from kpam_bt.motion.cartesian import CartesianPathError
from kpam_bt.motion.grasp import Grasp, plan_grasps
from kpam_bt.motion.planner import NoPathFound
from kpam_bt.perception.segmentation import segment_object
from kpam_bt.skills.codes import ErrorCode
from kpam_bt.transforms import make_X, transform_points
from kpam_bt.world.camera import CameraConfig, CameraIntrinsics
from kpam_bt.world.cell import Cell
from kpam_bt.world.objects.asset import load_asset
from kpam_bt.world.robot import HOME_Q
from kpam_bt.world.sim_robot import SimRobot

SMALL_WRIST = CameraConfig(intrinsics=CameraIntrinsics.from_fov(320, 240, 42.5))
MAX_STEPS = 20 * 240


@pytest.fixture(scope="module")
def mug_asset(tmp_path_factory):
    return load_asset(registry.load("category", "mug").generate("test", 1, tmp_path_factory.mktemp("mugs")))


@pytest.fixture
def mug_cell(mug_asset):
    with Cell.build(fixtures=("shelf",), camera_configs={"wrist": SMALL_WRIST}) as cell:
        cell.drop_object(mug_asset, np.random.default_rng(3))
        with Toolbox(SimRobot(cell)) as toolbox:
            yield cell, toolbox


def ground_truth_keypoints(cell: Cell) -> dict[str, np.ndarray]:
    """The mug's true keypoints: the test's judge, never handed to the primitives."""
    return {name: transform_points(cell.X_WO(), p_O) for name, p_O in cell.asset.keypoints_O.items()}


def _grasps(cell: Cell, toolbox: Toolbox) -> tuple[list[Grasp], np.ndarray, dict[str, np.ndarray]]:
    keypoints_W = ground_truth_keypoints(cell)
    start = cell.layout.object_start
    cloud = segment_object(cell.capture("wrist"), np.array([*start.center_xy, 0.04]), fixtures=("shelf",)).points_W
    grasps = plan_grasps("mug", cloud, keypoints_W, reachable=reachable(toolbox, cell.robot.q()))
    assert grasps
    see_object(toolbox, cloud, keypoints_W)  # the planning scene: the mug where the camera saw it
    return grasps, cloud, keypoints_W


def test_a_mug_is_picked_from_its_cloud_carried_held_and_released(mug_cell):
    cell, toolbox = mug_cell
    grasps, cloud, keypoints_W = _grasps(cell, toolbox)
    z_before = cell.X_WO()[2, 3]
    status = run_to_end(pick(toolbox, grasps[0], lift_m=0.1), MAX_STEPS)
    assert status.state is MotionState.DONE, status.reason
    assert cell.X_WO()[2, 3] > z_before + 0.08  # measured in the simulator: it went up with the hand
    held = held_object_from_points(cloud, keypoints_W, grasps[0].X_WG)
    X_WT_goal = tool_pose_now(toolbox) @ make_X(p=[0.0, 0.0, -0.05])
    X_WT_goal[:3, 3] += [-0.05, -0.08, 0.0]
    status = run_to_end(move_tool_to(toolbox, X_WT_goal, held=held), MAX_STEPS)
    assert status.state is MotionState.DONE, status.reason
    assert np.linalg.norm(tool_pose_now(toolbox)[:3, 3] - X_WT_goal[:3, 3]) < 0.01
    # The belief about where the mug is matches where it is (slip in the hand included).
    p_believed = held.keypoints_W(tool_pose_now(toolbox))["bottom_center"]
    assert np.linalg.norm(p_believed - ground_truth_keypoints(cell)["bottom_center"]) < 0.02
    assert toolbox.gripper.grasp_check().held
    assert run_to_end(release(toolbox), MAX_STEPS).state is MotionState.DONE
    assert run_to_end(retreat(toolbox, np.array([0.0, 0.0, 1.0]), 0.08), MAX_STEPS).state is MotionState.DONE
    cell.settle()
    assert cell.X_WO()[2, 3] < 0.01  # dropped back onto the table
    assert not toolbox.gripper.grasp_check().held


def test_closing_on_air_fails_with_grasp_failed(mug_cell):
    cell, toolbox = mug_cell
    grasps, _, _ = _grasps(cell, toolbox)
    beside = grasps[0].X_WG.copy()
    beside[:3, 3] += [0.0, 0.0, 0.06]  # 6 cm above the rim: the fingers close on nothing
    air = Grasp(beside, grasps[0].width_m, grasps[0].opening_m, grasps[0].score, grasps[0].kind, 0.05)
    motion = pick(toolbox, air)
    status = run_to_end(motion, MAX_STEPS)
    assert status.state is MotionState.FAILED
    assert status.code is ErrorCode.GRASP_FAILED
    assert motion.stage == "closed" and "closed" in status.reason  # found out before anything is lifted
    assert toolbox.gripper.width_m() < 0.002
    assert tool_pose_now(toolbox)[2, 3] < beside[2, 3] + 0.01  # the hand did not lift


def test_stop_mid_motion_halts_the_arm_where_it_is(mug_cell):
    cell, toolbox = mug_cell
    X_WT_goal = tool_pose_now(toolbox)
    X_WT_goal[:3, 3] += [0.0, -0.3, -0.1]
    motion = move_tool_to(toolbox, X_WT_goal)
    assert motion.advance(60).state is MotionState.RUNNING
    assert motion.steps_taken == 60
    q_moving = cell.robot.q()
    assert np.max(np.abs(q_moving - np.array(HOME_Q))) > 0.01
    status = motion.stop()
    assert status.state is MotionState.STOPPED and "move" in status.reason
    assert motion.advance(100).state is MotionState.STOPPED  # a stopped motion steps no more
    cell.step(240)
    q_held = cell.robot.q()
    assert np.max(np.abs(q_held - q_moving)) < 0.05  # it came to rest near where it was stopped
    cell.step(120)
    assert np.max(np.abs(cell.robot.q() - q_held)) < 1e-3
    assert np.linalg.norm(tool_pose_now(toolbox)[:3, 3] - X_WT_goal[:3, 3]) > 0.1


class _Steps(Motion):
    """A motion that takes `total` steps."""

    def __init__(self, total: int):
        self.total, self.taken, self.stopped = total, 0, False

    @property
    def steps_taken(self) -> int:
        return self.taken

    def advance(self, max_steps: int):
        self.taken += min(max_steps, self.total - self.taken)
        return DONE if self.taken == self.total else RUNNING

    def stop(self):
        self.stopped = True
        return MotionStatus(MotionState.STOPPED, None, "stopped")


@pytest.mark.parametrize(
    "error, code",
    [
        (CartesianPathError(3, 10, "no IK solution"), ErrorCode.UNREACHABLE),
        (NoPathFound("no collision-free motion"), ErrorCode.COLLISION),
        (PlanningError(ErrorCode.INFEASIBLE, "kPAM"), ErrorCode.INFEASIBLE),
    ],
)
def test_sequence_plans_stages_lazily_and_types_planning_failures(error, code):
    planned: list[str] = []

    def first():
        planned.append("first")
        return _Steps(50)

    def second():
        planned.append("second")
        raise error

    sequence = MotionSequence("demo", [("first", first), ("second", second)])
    assert planned == []  # nothing planned before the first advance
    assert sequence.advance(30).state is MotionState.RUNNING and planned == ["first"]
    status = sequence.advance(30)  # finishes the first stage, then plans the second, which fails
    assert planned == ["first", "second"]
    assert status.state is MotionState.FAILED and status.code is code
    assert status.reason.startswith("demo/second:") and sequence.steps_taken == 50


def test_run_to_end_stops_a_motion_over_budget():
    inner = _Steps(10_000)
    sequence = MotionSequence("long", [("wait", lambda: inner)])
    status = run_to_end(sequence, 500, chunk_steps=120)
    assert status.state is MotionState.FAILED and status.code is ErrorCode.TIMEOUT
    assert inner.taken == 500 and inner.stopped and sequence.status.state is MotionState.STOPPED


def test_the_held_object_moves_rigidly_and_its_proxy_is_checked_against_the_cell(mug_cell):
    cell, toolbox = mug_cell
    rng = np.random.default_rng(0)
    keypoints_W = {"a": np.array([0.5, 0.0, 0.05]), "b": np.array([0.5, 0.0, 0.15]), "c": np.array([0.56, 0.0, 0.1])}
    cloud_W = np.array([0.5, 0.0, 0.1]) + rng.uniform(-0.04, 0.04, (200, 3))
    X_WT = make_X(np.diag([1.0, -1.0, -1.0]), [0.5, 0.0, 0.2])
    held = held_object_from_points(cloud_W, keypoints_W, X_WT, support_z_m=0.0)
    np.testing.assert_allclose(held.keypoints_W(X_WT)["c"], keypoints_W["c"], atol=1e-12)
    # The object slipped 1 cm along the tool's x and turned 10 degrees: re-measured keypoints fix X_TO.
    X_slip = make_X(Rotation.from_euler("z", 10, degrees=True).as_matrix(), [0.01, 0.0, 0.0])
    now_W = {k: transform_points(X_WT @ X_slip @ np.linalg.inv(X_WT), v) for k, v in keypoints_W.items()}
    moved = held.moved(now_W, X_WT)
    for name in keypoints_W:
        np.testing.assert_allclose(moved.keypoints_W(X_WT)[name], now_W[name], atol=1e-9)
    np.testing.assert_allclose(rigid_fit(np.array(list(keypoints_W.values())), np.array(list(now_W.values()))), X_WT @ X_slip @ np.linalg.inv(X_WT), atol=1e-9)
    # The proxy hull reaches the table it stood on: held 5 cm lower it would cut into the table.
    assert held.hull_O[:, 2].min() + (X_WT @ held.X_TO)[2, 3] < 0.0
    q_home = cell.robot.q()
    attached = held.attached()
    free = toolbox.checker.check(q_home[None, :], attached=attached)
    assert free.collision_free, free.describe()
    q_low = q_home.copy()
    q_low[1] += 0.35  # the hand swings down towards the table: the proxy hits it before the fingers
    hits = toolbox.checker.check(np.stack([q_home, q_low]), attached=attached)
    assert not hits.collision_free
    assert any(c.link == "attached" for c in hits.collisions)
    assert p.getNumConstraints(physicsClientId=cell.client) == 1  # the finger coupling, from Robot.load
