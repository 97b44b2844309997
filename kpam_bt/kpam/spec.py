"""The kPAM spec: which keypoints a task uses, its costs and constraints on them, and its approach.

Every term acts on the keypoints after the action, q = T_action p (paper, Sec. 3.2). Geometric
data (targets, plane normals, target axes) is given in one named frame per term (``world`` or a
fixture frame such as ``rack/peg_tip``, see `kpam_bt.world.layout.fixture_frames`) and is
resolved to the world frame when a problem is built, so moving a fixture moves the term.

Costs (summed, each weighted):
  point_to_point   w ||q_k - c||^2                               (paper eq. 6)
  point_to_plane   w sum_k (n . q_k - b)^2                        (paper eq. 8)
  axis_alignment   w (1 - <t, R a>)^2, a = unit(p_to - p_from)    (paper eq. 2)
Constraints:
  point_to_point   ||q_k - c|| <= tolerance_m (0: equality, paper eq. 1)
  half_space       n . q_k <= b for the listed keypoints or ``all`` (paper eq. 7)
  relative_position n . (q_k - q_ref) <= b (one keypoint relative to another)
  axis_alignment   <t, R a> >= 1 - tolerance
  axis_parallel    |<t, R a>| >= 1 - tolerance
  axis_orthogonal  |<t, R a>| <= tolerance
A plane is {n . x = b} with ``normal`` n (normalised on load) and ``offset_m`` b, in its frame.

Frames. A term's ``frame`` (and the approach's) defaults to ``world``, with one rule that keeps a
forgotten ``frame`` from going unnoticed: in a spec where some term or the approach names a
fixture frame, every term that places a point or a plane (``point_to_point``, ``point_to_plane``,
``half_space``) must name its frame, ``frame: world`` included; leaving it out is an error.
Directions (the axis terms, ``relative_position``, the approach) may still leave it out: a
direction in ``world`` is one relative to gravity, which does not move with a fixture.

Every number is a YAML number (not a boolean, not a string), finite and small enough to be a
float; every name is a string.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection, Mapping
from dataclasses import MISSING, dataclass, fields
from typing import Any, ClassVar

from kpam_bt.errors import choices
from kpam_bt.inputs import number_problem, shown

Vec3 = tuple[float, float, float]
MAX_LENGTH_M = 10.0  # no length or coordinate in a spec is larger: the cell is 2 m across
MAX_WEIGHT = 1e6  # a cost weight beyond this swamps every other term (and overflows squared)


@dataclass(frozen=True)
class Term:
    """One cost or constraint; `where` is its place in the spec, e.g. ``costs[2]``."""

    kind: ClassVar[str]
    where: str

    @property
    def keypoints_used(self) -> tuple[str, ...]:
        """Every keypoint the term reads, in order."""
        names: list[str] = []
        for name in ("keypoint", "relative_to"):
            if hasattr(self, name):
                names.append(getattr(self, name))
        for name in ("keypoints", "axis"):
            if hasattr(self, name):
                names.extend(getattr(self, name))
        return tuple(names)

    def describe(self) -> str:
        """``costs[2] (point_to_point top_center)``: how messages name the term."""
        return f"{self.where} ({self.kind} {', '.join(self.keypoints_used)})"


@dataclass(frozen=True)
class PointToPoint(Term):
    kind: ClassVar[str] = "point_to_point"
    keypoint: str
    target: Vec3  # [m] in `frame`
    frame: str = "world"
    weight: float = 1.0  # costs only: [cost] / [m^2]
    tolerance_m: float = 0.0  # constraints only


@dataclass(frozen=True)
class PointToPlane(Term):
    kind: ClassVar[str] = "point_to_plane"
    keypoints: tuple[str, ...]
    normal: Vec3
    offset_m: float = 0.0
    frame: str = "world"
    weight: float = 1.0  # [cost] / [m^2]


@dataclass(frozen=True)
class HalfSpace(Term):
    kind: ClassVar[str] = "half_space"
    keypoints: tuple[str, ...]
    normal: Vec3
    offset_m: float = 0.0
    frame: str = "world"


@dataclass(frozen=True)
class RelativePosition(Term):
    kind: ClassVar[str] = "relative_position"
    keypoint: str
    relative_to: str
    normal: Vec3
    offset_m: float = 0.0
    frame: str = "world"


@dataclass(frozen=True)
class AxisAlignment(Term):
    kind: ClassVar[str] = "axis_alignment"
    axis: tuple[str, str]  # (from, to) keypoints
    target_axis: Vec3
    frame: str = "world"
    weight: float = 1.0  # costs only, dimensionless
    tolerance: float = 0.0  # constraints only: <t, R a> >= 1 - tolerance, must be > 0


@dataclass(frozen=True)
class AxisParallel(Term):
    kind: ClassVar[str] = "axis_parallel"
    axis: tuple[str, str]
    target_axis: Vec3
    tolerance: float  # |<t, R a>| >= 1 - tolerance, must be > 0
    frame: str = "world"


@dataclass(frozen=True)
class AxisOrthogonal(Term):
    kind: ClassVar[str] = "axis_orthogonal"
    axis: tuple[str, str]
    target_axis: Vec3
    tolerance: float = 0.0  # |<t, R a>| <= tolerance
    frame: str = "world"


@dataclass(frozen=True)
class Approach:
    """The pre-place offset: T_approach is T_action moved `distance_m` along `direction` (in `frame`).

    `direction` points the way the object moves away from its target (out along the peg, up
    from a shelf); the place motion goes from T_approach back to T_action in a straight line.
    """

    direction: Vec3
    distance_m: float
    frame: str = "world"


@dataclass(frozen=True)
class KpamSpec:
    category: str
    keypoints: tuple[str, ...]
    costs: tuple[Term, ...]
    constraints: tuple[Term, ...]
    approach: Approach | None = None

    @property
    def terms(self) -> tuple[Term, ...]:
        return self.costs + self.constraints


COST_KINDS: dict[str, type[Term]] = {t.kind: t for t in (PointToPoint, PointToPlane, AxisAlignment)}
CONSTRAINT_KINDS: dict[str, type[Term]] = {
    t.kind: t for t in (PointToPoint, HalfSpace, RelativePosition, AxisAlignment, AxisParallel, AxisOrthogonal)
}
# Terms that place a point or a plane, whose frame must be named in a spec that names a fixture frame.
_PLACING_KINDS = (PointToPoint, PointToPlane, HalfSpace)
_COST_ONLY_FIELDS = {"weight"}
_CONSTRAINT_ONLY_FIELDS = {"tolerance_m", "tolerance"}


class _Problems:
    """Collects every problem in a file, each as ``<file>: <path>: <message>``."""

    def __init__(self, source: str):
        self.source = source
        self.items: list[str] = []

    def add(self, path: str, message: str) -> None:
        self.items.append(f"{self.source}: {path}: {message}")


class _Checker:
    """Parses one spec mapping, recording problems instead of stopping at the first."""

    def __init__(
        self,
        problems: _Problems,
        category: str,
        category_keypoints: Collection[str],
        frame_names: Collection[str],
        path_prefix: str,
    ):
        self.problems = problems
        self.category = category
        self.category_keypoints = tuple(category_keypoints)
        self.frame_names = tuple(frame_names)
        self.prefix = path_prefix
        self.spec_keypoints: tuple[str, ...] = ()
        self.fixture_frames_named: set[str] = set()  # frames other than world that a record names
        self.frameless_placing: list[str] = []  # paths of point and plane terms that leave `frame` out

    def path(self, *parts: object) -> str:
        joined = ".".join(str(part) for part in parts)
        return self.prefix + joined if self.prefix else joined

    # -- scalar and vector fields ---------------------------------------------------------------

    def number(self, path: str, value: Any, minimum: float | None = None, strict: bool = False,
               maximum: float | None = None) -> float | None:
        problem = number_problem(value)
        if problem:
            self.problems.add(path, problem)
            return None
        if minimum is not None and (value <= minimum if strict else value < minimum):
            self.problems.add(path, f"{shown(value)} must be {'>' if strict else '>='} {minimum}")
            return None
        if maximum is not None and value >= maximum:
            self.problems.add(path, f"{shown(value)} must be < {maximum}")
            return None
        return float(value)

    def length(self, path: str, value: Any, minimum: float | None = None) -> float | None:
        """A length or coordinate [m]: a number no larger than MAX_LENGTH_M."""
        number = self.number(path, value, minimum=minimum)
        if number is not None and abs(number) > MAX_LENGTH_M:
            self.problems.add(path, f"{shown(value)} is more than {MAX_LENGTH_M:g} m: lengths are in metres "
                                    f"(the cell is 2 m across)")
            return None
        return number

    def vector(self, path: str, value: Any, unit: bool = False) -> Vec3 | None:
        """A point [m] in the term's frame, or with `unit` a direction (any non-zero length, normalised)."""
        if not isinstance(value, list | tuple) or len(value) != 3:
            self.problems.add(path, f"{shown(value)} is not a list of 3 numbers [x, y, z]")
            return None
        parse = self.number if unit else self.length
        numbers = [parse(f"{path}[{i}]", v) for i, v in enumerate(value)]
        if any(n is None for n in numbers):
            return None
        if unit:
            largest = max(abs(n) for n in numbers)
            if largest < 1e-9:
                self.problems.add(path, f"{shown(value)} is a zero vector; a direction must have non-zero length")
                return None
            scaled = [n / largest for n in numbers]  # first, so that 1e200 squared does not overflow
            norm = math.sqrt(sum(n * n for n in scaled))
            numbers = [n / norm for n in scaled]
        return (numbers[0], numbers[1], numbers[2])

    def weight(self, path: str, value: Any) -> float | None:
        number = self.number(path, value, minimum=0.0, strict=True)
        if number is not None and number > MAX_WEIGHT:
            self.problems.add(path, f"{shown(value)} is more than {MAX_WEIGHT:g}, which swamps every other term")
            return None
        return number

    def frame(self, path: str, value: Any) -> str | None:
        if not isinstance(value, str) or value not in self.frame_names:
            self.problems.add(path, f"{shown(value)} is not a frame of the cell {choices(self.frame_names)}")
            return None
        if value != "world":
            self.fixture_frames_named.add(value)
        return value

    def keypoint(self, path: str, value: Any) -> str | None:
        if not isinstance(value, str) or value not in self.category_keypoints:
            self.problems.add(
                path, f"{shown(value)} is not a keypoint of {self.category} {choices(self.category_keypoints)}"
            )
            return None
        if self.spec_keypoints and value not in self.spec_keypoints:
            self.problems.add(path, f"{shown(value)} is not listed in keypoints {choices(self.spec_keypoints)}")
            return None
        return value

    def keypoint_list(self, path: str, value: Any) -> tuple[str, ...] | None:
        if value == "all":
            return self.spec_keypoints
        if isinstance(value, str):
            value = [value]
        if not isinstance(value, list | tuple) or not value:
            self.problems.add(path, f"{shown(value)} is not a non-empty list of keypoint names or 'all'")
            return None
        names = [self.keypoint(f"{path}[{i}]", v) for i, v in enumerate(value)]
        return None if any(n is None for n in names) else tuple(names)

    def axis(self, path: str, value: Any) -> tuple[str, str] | None:
        if not isinstance(value, list | tuple) or len(value) != 2:
            self.problems.add(path, f"{shown(value)} is not a pair of keypoints [from, to]")
            return None
        start, end = self.keypoint(f"{path}[0]", value[0]), self.keypoint(f"{path}[1]", value[1])
        if start is None or end is None:
            return None
        if start == end:
            self.problems.add(path, f"{shown(value)} uses one keypoint twice; an axis needs two different keypoints")
            return None
        return (start, end)

    def field_value(self, path: str, name: str, value: Any, term_type: type[Term]) -> Any:
        parsers: dict[str, Callable[[str, Any], Any]] = {
            "keypoint": self.keypoint,
            "relative_to": self.keypoint,
            "keypoints": self.keypoint_list,
            "axis": self.axis,
            "target": self.vector,
            "normal": lambda p, v: self.vector(p, v, unit=True),
            "target_axis": lambda p, v: self.vector(p, v, unit=True),
            "direction": lambda p, v: self.vector(p, v, unit=True),
            "offset_m": self.length,
            "frame": self.frame,
            "weight": self.weight,
            "tolerance_m": lambda p, v: self.length(p, v, minimum=0.0),
            "distance_m": lambda p, v: self.length(p, v, minimum=0.0),
        }
        if name == "tolerance":
            # dot >= 1 - tol has no interior when tol = 0; orthogonality (|dot| <= tol) allows 0.
            strict = term_type is not AxisOrthogonal
            return self.number(path, value, minimum=0.0, strict=strict, maximum=1.0)
        return parsers[name](path, value)

    # -- structures -----------------------------------------------------------------------------

    def record(self, path: str, value: Any, cls: type, allowed: Collection[str], **fixed: Any) -> Any:
        """Build dataclass `cls` from mapping `value`, checking keys: unknown, missing, bad values."""
        if not isinstance(value, Mapping):
            self.problems.add(path, f"{shown(value)} is not a mapping")
            return None
        if cls in _PLACING_KINDS and "frame" not in value:
            self.frameless_placing.append(path)
        ok = True
        for key in value:
            if key not in allowed and key != "type":
                self.problems.add(f"{path}.{key}", f"unknown field {choices(allowed)}")
                ok = False
        kwargs: dict[str, Any] = dict(fixed)
        for spec_field in fields(cls):
            name = spec_field.name
            if name in fixed or name not in allowed:
                continue
            if name not in value:
                if spec_field.default is MISSING:
                    self.problems.add(f"{path}.{name}", "missing (required)")
                    ok = False
                continue
            parsed = self.field_value(f"{path}.{name}", name, value[name], cls)
            ok = ok and parsed is not None
            kwargs[name] = parsed
        return cls(**kwargs) if ok else None

    def term(self, section: str, index: int, value: Any) -> Term | None:
        where = f"{section}[{index}]"
        path = self.path(where)
        kinds = COST_KINDS if section == "costs" else CONSTRAINT_KINDS
        kind = value.get("type") if isinstance(value, Mapping) else None
        if not isinstance(kind, str) or kind not in kinds:
            self.problems.add(f"{path}.type", f"{shown(kind)} is not a {section[:-1]} type {choices(kinds)}")
            return None
        cls = kinds[kind]
        excluded = _CONSTRAINT_ONLY_FIELDS if section == "costs" else _COST_ONLY_FIELDS
        allowed = [f.name for f in fields(cls) if f.name != "where" and f.name not in excluded]
        return self.record(path, value, cls, allowed, where=where)

    def spec(self, data: Mapping[str, Any]) -> KpamSpec | None:
        known = ("keypoints", "costs", "constraints", "approach")
        for key in data:
            if key not in known:
                self.problems.add(self.path(key), f"unknown field {choices(known)}")
        before = len(self.problems.items)
        listed = data.get("keypoints")
        if listed is None:
            self.problems.add(self.path("keypoints"), f"missing (required) {choices(self.category_keypoints)}")
        else:
            names = self.category_keypoints if listed == "all" else self.keypoint_list(self.path("keypoints"), listed)
            if names is not None and len(set(names)) != len(names):
                self.problems.add(self.path("keypoints"), f"{shown(list(names))} names a keypoint twice")
            self.spec_keypoints = tuple(dict.fromkeys(names or ()))
        sections: dict[str, tuple[Term, ...]] = {}
        for section in ("costs", "constraints"):
            items = data.get(section, [])
            if not isinstance(items, list | tuple):
                self.problems.add(self.path(section), f"{shown(items)} is not a list of terms")
                items = []
            sections[section] = tuple(self.term(section, i, item) for i, item in enumerate(items))
        if not sections["costs"] and not sections["constraints"]:
            self.problems.add(self.path("costs"), "the spec has no costs and no constraints")
        approach = None
        if data.get("approach") is not None:
            approach = self.record(
                self.path("approach"), data["approach"], Approach, ("direction", "distance_m", "frame")
            )
        if self.fixture_frames_named:
            for path in self.frameless_placing:
                self.problems.add(
                    f"{path}.frame",
                    f"missing: this spec uses the fixture frames {', '.join(sorted(self.fixture_frames_named))}, so "
                    f"a point or plane term must name its frame (frame: world for the world frame) "
                    f"{choices(self.frame_names)}",
                )
        if len(self.problems.items) > before:
            return None
        return KpamSpec(self.category, self.spec_keypoints, sections["costs"], sections["constraints"], approach)


def parse_spec(
    data: Any,
    *,
    category: str,
    category_keypoints: Collection[str],
    frame_names: Collection[str],
    source: str,
    path_prefix: str = "",
) -> tuple[KpamSpec | None, list[str]]:
    """Parse and validate a kPAM mapping; returns the spec (None if invalid) and every problem found.

    `source` is the file name problems start with; `path_prefix` (e.g. ``kpam.``) is prepended to
    each field path. The caller raises `SpecError` with the problems, together with its own.
    """
    problems = _Problems(source)
    if not isinstance(data, Mapping):
        problems.add(path_prefix.rstrip(".") or "kpam", f"{shown(data)} is not a mapping")
        return None, problems.items
    checker = _Checker(problems, category, category_keypoints, frame_names, path_prefix)
    return checker.spec(data), problems.items
