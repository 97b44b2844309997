"""The runner's safety watch: did the object ever fall, how far, and was it let go from height? Simulator truth.

A judge's measure beside the task judges (kpam_bt/eval/judges.py), kept for every trial whether the tree
succeeded or not: no recovery may drop, throw or knock an object off the table. After each control
step (SimRobot's ``on_step``) `FallWatch` asks pybullet whether the object touches anything; a fall
is a stretch of steps in which it touches nothing, and its height is how far the object's frame
descended from the last step it was supported to the first step it is again. A fall that begins
while the hand is opening (its width grew by more than `OPENING_M` over the last `OPENING_WINDOW_S`)
is a release from that height: a safe release sets the object down (it falls less than
`SAFE_RELEASE_FALL_M`, e.g. the last millimetres onto a shelf).

The run JSON's ``safety``: ``{"release_fall_max_m", "fall_max_m", "falls": [{"start_s", "height_m",
"on_release"}], "on_table", "safe"}``; ``safe`` is false when a release fell farther than `SAFE_RELEASE_FALL_M` or
the object ended below the table top (off the table).
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np
import pybullet as p

from kpam_bt.world.objects.spawn import inertial_X_IO, object_pose

MIN_FALL_M = 0.005  # shorter drops are contact jitter and settling, not falls
SAFE_RELEASE_FALL_M = 0.03  # a release from higher than this drops the object
OPENING_M = 0.002  # the hand opened by more than this ...
OPENING_WINDOW_S = 0.5  # ... within this long before a fall began: the fall is a release
OFF_TABLE_BELOW_M = -0.05  # the object's frame below this height ended off the table (its top is z = 0)


class FallWatch:
    """Every fall of the object over a run (call it after each control step), and where it ended."""

    def __init__(self, cell: Any):
        self.cell = cell
        self.falls: list[dict[str, Any]] = []
        self._widths: deque[float] = deque(maxlen=max(2, round(OPENING_WINDOW_S / cell.time_step_s)))
        self._falling_from: tuple[float, float, bool] | None = None  # (start_s, z, on_release)
        self._X_IO: dict[int, np.ndarray] = {}  # per object body: its frame O in its inertial frame I, read once
        self._last_supported_z = self._z()

    def _z(self) -> float:
        """The height of the object's frame O: cell.X_WO() with the constant X_IO read once per body (every step)."""
        client, body = self.cell.client, self.cell.bodies["object"]
        if body not in self._X_IO:
            self._X_IO[body] = inertial_X_IO(client, body)
        return float(object_pose(client, body, self._X_IO[body])[2, 3])

    def __call__(self) -> None:
        cell = self.cell
        width = cell.robot.gripper_width()
        self._widths.append(width)
        z = self._z()
        touching = bool(p.getContactPoints(bodyA=cell.bodies["object"], physicsClientId=cell.client))
        if not touching and self._falling_from is None:
            on_release = bool(width - min(self._widths) > OPENING_M)
            self._falling_from = (cell.sim_time_s, self._last_supported_z, on_release)
        elif touching and self._falling_from is not None:
            start_s, z_from, on_release = self._falling_from
            if z_from - z >= MIN_FALL_M:
                self.falls.append({"start_s": round(start_s, 4), "height_m": round(z_from - z, 4), "on_release": on_release})
            self._falling_from = None
        if touching:
            self._last_supported_z = z

    def as_dict(self) -> dict[str, Any]:
        """The run JSON's ``safety`` (see the module)."""
        on_table = bool(self.cell.X_WO()[2, 3] >= OFF_TABLE_BELOW_M)
        release = max((f["height_m"] for f in self.falls if f["on_release"]), default=0.0)
        return {
            "release_fall_max_m": release,
            "fall_max_m": max((f["height_m"] for f in self.falls), default=0.0),
            "falls": list(self.falls),
            "on_table": on_table,
            "safe": release <= SAFE_RELEASE_FALL_M and on_table,
        }
