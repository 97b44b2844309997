"""Where everything stands in the cell, and the named fixture frames task files refer to.

Pure numpy, no simulator: the kPAM solver resolves targets such as ``rack/peg_tip`` from here,
and the cell builds its fixtures from the same numbers, so moving a fixture moves its targets.

World frame W: z up, origin on the table surface at the robot's base. The Panda stands at the
origin facing +x; the table top is the plane z = 0 and the floor is at z = -table_height_m.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from kpam_bt.errors import UserInputError, choices
from kpam_bt.transforms import make_X, rot_z

FIXTURE_NAMES = ("shelf", "rack", "shoe_rack")


@dataclass(frozen=True)
class TableLayout:
    center_xy: tuple[float, float] = (0.35, 0.0)
    size_xy: tuple[float, float] = (1.3, 1.6)  # [m]
    height_m: float = 0.75  # table top above the floor


@dataclass(frozen=True)
class ShelfLayout:
    """A box whose top face is the shelf surface; frame ``shelf/surface`` is its top centre."""

    center_xy: tuple[float, float] = (0.45, -0.38)
    yaw_rad: float = 0.0
    size_m: tuple[float, float, float] = (0.30, 0.30, 0.10)  # x, y, height of the top face


@dataclass(frozen=True)
class RackLayout:
    """A post on a base plate with one cylindrical peg tilted upward.

    Frame ``rack/peg_base`` sits where the peg leaves the post; its +x axis is the peg axis
    (pointing out, tilted up by ``peg_tilt_rad``); ``rack/peg_tip`` is the same frame moved
    ``peg_length_m`` along +x. The post stands at ``post_xy``; the peg points along ``yaw_rad``
    in the horizontal plane.
    """

    post_xy: tuple[float, float] = (0.50, 0.40)
    yaw_rad: float = -np.pi / 2  # the peg points towards -y, into the workspace
    peg_height_m: float = 0.22  # height of the peg base above the table
    peg_tilt_rad: float = np.deg2rad(20.0)  # 15 to 30 degrees, as in the issue
    peg_length_m: float = 0.10
    peg_radius_m: float = 0.006  # 1.2 cm thick
    post_radius_m: float = 0.012
    base_size_m: tuple[float, float, float] = (0.16, 0.16, 0.012)


@dataclass(frozen=True)
class ShoeRackLayout:
    """A low platform; frame ``shoe_rack/surface`` is its top centre, +x along the platform's length."""

    center_xy: tuple[float, float] = (0.45, -0.40)
    yaw_rad: float = 0.0
    size_m: tuple[float, float, float] = (0.40, 0.24, 0.08)


@dataclass(frozen=True)
class ObjectStartLayout:
    """Where a trial's object starts on the table (it is dropped there and settles)."""

    center_xy: tuple[float, float] = (0.50, 0.05)
    jitter_xy_m: float = 0.04
    yaw_range_rad: tuple[float, float] = (-np.pi, np.pi)


@dataclass(frozen=True)
class CellLayout:
    table: TableLayout = field(default_factory=TableLayout)
    shelf: ShelfLayout = field(default_factory=ShelfLayout)
    rack: RackLayout = field(default_factory=RackLayout)
    shoe_rack: ShoeRackLayout = field(default_factory=ShoeRackLayout)
    object_start: ObjectStartLayout = field(default_factory=ObjectStartLayout)
    # Where the fixed external camera looks: the robot holds a grasped object here to re-perceive it.
    holding_point_W: tuple[float, float, float] = (0.45, 0.0, 0.35)


DEFAULT_LAYOUT = CellLayout()


def _rack_frames(rack: RackLayout) -> dict[str, np.ndarray]:
    R_WP = rot_z(rack.yaw_rad) @ Rotation.from_euler("y", -rack.peg_tilt_rad).as_matrix()
    axis_W = R_WP[:, 0]
    post_W = np.array([*rack.post_xy, rack.peg_height_m])
    # The peg starts on the post's surface, not at its axis.
    base_W = post_W + rack.post_radius_m * np.array([axis_W[0], axis_W[1], 0.0]) / np.linalg.norm(axis_W[:2])
    return {
        "rack/peg_base": make_X(R_WP, base_W),
        "rack/peg_tip": make_X(R_WP, base_W + rack.peg_length_m * axis_W),
    }


def fixture_frames(layout: CellLayout = DEFAULT_LAYOUT) -> dict[str, np.ndarray]:
    """Every named frame (X_WF, 4x4) a task file may refer to, for the given layout."""
    frames = {
        "world": np.eye(4),
        "table/surface": make_X(p=[*layout.table.center_xy, 0.0]),
        "shelf/surface": make_X(rot_z(layout.shelf.yaw_rad), [*layout.shelf.center_xy, layout.shelf.size_m[2]]),
        "shoe_rack/surface": make_X(
            rot_z(layout.shoe_rack.yaw_rad), [*layout.shoe_rack.center_xy, layout.shoe_rack.size_m[2]]
        ),
    }
    frames.update(_rack_frames(layout.rack))
    return frames


def frame(name: str, layout: CellLayout = DEFAULT_LAYOUT) -> np.ndarray:
    """X_WF of one named frame; an unknown name is a user error listing the valid ones."""
    frames = fixture_frames(layout)
    if name not in frames:
        raise UserInputError(f"frame '{name}' is not a frame of the cell {choices(frames)}")
    return frames[name]
