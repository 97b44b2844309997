"""Collision checking of joint paths against the cell, before anything moves.

The checker keeps a mirror of the cell in its own pybullet DIRECT client: the same Panda URDF and
a static copy of every collision shape of the named cell bodies (read back from the live client
with getCollisionShapeData / getMeshData, so boxes, cylinders and convex mesh pieces are exact
copies). Checking moves only the mirror, so it never disturbs the running simulation (no state
save and restore, no contact caches or motor targets touched, usable mid-tick and from any skill),
and `sync()` copies the live poses of the mirrored bodies first, so the object being approached is
where it really is.

For every configuration of a densely interpolated path (no joint moving more than max_step_rad
between two checked configurations), getClosestPoints finds robot links closer than margin_m to an
obstacle, and, with `check_self_collision`, pairs of robot links (three or more links apart in the
chain) that penetrate. A held object (`AttachedBody`) is moved with the hand, so it must itself
clear the obstacles and the arm; it is either a mirrored cell body or, when the caller gives its
vertices, a convex proxy of what perception saw of it (built once per vertex set), which then
stands in for the cell body of that name (the body's own mirrored shapes are ignored). The Panda's fixed base (panda_link0) stands on the table and is
not checked. Allowances tolerate chosen link-body contacts from a point of the path on (the fingers
on the object at the final grasp configuration).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pybullet as p

from kpam_bt.errors import KpamBtError
from kpam_bt.transforms import from_pos_quat, to_pos_quat
from kpam_bt.world.robot import FINGER_JOINTS, HAND_LINK, Robot

ATTACHED = "attached"  # the link name under which a held object's collisions are reported
HOLDING_LINKS = (HAND_LINK, *FINGER_JOINTS)  # robot links a held object may touch


class PathInCollision(KpamBtError):
    """A path would collide; `result` says where and with what."""

    def __init__(self, result: PathCheckResult):
        self.result = result
        super().__init__(result.describe())


@dataclass(frozen=True)
class Allowance:
    """Contacts of `body` with the given robot links (ATTACHED for the held object; None: all of them)
    are tolerated where the fraction of the path's joint-space length covered is within
    [from_fraction, until_fraction] (from_fraction=1.0: only at the final configuration, e.g. the
    fingers on the object at the grasp; until_fraction=0.2: a lifted object leaving the table)."""

    body: str
    links: tuple[str, ...] | None = None
    from_fraction: float = 0.0
    until_fraction: float = 1.0


@dataclass(frozen=True, eq=False)
class AttachedBody:
    """A held cell body that moves with the hand: its frame O is at X_HO in the panda_hand frame H.

    vertices_O: None to carry the body's own mirrored collision shapes; else (N, 3) points in O
    whose convex hull is the held object's collision proxy.
    """

    body: str
    X_HO: np.ndarray
    vertices_O: np.ndarray | None = None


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
    body: str  # cell body name, or 'self:<link>' for self collision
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


@dataclass(frozen=True)
class _MirrorShape:
    """One collision shape of a live body, copied into the mirror: X_IS is its pose in the live link's inertial frame I."""

    name: str
    live_body: int
    live_link: int
    X_IS: np.ndarray
    mirror_body: int


def _live_inertial_pose(client: int, body: int, link: int) -> tuple[tuple, tuple]:
    """The live link's inertial frame as pybullet's (position, xyzw quaternion)."""
    if link < 0:
        return p.getBasePositionAndOrientation(body, physicsClientId=client)
    state = p.getLinkState(body, link, computeForwardKinematics=True, physicsClientId=client)
    return state[0], state[1]


