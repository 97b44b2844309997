"""The Franka hand as a few boxes in the grasp frame G, for clearance checks on a point cloud.

Frame G (the tool frame between the fingertip pads): +z is the approach direction (from the
hand into the object, as panda_hand's +z), +y the closing axis (the fingers slide along y), the
origin at the centre between the pads. With the fingers open to `opening_m`, the inner faces of
the fingers are the planes y = +-opening_m / 2.

    z = -finger_length_m - hand_height_m  ..  -finger_length_m : the hand body (palm)
    z = -finger_length_m .. pad_depth_m / 2                     : the fingers
    z = -pad_depth_m / 2 .. pad_depth_m / 2                     : the pads (where contact is meant)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class HandGeometry:
    max_opening_m: float = 0.08  # the Panda's stroke, between the fingers' inner faces
    pad_width_m: float = 0.018  # along x
    pad_depth_m: float = 0.02  # along z
    finger_width_m: float = 0.022  # along x, the finger body around the pad
    finger_thickness_m: float = 0.015  # along y, each finger
    finger_length_m: float = 0.045  # from the pad centre back to the palm, along -z
    hand_width_m: float = 0.2  # along y
    hand_thickness_m: float = 0.06  # along x
    hand_height_m: float = 0.06  # along z, behind the fingers

    @property
    def tip_z_m(self) -> float:
        """The fingertips' z in G."""
        return self.pad_depth_m / 2


Box = tuple[np.ndarray, np.ndarray]  # (lower corner, upper corner) in G [m]


def body_boxes(hand: HandGeometry, opening_m: float) -> list[Box]:
    """The two fingers (open to `opening_m`) and the hand body, as axis-aligned boxes in G."""
    z_palm = -hand.finger_length_m
    finger_x = hand.finger_width_m / 2
    y_in = opening_m / 2
    y_out = y_in + hand.finger_thickness_m
    return [
        (np.array([-finger_x, y_in, z_palm]), np.array([finger_x, y_out, hand.tip_z_m])),
        (np.array([-finger_x, -y_out, z_palm]), np.array([finger_x, -y_in, hand.tip_z_m])),
        (
            np.array([-hand.hand_thickness_m / 2, -hand.hand_width_m / 2, z_palm - hand.hand_height_m]),
            np.array([hand.hand_thickness_m / 2, hand.hand_width_m / 2, z_palm]),
        ),
    ]


def count_inside(p_G: np.ndarray, boxes: list[Box]) -> int:
    """How many of the points (N, 3) in G lie inside any of the boxes."""
    inside = np.zeros(len(p_G), dtype=bool)
    for lower, upper in boxes:
        # One axis first on every point, the other two only on the few that pass.
        index = np.flatnonzero((p_G[:, 2] >= lower[2]) & (p_G[:, 2] <= upper[2]))
        q = p_G[index, :2]
        inside[index[np.all((q >= lower[:2]) & (q <= upper[:2]), axis=1)]] = True
    return int(inside.sum())


def box_corners(boxes: list[Box]) -> np.ndarray:
    """Every corner of the boxes, (8 * len(boxes), 3), in G."""
    corners = []
    for lower, upper in boxes:
        for i in range(8):
            corners.append(np.where([(i >> 0) & 1, (i >> 1) & 1, (i >> 2) & 1], upper, lower))
    return np.array(corners)
