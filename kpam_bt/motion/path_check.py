"""Collision checking of joint paths against what the robot knows of the scene, before anything moves.

The checker keeps its own pybullet DIRECT client with the robot's model (the Panda URDF) and the
obstacles the robot knows of, never the simulator's bodies:

- the known static scene (`robot.scene`): the floor, the table and the named fixtures, built from
  the layout by kpam_bt.world.fixtures (pure geometry of the layout's numbers);
- obstacles perception gave it (`set_obstacle`): static convex hulls in the world frame, e.g. the
  object where its segmented cloud was seen (kpam_bt.motion.obstacles.perceived_hull_W), or a
  released object's proxy where the hand put it. They stay where they were set until set again
  or removed: the checker never reads where anything really is.

Checking moves only the checker's own bodies, so it never disturbs the running robot (usable
mid-tick and from any skill); the one thing it asks the robot is its gripper width, when the caller
gives none.

For every configuration of a densely interpolated path (no joint moving more than max_step_rad
between two checked configurations), getClosestPoints finds robot links closer than margin_m to an
obstacle, and, with `check_self_collision`, pairs of robot links (three or more links apart in the
chain) that penetrate. A held object (`AttachedBody`) is the convex proxy of what perception saw of
it, carried with the hand: it must itself clear the obstacles and the arm, and an obstacle of its
name (where it was seen before the grasp) is ignored while it is held. The Panda's fixed base
(panda_link0) stands on the table and is not checked. Allowances tolerate chosen link-obstacle
contacts over a stretch of the path (the fingers on the object at the final grasp configuration).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pybullet as p
from scipy.spatial import ConvexHull, QhullError

from kpam_bt.errors import KpamBtError
from kpam_bt.robot_interface import RobotInterface
from kpam_bt.transforms import to_pos_quat
from kpam_bt.world.fixtures import create_fixture, create_floor, create_table
from kpam_bt.world.robot import FINGER_JOINTS, HAND_LINK, Robot

ATTACHED = "attached"  # the link name under which a held object's collisions are reported
HOLDING_LINKS = (HAND_LINK, *FINGER_JOINTS)  # robot links a held object may touch
PARKED_W = (0.0, 0.0, -10.0)  # where a held object's proxy waits, far below the floor, between checks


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
    """Checks joint paths of `robot` against its known scene and the obstacles set on the checker.
    Owns a pybullet DIRECT client; `close()` it (or use `with`)."""

    def __init__(self, robot: RobotInterface, config: PathCheckConfig = PathCheckConfig()):
        self.robot = robot
        self.config = config
        client = p.connect(p.DIRECT)
        self._client = client
        self._robot = Robot.load(client)
        layout = robot.scene.layout
        self._obstacles: dict[str, int] = {"floor": create_floor(client, layout), "table": create_table(client, layout)}
        for name in robot.scene.fixtures:
            self._obstacles[name] = create_fixture(client, name, layout)
        self._self_pairs = _self_collision_pairs(self._robot) if config.check_self_collision else []
        self._convex_shapes: dict[bytes, int] = {}  # vertex bytes -> collision shape
        self._proxies: dict[bytes, int] = {}  # vertex bytes -> the body carrying a held object's proxy

    def close(self) -> None:
        if self._client >= 0:
            p.disconnect(physicsClientId=self._client)
            self._client = -1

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
        body = p.createMultiBody(0.0, self._convex_shape(vertices_W), physicsClientId=self._client)
        if name in self._obstacles:
            p.removeBody(self._obstacles.pop(name), physicsClientId=self._client)
        self._obstacles[name] = body

    def remove_obstacle(self, name: str) -> None:
        """Forget the obstacle `name`; an unknown name raises UnknownObstacle listing the known ones."""
        if name not in self._obstacles:
            raise UnknownObstacle(f"the path checker has no obstacle {name!r} (obstacles: {', '.join(self._obstacles)})")
        p.removeBody(self._obstacles.pop(name), physicsClientId=self._client)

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
        self._robot.set_gripper_width(self.robot.gripper_width() if finger_width_m is None else finger_width_m)
        proxy = self._proxy(attached)
        obstacles = self._obstacles_except(attached)
        lengths = np.abs(np.diff(q_path, axis=0)).sum(axis=1)
        total = float(lengths.sum()) or 1.0
        done = 0.0
        checked = 0
        for waypoint, (q_from, q_to) in enumerate(self._segments(q_path)):
            n = max(1, math.ceil(float(np.max(np.abs(q_to - q_from))) / step_rad))
            first = 0 if waypoint == 0 else 1
            for k in range(first, n + 1):
                fraction = (done + lengths[waypoint] * k / n) / total if len(q_path) > 1 else 1.0
                self._pose(q_from + (q_to - q_from) * k / n, attached, proxy)
                checked += 1
                hits = self._collisions_now(waypoint, fraction, obstacles, proxy, allowances)
                if hits:
                    return PathCheckResult(tuple(hits), checked)
            done += lengths[waypoint] if len(q_path) > 1 else 0.0
        return PathCheckResult((), checked)

    def check_or_raise(self, path: np.ndarray, **kwargs: object) -> PathCheckResult:
        """`check`, raising PathInCollision for a colliding path."""
        result = self.check(path, **kwargs)
        if not result.collision_free:
            raise PathInCollision(result)
        return result

    def highest_obstacle_point_m(self, attached: AttachedBody | None = None) -> float:
        """The top of the highest obstacle (axis-aligned bounds), the held object's name excluded [m]."""
        client = self._client
        return max(p.getAABB(body, physicsClientId=client)[1][2] for body in self._obstacles_except(attached).values())

    def lowest_held_point_m(self, q: np.ndarray, finger_width_m: float | None = None, attached: AttachedBody | None = None) -> float:
        """The lowest point of the hand, the fingers and the held object at q (axis-aligned bounds) [m]."""
        self._robot.set_gripper_width(self.robot.gripper_width() if finger_width_m is None else finger_width_m)
        proxy = self._proxy(attached)
        self._pose(np.asarray(q, dtype=float), attached, proxy)
        client, robot = self._client, self._robot.body
        bounds = [p.getAABB(robot, link, physicsClientId=client) for link in HOLDING_LINKS]
        if proxy is not None:
            bounds.append(p.getAABB(proxy, physicsClientId=client))
        return min(b[0][2] for b in bounds)

    def _convex_shape(self, vertices: np.ndarray) -> int:
        """The convex collision shape of the points' hull, made once per vertex set."""
        vertices = np.ascontiguousarray(vertices, dtype=float).reshape(-1, 3)
        key = vertices.tobytes()
        if key not in self._convex_shapes:
            if len(vertices) < 4 or not np.all(np.isfinite(vertices)):
                raise KpamBtError(f"a convex obstacle needs at least 4 finite vertices, got {len(vertices)} rows")
            try:
                hull = vertices[ConvexHull(vertices).vertices]  # pybullet's hull of every point costs every query
            except QhullError:  # flat or tiny: pybullet still makes a convex shape of the points
                hull = vertices
            self._convex_shapes[key] = p.createCollisionShape(p.GEOM_MESH, vertices=hull.tolist(), physicsClientId=self._client)
        return self._convex_shapes[key]

    def _proxy(self, attached: AttachedBody | None) -> int | None:
        """The body carrying the held object's proxy (its base frame is O), made once per vertex set."""
        if attached is None:
            return None
        key = np.ascontiguousarray(attached.vertices_O, dtype=float).tobytes()
        if key not in self._proxies:
            shape = self._convex_shape(attached.vertices_O)
            self._proxies[key] = p.createMultiBody(0.0, shape, basePosition=PARKED_W, physicsClientId=self._client)
        return self._proxies[key]

    def _obstacles_except(self, attached: AttachedBody | None) -> dict[str, int]:
        """Every obstacle but the one the held object stands for."""
        return {name: body for name, body in self._obstacles.items() if attached is None or name != attached.body}

    def _pose(self, q: np.ndarray, attached: AttachedBody | None, proxy: int | None) -> None:
        """Put the robot at q and the held object's proxy where the hand carries it."""
        self._robot.set_q(q)
        if attached is not None:
            X_WO = self._robot.X_WL(HAND_LINK) @ attached.X_HO
            p.resetBasePositionAndOrientation(proxy, *to_pos_quat(X_WO), physicsClientId=self._client)

    def _segments(self, q_path: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        if len(q_path) == 1:
            return [(q_path[0], q_path[0])]
        return list(zip(q_path[:-1], q_path[1:]))

    def _collisions_now(
        self,
        waypoint: int,
        fraction: float,
        obstacles: dict[str, int],
        proxy: int | None,
        allowances: Sequence[Allowance],
    ) -> list[Collision]:
        client, robot = self._client, self._robot
        names = robot.link_names
        margin = self.config.margin_m
        hits = []

        def allowed(link: str, body: str) -> bool:
            return any(
                a.body == body
                and (a.links is None or link in a.links)
                and a.from_fraction - 1e-9 <= fraction <= a.until_fraction + 1e-9
                for a in allowances
            )

        for name, body in obstacles.items():
            for c in p.getClosestPoints(robot.body, body, margin, physicsClientId=client):
                link = names[c[3]] if c[3] >= 0 else None
                if link is not None and not allowed(link, name):
                    hits.append(Collision(waypoint, fraction, link, name, c[8]))
            if proxy is not None:
                for c in p.getClosestPoints(proxy, body, margin, physicsClientId=client):
                    if not allowed(ATTACHED, name):
                        hits.append(Collision(waypoint, fraction, ATTACHED, name, c[8]))
        if proxy is not None:
            for c in p.getClosestPoints(proxy, robot.body, 0.0, physicsClientId=client):
                if c[4] not in HOLDING_LINKS:  # the hand and the fingers hold it; the arm must stay clear
                    hits.append(Collision(waypoint, fraction, ATTACHED, "self:" + _link_name(robot, c[4]), c[8]))
        for la, lb in self._self_pairs:
            for c in p.getClosestPoints(robot.body, robot.body, 0.0, linkIndexA=la, linkIndexB=lb, physicsClientId=client):
                hits.append(Collision(waypoint, fraction, _link_name(robot, la), "self:" + _link_name(robot, lb), c[8]))
        return _dedupe(hits)


def _dedupe(hits: list[Collision]) -> list[Collision]:
    """One collision per (link, body): the deepest."""
    best: dict[tuple[str, str], Collision] = {}
    for h in hits:
        key = (h.link, h.body)
        if key not in best or h.distance_m < best[key].distance_m:
            best[key] = h
    return sorted(best.values(), key=lambda h: h.distance_m)
