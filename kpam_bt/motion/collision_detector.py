"""Collision detection from the external-torque estimate, as Franka's reflex does it.

The arm reports an estimate of the external joint torques (`RobotInterface.external_torques`:
measured minus the dynamic model's). A motion collides when any joint's estimate crosses its
threshold (`CollisionConfig.thresholds_Nm`), without knowing what was touched. Each threshold is a
contact force times a lever: a push on the hand reaches joints 1, 3 and 4 over a median lever of
0.24 m, joints 5 and 6 over 0.07-0.15 m and joint 7 only through an offset, so 5, 5, 4, 4, 2.5,
2.5 and 1.5 N m answer to a push of about 20 N on the hand (median 11 N, 90 % of poses and
directions under 16 N; on the wrist 13 and 22 N; at the elbow, close to the joint axes, 23 and
48 N). The simulated estimate is exact without contact (`kpam_bt.world.external_torque`), so what
sets the floor is a held load: its torques left after compensation reached 1.2 N m (0.30 of the
thresholds) over 99 normal motions holding a mug (`kpam_bt.eval.collision_bench` measures both).

Two things a plan knows change the test:

- **Expected contact.** During the part of a motion where the plan expects contact (closing in on
  an object to grasp, placing it, an object leaving the table on lift, the hand brushing a
  released object on retreat), the external torque does not fail the motion; the execution's
  tracking-error limit still does. Measured: a place line ending 2 cm past touching the table
  presses with up to 38 N m on joint 2 and 13 N m on joint 6, so a threshold that lets places pass
  would be near or past the joints' torque ratings (87 and 12 N m) and guard nothing. The peak in
  the window is still reported (`peak_contact_ratio`, against the normal thresholds).
- **A held load.** Holding an object of unknown mass adds its weight (and its inertia) to the
  estimate. Like Franka's load identification, `PointMassLoad.identify` fits a point mass fixed to
  the flange to the static estimate at the start of the motion, and its predicted torque (gravity
  and inertia, by Pinocchio) is subtracted along the path. `load_compensation="start_bias"`
  instead subtracts the estimate at the start, unchanged: over the same motions it left up to
  3.4 N m (joint 2, the load's gravity torque changing with the arm's reach; 0.81 of the
  thresholds) where the point mass left 1.2 N m. The arm must be at rest, the load hanging free,
  when a motion starts.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import pinocchio as pin

from kpam_bt.motion.kinematics import PandaModel

LoadCompensation = Literal["point_mass", "start_bias"]
FLANGE_JOINT = 7  # Pinocchio joint panda_joint7: the hand, and what it holds, are welded to its link


@dataclass(frozen=True)
class CollisionConfig:
    thresholds_Nm: tuple[float, ...] = (5.0, 5.0, 4.0, 4.0, 2.5, 2.5, 1.5)  # per arm joint [N m], outside expected contact
    load_compensation: LoadCompensation = "point_mass"  # how a held load is taken out of the estimate


@dataclass(frozen=True)
class TorqueCollision:
    """The first joint whose (load-compensated) external torque crossed its threshold."""

    joint: int  # 1..7 (panda_joint1..7)
    torque_Nm: float  # signed estimate then
    threshold_Nm: float
    time_s: float  # since the motion started

    def describe(self) -> str:
        return f"external torque {abs(self.torque_Nm):.1f} N m on joint {self.joint} (threshold {self.threshold_Nm:.3g})"


@dataclass(frozen=True)
class PointMassLoad:
    """A point mass fixed to the flange (the frame of panda_joint7): what the hand holds, identified."""

    mass_kg: float
    h_kg_m: np.ndarray  # (3,) mass times the position of the mass in the flange frame

    @classmethod
    def identify(cls, model: PandaModel, q_arm: np.ndarray, tau_ext_static: np.ndarray) -> PointMassLoad:
        """The point mass whose weight best explains the static external torques (7,) at q_arm.

        Gravity cannot tell the component of the mass's position along the vertical at q_arm; the
        least-squares solution of least norm puts it on the horizontal through the flange axis.
        """
        Y = _load_regressor(model, model.model.createData(), q_arm, np.zeros(7), np.zeros(7))
        theta, *_ = np.linalg.lstsq(Y[:, :4], np.asarray(tau_ext_static, float), rcond=None)
        return cls(float(theta[0]), theta[1:4].copy())

    def parameters(self) -> np.ndarray:
        """Pinocchio's 10 dynamic parameters of the point mass about the flange frame's origin."""
        if self.mass_kg <= 0.0:
            return np.zeros(10)
        return pin.Inertia(self.mass_kg, self.h_kg_m / self.mass_kg, np.zeros((3, 3))).toDynamicParameters()


def _load_regressor(model: PandaModel, data: pin.Data, q_arm: np.ndarray, dq_arm: np.ndarray, ddq_arm: np.ndarray) -> np.ndarray:
    """The arm torques' (7,) linear map from the flange link's 10 dynamic parameters, at (q, dq, ddq)
    (the fingers do not move that link's frame, so they are left closed)."""
    arm_v = [model.model.idx_vs[j] for j in model.arm_joint_ids]
    q = model.full_configuration(q_arm)
    dq, ddq = np.zeros(model.model.nv), np.zeros(model.model.nv)
    dq[arm_v], ddq[arm_v] = dq_arm, ddq_arm
    Y = pin.computeJointTorqueRegressor(model.model, data, q, dq, ddq)
    return Y[np.ix_(arm_v, range(10 * (FLANGE_JOINT - 1), 10 * FLANGE_JOINT))]


class CollisionDetector:
    """Watches one motion's external-torque estimates; `update` after every control step.

    `holding`: the hand holds a load of unknown mass; it is identified (or its bias taken) from
    `tau_ext_start`, the estimate with the arm at rest at `q_start` before the motion.
    """

    def __init__(
        self,
        model: PandaModel,
        config: CollisionConfig,
        dt_s: float,
        *,
        holding: bool,
        q_start: np.ndarray,
        tau_ext_start: np.ndarray,
    ):
        self.model, self.config, self.dt_s = model, config, dt_s
        self._data = model.model.createData()
        self._thresholds = np.asarray(config.thresholds_Nm, float)
        self._bias = np.zeros(7)
        self.load: PointMassLoad | None = None
        if holding and config.load_compensation == "point_mass":
            self.load = PointMassLoad.identify(model, q_start, tau_ext_start)
            self._load_parameters = self.load.parameters()
        elif holding:
            self._bias = np.asarray(tau_ext_start, float).copy()
        self._dq_previous = np.zeros(7)
        self.peak_ratio = 0.0  # max over the motion of |tau| / threshold, outside expected contact
        self.peak_contact_ratio = 0.0  # the same inside the expected-contact window (which does not fail)
        self.peak_Nm = np.zeros(7)  # per joint, max |tau| outside expected contact
        self.peak_contact_Nm = np.zeros(7)  # per joint, max |tau| inside the expected-contact window

    def compensated(self, q: np.ndarray, dq: np.ndarray, tau_ext: np.ndarray) -> np.ndarray:
        """The external torques (7,) [N m] less the held load's (call once per step: it differentiates dq)."""
        ddq = (dq - self._dq_previous) / self.dt_s
        self._dq_previous = np.asarray(dq, float).copy()
        tau = np.asarray(tau_ext, float) - self._bias
        if self.load is not None:
            tau = tau - _load_regressor(self.model, self._data, q, dq, ddq) @ self._load_parameters
        return tau

    def update(
        self, t_s: float, q: np.ndarray, dq: np.ndarray, tau_ext: np.ndarray, contact_expected: bool
    ) -> TorqueCollision | None:
        """The collision this step's estimate shows, or None."""
        tau = self.compensated(q, dq, tau_ext)
        ratios = np.abs(tau) / self._thresholds
        if contact_expected:
            self.peak_contact_ratio = max(self.peak_contact_ratio, float(ratios.max()))
            self.peak_contact_Nm = np.maximum(self.peak_contact_Nm, np.abs(tau))
            return None
        self.peak_ratio = max(self.peak_ratio, float(ratios.max()))
        self.peak_Nm = np.maximum(self.peak_Nm, np.abs(tau))
        joint = int(np.argmax(ratios))
        if ratios[joint] <= 1.0:
            return None
        return TorqueCollision(joint + 1, float(tau[joint]), float(self._thresholds[joint]), t_s)
