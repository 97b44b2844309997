"""The gripper through the robot interface: closing on a box, on a mug's rim and on nothing, the
grasp told from finger width and force alone, holding while the arm moves (its load compensated
in the collision detector), GRASP_LOST when the object is pulled out, letting go."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest
import trimesh

from kpam_bt import registry
from kpam_bt.manipulation.motion import ExecutionMotion, MotionState
from kpam_bt.motion.cartesian import CartesianPathError, plan_cartesian_line
from kpam_bt.motion.collision_detector import PointMassLoad
from kpam_bt.motion.execution import ExecutionState, TrajectoryExecution
from kpam_bt.motion.grasp import plan_grasps
from kpam_bt.motion.gripper import Gripper
from kpam_bt.motion.ik import solve_ik
from kpam_bt.motion.kinematics import TOOL_FRAME, panda_model
from kpam_bt.motion.trajectory import panda_speed_limits, trajectory_along_path, trajectory_through_waypoints
from kpam_bt.skills.codes import ErrorCode
from kpam_bt.transforms import from_pos_quat, inv, make_X, to_pos_quat, transform_points
from kpam_bt.world.cell import Cell
from kpam_bt.world.objects.asset import load_asset
from kpam_bt.world.robot import FINGER_JOINTS, HAND_LINK, HOME_Q
from kpam_bt.world.sim_robot import SimRobot

BOX_HALF_EXTENTS_M = (0.02, 0.025, 0.03)  # 5 cm between the fingers (the hand's y axis)
BOX_MASS_KG = 0.3
Q_HOME = np.array(HOME_Q)
Q_LIFTED = Q_HOME + np.array([0.0, -0.25, 0.0, 0.35, 0.0, 0.1, 0.0])  # the hand raised
Q_SWUNG = Q_LIFTED + np.array([0.9, 0.0, 0.0, 0.0, 0.4, 0.0, 0.6])  # the box swung around


def _box(client: int, X_WB: np.ndarray, half_extents, mass_kg: float) -> int:
    shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(half_extents), physicsClientId=client)
    position, quat = to_pos_quat(X_WB)
    return p.createMultiBody(mass_kg, shape, basePosition=position, baseOrientation=quat, physicsClientId=client)


@pytest.fixture
def cell():
    with Cell.build() as built:
        yield built


def _box_between_fingers(cell: Cell) -> int:
    """A 5 cm box centred between the open fingers at HOME_Q, standing on a pedestal (bodies['pedestal'])."""
    X_WT = cell.robot.X_WT()
    R = X_WT[:3, :3]
    R_WB = np.column_stack([R[:, 0], R[:, 1], np.cross(R[:, 0], R[:, 1])])
    box = _box(cell.client, make_X(R_WB, X_WT[:3, 3]), BOX_HALF_EXTENTS_M, BOX_MASS_KG)
    top = X_WT[2, 3] - BOX_HALF_EXTENTS_M[2] - 0.002
    cell.bodies["pedestal"] = _box(cell.client, make_X(p=[*X_WT[:2, 3], 0.5 * top]), (0.03, 0.03, 0.5 * top), 0.0)
    cell.bodies["box"] = box
    cell.step(60)
    return box


def _finish(gripper: Gripper):
    for _ in range(100):
        status = gripper.advance(10)
        if status.state is not ExecutionState.RUNNING:
            return status
    raise AssertionError("gripper never stopped")


def _run(execution) -> None:
    while execution.advance(24).state is ExecutionState.RUNNING:
        pass


@pytest.mark.parametrize("force_N", [20.0, 60.0])
def test_close_on_a_box_detects_the_grasp_from_width_and_force(cell, force_N):
    box = _box_between_fingers(cell)
    robot = SimRobot(cell)
    gripper = Gripper(robot)
    assert gripper.width_m() == pytest.approx(0.08, abs=1e-4)  # open
    assert not gripper.grasp_check().held and not gripper.grasp_check().closed_apart  # open
    gripper.close(force_N)
    assert _finish(gripper).state is ExecutionState.DONE
    check = gripper.grasp_check()
    assert check.held and check.closed_apart, check.reason
    assert check.width_m == pytest.approx(2 * BOX_HALF_EXTENTS_M[1], abs=0.003)
    assert check.force_N == pytest.approx(force_N, rel=0.05)
    for finger in FINGER_JOINTS:  # measured in the simulator: each pad squeezes the box with that force
        squeeze = sum(c[9] for c in p.getContactPoints(cell.robot.body, box, linkIndexA=finger, physicsClientId=cell.client))
        assert squeeze == pytest.approx(force_N, rel=0.2)


def test_close_on_nothing_reports_no_grasp(cell):
    robot = SimRobot(cell)
    gripper = Gripper(robot)
    gripper.close()
    assert _finish(gripper).state is ExecutionState.DONE
    check = gripper.grasp_check()
    assert not check.held and not check.closed_apart
    assert check.width_m < 0.002 and check.force_N < 1.0  # closed, pushing on nothing
    assert "closed" in check.reason
    # The pads pressing on each other are the hand's own business: the arm senses no collision.
    q = robot.joint_positions()
    execution = TrajectoryExecution(robot, trajectory_through_waypoints([q, q + 0.2], panda_speed_limits()))
    _run(execution)
    assert execution.status.state is ExecutionState.DONE, execution.status.reason


def test_a_grasp_on_a_mug_rim_is_held(tmp_path):
    asset = load_asset(registry.load("category", "mug").generate("test", 1, tmp_path))
    with Cell.build() as cell:
        X_WO = cell.drop_object(asset, np.random.default_rng(3))
        robot = SimRobot(cell)
        cloud = transform_points(X_WO, trimesh.load(asset.visual_path, force="mesh").sample(3000, seed=0))
        keypoints_W = {name: transform_points(X_WO, point) for name, point in asset.keypoints_O.items()}
        q = robot.joint_positions()
        grasps = plan_grasps("mug", cloud, keypoints_W, reachable=lambda X: solve_ik(X, frame=TOOL_FRAME, q_seed=q).success)
        panda, limits = panda_model(), panda_speed_limits()

        def plan(grasp):
            """The motion to the pregrasp and the approach line from there, or None."""
            pregrasp = solve_ik(grasp.X_WGpregrasp, frame=TOOL_FRAME, q_seed=q)
            if not grasp.kind.startswith("rim") or not pregrasp.success:
                return None
            try:
                line = plan_cartesian_line(grasp.X_WGpregrasp, grasp.X_WG, pregrasp.q, TOOL_FRAME)
            except CartesianPathError:
                return None
            return trajectory_through_waypoints([q, pregrasp.q], limits, 0.6), trajectory_along_path(line.q, limits, 0.25)

        grasp, (to_pregrasp, approach) = next((g, plan(g)) for g in grasps if plan(g) is not None)
        gripper = Gripper(robot)
        gripper.open(grasp.opening_m)
        _finish(gripper)
        for trajectory, expected in ((to_pregrasp, None), (approach, (0.4, 1.0))):
            execution = TrajectoryExecution(robot, trajectory, expected_contact=expected)
            _run(execution)
            assert execution.status.state is ExecutionState.DONE, execution.status.reason
        gripper.close(40.0)
        _finish(gripper)
        check = gripper.grasp_check()
        print(f"mug rim: {1000 * check.width_m:.1f} mm (planned {1000 * grasp.width_m:.1f}), {check.force_N:.1f} N")
        assert check.held, check.reason
        assert check.width_m < 0.02  # a wall between the pads, not the mug's 7-9 cm body
        # Measured in the simulator: both pads are on the mug.
        fingers = {c[3] for c in p.getContactPoints(cell.robot.body, cell.bodies["object"], physicsClientId=cell.client)}
        assert set(FINGER_JOINTS) <= fingers


def test_a_lifted_box_stays_held_its_load_is_identified_and_compensated_and_it_drops_when_opened(cell):
    box = _box_between_fingers(cell)
    robot = SimRobot(cell)
    gripper = Gripper(robot)
    gripper.close(40.0)
    _finish(gripper)

    def X_HB() -> np.ndarray:
        return inv(cell.robot.X_WL(HAND_LINK)) @ from_pos_quat(*p.getBasePositionAndOrientation(box, physicsClientId=cell.client))

    X_HB_grasped = X_HB()
    lift = trajectory_through_waypoints([Q_HOME, Q_LIFTED], panda_speed_limits(), 0.6)
    _run(TrajectoryExecution(robot, lift, holding=True, expected_contact=(0.0, 1.0)))  # the box leaves its pedestal
    for _ in range(48):
        robot.step()
    load = PointMassLoad.identify(panda_model(), robot.joint_positions(), robot.external_torques())
    assert load.mass_kg == pytest.approx(BOX_MASS_KG, rel=0.05)  # its weight, as the arm senses it
    swing = trajectory_through_waypoints([Q_LIFTED, Q_SWUNG, Q_LIFTED], panda_speed_limits(), 0.6)
    held = TrajectoryExecution(robot, swing, holding=True)
    while held.advance(24).state is ExecutionState.RUNNING:
        assert gripper.grasp_check().held
    assert held.status.state is ExecutionState.DONE, held.status.reason
    not_compensated = TrajectoryExecution(robot, swing)  # the same swing, the load not taken out
    _run(not_compensated)
    ratios = held.status.peak_torque_ratio, not_compensated.status.peak_torque_ratio
    print(f"held box: peak |tau_ext| / threshold {ratios[0]:.2f} compensated, {ratios[1]:.2f} not")
    assert ratios[0] < 0.25 and ratios[1] > 2 * ratios[0]
    slip = X_HB()[:3, 3] - X_HB_grasped[:3, 3]
    assert np.linalg.norm(slip) < 0.005  # m
    box_z = p.getBasePositionAndOrientation(box, physicsClientId=cell.client)[0][2]
    assert box_z > cell.robot.X_WT()[2, 3] - 0.01 > 0.4  # it went up with the hand

    gripper.open()
    assert _finish(gripper).state is ExecutionState.DONE
    assert gripper.width_m() == pytest.approx(0.08, abs=1e-3)  # the fingers came away (no glued contacts)
    cell.step(120)
    assert not gripper.grasp_check().held
    assert p.getBasePositionAndOrientation(box, physicsClientId=cell.client)[0][2] < 0.1  # fell to the table


def test_an_object_pulled_out_of_the_hand_is_grasp_lost(cell):
    box = _box_between_fingers(cell)
    robot = SimRobot(cell)
    gripper = Gripper(robot)
    gripper.close(40.0)
    _finish(gripper)
    motion = ExecutionMotion(
        TrajectoryExecution(robot, trajectory_through_waypoints([Q_HOME, Q_LIFTED], panda_speed_limits(), 0.3), holding=True, expected_contact=(0.0, 1.0)),
        held=gripper,
    )
    assert motion.advance(24).state is MotionState.RUNNING
    # Someone pulls the box out of the hand.
    p.resetBasePositionAndOrientation(box, [0.3, -0.4, 0.05], [0, 0, 0, 1], physicsClientId=cell.client)
    status = motion.advance(24)
    assert status.state is MotionState.FAILED and status.code is ErrorCode.GRASP_LOST, status.reason
    print(status.reason)  # the fingers no longer push on anything (they are closing on air)
    assert motion.execution.status.state is ExecutionState.STOPPED  # the arm was halted
    for _ in range(48):
        robot.step()
    check = gripper.grasp_check()
    assert not check.held and check.width_m < 0.002  # measured: the fingers closed on nothing
