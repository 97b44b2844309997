"""The static bodies of the cell: floor, table, shelf, mug rack and shoe rack, built from a CellLayout.

Every fixture is one static (mass 0) pybullet body made of primitive shapes whose geometry is
exactly the layout's numbers, so the frames of kpam_bt.world.layout.fixture_frames lie on it:
``shelf/surface`` and ``shoe_rack/surface`` are the top-face centres, the rack's one cylindrical
peg runs from ``rack/peg_base`` (on the post's surface) to ``rack/peg_tip`` along the frames' +x.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pybullet as p
from scipy.spatial.transform import Rotation

from kpam_bt.transforms import make_X, rot_z, to_pos_quat
from kpam_bt.world.layout import CellLayout, ShelfLayout, ShoeRackLayout, fixture_frames


@dataclass(frozen=True)
class Surface:
    """Contact properties of a fixture (pybullet's Coulomb friction model)."""

    lateral_friction: float
    rgba: tuple[float, float, float, float]
    rolling_friction: float = 0.0001  # [m]
    spinning_friction: float = 0.001  # [m]


TABLE = Surface(0.6, (0.72, 0.58, 0.42, 1.0))  # lacquered wood
FLOOR = Surface(0.8, (0.35, 0.35, 0.37, 1.0))
SHELF = Surface(0.5, (0.90, 0.90, 0.88, 1.0))  # painted board
RACK = Surface(0.4, (0.55, 0.35, 0.20, 1.0))  # varnished wooden mug tree
SHOE_RACK = Surface(0.7, (0.25, 0.28, 0.32, 1.0))  # rubber-topped platform

POST_ABOVE_PEG_M = 0.04  # the rack's post rises this far above the peg's base


@dataclass(frozen=True, eq=False)
class Part:
    """One primitive of a fixture, posed in the world: a box (half extents) or a z-axis cylinder."""

    X_WP: np.ndarray
    half_extents_m: tuple[float, float, float] | None = None
    cylinder_radius_m: float = 0.0
    cylinder_length_m: float = 0.0


def _box(center_W: np.ndarray, size_m: tuple[float, float, float], yaw_rad: float = 0.0) -> Part:
    return Part(make_X(rot_z(yaw_rad), center_W), half_extents_m=tuple(0.5 * np.asarray(size_m)))


def _cylinder_between(a_W: np.ndarray, b_W: np.ndarray, radius_m: float) -> Part:
    axis = np.asarray(b_W, float) - np.asarray(a_W, float)
    length = float(np.linalg.norm(axis))
    R_WP = Rotation.align_vectors([axis / length], [[0.0, 0.0, 1.0]])[0].as_matrix()
    return Part(make_X(R_WP, 0.5 * (np.asarray(a_W) + b_W)), cylinder_radius_m=radius_m, cylinder_length_m=length)


def floor_parts(layout: CellLayout) -> list[Part]:
    """A 6 m square slab whose top is the floor plane, z = -table height."""
    return [_box(np.array([0.0, 0.0, -layout.table.height_m - 0.05]), (6.0, 6.0, 0.1))]


def table_parts(layout: CellLayout) -> list[Part]:
    t = layout.table
    return [_box(np.array([*t.center_xy, -0.5 * t.height_m]), (*t.size_xy, t.height_m))]


def platform_parts(platform: ShelfLayout | ShoeRackLayout) -> list[Part]:
    """A box standing on the table; its top face is the platform's ``<name>/surface`` frame."""
    return [_box(np.array([*platform.center_xy, 0.5 * platform.size_m[2]]), platform.size_m, platform.yaw_rad)]


def rack_parts(layout: CellLayout) -> list[Part]:
    """Base plate on the table, a vertical post, and the peg from the post's axis out to rack/peg_tip."""
    r = layout.rack
    frames = fixture_frames(layout)
    plate_top = r.base_size_m[2]
    post_top = r.peg_height_m + POST_ABOVE_PEG_M
    peg_tip_W = frames["rack/peg_tip"][:3, 3]
    axis_W = frames["rack/peg_base"][:3, 0]
    # The peg starts inside the post (where its axis meets the post's axis line) so the joint is solid.
    peg_root_W = frames["rack/peg_base"][:3, 3] - axis_W * r.post_radius_m / np.linalg.norm(axis_W[:2])
    return [
        _box(np.array([*r.post_xy, 0.5 * plate_top]), r.base_size_m, r.yaw_rad),
        _cylinder_between(np.array([*r.post_xy, plate_top]), np.array([*r.post_xy, post_top]), r.post_radius_m),
        _cylinder_between(peg_root_W, peg_tip_W, r.peg_radius_m),
    ]


FIXTURE_PARTS: dict[str, Callable[[CellLayout], list[Part]]] = {
    "shelf": lambda layout: platform_parts(layout.shelf),
    "rack": rack_parts,
    "shoe_rack": lambda layout: platform_parts(layout.shoe_rack),
}
FIXTURE_SURFACES = {"shelf": SHELF, "rack": RACK, "shoe_rack": SHOE_RACK}


def create_static_body(client: int, parts: list[Part], surface: Surface) -> int:
    """One static body holding every part (base frame = world frame), with the surface's friction and colour."""
    poses = [to_pos_quat(part.X_WP) for part in parts]
    common = dict(
        shapeTypes=[p.GEOM_CYLINDER if part.half_extents_m is None else p.GEOM_BOX for part in parts],
        halfExtents=[list(part.half_extents_m or (0.0, 0.0, 0.0)) for part in parts],
        radii=[part.cylinder_radius_m for part in parts],
        lengths=[part.cylinder_length_m for part in parts],
        physicsClientId=client,
    )
    collision = p.createCollisionShapeArray(
        **common,
        collisionFramePositions=[pos for pos, _ in poses],
        collisionFrameOrientations=[quat for _, quat in poses],
    )
    visual = p.createVisualShapeArray(
        **common,
        rgbaColors=[list(surface.rgba)] * len(parts),
        visualFramePositions=[pos for pos, _ in poses],
        visualFrameOrientations=[quat for _, quat in poses],
    )
    body = p.createMultiBody(0.0, collision, visual, physicsClientId=client)
    p.changeDynamics(
        body,
        -1,
        lateralFriction=surface.lateral_friction,
        rollingFriction=surface.rolling_friction,
        spinningFriction=surface.spinning_friction,
        physicsClientId=client,
    )
    return body


def create_floor(client: int, layout: CellLayout) -> int:
    return create_static_body(client, floor_parts(layout), FLOOR)


def create_table(client: int, layout: CellLayout) -> int:
    return create_static_body(client, table_parts(layout), TABLE)


def create_fixture(client: int, name: str, layout: CellLayout) -> int:
    """The static body of one fixture (a name in FIXTURE_NAMES)."""
    return create_static_body(client, FIXTURE_PARTS[name](layout), FIXTURE_SURFACES[name])