def _copy_shape(live: int, mirror: int, body: int, link: int, index: int, entry: tuple) -> tuple[int, np.ndarray]:
    """Create one collision shape of a live body in the mirror client; (shape id, X_IS)."""
    geometry, dims, X_IS = entry[2], entry[3], from_pos_quat(entry[5], entry[6])
    if geometry == p.GEOM_BOX:
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.5 * d for d in dims], physicsClientId=mirror)
    elif geometry == p.GEOM_SPHERE:
        shape = p.createCollisionShape(p.GEOM_SPHERE, radius=dims[0], physicsClientId=mirror)
    elif geometry in (p.GEOM_CYLINDER, p.GEOM_CAPSULE):
        shape = p.createCollisionShape(geometry, height=dims[0], radius=dims[1], physicsClientId=mirror)
    elif geometry == p.GEOM_MESH:
        # getMeshData gives the piece's vertices already in the inertial frame I.
        _, vertices = p.getMeshData(body, link, collisionShapeIndex=index, physicsClientId=live)
        shape = p.createCollisionShape(p.GEOM_MESH, vertices=[list(v) for v in vertices], physicsClientId=mirror)
        X_IS = np.eye(4)
    else:
        raise KpamBtError(f"path check: body {body} link {link} has a collision geometry type {geometry} it cannot copy")
    return shape, X_IS


def _link_name(robot: Robot, link: int) -> str:
    return robot.link_names[link] if link >= 0 else "panda_link0"


def _self_collision_pairs(robot: Robot) -> list[tuple[int, int]]:
    """Robot link pairs three or more joints apart in the chain that do not touch at HOME_Q."""
    client, body = robot.client, robot.body
    parent = {j: p.getJointInfo(body, j, physicsClientId=client)[16] for j in range(len(robot.link_names))}

    def chain(link: int) -> list[int]:
        """The link and its ancestors up to the base (-1)."""
        return [link] if link < 0 else [link] + chain(parent[link])

    links = [j for j in range(-1, len(robot.link_names)) if p.getCollisionShapeData(body, j, physicsClientId=client)]
    pairs = []
    for i, a in enumerate(links):
        for b in links[i + 1 :]:
            common = set(chain(a)) & set(chain(b))
            apart = len(chain(a)) + len(chain(b)) - 2 * len(common)
            if apart >= 3 and not p.getClosestPoints(body, body, 0.0, linkIndexA=a, linkIndexB=b, physicsClientId=client):
                pairs.append((a, b))
    return pairs


