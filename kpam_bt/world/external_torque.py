"""The simulated arm's external-torque estimate, as Franka's controller computes it.

Franka's ``tau_ext_hat_filtered`` is the measured joint torque minus the torque the robot's
dynamic model predicts for the motion it makes (gravity, inertia, Coriolis), low-pass filtered.
Here the measured torque is what pybullet's joint motors applied during a step
(``appliedJointMotorTorque``) and the model is Pinocchio's inverse dynamics (RNEA).

The model is the one pybullet simulates, read back from it (`identified_model`), as a real arm's
model comes from identification rather than from its URDF. They differ: without
``URDF_USE_INERTIA_FROM_FILE`` pybullet replaces each link's inertia tensor by one computed from
its collision shape (the Panda URDF's placeholder 0.1 kg m^2 on every link becomes 0.0004 to 0.036),
keeping the URDF's mass and centre of mass. The cell's Panda has no link damping (kpam_bt/world/robot.py
sets pybullet's default drag to 0), and the URDF gives no joint damping or friction, so nothing else
acts on the arm but its motors, gravity and contacts.

Each step is evaluated as pybullet integrates it (semi-implicit Euler): the dynamics at the state
before the step (q_k, dq_k) with the acceleration (dq_k+1 - dq_k) / dt, against the motor torque of
that step. With nothing touching the arm the residual is then under 1e-8 N m (the model is the
simulated one; `kpam_bt.eval.collision_bench` measures it); a contact anywhere on the arm, the
hand or what the hand holds shows as a difference. A force F pushing on the arm at a point with
Jacobian J reads ``-J^T F`` (the motors resist it; Franka's sign), a held load's weight reads as the
torque that carries it.

SIMULATOR ARTEFACT: pybullet holds a joint at its position limit with a constraint whose torque is
not in ``appliedJointMotorTorque`` (a real Panda's controller keeps the arm off its limits). That
torque acts on the joint's own row of the dynamics only, where it cannot be told from a contact, so
a joint at (within `AT_LIMIT_RAD` of) a limit after a step reports no external torque for that step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import pybullet as p

from kpam_bt.motion.kinematics import PandaModel, panda_model
from kpam_bt.world.robot import ARM_JOINTS, FINGER_JOINTS

AT_LIMIT_RAD = 1e-3  # a joint this close to a position limit, or past it, may be pushed by the limit


@dataclass(frozen=True)
class ExternalTorqueConfig:
    filter_time_constant_s: float = 0.01  # first-order low-pass of the estimate (Franka's filtered estimate)


@dataclass(frozen=True)
class _LinkDynamics:
    """One pybullet link as the identified model sees it: its Pinocchio joint and inertia there."""

    joint: int  # Pinocchio joint the link is rigidly attached to
    X_JC: pin.SE3  # the link's centre-of-mass frame (pybullet's inertial frame) in that joint's frame
    mass_kg: float
    inertia_diagonal: np.ndarray  # (3,) [kg m^2], in the inertial frame


def _simulated_links(client: int, body: int, model: pin.Model) -> list[_LinkDynamics]:
    links = []
    for link in range(p.getNumJoints(body, physicsClientId=client)):
        name = p.getJointInfo(body, link, physicsClientId=client)[12].decode()
        mass, _, inertia, position, quat = p.getDynamicsInfo(body, link, physicsClientId=client)[:5]
        if mass <= 0.0:
            continue
        frame = model.frames[model.getFrameId(name, pin.FrameType.BODY)]
        X_LC = pin.XYZQUATToSE3(np.array([*position, *quat]))
        links.append(_LinkDynamics(frame.parentJoint, frame.placement * X_LC, float(mass), np.array(inertia, dtype=float)))
    return links


def identified_model(client: int, body: int, model: PandaModel | None = None) -> pin.Model:
    """A copy of the Panda's Pinocchio model with the masses, centres of mass and inertia tensors
    (and the gravity) that pybullet simulates for `body`; links welded to one joint are summed."""
    base = (panda_model() if model is None else model).model
    identified = pin.Model(base)
    for joint in range(1, identified.njoints):
        identified.inertias[joint] = pin.Inertia.Zero()
    for link in _simulated_links(client, body, base):
        inertia_C = pin.Inertia(link.mass_kg, np.zeros(3), np.diag(link.inertia_diagonal))
        identified.inertias[link.joint] = identified.inertias[link.joint] + link.X_JC.act(inertia_C)
    gravity = p.getPhysicsEngineParameters(physicsClientId=client)
    identified.gravity = pin.Motion(
        np.array([gravity["gravityAccelerationX"], gravity["gravityAccelerationY"], gravity["gravityAccelerationZ"], 0.0, 0.0, 0.0])
    )
    return identified


class ExternalTorqueEstimator:
    """Tracks one pybullet Panda body; call `before_step()` and `after_step()` around every physics step."""

    def __init__(
        self, client: int, body: int, dt_s: float, config: ExternalTorqueConfig = ExternalTorqueConfig(), model: PandaModel | None = None
    ):
        self.client, self.body, self.dt_s, self.config = client, body, dt_s, config
        panda = panda_model() if model is None else model
        self.model = identified_model(client, body, panda)
        self._data = self.model.createData()
        self._joints = (*ARM_JOINTS, *FINGER_JOINTS)
        info = [p.getJointInfo(body, j, physicsClientId=client) for j in ARM_JOINTS]
        self._lower, self._upper = np.array([row[8] for row in info]), np.array([row[9] for row in info])
        joint_ids = (*panda.arm_joint_ids, *panda.finger_joint_ids)
        self._q_index = np.array([self.model.idx_qs[j] for j in joint_ids])
        self._v_index = np.array([self.model.idx_vs[j] for j in joint_ids])
        self._before: tuple[np.ndarray, np.ndarray] | None = None
        self._tau_ext = np.zeros(len(ARM_JOINTS))

    def before_step(self) -> None:
        """Note the joint state the coming step starts from."""
        states = p.getJointStates(self.body, self._joints, physicsClientId=self.client)
        self._before = (np.array([s[0] for s in states]), np.array([s[1] for s in states]))

    def after_step(self) -> np.ndarray:
        """The filtered estimate after the step just taken (7,) [N m]."""
        if self._before is None:
            return self._tau_ext
        q, dq = self._before
        self._before = None
        states = p.getJointStates(self.body, self._joints, physicsClientId=self.client)
        n = len(ARM_JOINTS)
        q_arm_after = np.array([s[0] for s in states[:n]])
        dq_after = np.array([s[1] for s in states])
        tau_motor = np.array([s[3] for s in states[:n]])
        tau_raw = tau_motor - self._model_torques(q, dq, (dq_after - dq) / self.dt_s)
        tau_raw[(q_arm_after <= self._lower + AT_LIMIT_RAD) | (q_arm_after >= self._upper - AT_LIMIT_RAD)] = 0.0
        alpha = self.dt_s / (self.dt_s + self.config.filter_time_constant_s)
        self._tau_ext = self._tau_ext + alpha * (tau_raw - self._tau_ext)
        return self._tau_ext

    def _model_torques(self, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray) -> np.ndarray:
        """The arm torques (7,) [N m] the simulated dynamics need for (q, dq, ddq) of arm and fingers (9,)."""
        q_full, dq_full, ddq_full = np.zeros(self.model.nq), np.zeros(self.model.nv), np.zeros(self.model.nv)
        q_full[self._q_index], dq_full[self._v_index], ddq_full[self._v_index] = q, dq, ddq
        tau = pin.rnea(self.model, self._data, q_full, dq_full, ddq_full)
        return tau[self._v_index[: len(ARM_JOINTS)]]

    def tau_ext(self) -> np.ndarray:
        """The filtered estimate (7,) [N m]."""
        return self._tau_ext.copy()

