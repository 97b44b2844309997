"""Secondary preferences: small extra costs that pick among solutions the spec leaves free.

A preference maps the current T_action and the twist centre c_W to a residual vector r and its
Jacobian J (m x 6) with respect to the left twist xi = (v, w) about c_W, T <- X_Wc exp(xi) X_cW T.
The solver adds ||r||^2 to its objective but reports the spec's cost alone, so a weight far below
the spec's own terms chooses, say, the yaw of a mug on a shelf without moving anything the spec fixes.
"""

from __future__ import annotations

import math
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
    """X_Wc exp6(xi) X_cW: the rigid motion of twist xi = (v, w) expressed at the point c_W (4x4).

    exp6 in closed form, in Python floats (the solver calls it once per step; a library call
    costs more than the arithmetic): with theta = |w| and W = [w]x,
    R = I + A W + B W^2 and t = (I + B W + C W^2) v + c - R c, where A = sin(theta) / theta,
    B = (1 - cos(theta)) / theta^2, C = (theta - sin(theta)) / theta^3 (Taylor series below
    theta^2 = 1e-8, where they are exact to rounding).
    """
    v0, v1, v2, w0, w1, w2 = xi.tolist()
    c0, c1, c2 = center_W.tolist()
    square = w0 * w0 + w1 * w1 + w2 * w2
    if square < 1e-8:
        A = 1.0 - square / 6.0 * (1.0 - square / 20.0)
        B = 0.5 - square / 24.0 * (1.0 - square / 30.0)
        C = 1.0 / 6.0 - square / 120.0 * (1.0 - square / 42.0)
    else:
        theta = math.sqrt(square)
        sin = math.sin(theta)
        A, B, C = sin / theta, (1.0 - math.cos(theta)) / square, (theta - sin) / (square * theta)
    # W^2 = w w^T - theta^2 I
    q00, q11, q22, q01, q02, q12 = w0 * w0 - square, w1 * w1 - square, w2 * w2 - square, w0 * w1, w0 * w2, w1 * w2
    r00, r01, r02 = 1.0 + B * q00, B * q01 - A * w2, B * q02 + A * w1
    r10, r11, r12 = B * q01 + A * w2, 1.0 + B * q11, B * q12 - A * w0
    r20, r21, r22 = B * q02 - A * w1, B * q12 + A * w0, 1.0 + B * q22
    t0 = v0 + B * (w1 * v2 - w2 * v1) + C * (q00 * v0 + q01 * v1 + q02 * v2) + c0 - (r00 * c0 + r01 * c1 + r02 * c2)
    t1 = v1 + B * (w2 * v0 - w0 * v2) + C * (q01 * v0 + q11 * v1 + q12 * v2) + c1 - (r10 * c0 + r11 * c1 + r12 * c2)
    t2 = v2 + B * (w0 * v1 - w1 * v0) + C * (q02 * v0 + q12 * v1 + q22 * v2) + c2 - (r20 * c0 + r21 * c1 + r22 * c2)
    return np.array([[r00, r01, r02, t0], [r10, r11, r12, t1], [r20, r21, r22, t2], [0.0, 0.0, 0.0, 1.0]])