class PathChecker:
    """Checks joint paths of `robot` against the cell bodies named in `bodies` (a cell's `bodies`;
    the robot itself is skipped). The bodies are copied when the checker is made: make a new one
    after adding a body to the cell. Owns a pybullet DIRECT client; `close()` it (or use `with`)."""

    def __init__(self, robot: Robot, bodies: Mapping[str, int], config: PathCheckConfig = PathCheckConfig()):
        self.live_robot = robot
        self.live_client = robot.client
        self.config = config
        client = p.connect(p.DIRECT)
        self._client = client
        self._robot = Robot.load(client)
        self._shapes: list[_MirrorShape] = []
        for name, body in bodies.items():
            if body == robot.body:
                continue
            for link in range(-1, p.getNumJoints(body, physicsClientId=self.live_client)):
                entries = p.getCollisionShapeData(body, link, physicsClientId=self.live_client)
                for index, entry in enumerate(entries):
                    shape, X_IS = _copy_shape(self.live_client, client, body, link, index, entry)
                    mirror_body = p.createMultiBody(0.0, shape, physicsClientId=client)
                    self._shapes.append(_MirrorShape(name, body, link, X_IS, mirror_body))
        self._self_pairs = _self_collision_pairs(self._robot) if config.check_self_collision else []
        self._proxies: dict[bytes, _MirrorShape] = {}
        self._X_IS_pos_quat = [to_pos_quat(shape.X_IS) for shape in self._shapes]
        self.sync()

    def close(self) -> None:
        if self._client >= 0:
            p.disconnect(physicsClientId=self._client)
            self._client = -1

    def __enter__(self) -> PathChecker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def sync(self) -> None:
        """Copy the live poses of every mirrored body into the mirror (pybullet's own transform
        maths: this runs before every check, for every convex piece)."""
        for shape, (position_IS, quat_IS) in zip(self._shapes, self._X_IS_pos_quat):
            position, quat = p.multiplyTransforms(
                *_live_inertial_pose(self.live_client, shape.live_body, shape.live_link), position_IS, quat_IS
            )
            p.resetBasePositionAndOrientation(shape.mirror_body, position, quat, physicsClientId=self._client)

    def check(
        self,
        path: np.ndarray | Sequence[Sequence[float]],
        finger_width_m: float | None = None,
        allowances: Sequence[Allowance] = (),
        attached: AttachedBody | None = None,
        max_step_rad: float | None = None,
    ) -> PathCheckResult:
        """Check the polyline through the rows of `path` (N, 7), densely interpolated.

        finger_width_m: the gripper opening along the path (default: the live robot's now).
        max_step_rad: the interpolation step (default: the config's); np.inf checks the rows only
        (a quick screen of a dense path, e.g. a planned line's waypoints).
        """
        step_rad = self.config.max_step_rad if max_step_rad is None else max_step_rad
        self.sync()
        q_path = np.atleast_2d(np.asarray(path, dtype=float))
        width = self.live_robot.gripper_width() if finger_width_m is None else finger_width_m
        self._robot.set_gripper_width(width)
        attached_shapes = self._attached_shapes(attached)
        obstacles = self._obstacles(attached)
        lengths = np.abs(np.diff(q_path, axis=0)).sum(axis=1)
        total = float(lengths.sum()) or 1.0
        done = 0.0
        checked = 0
        for waypoint, (q_from, q_to) in enumerate(self._segments(q_path)):
            n = max(1, math.ceil(float(np.max(np.abs(q_to - q_from))) / step_rad))
            first = 0 if waypoint == 0 else 1
            for k in range(first, n + 1):
                fraction = (done + lengths[waypoint] * k / n) / total if len(q_path) > 1 else 1.0
                self._pose(q_from + (q_to - q_from) * k / n, attached, attached_shapes)
                checked += 1
                hits = self._collisions_now(waypoint, fraction, obstacles, attached_shapes, allowances)
                if hits:
                    return PathCheckResult(tuple(hits), checked)
            done += lengths[waypoint] if len(q_path) > 1 else 0.0
        return PathCheckResult((), checked)

    def highest_obstacle_point_m(self, attached: AttachedBody | None = None) -> float:
        """The top of the highest mirrored obstacle (axis-aligned bounds), the held object excluded [m]."""
        self.sync()
        return max(p.getAABB(s.mirror_body, physicsClientId=self._client)[1][2] for s in self._obstacles(attached))

    def lowest_held_point_m(self, q: np.ndarray, finger_width_m: float | None = None, attached: AttachedBody | None = None) -> float:
        """The lowest point of the hand, the fingers and the held object at q (axis-aligned bounds) [m]."""
        width = self.live_robot.gripper_width() if finger_width_m is None else finger_width_m
        self._robot.set_gripper_width(width)
        shapes = self._attached_shapes(attached)
        self._pose(np.asarray(q, dtype=float), attached, shapes)
        client, robot = self._client, self._robot.body
        bounds = [p.getAABB(robot, link, physicsClientId=client) for link in HOLDING_LINKS]
        bounds += [p.getAABB(s.mirror_body, physicsClientId=client) for s in shapes]
        return min(b[0][2] for b in bounds)

    def _attached_shapes(self, attached: AttachedBody | None) -> list[_MirrorShape]:
        """What moves with the hand: the named body's mirrored shapes, or its proxy."""
        if attached is None:
            return []
        if attached.vertices_O is None:
            return [s for s in self._shapes if s.name == attached.body]
        vertices_O = np.ascontiguousarray(attached.vertices_O, dtype=float)
        key = vertices_O.tobytes()
        if key not in self._proxies:
            vertices = vertices_O.tolist()
            shape = p.createCollisionShape(p.GEOM_MESH, vertices=vertices, physicsClientId=self._client)
            body = p.createMultiBody(0.0, shape, basePosition=[0.0, 0.0, -10.0], physicsClientId=self._client)
            self._proxies[key] = _MirrorShape(attached.body, -1, -1, np.eye(4), body)
        return [self._proxies[key]]

    def _obstacles(self, attached: AttachedBody | None) -> list[_MirrorShape]:
        """Every mirrored shape except the held body's."""
        return [s for s in self._shapes if attached is None or s.name != attached.body]

    def _pose(self, q: np.ndarray, attached: AttachedBody | None, attached_shapes: list[_MirrorShape]) -> None:
        """Put the mirror robot at q and the held object's shapes where the hand carries them."""
        self._robot.set_q(q)
        if attached is None:
            return
        X_WH = self._robot.X_WL(HAND_LINK)
        for s in attached_shapes:
            X_OS = s.X_IS if s.live_body < 0 else self._X_OI(s.live_body) @ s.X_IS  # a proxy's vertices are in O
            X_WS = X_WH @ attached.X_HO @ X_OS
            p.resetBasePositionAndOrientation(s.mirror_body, *to_pos_quat(X_WS), physicsClientId=self._client)

    def check_or_raise(self, path: np.ndarray, **kwargs: object) -> PathCheckResult:
        """`check`, raising PathInCollision for a colliding path."""
        result = self.check(path, **kwargs)
        if not result.collision_free:
            raise PathInCollision(result)
        return result

    def _segments(self, q_path: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        if len(q_path) == 1:
            return [(q_path[0], q_path[0])]
        return list(zip(q_path[:-1], q_path[1:]))

    def _collisions_now(
        self,
        waypoint: int,
        fraction: float,
        obstacles: list[_MirrorShape],
        attached_shapes: list[_MirrorShape],
        allowances: Sequence[Allowance],
    ) -> list[Collision]:
        client, robot = self._client, self._robot
        names = robot.link_names
        hits = []

        def allowed(link: str, body: str) -> bool:
            return any(
                a.body == body
                and (a.links is None or link in a.links)
                and a.from_fraction - 1e-9 <= fraction <= a.until_fraction + 1e-9
                for a in allowances
            )

        for s in obstacles:
            for c in p.getClosestPoints(robot.body, s.mirror_body, self.config.margin_m, physicsClientId=client):
                link = names[c[3]] if c[3] >= 0 else None
                if link is not None and not allowed(link, s.name):
                    hits.append(Collision(waypoint, fraction, link, s.name, c[8]))
            for a in attached_shapes:
                for c in p.getClosestPoints(a.mirror_body, s.mirror_body, self.config.margin_m, physicsClientId=client):
                    if not allowed(ATTACHED, s.name):
                        hits.append(Collision(waypoint, fraction, ATTACHED, s.name, c[8]))
        for a in attached_shapes:
            for c in p.getClosestPoints(a.mirror_body, robot.body, 0.0, physicsClientId=client):
                if c[4] not in HOLDING_LINKS:  # the hand and the fingers hold it; the arm must stay clear
                    hits.append(Collision(waypoint, fraction, ATTACHED, "self:" + _link_name(robot, c[4]), c[8]))
        for la, lb in self._self_pairs:
            for c in p.getClosestPoints(robot.body, robot.body, 0.0, linkIndexA=la, linkIndexB=lb, physicsClientId=client):
                hits.append(Collision(waypoint, fraction, _link_name(robot, la), "self:" + _link_name(robot, lb), c[8]))
        return _dedupe(hits)

    def _X_OI(self, body: int) -> np.ndarray:
        """The live body's inertial frame I in its own frame O (pybullet's base frame offset)."""
        local = p.getDynamicsInfo(body, -1, physicsClientId=self.live_client)
        return from_pos_quat(local[3], local[4])


def _dedupe(hits: list[Collision]) -> list[Collision]:
    """One collision per (link, body): the deepest."""
    best: dict[tuple[str, str], Collision] = {}
    for h in hits:
        key = (h.link, h.body)
        if key not in best or h.distance_m < best[key].distance_m:
            best[key] = h
    return sorted(best.values(), key=lambda h: h.distance_m)
