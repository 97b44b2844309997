"""The Franka Panda in pybullet: loading, joint indices, home configuration, arm and gripper drives.

The robot is pybullet_data's ``franka_panda/panda.urdf`` loaded unchanged (fixed base at the world
origin), so a Pinocchio model built from the same file has the same kinematics. pybullet indexes
its joints 0..11: the 7 arm joints are 0..6, the fingers (``panda_finger_joint1/2``, prismatic,
0..0.04 m each, opening along the hand's y axis) are 9 and 10; link 8 is ``panda_hand``, whose +z
axis is the approach axis.

The tool frame T (the grasp point between the finger pads) is ``panda_hand`` moved by
``kpam_bt.motion.kinematics.X_HT`` (0.1034 m along z, measured from the finger meshes), the same
frame the Pinocchio model and IK use. The URDF's own ``panda_grasptarget`` link (0.105 m) is not
used anywhere, so one tool frame serves planning, execution and checks.

Self collision is on (adjacent links excluded); the pair ``panda_link7``/``panda_hand`` overlaps by
construction (they are welded through the massless ``panda_link8``) and is excluded too, and so is
the finger/finger pair: pads closed on each other are the hand's business, not a collision.

The URDF's mimic joint (the right finger follows the left) is made real with a gear constraint
between the fingers, added on load, so they stay symmetric about the hand and a gripped object
cannot drift along the closing axis.

The finger pads keep the URDF's friction anchors (``<friction_anchor/>``: a grip does not creep),
and the hand drops the contact points they hold when it lets go (`drop_finger_contacts`: see there why).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet as p
import pybullet_data

from kpam_bt.transforms import from_pos_quat, make_X
from kpam_bt.world.fixtures import Part

PANDA_URDF = "franka_panda/panda.urdf"
ARM_JOINTS: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6)
FINGER_JOINTS: tuple[int, int] = (9, 10)
HAND_LINK = 8
FINGER_MAX_OPENING_M = 0.04  # per finger; the gripper opens to twice this
FINGER_COUPLING_MAX_FORCE_N = 100.0  # the gear constraint that keeps both fingers at the same opening

# Home: the wrist camera (kpam_bt/world/camera.py WristMount) 0.45 m above the centre of the object
# start area (layout.object_start), looking straight down, image top away from the robot. Found
# once by IK on that camera pose (0.9 mm residual); tests/test_cell.py checks the view.
HOME_Q = (0.0292, -0.4261, 0.0812, -2.4409, 0.0184, 2.191, 0.882)


@dataclass(frozen=True)
class DriveGains:
    """Position-control limits for pybullet's joint motors."""

    arm_max_force_N: tuple[float, ...] = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)  # joint torques [N m] (pybullet: "forces"), the Panda's ratings
    finger_max_force_N: float = 40.0  # [N] per finger; the Panda hand grips with up to 70 N continuous
    finger_lateral_friction: float = 1.2
    finger_spinning_friction: float = 0.01  # [m]


