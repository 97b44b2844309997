"""Rigid transforms as 4x4 numpy arrays, named in monogram notation (X_WG: frame G in world W).

Every module exchanges poses as 4x4 float arrays; this module is the one place that converts
between them and pybullet's (position, xyzw quaternion) pairs. Rotation maths is SciPy's, but
for the quaternion to matrix conversion every physics step needs (closed form).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def make_X(R: np.ndarray | None = None, p: np.ndarray | None = None) -> np.ndarray:
    """The 4x4 transform with rotation R (3x3, default identity) and translation p (3, default zero)."""
    X = np.eye(4)
    if R is not None:
        X[:3, :3] = R
    if p is not None:
        X[:3, 3] = p
    return X


def inv(X_AB: np.ndarray) -> np.ndarray:
    """X_BA from X_AB."""
    R = X_AB[:3, :3]
    X_BA = np.eye(4)
    X_BA[:3, :3] = R.T
    X_BA[:3, 3] = -R.T @ X_AB[:3, 3]
    return X_BA


def transform_points(X_AB: np.ndarray, p_B: np.ndarray) -> np.ndarray:
    """Points given in B, shape (N, 3) or (3,), expressed in A."""
    p_B = np.asarray(p_B, dtype=float)
    return p_B @ X_AB[:3, :3].T + X_AB[:3, 3]


def from_pos_quat(position: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
    """A 4x4 transform from pybullet's position and (x, y, z, w) quaternion (normalised first).

    Closed form on Python floats: called every physics step (the fall watch, object poses), where
    SciPy's Rotation cost about 50 us a call."""
    x, y, z, w = (float(v) for v in quat_xyzw)
    s = 2.0 / (x * x + y * y + z * z + w * w)
    px, py, pz = (float(v) for v in position)
    return np.array([
        [1.0 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w), px],
        [s * (x * y + z * w), 1.0 - s * (x * x + z * z), s * (y * z - x * w), py],
        [s * (x * z - y * w), s * (y * z + x * w), 1.0 - s * (x * x + y * y), pz],
        [0.0, 0.0, 0.0, 1.0],
    ])


def to_pos_quat(X: np.ndarray) -> tuple[list[float], list[float]]:
    """pybullet's (position, (x, y, z, w) quaternion) from a 4x4 transform."""
    return X[:3, 3].tolist(), Rotation.from_matrix(X[:3, :3]).as_quat().tolist()


def rot_z(angle_rad: float) -> np.ndarray:
    """A rotation about z as a 3x3 matrix."""
    return Rotation.from_euler("z", angle_rad).as_matrix()


def look_at(eye_W: np.ndarray, target_W: np.ndarray, up_W: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """X_WC for a camera at eye looking at target, in the OpenCV camera convention (z forward, x right, y down)."""
    z = np.asarray(target_W, float) - np.asarray(eye_W, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, up_W)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_X(np.column_stack([x, y, z]), eye_W)
