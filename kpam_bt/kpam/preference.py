"""Secondary preferences: small extra costs that pick among solutions the spec leaves free.

A preference maps the current T_action and the twist centre c_W to a residual vector r and its
Jacobian J (m x 6) with respect to the left twist xi = (v, w) about c_W, T <- X_Wc exp(xi) X_cW T.
The solver adds ||r||^2 to its objective but reports the spec's cost alone, so a weight far below
the spec's own terms chooses, say, the yaw of a mug on a shelf without moving anything the spec fixes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import pinocchio as pin


class Preference(Protocol):
    def __call__(self, T_action: np.ndarray, center_W: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass(frozen=True)
class MinimalRotation:
    """r = sqrt(weight) log3(R_action R_ref^T): prefer the action that rotates the object least.

    With exp(w) R on the left, d log3(R') / d w = Jlog3(R') R'^T (Pinocchio's Jlog3 is a right Jacobian).
    """

    weight: float = 1e-4  # [cost] / [rad^2]
    R_reference: np.ndarray | None = None  # default identity: no rotation

    def __call__(self, T_action: np.ndarray, center_W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        R = T_action[:3, :3] if self.R_reference is None else T_action[:3, :3] @ self.R_reference.T
        scale = np.sqrt(self.weight)
        J = np.zeros((3, 6))
        J[:, 3:] = scale * pin.Jlog3(R) @ R.T
        return scale * pin.log3(R), J


@dataclass(frozen=True)
class ResidualPreference:
    """Any residual the caller computes from T_action (e.g. the gripper's distance to a reachable pose).

    The Jacobian is taken by forward differences along the six twist directions (`step`: rad or m).
    """

    residual: Callable[[np.ndarray], np.ndarray]
    weight: float = 1e-4
    step: float = 1e-7

    def __call__(self, T_action: np.ndarray, center_W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        scale = np.sqrt(self.weight)
        r0 = np.atleast_1d(np.asarray(self.residual(T_action), float))
        J = np.empty((len(r0), 6))
        for i in range(6):
            twist = np.zeros(6)
            twist[i] = self.step
            J[:, i] = (np.atleast_1d(self.residual(twist_about(twist, center_W) @ T_action)) - r0) / self.step
        return scale * r0, scale * J


def twist_about(xi: np.ndarray, center_W: np.ndarray) -> np.ndarray:
    """X_Wc exp6(xi) X_cW: the rigid motion of twist xi = (v, w) expressed at the point c_W (4x4)."""
    M = pin.exp6(xi).homogeneous
    M[:3, 3] += center_W - M[:3, :3].dot(center_W)
    return M