class Robot:
    """A loaded Panda in one pybullet client: state queries, resets and motor commands."""

    def __init__(self, client: int, body: int, gains: DriveGains):
        self.client = client
        self.body = body
        self.gains = gains
        info = [p.getJointInfo(body, j, physicsClientId=client) for j in range(p.getNumJoints(body, physicsClientId=client))]
        self.link_names: tuple[str, ...] = tuple(row[12].decode() for row in info)
        self.q_lower = np.array([info[j][8] for j in ARM_JOINTS])
        self.q_upper = np.array([info[j][9] for j in ARM_JOINTS])

    @classmethod
    def load(cls, client: int, gains: DriveGains = DriveGains()) -> Robot:
        """Load the Panda with its base at the world origin and set it to HOME_Q, gripper open."""
        body = p.loadURDF(
            str(Path(pybullet_data.getDataPath()) / PANDA_URDF),
            basePosition=[0.0, 0.0, 0.0],
            useFixedBase=True,
            flags=p.URDF_USE_SELF_COLLISION | p.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT,
            physicsClientId=client,
        )
        # No link damping: pybullet's default (a drag -m v (0.04 + 0.04 |v|) on every link, Bullet's
        # btMultiBody) is no force a real arm feels, and the external-torque estimate would have to model it.
        p.changeDynamics(body, -1, linearDamping=0.0, angularDamping=0.0, physicsClientId=client)
        p.setCollisionFilterPair(body, body, 6, HAND_LINK, 0, physicsClientId=client)
        p.setCollisionFilterPair(body, body, FINGER_JOINTS[0], FINGER_JOINTS[1], 0, physicsClientId=client)
        gear = p.createConstraint(
            body, FINGER_JOINTS[0], body, FINGER_JOINTS[1], p.JOINT_GEAR, [1, 0, 0], [0, 0, 0], [0, 0, 0], physicsClientId=client
        )
        p.changeConstraint(gear, gearRatio=-1, erp=0.1, maxForce=FINGER_COUPLING_MAX_FORCE_N, physicsClientId=client)
        for finger in FINGER_JOINTS:
            p.changeDynamics(
                body,
                finger,
                lateralFriction=gains.finger_lateral_friction,
                spinningFriction=gains.finger_spinning_friction,
                physicsClientId=client,
            )
        robot = cls(client, body, gains)
        robot.set_q(np.array(HOME_Q))
        robot.set_gripper_width(2 * FINGER_MAX_OPENING_M)
        return robot

    def q(self) -> np.ndarray:
        """The 7 arm joint angles [rad]."""
        return np.array([s[0] for s in p.getJointStates(self.body, ARM_JOINTS, physicsClientId=self.client)])

    def set_q(self, q: np.ndarray) -> None:
        """Teleport the arm to q (7,) [rad] at rest, and hold it there with the motors."""
        for joint, angle in zip(ARM_JOINTS, q):
            p.resetJointState(self.body, joint, float(angle), 0.0, physicsClientId=self.client)
        self.command_q(q)

    def command_q(self, q: np.ndarray) -> None:
        """Drive the arm towards q (7,) [rad] under position control, within the torque ratings."""
        p.setJointMotorControlArray(
            self.body,
            ARM_JOINTS,
            p.POSITION_CONTROL,
            targetPositions=[float(a) for a in q],
            forces=list(self.gains.arm_max_force_N),
            physicsClientId=self.client,
        )

    def gripper_width(self) -> float:
        """The distance between the finger pads [m] (sum of both finger joints)."""
        return float(sum(s[0] for s in p.getJointStates(self.body, FINGER_JOINTS, physicsClientId=self.client)))

    def set_gripper_width(self, width_m: float) -> None:
        """Teleport the fingers to an opening of width_m (0 to 0.08 m), and hold it."""
        half = float(np.clip(width_m / 2, 0.0, FINGER_MAX_OPENING_M))
        for joint in FINGER_JOINTS:
            p.resetJointState(self.body, joint, half, 0.0, physicsClientId=self.client)
        self.command_gripper(2 * half)

    def command_gripper(self, width_m: float, force_N: float | None = None) -> None:
        """Drive both fingers towards an opening of width_m, each pushing with at most force_N."""
        half = float(np.clip(width_m / 2, 0.0, FINGER_MAX_OPENING_M))
        force = self.gains.finger_max_force_N if force_N is None else force_N
        p.setJointMotorControlArray(
            self.body,
            FINGER_JOINTS,
            p.POSITION_CONTROL,
            targetPositions=[half, half],
            forces=[force, force],
            physicsClientId=self.client,
        )

    def drop_finger_contacts(self) -> None:
        """Forget every contact point the fingers have now (the hand is about to let go).

        The pads' friction anchors (the URDF's ``<friction_anchor/>``) keep a contact point where it
        formed, so a gripped object does not creep in the hand (without them a heel-pinched shoe
        slides up to 10 cm in the hand between grasp and place, measured over test shoes 0-29). But
        pybullet keeps such a point, with the normal it had when it formed, for as long as the finger
        does not slide past the contact-breaking threshold, and a finger opening straight along that
        stale normal is pushed back by it: the fingers stay glued to the released object at the full
        opening force and the retreat drags it (measured: mugs pulled off their peg, shoes lifted off
        or turned 20 cm on the rack). So the fingers' collision pairs are switched off for one
        collision pass, which drops their contact points, then back on: new (anchored) points form
        at the next step where the geometry really touches.
        """
        client = self.client
        pairs = [
            (other, link, finger)
            for other in (p.getBodyUniqueId(i, physicsClientId=client) for i in range(p.getNumBodies(physicsClientId=client)))
            if other != self.body
            for link in range(-1, p.getNumJoints(other, physicsClientId=client))
            for finger in FINGER_JOINTS
        ]
        for other, link, finger in pairs:
            p.setCollisionFilterPair(self.body, other, finger, link, 0, physicsClientId=client)
        p.performCollisionDetection(physicsClientId=client)
        for other, link, finger in pairs:
            p.setCollisionFilterPair(self.body, other, finger, link, 1, physicsClientId=client)

    def X_WL(self, link: int) -> np.ndarray:
        """The pose of a link's URDF frame in the world (4x4)."""
        state = p.getLinkState(self.body, link, computeForwardKinematics=True, physicsClientId=self.client)
        return from_pos_quat(state[4], state[5])

    def X_WHand(self) -> np.ndarray:
        """The pose of ``panda_hand`` in the world (4x4); +z is the approach axis, fingers open along y."""
        return self.X_WL(HAND_LINK)

    def X_WT(self) -> np.ndarray:
        """The pose of the tool frame T (between the finger pads, kinematics.X_HT) in the world (4x4)."""
        from kpam_bt.motion.kinematics import X_HT

        return self.X_WHand() @ X_HT

    def collision_boxes(self) -> list[Part]:
        """Boxes the robot occupies now: per collision piece of every link, the box bounding its vertices in the
        link's inertial frame, posed where the link is (its own geometry and joint state, which a real robot knows
        from its model; segmentation drops the points inside)."""
        client, body = self.client, self.body
        parts = []
        for link in range(-1, p.getNumJoints(body, physicsClientId=client)):
            if link < 0:
                X_WI = from_pos_quat(*p.getBasePositionAndOrientation(body, physicsClientId=client))
            else:
                X_WI = from_pos_quat(*p.getLinkState(body, link, computeForwardKinematics=True, physicsClientId=client)[:2])
            for index in range(len(p.getCollisionShapeData(body, link, physicsClientId=client))):
                _, vertices_I = p.getMeshData(body, link, collisionShapeIndex=index, physicsClientId=client)
                if not vertices_I:
                    continue
                lower, upper = np.min(vertices_I, axis=0), np.max(vertices_I, axis=0)
                parts.append(Part(X_WI @ make_X(p=0.5 * (lower + upper)), half_extents_m=tuple(0.5 * (upper - lower))))
        return parts
