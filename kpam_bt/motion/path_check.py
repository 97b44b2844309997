"""Collision checking of joint paths against what the robot knows of the scene, before anything moves.

The checker is coal (through Pinocchio's GeometryModel) on its own model of the robot (the Panda
URDF's collision meshes, each as its convex hull) and of the obstacles the robot knows of, never
the simulator's bodies:

- the known static scene (`robot.scene`): the floor, the table and the named fixtures, the boxes
  and cylinders kpam_bt.world.fixtures builds the cell's bodies of (pure geometry of the layout's
  numbers);
- obstacles perception gave it (`set_obstacle`): static convex hulls in the world frame, e.g. the
  object where its segmented cloud was seen (kpam_bt.motion.obstacles.perceived_hull_W), or a
  released object's proxy where the hand put it. They stay where they were set until set again
  or removed: the checker never reads where anything really is.

Every shape is the one pybullet collides: a convex mesh (the links' hulls, perceived hulls, a held
object's proxy) inflated by pybullet's 1 mm collision margin (MARGIN_M), a box or cylinder shrunk
by it and rounded by it (coal's swept-sphere radius). The checker touches
no simulator, so it never disturbs the running robot (usable mid-tick and from any skill); the one
thing it asks the robot is its gripper width, when the caller gives none.

For every configuration of a densely interpolated path (no joint moving more than max_step_rad
between two checked configurations), one pass of `pin.computeCollisions` (stopping at the first
pair) asks whether a robot link is closer than margin_m to an obstacle (each pair's security
margin), and, with `check_self_collision`, whether two robot links (three or more links apart in
the chain, and apart at HOME_Q) touch. Only at a configuration where some pair does are all pairs
collided and the touching ones' signed distances computed, for the report. A held object
(`AttachedBody`) is the convex proxy of what perception saw of it, fixed to the hand: it must
itself clear the obstacles and the arm (the hand and the fingers hold it), and an obstacle of its
name (where it was seen before the grasp) is ignored while it is held. The Panda's fixed base
(panda_link0) stands on the table and is not checked against obstacles. Allowances tolerate
chosen link-obstacle contacts over a stretch of the path (the fingers on the object at the final
grasp configuration).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin
from scipy.spatial import ConvexHull, QhullError

from kpam_bt.errors import KpamBtError
from kpam_bt.motion.kinematics import HAND_FRAME, panda_model
from kpam_bt.robot_interface import RobotInterface
from kpam_bt.world.fixtures import FIXTURE_PARTS, Part, floor_parts, table_parts
from kpam_bt.world.robot import FINGER_MAX_OPENING_M, HOME_Q

ATTACHED = "attached"  # the link name under which a held object's collisions are reported
HOLDING_LINKS = (HAND_FRAME, "panda_leftfinger", "panda_rightfinger")  # robot links a held object may touch
BASE_LINK = "panda_link0"  # stands on the table: not checked against obstacles
MARGIN_M = 0.001  # pybullet's collision margin: around every convex mesh, inside every box and cylinder (rounding its edges)
SELF = "self:"  # prefix of the body of a self collision: 'self:<link>'


class PathInCollision(KpamBtError):
    """A path would collide; `result` says where and with what."""

    def __init__(self, result: PathCheckResult):
        self.result = result
        super().__init__(result.describe())


class UnknownObstacle(KpamBtError):
    """An obstacle name the checker does not hold; the message lists the ones it does."""


@dataclass(frozen=True)
class Allowance:
    """Contacts of obstacle `body` with the given robot links (ATTACHED for the held object; None: all
    of them) are tolerated where the fraction of the path's joint-space length covered is within
    [from_fraction, until_fraction] (from_fraction=1.0: only at the final configuration, e.g. the
    fingers on the object at the grasp; until_fraction=0.2: a lifted object leaving the table)."""

    body: str
    links: tuple[str, ...] | None = None
    from_fraction: float = 0.0
    until_fraction: float = 1.0


@dataclass(frozen=True, eq=False)
class AttachedBody:
    """A held object that moves with the hand: its frame O is at X_HO in the panda_hand frame H, and
    the convex hull of vertices_O ((N, 3) [m], in O) is its collision proxy, as perception saw it.
    `body` names it: an obstacle of that name is ignored while it is held."""

    body: str
    X_HO: np.ndarray
    vertices_O: np.ndarray


@dataclass(frozen=True)
class PathCheckConfig:
    margin_m: float = 0.005  # closer than this to an obstacle counts as a collision
    max_step_rad: float = 0.01  # interpolation: no joint moves more than this between checks
    check_self_collision: bool = True


@dataclass(frozen=True)
class Collision:
    waypoint: int  # index of the path row the colliding segment starts from
    path_fraction: float  # how far along the path (joint-space length), 0..1
    link: str  # robot link, or ATTACHED for the held object
    body: str  # obstacle name, or 'self:<link>' for self collision
    distance_m: float  # signed: negative is penetration


@dataclass(frozen=True)
class PathCheckResult:
    """All collisions at the first colliding configuration (empty when the path is free)."""

    collisions: tuple[Collision, ...]
    configurations_checked: int

    @property
    def collision_free(self) -> bool:
        return not self.collisions

    def describe(self) -> str:
        if self.collision_free:
            return f"path is collision free ({self.configurations_checked} configurations checked)"
        first = self.collisions[0]
        pairs = sorted({f"{c.link} - {c.body} ({1000 * c.distance_m:.1f} mm)" for c in self.collisions})
        return f"path collides at waypoint {first.waypoint} ({100 * first.path_fraction:.0f}% along): " + ", ".join(pairs)


@dataclass(frozen=True, eq=False)
class _Solid:
    """One convex piece of an obstacle, posed in the world."""

    geometry: coal.CollisionGeometry
    X_WP: pin.SE3


@dataclass(frozen=True)
class _PairLabel:
    """What a collision pair is reported as, and whether allowances apply to it."""

    link: str
    body: str
    allowable: bool


@dataclass(frozen=True, eq=False)
class _Scene:
    """The geometry model of the robot, the obstacles and a held object, with its collision pairs."""

    key: tuple
    geometry_model: pin.GeometryModel
    geometry_data: pin.GeometryData
    labels: tuple[_PairLabel, ...]  # one per collision pair, in the pairs' order
    holding: tuple[int, ...]  # geometries of the hand, the fingers and the held object


@functools.cache
def _panda_hulls() -> pin.GeometryModel:
    """The Panda URDF's collision meshes, each replaced by its convex hull inflated by MARGIN_M
    (what pybullet collides a URDF mesh link with), loaded once per process (about a second)."""
    panda = panda_model()
    urdf = panda.urdf_path
    hulls = pin.buildGeomFromUrdf(panda.model, str(urdf), pin.GeometryType.COLLISION, package_dirs=str(urdf.parent))
    for link in hulls.geometryObjects:
        link.geometry.buildConvexHull(True, "Qt")  # the hull (buildConvexRepresentation keeps every vertex: wrong supports)
        link.geometry = link.geometry.convex
        link.geometry.setSweptSphereRadius(MARGIN_M)
        link.geometry.computeLocalAABB()
    return hulls


def _link_name(hulls: pin.GeometryModel, geometry: int) -> str:
    return panda_model().model.frames[hulls.geometryObjects[geometry].parentFrame].name


def _links_apart(a: str, b: str) -> int:
    """How many joints of the chain separate two links (pybullet's links: the model's body frames)."""
    model = panda_model().model

    def chain(name: str) -> list[str]:
        """The link and its ancestor links up to the base."""
        links, frame = [], model.getFrameId(name)
        while frame > 0:
            if model.frames[frame].type == pin.FrameType.BODY:
                links.append(model.frames[frame].name)
            frame = model.frames[frame].parentFrame
        return links

    common = set(chain(a)) & set(chain(b))
    return len(chain(a)) + len(chain(b)) - 2 * len(common)


@functools.cache
def _self_collision_pairs() -> tuple[tuple[int, int], ...]:
    """Pairs of _panda_hulls() geometries three or more links apart that do not touch at HOME_Q with
    the gripper open (the robot as pybullet loads it)."""
    hulls = _panda_hulls()
    geometry = pin.GeometryModel()
    for link in hulls.geometryObjects:
        geometry.addGeometryObject(link)
    names = [_link_name(hulls, i) for i in range(hulls.ngeoms)]
    candidates = [(i, j) for i in range(hulls.ngeoms) for j in range(i + 1, hulls.ngeoms) if _links_apart(names[i], names[j]) >= 3]
    for i, j in candidates:
        geometry.addCollisionPair(pin.CollisionPair(i, j))
    data = pin.GeometryData(geometry)
    panda = panda_model()
    q = panda.full_configuration(np.array(HOME_Q), 2 * FINGER_MAX_OPENING_M)
    pin.computeCollisions(panda.model, panda.model.createData(), geometry, data, q, False)
    return tuple(pair for pair, result in zip(candidates, data.collisionResults) if not result.isCollision())


def _parts(parts: list[Part]) -> tuple[_Solid, ...]:
    """The boxes and z-axis cylinders of a fixture as pybullet collides them: shrunk by MARGIN_M, then
    rounded by it (the same outer faces, edges and corners rounded with a 1 mm radius)."""
    solids = []
    for part in parts:
        if part.half_extents_m is None:
            shape = coal.Cylinder(part.cylinder_radius_m - MARGIN_M, part.cylinder_length_m - 2 * MARGIN_M)
        else:
            shape = coal.Box(*(2.0 * (np.asarray(part.half_extents_m) - MARGIN_M)))
        shape.setSweptSphereRadius(MARGIN_M)
        shape.computeLocalAABB()
        solids.append(_Solid(shape, pin.SE3(part.X_WP)))
    return tuple(solids)


def _convex_hull(vertices: np.ndarray) -> coal.Convex:
    """The convex hull of the points (N, 3) [m] as a coal shape inflated by MARGIN_M."""
    if len(vertices) < 4 or not np.all(np.isfinite(vertices)):
        raise KpamBtError(f"a convex obstacle needs at least 4 finite vertices, got {len(vertices)} rows")
    try:
        hull = ConvexHull(vertices)
    except QhullError:  # flat or tiny: joggled, the hull of the points is still a (thin) convex shape
        hull = ConvexHull(vertices, qhull_options="QJ")
    index = {vertex: k for k, vertex in enumerate(hull.vertices)}
    points = coal.StdVec_Vec3s()
    points.extend(list(vertices[hull.vertices]))
    triangles = coal.StdVec_Triangle()
    triangles.extend([coal.Triangle(index[a], index[b], index[c]) for a, b, c in hull.simplices])
    shape = coal.Convex(points, triangles)
    shape.setSweptSphereRadius(MARGIN_M)
    shape.computeLocalAABB()
    return shape


def _world_z_range(geometry: coal.CollisionGeometry, X_WG: pin.SE3) -> tuple[float, float]:
    """The lowest and highest z [m] of the geometry's local bounding box (margin included) posed at X_WG."""
    box = geometry.aabb_local
    corners = np.array([[x, y, z] for x in (box.min_[0], box.max_[0]) for y in (box.min_[1], box.max_[1]) for z in (box.min_[2], box.max_[2])])
    z = corners @ X_WG.rotation[2] + X_WG.translation[2]
    return float(z.min()), float(z.max())


