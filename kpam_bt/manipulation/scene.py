"""The planning scene's object: where the robot believes the object is, from perception alone.

The path checker knows the static scene the robot was told about (table, fixtures); the object is
added as an obstacle named OBJECT from what perception saw (MoveIt's planning-scene monitor does
the same): the convex hull of its segmented cloud and keypoints, extended down to the table
(`see_object`), and, once the hand has let go of it, its proxy where the hand put it
(`set_down`). The simulator's body is never consulted.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from kpam_bt.manipulation.held import HeldObject
from kpam_bt.manipulation.toolbox import Toolbox
from kpam_bt.motion.obstacles import perceived_hull_W
from kpam_bt.transforms import transform_points
from kpam_bt.world.layout import fixture_frames

OBJECT = "object"  # the obstacle's name: path-check allowances and held proxies refer to it


def see_object(toolbox: Toolbox, points_W: np.ndarray, keypoints_W: Mapping[str, np.ndarray]) -> None:
    """The object is where this segmented cloud (and the keypoints seen with it) says, standing on the table."""
    extra_W = [p for p in keypoints_W.values() if np.all(np.isfinite(p))]
    support_z_m = float(fixture_frames(toolbox.robot.scene.layout)["table/surface"][2, 3])
    hull_W = perceived_hull_W(points_W, support_z_m=support_z_m, extra_points_W=np.array(extra_W).reshape(-1, 3))
    toolbox.checker.set_obstacle(OBJECT, hull_W)


def set_down(toolbox: Toolbox, held: HeldObject, X_WT: np.ndarray) -> None:
    """The hand let go of `held` with the tool at X_WT: the object stays there, as its proxy."""
    toolbox.checker.set_obstacle(held.body, transform_points(X_WT @ held.X_TO, held.hull_O))
