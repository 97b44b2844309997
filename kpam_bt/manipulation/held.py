"""What the robot believes it holds: the object's pose in the tool frame and a collision proxy, from perception.

Nothing here reads simulator ground truth. At grasp time the observed keypoints and point cloud
(world frame) and the tool pose X_WT give the held object in the tool frame T:

- O, the observed object frame: world-aligned axes at the keypoints' centroid when it was seen,
  so X_TO = inv(X_WT) X_WO and the keypoints and cloud are stored in O;
- the collision proxy: the convex hull of the cloud and keypoints (kpam_bt.motion.obstacles.
  perceived_hull_W: extended down to the table plane the object stood on, each vertex pushed
  `inflate_m` away from the centroid), carried by the path checker in place of the planning
  scene's obstacle of that name.

When the keypoints are measured again with the object in the hand (re-perception), `moved`
re-estimates X_TO from the rigid motion that takes the stored keypoints to the new ones, and the
proxy moves with it: the paper's tight-grasp assumption, corrected for the slip closing causes.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from kpam_bt.errors import KpamBtError
from kpam_bt.motion.kinematics import X_HT
from kpam_bt.motion.obstacles import PerceivedHullError, perceived_hull_W
from kpam_bt.motion.path_check import AttachedBody
from kpam_bt.transforms import inv, make_X, transform_points


class HeldObjectError(KpamBtError):
    """Too few points or keypoints to describe the held object."""


@dataclass(frozen=True, eq=False)
class HeldObject:
    """The held object as perceived: X_TO (4x4), keypoints and proxy hull vertices in its frame O."""

    X_TO: np.ndarray
    keypoints_O: dict[str, np.ndarray]
    hull_O: np.ndarray  # (N, 3) [m], convex
    body: str = "object"  # the planning-scene obstacle the proxy stands in for in path checks

    def keypoints_W(self, X_WT: np.ndarray) -> dict[str, np.ndarray]:
        """Where the keypoints are with the tool at X_WT, if the grasp holds."""
        X_WO = X_WT @ self.X_TO
        return {name: transform_points(X_WO, p_O) for name, p_O in self.keypoints_O.items()}

    def attached(self) -> AttachedBody:
        """The proxy as the path checker carries it (X_HO = X_HT X_TO)."""
        return AttachedBody(self.body, X_HT @ self.X_TO, self.hull_O)

    def moved(self, keypoints_W_now: Mapping[str, np.ndarray], X_WT_now: np.ndarray) -> HeldObject:
        """The held object re-estimated from keypoints measured now with the tool at X_WT_now.

        X_OO' is the rigid (Kabsch) fit taking the stored keypoints to the new ones seen from the
        tool; keypoints and proxy are fixed in the object frame, so only X_TO' = X_TO X_OO' changes.
        """
        names = [name for name in self.keypoints_O if name in keypoints_W_now and np.all(np.isfinite(keypoints_W_now[name]))]
        if len(names) < 3:
            raise HeldObjectError(f"re-estimating the grasp needs 3 keypoints, got {len(names)} ({', '.join(names)})")
        source_O = np.array([self.keypoints_O[n] for n in names])
        target_O = transform_points(inv(X_WT_now @ self.X_TO), np.array([keypoints_W_now[n] for n in names]))
        return HeldObject(self.X_TO @ rigid_fit(source_O, target_O), self.keypoints_O, self.hull_O, self.body)


def rigid_fit(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The rigid X minimising sum ||X s_i - t_i||^2 (Kabsch, via SciPy), 4x4."""
    s0, t0 = source.mean(axis=0), target.mean(axis=0)
    rotation, _ = Rotation.align_vectors(target - t0, source - s0)
    R = rotation.as_matrix()
    return make_X(R, t0 - R @ s0)


def held_object_from_points(
    points_W: np.ndarray,
    keypoints_W: Mapping[str, np.ndarray],
    X_WT: np.ndarray,
    *,
    support_z_m: float | None = 0.0,
    inflate_m: float = 0.005,
    body: str = "object",
) -> HeldObject:
    """The held object from a segmented cloud (N, 3) and keypoints seen with the object where the
    tool at X_WT grasps it. support_z_m: the height of the surface it stood on (None: not on one)."""
    points_W = np.asarray(points_W, dtype=float).reshape(-1, 3)
    points_W = points_W[np.all(np.isfinite(points_W), axis=1)]
    keypoints = {name: np.asarray(p, dtype=float) for name, p in keypoints_W.items() if np.all(np.isfinite(p))}
    if len(points_W) < 10 or not keypoints:
        raise HeldObjectError(f"a held object needs a cloud and keypoints, got {len(points_W)} points, {len(keypoints)} keypoints")
    try:
        hull_W = perceived_hull_W(points_W, support_z_m, inflate_m, np.array(list(keypoints.values())))
    except PerceivedHullError as error:
        raise HeldObjectError(f"the held object's proxy: {error}") from error
    X_WO = make_X(p=np.mean(list(keypoints.values()), axis=0))
    X_OW = inv(X_WO)
    return HeldObject(
        inv(X_WT) @ X_WO,
        {name: transform_points(X_OW, p) for name, p in keypoints.items()},
        transform_points(X_OW, hull_W),
        body,
    )