class PathChecker:
    """Checks joint paths of `robot` against its known scene and the obstacles set on the checker.
    Holds no simulator; `close()` (or `with`) is kept for the owners that scope it."""

    def __init__(self, robot: RobotInterface, config: PathCheckConfig = PathCheckConfig()):
        self.robot = robot
        self.config = config
        layout = robot.scene.layout
        self._obstacles: dict[str, tuple[_Solid, ...]] = {"floor": _parts(floor_parts(layout)), "table": _parts(table_parts(layout))}
        for name in robot.scene.fixtures:
            self._obstacles[name] = _parts(FIXTURE_PARTS[name](layout))
        self._hulls = _panda_hulls()
        self._self_pairs = _self_collision_pairs() if config.check_self_collision else ()
        self._panda = panda_model()
        self._data = self._panda.model.createData()
        self._arm_q = np.array([self._panda.model.idx_qs[j] for j in self._panda.arm_joint_ids])
        self._convex_shapes: dict[bytes, coal.Convex] = {}  # vertex bytes -> hull
        self._version = 0  # counts changes of the obstacles
        self._scene: _Scene | None = None

    def close(self) -> None:
        self._scene = None

    def __enter__(self) -> PathChecker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def obstacle_names(self) -> tuple[str, ...]:
        """The known scene's obstacles ('floor', 'table', the fixtures), then those set, in order."""
        return tuple(self._obstacles)

    def set_obstacle(self, name: str, vertices_W: np.ndarray) -> None:
        """A static obstacle: the convex hull of vertices_W ((N, 3) [m], world frame), replacing any
        obstacle named `name` (the perceived object, or a released object's proxy where the hand put it)."""
        solid = _Solid(self._convex_shape(vertices_W), pin.SE3.Identity())
        self._obstacles.pop(name, None)
        self._obstacles[name] = (solid,)
        self._version += 1

    def remove_obstacle(self, name: str) -> None:
        """Forget the obstacle `name`; an unknown name raises UnknownObstacle listing the known ones."""
        if name not in self._obstacles:
            raise UnknownObstacle(f"the path checker has no obstacle {name!r} (obstacles: {', '.join(self._obstacles)})")
        del self._obstacles[name]
        self._version += 1

    def check(
        self,
        path: np.ndarray | Sequence[Sequence[float]],
        finger_width_m: float | None = None,
        allowances: Sequence[Allowance] = (),
        attached: AttachedBody | None = None,
        max_step_rad: float | None = None,
    ) -> PathCheckResult:
        """Check the polyline through the rows of `path` (N, 7), densely interpolated.

        finger_width_m: the gripper opening along the path (default: the robot's now).
        max_step_rad: the interpolation step (default: the config's); np.inf checks the rows only
        (a quick screen of a dense path, e.g. a planned line's waypoints).
        """
        step_rad = self.config.max_step_rad if max_step_rad is None else max_step_rad
        q_path = np.atleast_2d(np.asarray(path, dtype=float))
        scene = self._scene_for(attached)
        waypoints, fractions, configurations = self._interpolate(q_path, step_rad, self._width(finger_width_m))
        model, data, geometry, geometry_data = self._panda.model, self._data, scene.geometry_model, scene.geometry_data
        for index, q in enumerate(configurations):
            if pin.computeCollisions(model, data, geometry, geometry_data, q, True):
                hits = self._collisions_now(scene, int(waypoints[index]), float(fractions[index]), allowances)
                if hits:
                    return PathCheckResult(tuple(hits), index + 1)
        return PathCheckResult((), len(configurations))

    def check_or_raise(self, path: np.ndarray, **kwargs: object) -> PathCheckResult:
        """`check`, raising PathInCollision for a colliding path."""
        result = self.check(path, **kwargs)
        if not result.collision_free:
            raise PathInCollision(result)
        return result

    def highest_obstacle_point_m(self, attached: AttachedBody | None = None) -> float:
        """The top of the highest obstacle (axis-aligned bounds), the held object's name excluded [m]."""
        return max(
            _world_z_range(solid.geometry, solid.X_WP)[1]
            for name, solids in self._obstacles.items()
            if attached is None or name != attached.body
            for solid in solids
        )

    def lowest_held_point_m(self, q: np.ndarray, finger_width_m: float | None = None, attached: AttachedBody | None = None) -> float:
        """The lowest point of the hand, the fingers and the held object at q (axis-aligned bounds) [m]."""
        scene = self._scene_for(attached)
        q_full = self._panda.full_configuration(np.asarray(q, dtype=float), self._width(finger_width_m))
        pin.updateGeometryPlacements(self._panda.model, self._data, scene.geometry_model, scene.geometry_data, q_full)
        objects, placements = scene.geometry_model.geometryObjects, scene.geometry_data.oMg
        return min(_world_z_range(objects[i].geometry, placements[i])[0] for i in scene.holding)

    def _width(self, finger_width_m: float | None) -> float:
        """The finger opening to check with, clipped to the gripper's range [m]."""
        width = self.robot.gripper_width() if finger_width_m is None else finger_width_m
        return min(max(float(width), 0.0), 2 * FINGER_MAX_OPENING_M)

    def _convex_shape(self, vertices: np.ndarray) -> coal.Convex:
        """The hull shape of the points, made once per vertex set."""
        vertices = np.ascontiguousarray(vertices, dtype=float).reshape(-1, 3)
        key = vertices.tobytes()
        if key not in self._convex_shapes:
            self._convex_shapes[key] = _convex_hull(vertices)
        return self._convex_shapes[key]

    def _scene_for(self, attached: AttachedBody | None) -> _Scene:
        """The geometry model of the obstacles now and the held object, rebuilt only when they changed."""
        held = None
        if attached is not None:
            held = (attached.body, np.asarray(attached.X_HO, dtype=float).tobytes(), np.ascontiguousarray(attached.vertices_O, dtype=float).tobytes())
        key = (self._version, held)
        if self._scene is None or self._scene.key != key:
            self._scene = self._build_scene(key, attached)
        return self._scene

    def _build_scene(self, key: tuple, attached: AttachedBody | None) -> _Scene:
        """Pairs: every checked link with every obstacle piece (margin_m), the held object with every
        obstacle piece (margin_m) and the links that do not hold it (touching), and the self-collision
        pairs (touching); an obstacle of the held object's name is left out."""
        hulls, margin = self._hulls, self.config.margin_m
        geometry = pin.GeometryModel()
        links = [geometry.addGeometryObject(link) for link in hulls.geometryObjects]
        names = [_link_name(hulls, i) for i in links]
        labels: list[_PairLabel] = []
        margins: list[float] = []

        def pair(a: int, b: int, label: _PairLabel, security_margin_m: float) -> None:
            geometry.addCollisionPair(pin.CollisionPair(a, b))
            labels.append(label)
            margins.append(security_margin_m)

        holding = [i for i in links if names[i] in HOLDING_LINKS]
        held = None
        if attached is not None:
            hand = self._panda.model.frames[self._panda.frame_id(HAND_FRAME)]
            X_JO = hand.placement * pin.SE3(np.asarray(attached.X_HO, dtype=float))
            proxy = pin.GeometryObject(ATTACHED, hand.parentJoint, self._panda.frame_id(HAND_FRAME), X_JO, self._convex_shape(attached.vertices_O))
            held = geometry.addGeometryObject(proxy)
            holding.append(held)
        for name, solids in self._obstacles.items():
            if attached is not None and name == attached.body:
                continue
            for k, solid in enumerate(solids):
                piece = geometry.addGeometryObject(pin.GeometryObject(f"{name}/{k}", 0, 0, solid.X_WP, solid.geometry))
                for i in links:
                    if names[i] != BASE_LINK:
                        pair(i, piece, _PairLabel(names[i], name, True), margin)
                if held is not None:
                    pair(held, piece, _PairLabel(ATTACHED, name, True), margin)
        if held is not None:
            for i in links:
                if names[i] not in HOLDING_LINKS:
                    pair(held, i, _PairLabel(ATTACHED, SELF + names[i], False), 0.0)
        for a, b in self._self_pairs:
            pair(a, b, _PairLabel(names[a], SELF + names[b], False), 0.0)
        data = pin.GeometryData(geometry)
        for request, security_margin_m in zip(data.collisionRequests, margins):
            request.security_margin = security_margin_m
        return _Scene(key, geometry, data, tuple(labels), tuple(holding))

    def _interpolate(self, q_path: np.ndarray, step_rad: float, width_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The configurations to check along the polyline through the rows of q_path, no joint moving more
        than step_rad between two: the first row, then each segment's steps up to its end (a single row:
        itself). Returns, per configuration, the segment (waypoint) it lies on, the fraction of the path's
        joint-space length covered there (1.0 for a single row), and Pinocchio's configuration (M, nq)
        with the fingers at width_m."""
        if len(q_path) == 1:
            return np.zeros(1, dtype=int), np.ones(1), self._panda.full_configuration(q_path[0], width_m)[None]
        deltas = np.diff(q_path, axis=0)
        steps = np.maximum(1, np.ceil(np.abs(deltas).max(axis=1) / step_rad)).astype(int)
        steps[0] += 1  # the first segment starts with its first row (step 0)
        waypoints = np.repeat(np.arange(len(steps)), steps)
        k = np.arange(len(waypoints)) - np.repeat(np.cumsum(steps) - steps, steps) + 1
        k[: steps[0]] -= 1
        steps[0] -= 1
        t = k / steps[waypoints]
        q_arm = q_path[waypoints] + t[:, None] * deltas[waypoints]
        lengths = np.abs(deltas).sum(axis=1)
        fractions = (np.cumsum(lengths)[waypoints] - lengths[waypoints] * (1.0 - t)) / (float(lengths.sum()) or 1.0)
        configurations = np.tile(self._panda.full_configuration(q_path[0], width_m), (len(q_arm), 1))
        configurations[:, self._arm_q] = q_arm
        return waypoints, fractions, configurations

    def _collisions_now(self, scene: _Scene, waypoint: int, fraction: float, allowances: Sequence[Allowance]) -> list[Collision]:
        """Every pair in collision at the configuration just placed, less the allowed ones, with its distance."""
        geometry, data = scene.geometry_model, scene.geometry_data
        pin.computeCollisions(geometry, data, False)

        def allowed(label: _PairLabel) -> bool:
            return label.allowable and any(
                a.body == label.body
                and (a.links is None or label.link in a.links)
                and a.from_fraction - 1e-9 <= fraction <= a.until_fraction + 1e-9
                for a in allowances
            )

        hits = []
        for index, (label, result) in enumerate(zip(scene.labels, data.collisionResults)):
            if result.isCollision() and not allowed(label):
                distance_m = pin.computeDistance(geometry, data, index).min_distance
                hits.append(Collision(waypoint, fraction, label.link, label.body, float(distance_m)))
        return _dedupe(hits)


def _dedupe(hits: list[Collision]) -> list[Collision]:
    """One collision per (link, body): the deepest."""
    best: dict[tuple[str, str], Collision] = {}
    for h in hits:
        key = (h.link, h.body)
        if key not in best or h.distance_m < best[key].distance_m:
            best[key] = h
    return sorted(best.values(), key=lambda h: h.distance_m)
