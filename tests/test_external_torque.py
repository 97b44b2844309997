"""The simulated arm's external-torque estimate: ~0 at rest and in free motion with the identified
model, the torque of a known force pushing on the hand, and no phantom torque at a joint limit."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pybullet as p
import pytest

from kpam_bt.motion.kinematics import HAND_FRAME, panda_model
from kpam_bt.motion.trajectory import panda_speed_limits, trajectory_through_waypoints
from kpam_bt.world.cell import Cell
from kpam_bt.world.external_torque import identified_model
from kpam_bt.world.robot import HAND_LINK, HOME_Q
from kpam_bt.world.sim_robot import SimRobot

Q_HOME = np.array(HOME_Q)
Q_AWAY = Q_HOME + np.array([0.7, 0.35, -0.3, 0.45, 0.4, -0.35, 0.8])


@pytest.fixture
def cell():
    with Cell.build() as built:
        yield built


def _track(robot: SimRobot, trajectory, extra_s: float = 0.2) -> np.ndarray:
    """Run the trajectory with the joint controller; |tau_ext| per step (N, 7)."""
    readings = []
    for i in range(int((trajectory.duration_s + extra_s) / robot.control_period_s)):
        robot.command_joints(*trajectory.sample((i + 1) * robot.control_period_s))
        robot.step()
        readings.append(np.abs(robot.external_torques()))
    return np.array(readings)


def test_the_identified_model_is_the_one_pybullet_simulates(cell):
    model = identified_model(cell.client, cell.robot.body)
    urdf = panda_model().model
    # Same masses and centres of mass as the URDF, but the inertia tensors pybullet computed from the
    # collision shapes (the URDF's 0.1 kg m^2 placeholders are not what is simulated).
    for joint in range(1, 7):
        assert model.inertias[joint].mass == pytest.approx(urdf.inertias[joint].mass)
        np.testing.assert_allclose(model.inertias[joint].lever, urdf.inertias[joint].lever, atol=1e-9)
        assert np.max(np.diag(model.inertias[joint].inertia)) < 0.05
    hand = p.getDynamicsInfo(cell.robot.body, HAND_LINK, physicsClientId=cell.client)[0]
    link7 = p.getDynamicsInfo(cell.robot.body, 6, physicsClientId=cell.client)[0]
    assert model.inertias[7].mass == pytest.approx(hand + link7)  # the hand is welded to link 7


def test_at_rest_and_in_free_motion_the_estimate_is_zero(cell):
    robot = SimRobot(cell)
    for _ in range(60):
        robot.step()
    assert np.max(np.abs(robot.external_torques())) < 1e-6  # N m
    trajectory = trajectory_through_waypoints([Q_HOME, Q_AWAY, Q_HOME], panda_speed_limits(), 0.6)
    residual = _track(robot, trajectory)
    print(f"free motion: max |tau_ext| per joint {np.round(residual.max(axis=0), 9)} N m")
    assert residual.max() < 1e-6  # N m: the model is the simulated dynamics (pybullet's link damping, ~0.1 N m, is off)


def test_the_urdf_inertias_leave_errors_the_identified_model_does_not(cell):
    """What the identification is for: the URDF's inertias are off by N m."""
    trajectory = trajectory_through_waypoints([Q_HOME, Q_AWAY, Q_HOME], panda_speed_limits(), 0.6)
    robot = SimRobot(cell)
    urdf, panda = panda_model().model, panda_model()
    data = urdf.createData()
    joints = list(range(7)) + [9, 10]
    v_index = [urdf.idx_vs[j] for j in (*panda.arm_joint_ids, *panda.finger_joint_ids)]
    identified_worst, urdf_worst = 0.0, 0.0
    for i in range(int(trajectory.duration_s / cell.time_step_s)):
        before = p.getJointStates(cell.robot.body, joints, physicsClientId=cell.client)
        robot.command_joints(*trajectory.sample((i + 1) * cell.time_step_s))
        robot.step()
        after = p.getJointStates(cell.robot.body, joints, physicsClientId=cell.client)
        q, dq, ddq = np.zeros(urdf.nq), np.zeros(urdf.nv), np.zeros(urdf.nv)
        q[v_index] = [s[0] for s in before]
        dq[v_index] = [s[1] for s in before]
        ddq[v_index] = [(a[1] - b[1]) / cell.time_step_s for a, b in zip(after, before)]
        tau_urdf = pin.rnea(urdf, data, q, dq, ddq)[v_index[:7]]
        urdf_worst = max(urdf_worst, float(np.max(np.abs([s[3] for s in after[:7]] - tau_urdf))))
        identified_worst = max(identified_worst, float(np.max(np.abs(robot.external_torques()))))
    print(f"max |residual|: URDF inertias {urdf_worst:.2f} N m, identified {identified_worst:.2e} N m")
    assert urdf_worst > 1.0  # N m
    assert identified_worst < 1e-6  # N m


def test_a_force_on_the_hand_shows_as_its_joint_torques(cell):
    robot = SimRobot(cell)
    force_W = np.array([0.0, 8.0, -15.0])  # N, at the hand's origin
    for _ in range(120):
        hand_W = p.getLinkState(cell.robot.body, HAND_LINK, computeForwardKinematics=True, physicsClientId=cell.client)[4]
        p.applyExternalForce(cell.robot.body, HAND_LINK, force_W.tolist(), hand_W, p.WORLD_FRAME, physicsClientId=cell.client)
        robot.step()
    panda = panda_model()
    J = panda.frame_jacobian(robot.joint_positions(), HAND_FRAME, world_aligned=True, finger_width_m=robot.gripper_width())
    expected = J[:3].T @ force_W  # the torques the joints feel from the push
    measured = robot.external_torques()
    print(f"tau_ext {np.round(measured, 3)}, J^T F {np.round(expected, 3)}")
    # tau_ext is measured minus model: a push the motors resist appears with the opposite sign.
    np.testing.assert_allclose(measured, -expected, atol=0.02 * np.max(np.abs(expected)))


def test_a_joint_held_at_its_limit_reports_no_phantom_torque(cell):
    robot = SimRobot(cell)
    q = Q_HOME.copy()
    q[1] = cell.robot.q_lower[1] + 0.05
    cell.robot.set_q(q)
    beyond = q.copy()
    beyond[1] = cell.robot.q_lower[1] - 0.05  # the controller pulls the joint onto its limit
    for _ in range(240):
        robot.command_joints(beyond)
        robot.step()
    assert robot.joint_positions()[1] == pytest.approx(cell.robot.q_lower[1], abs=2e-3)
    assert abs(robot.external_torques()[1]) < 1e-6  # the limit's torque is not an external one
