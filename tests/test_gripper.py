"""The gripper in the pybullet cell: closing on a box, on nothing, grip force, holding while the arm moves."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from kpam_bt.motion.execution import ExecutionState, TrajectoryExecution
from kpam_bt.motion.gripper import Gripper
from kpam_bt.motion.trajectory import panda_speed_limits, trajectory_through_waypoints
from kpam_bt.transforms import from_pos_quat, inv, make_X, to_pos_quat
from kpam_bt.world.cell import Cell
from kpam_bt.world.robot import FINGER_JOINTS, HAND_LINK, HOME_Q

BOX_HALF_EXTENTS_M = (0.02, 0.025, 0.03)  # 5 cm between the fingers (the hand's y axis)
BOX_MASS_KG = 0.3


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


@pytest.mark.parametrize("force_N", [20.0, 60.0])
def test_close_on_a_box_detects_the_grasp_and_squeezes_with_the_force_limit(cell, force_N):
    box = _box_between_fingers(cell)
    gripper = Gripper(cell.robot)
    Gripper(cell.robot)
    assert p.getNumConstraints(physicsClientId=cell.client) == 1  # the fingers' gear coupling, added once
    assert gripper.width_m() == pytest.approx(0.08, abs=1e-4)
    assert not gripper.grasp_check(box).held  # open, nothing touched
    gripper.close(force_N)
    status = _finish(gripper)
    assert status.state is ExecutionState.DONE
    check = gripper.grasp_check(box)
    assert check.held, check.reason
    assert check.width_m == pytest.approx(2 * BOX_HALF_EXTENTS_M[1], abs=0.003)
    for finger in FINGER_JOINTS:
        squeeze = sum(c[9] for c in p.getContactPoints(cell.robot.body, box, linkIndexA=finger, physicsClientId=cell.client))
        assert squeeze == pytest.approx(force_N, rel=0.2)


def test_close_on_nothing_reports_no_grasp(cell):
    box = _box(cell.client, make_X(p=[0.3, -0.3, 0.03]), BOX_HALF_EXTENTS_M, BOX_MASS_KG)  # far from the hand
    gripper = Gripper(cell.robot)
    gripper.close()
    assert _finish(gripper).state is ExecutionState.DONE
    check = gripper.grasp_check(box)
    assert not check.held
    assert check.width_m < 0.002
    assert "closed" in check.reason
    # The pads pressing on each other are the hand's own business, not a collision of the arm's motion.
    q = cell.robot.q()
    execution = TrajectoryExecution(cell.robot, trajectory_through_waypoints([q, q + 0.2], panda_speed_limits()))
    while execution.advance(24).state is ExecutionState.RUNNING:
        pass
    assert execution.status.state is ExecutionState.DONE, execution.status.contacts


def test_a_lifted_box_stays_held_while_the_arm_moves_and_drops_when_opened(cell):
    box = _box_between_fingers(cell)
    gripper = Gripper(cell.robot)
    gripper.close(40.0)
    _finish(gripper)

    def X_HB() -> np.ndarray:
        return inv(cell.robot.X_WL(HAND_LINK)) @ from_pos_quat(*p.getBasePositionAndOrientation(box, physicsClientId=cell.client))

    X_HB_grasped = X_HB()
    q_home = np.array(HOME_Q)
    q_lifted = q_home + np.array([0.0, -0.25, 0.0, 0.35, 0.0, 0.1, 0.0])  # raise the hand
    q_swung = q_lifted + np.array([0.9, 0.0, 0.0, 0.0, 0.4, 0.0, 0.6])  # swing the box around
    trajectory = trajectory_through_waypoints([q_home, q_lifted, q_swung, q_lifted], panda_speed_limits(), 0.6)
    execution = TrajectoryExecution(
        cell.robot, trajectory, allowed_contact_bodies=(cell.bodies["pedestal"],), held_body=box, body_names=cell.bodies
    )
    while execution.advance(24).state is ExecutionState.RUNNING:
        assert gripper.grasp_check(box).held
    assert execution.status.state is ExecutionState.DONE, execution.status.reason
    assert gripper.grasp_check(box).held
    slip = X_HB()[:3, 3] - X_HB_grasped[:3, 3]
    print(f"slip of the held box in the hand: {1000 * np.linalg.norm(slip):.2f} mm")
    assert np.linalg.norm(slip) < 0.005  # m
    box_z = p.getBasePositionAndOrientation(box, physicsClientId=cell.client)[0][2]
    assert box_z > cell.robot.X_WT()[2, 3] - 0.01 > 0.4  # it went up with the hand

    gripper.open()
    assert _finish(gripper).state is ExecutionState.DONE
    cell.step(120)
    assert not gripper.grasp_check(box).held
    assert p.getBasePositionAndOrientation(box, physicsClientId=cell.client)[0][2] < 0.1  # fell to the table


def test_opening_drops_the_grip_contacts_and_new_ones_form_where_the_fingers_touch(cell):
    box = _box_between_fingers(cell)
    gripper = Gripper(cell.robot)
    gripper.close(40.0)
    _finish(gripper)

    def finger_contacts() -> int:
        return len(p.getContactPoints(cell.robot.body, box, physicsClientId=cell.client))

    assert finger_contacts() > 0
    # Letting go drops the (anchored) contact points pybullet kept from the grip ...
    cell.robot.drop_finger_contacts()
    assert finger_contacts() == 0
    # ... and the fingers, still squeezing, touch the box again at the next step: where they really touch.
    cell.step(1)
    assert finger_contacts() > 0 and gripper.grasp_check(box).held
    gripper.open()
    assert _finish(gripper).state is ExecutionState.DONE
    assert gripper.width_m() == pytest.approx(0.08, abs=1e-3)
    cell.step(60)
    assert finger_contacts() == 0
