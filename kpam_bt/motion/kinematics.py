"""The Franka Panda as a Pinocchio model of the URDF pybullet loads: forward kinematics, Jacobians, limits.

The model is pybullet_data's ``franka_panda/panda.urdf``: 9 degrees of freedom, the 7 arm joints
``panda_joint1..7`` and the two prismatic fingers, each opened by half the finger width. Every
function here takes the 7 arm angles; the fingers are set from ``finger_width_m`` (the distance
between the finger pads, 0 to 0.08 m).

Frames. Poses are expressed in the robot base frame ``panda_link0``, which the cell puts at the
world origin (see kpam_bt/world/layout.py), so they are named X_W*. The hand frame H is the URDF
link ``panda_hand`` (z along the fingers, y the direction the left finger opens). The tool frame
T (``panda_tool``, added to the model here) is the grasp point midway between the finger pads:

    X_HT = translation (0, 0, TOOL_OFFSET_M),  TOOL_OFFSET_M = 0.1034 m.

Measured from the URDF: the finger joints sit 0.0584 m along the hand's z, and the flat inner pad
of ``meshes/collision/finger.obj`` (the vertices within 1 mm of the face towards the other finger)
spans z = 0.0362..0.0537 m in the finger frame, so the pad centre is 0.0584 + 0.04495 = 0.1034 m from the
hand origin -- Franka's documented flange-to-TCP distance. tests/test_kinematics.py re-measures it.

Loading costs a few milliseconds; `panda_model()` loads once per process.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from kpam_bt.errors import KpamBtError
from kpam_bt.transforms import make_X

ARM_JOINT_NAMES = tuple(f"panda_joint{i}" for i in range(1, 8))
FINGER_JOINT_NAMES = ("panda_finger_joint1", "panda_finger_joint2")
HAND_FRAME = "panda_hand"
TOOL_FRAME = "panda_tool"
TOOL_OFFSET_M = 0.1034  # hand origin to the pad centre, along the hand's z
X_HT = make_X(p=[0.0, 0.0, TOOL_OFFSET_M])
FINGER_WIDTH_MAX_M = 0.08
# The usual "ready" pose: elbow up, hand pointing down, fingers along the world y axis.
Q_HOME = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])


class FrameNotFound(KpamBtError):
    """A frame name the Panda model does not have; the message lists the ones it has."""


def panda_urdf_path() -> Path:
    """pybullet_data's Panda URDF (the file the cell loads)."""
    import pybullet_data

    return Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"


@dataclass(frozen=True)
class JointLimits:
    """Position limits of the 7 arm joints [rad], from the URDF."""

    names: tuple[str, ...]
    lower: np.ndarray  # (7,)
    upper: np.ndarray  # (7,)

    def contains(self, q: np.ndarray, tolerance_rad: float = 0.0) -> bool:
        q = np.asarray(q, dtype=float)
        return bool(np.all(q >= self.lower - tolerance_rad) and np.all(q <= self.upper + tolerance_rad))

    def sample(self, rng: np.random.Generator, count: int) -> np.ndarray:
        """`count` configurations drawn uniformly within the limits, shape (count, 7)."""
        return self.lower + (self.upper - self.lower) * rng.random((count, len(self.names)))


class PandaModel:
    """The 9-DoF Pinocchio model with the tool frame added; functions take the 7 arm angles.

    Not thread-safe: one `pin.Data` is reused by every call.
    """

    def __init__(self, urdf_path: Path):
        self.urdf_path = urdf_path
        self.model: pin.Model = pin.buildModelFromUrdf(str(urdf_path))
        hand = self.model.frames[self.frame_id(HAND_FRAME)]
        self.model.addFrame(
            pin.Frame(TOOL_FRAME, hand.parentJoint, hand.placement * pin.SE3(X_HT), pin.FrameType.OP_FRAME)
        )
        self.data: pin.Data = self.model.createData()
        self.arm_joint_ids = tuple(self.model.getJointId(name) for name in ARM_JOINT_NAMES)
        self.finger_joint_ids = tuple(self.model.getJointId(name) for name in FINGER_JOINT_NAMES)
        arm_q = [self.model.idx_qs[j] for j in self.arm_joint_ids]
        self.arm_limits = JointLimits(
            ARM_JOINT_NAMES, self.model.lowerPositionLimit[arm_q].copy(), self.model.upperPositionLimit[arm_q].copy()
        )
        self._arm_q = np.array(arm_q)
        self._finger_q = np.array([self.model.idx_qs[j] for j in self.finger_joint_ids])

    def frame_id(self, frame: str) -> int:
        """Pinocchio's index of a frame; an unknown name raises FrameNotFound listing the frames."""
        if not self.model.existFrame(frame):
            names = sorted({f.name for f in self.model.frames})
            raise FrameNotFound(f"the Panda model has no frame {frame!r} (frames: {', '.join(names)})")
        return self.model.getFrameId(frame)

    def full_configuration(self, q_arm: np.ndarray, finger_width_m: float = 0.0) -> np.ndarray:
        """The 9-vector Pinocchio takes: the arm angles and each finger at half the width."""
        q = np.zeros(self.model.nq)
        q[self._arm_q] = q_arm
        q[self._finger_q] = 0.5 * finger_width_m
        return q

    def fk(self, q_arm: np.ndarray, frame: str = HAND_FRAME, finger_width_m: float = 0.0) -> np.ndarray:
        """X_WF: the pose (4x4) of `frame` for arm angles `q_arm` [rad] and the given finger width."""
        frame_id = self.frame_id(frame)
        pin.forwardKinematics(self.model, self.data, self.full_configuration(q_arm, finger_width_m))
        return pin.updateFramePlacement(self.model, self.data, frame_id).homogeneous

    def frame_jacobian(
        self, q_arm: np.ndarray, frame: str = HAND_FRAME, *, world_aligned: bool = False, finger_width_m: float = 0.0
    ) -> np.ndarray:
        """The 6x7 Jacobian of `frame`'s spatial velocity [linear; angular] w.r.t. the arm angles.

        Expressed in the frame itself (`world_aligned=False`: body twist, Pinocchio's LOCAL) or at the
        frame origin with world-aligned axes (`world_aligned=True`: d p_WF/dq and the world angular
        velocity, Pinocchio's LOCAL_WORLD_ALIGNED).
        """
        reference = pin.LOCAL_WORLD_ALIGNED if world_aligned else pin.LOCAL
        q = self.full_configuration(q_arm, finger_width_m)
        J = pin.computeFrameJacobian(self.model, self.data, q, self.frame_id(frame), reference)
        return J[:, [self.model.idx_vs[j] for j in self.arm_joint_ids]]


@functools.cache
def panda_model() -> PandaModel:
    """The process-wide Panda model (loaded on first use)."""
    return PandaModel(panda_urdf_path())
