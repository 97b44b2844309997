"""The simulated arm's external-torque estimate, as Franka's controller computes it.

Franka's ``tau_ext_hat_filtered`` is the measured joint torque minus the torque the robot's
dynamic model predicts for the motion it makes (gravity, inertia, Coriolis), low-pass filtered.
Here the measured torque is what pybullet's joint motors applied during the last step
(``appliedJointMotorTorque``) and the model is Pinocchio's inverse dynamics (RNEA) of the same
URDF, with the acceleration differentiated from the joint velocities of consecutive steps. With
nothing touching the arm, motors and model agree up to the acceleration's discretisation; a
contact anywhere on the arm, the hand or what the hand holds shows as a difference.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import pybullet as p

from kpam_bt.motion.kinematics import PandaModel, panda_model
from kpam_bt.world.robot import ARM_JOINTS, FINGER_JOINTS


@dataclass(frozen=True)
class ExternalTorqueConfig:
    filter_time_constant_s: float = 0.02  # first-order low-pass of the estimate (Franka's filtered estimate)


class ExternalTorqueEstimator:
    """Tracks one pybullet Panda body; call `update()` after every physics step."""

    def __init__(self, client: int, body: int, dt_s: float, config: ExternalTorqueConfig = ExternalTorqueConfig(),
                 model: PandaModel | None = None):
        self.client, self.body, self.dt_s, self.config = client, body, dt_s, config
        self.model = panda_model() if model is None else model
        self._data = self.model.model.createData()
        self._joints = (*ARM_JOINTS, *FINGER_JOINTS)
        self._v_index = np.array([self.model.model.idx_vs[j] for j in (*self.model.arm_joint_ids, *self.model.finger_joint_ids)])
        self._q_index = np.array([self.model.model.idx_qs[j] for j in (*self.model.arm_joint_ids, *self.model.finger_joint_ids)])
        self._dq_previous: np.ndarray | None = None
        self._tau_ext = np.zeros(len(ARM_JOINTS))

    def reset(self) -> None:
        """Forget the velocity history (after a teleport of the arm)."""
        self._dq_previous = None
        self._tau_ext = np.zeros(len(ARM_JOINTS))

    def update(self) -> np.ndarray:
        """The filtered estimate after the step just taken (7,) [N m]."""
        states = p.getJointStates(self.body, self._joints, physicsClientId=self.client)
        q = np.array([s[0] for s in states])
        dq = np.array([s[1] for s in states])
        tau_measured = np.array([s[3] for s in states[: len(ARM_JOINTS)]])
        if self._dq_previous is None:
            self._dq_previous = dq
            return self._tau_ext
        ddq = (dq - self._dq_previous) / self.dt_s
        self._dq_previous = dq
        nq, nv = self.model.model.nq, self.model.model.nv
        q_full, dq_full, ddq_full = np.zeros(nq), np.zeros(nv), np.zeros(nv)
        q_full[self._q_index], dq_full[self._v_index], ddq_full[self._v_index] = q, dq, ddq
        tau_model = pin.rnea(self.model.model, self._data, q_full, dq_full, ddq_full)[self._v_index[: len(ARM_JOINTS)]]
        alpha = self.dt_s / (self.dt_s + self.config.filter_time_constant_s)
        self._tau_ext = self._tau_ext + alpha * ((tau_measured - tau_model) - self._tau_ext)
        return self._tau_ext

    def tau_ext(self) -> np.ndarray:
        return self._tau_ext.copy()
