"""Putting an ObjectAsset into a pybullet world, and reading its pose back.

Every convex piece is kept: the asset's piece files are merged into one multi-object OBJ (one
``o`` group per piece, cached under ``<cache>/collision/<hash>.obj``) and loaded with
``createCollisionShape(GEOM_MESH, fileName=...)``, which makes one convex hull per group
(``createCollisionShapeArray`` would silently keep only 16). Mass and inertia are the asset's:
the inertial frame I (centre of mass, principal axes) is given to pybullet explicitly.

pybullet keeps every visual OBJ it parses, for the life of the process and keyed by path (its file
cache, which the robot's and fixtures' meshes load from on every cell build); it can only be emptied
whole. Each new object's mesh stays there (~40 KiB), so a worker that runs hundreds of objects grows
(issue 11 §4): `spawn_object` empties the cache before the visual mesh of an object beyond
`PARSED_MESH_LIMIT` is parsed.

pybullet reports a base's pose as its inertial frame: X_WO = X_WI * inv(X_OI).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from kpam_bt.transforms import from_pos_quat, inv, to_pos_quat
from kpam_bt.world.objects.asset import ObjectAsset
from kpam_bt.world.objects.cache import cache_dir, write_atomic
from kpam_bt.world.objects.pieces import obj_text, read_obj_pieces

LATERAL_FRICTION = 0.9
SPINNING_FRICTION = 0.003  # [m]: resists spinning about the contact normal
ROLLING_FRICTION = 0.0002  # [m]: resists rolling
PARSED_MESH_LIMIT = 16
"""How many objects' visual meshes pybullet's file cache may hold before it is emptied (the robot's then
parse again, once, at the next cell build)."""


class ParsedMeshes:
    """The object visual meshes pybullet's process-wide file cache has parsed since it was last emptied."""

    def __init__(self, limit: int):
        self.limit = limit
        self.paths: set[str] = set()

    def admit(self, client: int, path: str) -> None:
        """Note that `path` is about to be parsed on `client`; first empty the cache if it holds `limit` others
        (switching file caching off empties it; it is switched straight back on)."""
        import pybullet as p

        if path in self.paths:
            return
        if len(self.paths) >= self.limit:
            p.setPhysicsEngineParameter(enableFileCaching=0, physicsClientId=client)
            p.setPhysicsEngineParameter(enableFileCaching=1, physicsClientId=client)
            self.paths.clear()
        self.paths.add(path)


PARSED_MESHES = ParsedMeshes(PARSED_MESH_LIMIT)


def combined_collision_file(asset: ObjectAsset) -> Path:
    """One OBJ holding every collision piece of `asset` as its own ``o`` group (cached by content)."""
    digest = hashlib.sha256()
    for path in asset.collision_paths:
        digest.update(path.read_bytes())
    target = cache_dir() / "collision" / f"{digest.hexdigest()[:32]}.obj"
    if not target.is_file():
        pieces = [piece for path in asset.collision_paths for piece in read_obj_pieces(path)]
        write_atomic(target, obj_text(pieces))
    return target


def spawn_object(client: int, asset: ObjectAsset, X_WO: np.ndarray) -> int:
    """Create `asset` as a dynamic body with its frame O at X_WO; returns the body id."""
    import pybullet as p

    collision = p.createCollisionShape(p.GEOM_MESH, fileName=str(combined_collision_file(asset)), physicsClientId=client)
    PARSED_MESHES.admit(client, str(asset.visual_path))
    visual = p.createVisualShape(p.GEOM_MESH, fileName=str(asset.visual_path), rgbaColor=list(asset.color), physicsClientId=client)
    if collision < 0 or visual < 0:
        raise RuntimeError(f"pybullet could not create shapes for {asset.directory}")
    com_O, quat_OI = to_pos_quat(asset.X_OI)
    position, orientation = to_pos_quat(X_WO)
    body = p.createMultiBody(
        baseMass=asset.mass_kg,
        baseCollisionShapeIndex=collision,
        baseVisualShapeIndex=visual,
        basePosition=position,
        baseOrientation=orientation,
        baseInertialFramePosition=com_O,
        baseInertialFrameOrientation=quat_OI,
        physicsClientId=client,
    )
    p.changeDynamics(
        body,
        -1,
        localInertiaDiagonal=asset.inertia_diag_kgm2.tolist(),
        lateralFriction=LATERAL_FRICTION,
        spinningFriction=SPINNING_FRICTION,
        rollingFriction=ROLLING_FRICTION,
        physicsClientId=client,
    )
    # Until the next collision pass the broadphase holds a stale box for the new body, and ray
    # tests (cameras' depth is rendered separately; rayTest is not) miss parts of it.
    p.performCollisionDetection(physicsClientId=client)
    return body


def inertial_X_IO(client: int, body: int) -> np.ndarray:
    """X_IO of a body whose base frame is O: where O sits in the inertial frame I pybullet reports (constant)."""
    import pybullet as p

    info = p.getDynamicsInfo(body, -1, physicsClientId=client)
    return inv(from_pos_quat(info[3], info[4]))


def object_pose(client: int, body: int, X_IO: np.ndarray | None = None) -> np.ndarray:
    """X_WO of a body whose base frame is O: pybullet reports the inertial frame I, so X_WO = X_WI X_IO
    (X_IO read from pybullet unless given: `inertial_X_IO`, for a caller that asks every step)."""
    import pybullet as p

    X_WI = from_pos_quat(*p.getBasePositionAndOrientation(body, physicsClientId=client))
    return X_WI @ (inertial_X_IO(client, body) if X_IO is None else X_IO)


def set_object_pose(client: int, body: int, asset: ObjectAsset, X_WO: np.ndarray) -> None:
    """Teleport a spawned object so its frame O is at X_WO, at rest."""
    import pybullet as p

    position, orientation = to_pos_quat(X_WO @ asset.X_OI)
    p.resetBasePositionAndOrientation(body, position, orientation, physicsClientId=client)
    p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=client)
