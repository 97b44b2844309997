"""The Pinocchio Panda against pybullet's, the tool offset against the finger mesh, Jacobians against FK."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pybullet
import pytest
import trimesh

from kpam_bt.motion.kinematics import (
    ARM_JOINT_NAMES,
    FINGER_JOINT_NAMES,
    HAND_FRAME,
    TOOL_FRAME,
    TOOL_OFFSET_M,
    X_HT,
    FrameNotFound,
    panda_model,
)
from kpam_bt.transforms import from_pos_quat


@pytest.fixture(scope="module")
def bullet_panda():
    """A pybullet client with the same URDF, and its link and joint indices by name."""
    client = pybullet.connect(pybullet.DIRECT)
    body = pybullet.loadURDF(str(panda_model().urdf_path), useFixedBase=True, physicsClientId=client)
    infos = [pybullet.getJointInfo(body, i, physicsClientId=client) for i in range(pybullet.getNumJoints(body, physicsClientId=client))]
    joints = {info[1].decode(): info[0] for info in infos}
    links = {info[12].decode(): info[0] for info in infos}
    yield client, body, joints, links, infos
    pybullet.disconnect(physicsClientId=client)


def test_forward_kinematics_matches_pybullet_on_random_configurations(bullet_panda):
    client, body, joints, links, _ = bullet_panda
    panda = panda_model()
    rng = np.random.default_rng(7)
    for q in panda.arm_limits.sample(rng, 25):
        width_m = rng.uniform(0.0, 0.08)
        for name, angle in zip(ARM_JOINT_NAMES, q):
            pybullet.resetJointState(body, joints[name], angle, physicsClientId=client)
        for name in FINGER_JOINT_NAMES:
            pybullet.resetJointState(body, joints[name], width_m / 2, physicsClientId=client)
        for link, index in links.items():
            state = pybullet.getLinkState(body, index, computeForwardKinematics=1, physicsClientId=client)
            X_WL_bullet = from_pos_quat(state[4], state[5])  # the URDF link frame, not the inertial one
            X_WL = panda.fk(q, link, finger_width_m=width_m)
            assert np.linalg.norm(X_WL[:3, 3] - X_WL_bullet[:3, 3]) < 1e-6, link
            assert np.linalg.norm(pin.log3(X_WL[:3, :3].T @ X_WL_bullet[:3, :3])) < 1e-6, link


def test_arm_limits_are_the_urdf_limits(bullet_panda):
    _, _, joints, _, infos = bullet_panda
    limits = panda_model().arm_limits
    assert limits.names == ARM_JOINT_NAMES
    for name, low, high in zip(ARM_JOINT_NAMES, limits.lower, limits.upper):
        info = infos[joints[name]]
        assert (low, high) == pytest.approx((info[8], info[9]))
    assert limits.contains(limits.lower) and not limits.contains(limits.upper + 0.01)


def test_tool_frame_is_the_centre_of_the_finger_pads():
    panda = panda_model()
    finger = trimesh.load(panda.urdf_path.parent / "meshes" / "collision" / "finger.obj", force="mesh")
    # The left finger opens along +y; its pad is the flat inner face, the vertices within 1 mm of its innermost y.
    inner_y = finger.vertices[:, 1]
    pad_z = finger.vertices[inner_y < inner_y.min() + 1e-3, 2]
    X_HJ = panda.fk(np.zeros(7), HAND_FRAME, 0.0)
    X_WJ = panda.fk(np.zeros(7), "panda_leftfinger", 0.0)
    finger_joint = (np.linalg.inv(X_HJ) @ X_WJ)[:3, 3]  # the finger frame at zero opening, in the hand frame
    np.testing.assert_allclose(finger_joint[:2], 0.0, atol=1e-12)
    pad_centre_z = finger_joint[2] + 0.5 * (pad_z.min() + pad_z.max())
    assert pad_centre_z == pytest.approx(TOOL_OFFSET_M, abs=2e-4)
    q = panda.arm_limits.sample(np.random.default_rng(1), 1)[0]
    np.testing.assert_allclose(panda.fk(q, TOOL_FRAME), panda.fk(q, HAND_FRAME) @ X_HT, atol=1e-12)


def test_frame_jacobian_matches_finite_differences():
    panda = panda_model()
    q = panda.arm_limits.sample(np.random.default_rng(2), 1)[0]
    X = panda.fk(q, TOOL_FRAME)
    J = panda.frame_jacobian(q, TOOL_FRAME, world_aligned=True)
    J_local = panda.frame_jacobian(q, TOOL_FRAME)
    step = 1e-7
    for i in range(7):
        dq = np.zeros(7)
        dq[i] = step
        X_step = panda.fk(q + dq, TOOL_FRAME)
        np.testing.assert_allclose((X_step[:3, 3] - X[:3, 3]) / step, J[:3, i], atol=1e-5)
        np.testing.assert_allclose(pin.log3(X_step[:3, :3] @ X[:3, :3].T) / step, J[3:, i], atol=1e-5)
    np.testing.assert_allclose(J_local[3:], X[:3, :3].T @ J[3:], atol=1e-12)


def test_unknown_frame_lists_the_frames_there_are():
    with pytest.raises(FrameNotFound, match="panda_hand"):
        panda_model().fk(np.zeros(7), "gripper")


def test_model_is_loaded_once():
    assert panda_model() is panda_model()
