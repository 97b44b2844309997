"""A kPAM spec compiled against fixture frames into arrays the solver evaluates in one pass.

Every term reduces to rows of one primitive: for a row k,

    f_k(T) = n_k . y_k,   y_k = R x_k + delta_k t,

where x_k is a keypoint (delta_k = 1) or a direction between keypoints (delta_k = 0, unit for
axes), and n_k, b_k are the term's normal and offset resolved in the world frame. Under a left
twist T <- exp(xi) T about a centre c (xi = (v, w)), the derivative is
d f_k / d xi = [delta_k n_k, (y_k - delta_k c) x n_k]. Costs, equalities and inequalities are
blocks of these rows; two constraint kinds combine rows nonlinearly (the norm of a point
error, the absolute value of an axis dot product).

Building resolves frames once; `keypoint_matrix` then takes a caller's keypoints for each solve.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kpam_bt.errors import UserInputError, choices
from kpam_bt.kpam.spec import (
    AxisAlignment,
    AxisOrthogonal,
    AxisParallel,
    HalfSpace,
    KpamSpec,
    PointToPlane,
    PointToPoint,
    RelativePosition,
    Term,
)


class KeypointsError(UserInputError):
    """The keypoints given to a solve are missing, malformed or degenerate."""


@dataclass(frozen=True)
class KpamProblem:
    """A spec with every frame resolved to the world frame (arrays; see the module docstring).

    Rows are stored in blocks, in this order: `n_cost` cost rows (residual sqrt(w) (f - b)),
    `n_eq` equality rows (f - b = 0), `n_ineq` inequality rows (f - b <= 0), `n_norm` triples of
    point rows (||f - b|| <= tol) and `n_abs` axis rows (|f| >= bound).
    """

    spec: KpamSpec
    terms: tuple[Term, ...]  # costs then constraints, as indexed by the *_term arrays
    keypoints: tuple[str, ...]
    select: np.ndarray  # (K, M): x = select @ P, P the (M, 3) keypoints
    unit: np.ndarray  # (K,) bool: x is a direction to normalise
    delta: np.ndarray  # (K,) 1.0 for points, 0.0 for directions
    normal_W: np.ndarray  # (K, 3)
    minus_skew_normal_W: np.ndarray  # (K, 3, 3): -[n_k]x, so that -[n]x a = a x n
    offset_W: np.ndarray  # (K,)
    n_cost: int
    n_eq: int
    n_ineq: int
    n_norm: int
    n_abs: int
    cost_sqrt_weight: np.ndarray  # (n_cost,)
    cost_term: np.ndarray  # (n_cost,) term index of each row
    eq_term: np.ndarray
    ineq_term: np.ndarray
    norm_tol: np.ndarray  # (n_norm,)
    norm_term: np.ndarray
    abs_bound: np.ndarray  # (n_abs,)
    abs_term: np.ndarray
    target_index: np.ndarray  # (n,) keypoint index of each point target, for a rigid fit
    target_W: np.ndarray  # (n, 3)
    target_weight: np.ndarray  # (n,) summing to 1: constraints count 1000 times a unit-weight cost
    target_pinned: np.ndarray  # (n,) bool: the target is an exact point equality (tolerance_m 0)
    axis_targets: tuple[tuple[int, int, np.ndarray], ...]  # (from, to, t_W) to seed rotations
    approach_offset_W: np.ndarray | None  # distance * direction, world frame
    workspace: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @property
    def n_in(self) -> int:
        """Rows of h(T) <= 0: linear, norm and absolute-value inequalities."""
        return self.n_ineq + self.n_norm + self.n_abs


class _RowBuilder:
    def __init__(self, keypoints: tuple[str, ...]):
        self.index = {name: i for i, name in enumerate(keypoints)}
        self.select: list[np.ndarray] = []
        self.unit: list[bool] = []
        self.delta: list[float] = []
        self.normal: list[np.ndarray] = []
        self.offset: list[float] = []

    def add(self, source: dict[str, float], is_point: bool, unit: bool, n_W: np.ndarray, b_W: float) -> int:
        row = np.zeros(len(self.index))
        for name, coefficient in source.items():
            row[self.index[name]] += coefficient
        self.select.append(row)
        self.unit.append(unit)
        self.delta.append(1.0 if is_point else 0.0)
        self.normal.append(np.asarray(n_W, float))
        self.offset.append(float(b_W))
        return len(self.select) - 1


def _plane_W(X_WF: np.ndarray, normal_F, offset_m: float, is_point: bool) -> tuple[np.ndarray, float]:
    """A plane n_F . x_F = b_F in world coordinates; for directions the offset does not move."""
    n_W = X_WF[:3, :3] @ np.asarray(normal_F)
    return n_W, offset_m + (float(n_W @ X_WF[:3, 3]) if is_point else 0.0)


def build_problem(spec: KpamSpec, frames: Mapping[str, np.ndarray]) -> KpamProblem:
    """Compile `spec`, resolving each term's frame in `frames` (name -> X_WF; the caller's scene, e.g.
    `kpam_bt.world.layout.fixture_frames(layout)`)."""
    missing = sorted({t.frame for t in spec.terms if t.frame not in frames})
    if spec.approach is not None and spec.approach.frame not in frames:
        missing.append(spec.approach.frame)
    if missing:
        raise UserInputError(f"frames {', '.join(missing)} are not given {choices(frames)}")
    rows = _RowBuilder(spec.keypoints)
    groups: dict[str, list] = {k: [] for k in ("cost", "eq", "ineq", "norm", "abs")}
    point_targets: list[tuple[int, np.ndarray, float, bool]] = []
    axis_targets: list[tuple[int, int, np.ndarray]] = []
    terms = spec.terms
    for term_index, term in enumerate(terms):
        X_WF = np.asarray(frames[term.frame], float)
        is_cost = term_index < len(spec.costs)
        if isinstance(term, PointToPoint):
            c_W = X_WF[:3, :3] @ np.asarray(term.target) + X_WF[:3, 3]
            ids = [rows.add({term.keypoint: 1.0}, True, False, e, c) for e, c in zip(np.eye(3), c_W)]
            point_targets.append((rows.index[term.keypoint], c_W, term.weight if is_cost else 1e3,
                                  not is_cost and term.tolerance_m == 0.0))
            if is_cost:
                groups["cost"] += [(i, np.sqrt(term.weight), term_index) for i in ids]
            elif term.tolerance_m == 0.0:
                groups["eq"] += [(i, term_index) for i in ids]
            else:
                groups["norm"].append((ids, term.tolerance_m, term_index))
        elif isinstance(term, PointToPlane | HalfSpace):
            n_W, b_W = _plane_W(X_WF, term.normal, term.offset_m, True)
            for name in term.keypoints:
                i = rows.add({name: 1.0}, True, False, n_W, b_W)
                if is_cost:
                    groups["cost"].append((i, np.sqrt(term.weight), term_index))
                else:
                    groups["ineq"].append((i, term_index))
        elif isinstance(term, RelativePosition):
            n_W, b_W = _plane_W(X_WF, term.normal, term.offset_m, False)
            i = rows.add({term.keypoint: 1.0, term.relative_to: -1.0}, False, False, n_W, b_W)
            groups["ineq"].append((i, term_index))
        elif isinstance(term, AxisAlignment | AxisParallel | AxisOrthogonal):
            t_W = X_WF[:3, :3] @ np.asarray(term.target_axis)
            source = {term.axis[1]: 1.0, term.axis[0]: -1.0}
            if not isinstance(term, AxisOrthogonal):
                axis_targets.append((rows.index[term.axis[0]], rows.index[term.axis[1]], t_W))
            if isinstance(term, AxisAlignment) and is_cost:
                # residual <t, R a> - 1: the paper's (1 - <t, R a>)^2 up to sign
                i = rows.add(source, False, True, t_W, 1.0)
                groups["cost"].append((i, np.sqrt(term.weight), term_index))
            elif isinstance(term, AxisAlignment):
                groups["ineq"].append((rows.add(source, False, True, -t_W, -(1.0 - term.tolerance)), term_index))
            elif isinstance(term, AxisParallel):
                groups["abs"].append((rows.add(source, False, True, t_W, 0.0), 1.0 - term.tolerance, term_index))
            elif term.tolerance == 0.0:
                groups["eq"].append((rows.add(source, False, True, t_W, 0.0), term_index))
            else:
                groups["ineq"].append((rows.add(source, False, True, t_W, term.tolerance), term_index))
                groups["ineq"].append((rows.add(source, False, True, -t_W, term.tolerance), term_index))
        else:  # a new Term subclass must be compiled here
            raise TypeError(f"no rows for term kind {term.kind}")

    def column(group: str, position: int, dtype=int) -> np.ndarray:
        return np.array([entry[position] for entry in groups[group]], dtype=dtype)

    norm_rows = np.array([entry[0] for entry in groups["norm"]], dtype=int).reshape(-1, 3)
    order = np.concatenate([column("cost", 0), column("eq", 0), column("ineq", 0), norm_rows.ravel(), column("abs", 0)])
    normals = np.array(rows.normal).reshape(-1, 3)[order]
    weights = np.array([w for _, _, w, _ in point_targets])
    approach_offset = None
    if spec.approach is not None:
        R_WF = np.asarray(frames[spec.approach.frame], float)[:3, :3]
        approach_offset = spec.approach.distance_m * (R_WF @ np.asarray(spec.approach.direction))
    return KpamProblem(
        spec=spec,
        terms=terms,
        keypoints=spec.keypoints,
        select=np.array(rows.select).reshape(-1, len(spec.keypoints))[order],
        unit=np.array(rows.unit, dtype=bool)[order],
        delta=np.array(rows.delta)[order],
        normal_W=normals,
        minus_skew_normal_W=minus_skew(normals),
        offset_W=np.array(rows.offset)[order],
        n_cost=len(groups["cost"]),
        n_eq=len(groups["eq"]),
        n_ineq=len(groups["ineq"]),
        n_norm=len(groups["norm"]),
        n_abs=len(groups["abs"]),
        cost_sqrt_weight=column("cost", 1, float),
        cost_term=column("cost", 2),
        eq_term=column("eq", 1),
        ineq_term=column("ineq", 1),
        norm_tol=column("norm", 1, float),
        norm_term=column("norm", 2),
        abs_bound=column("abs", 1, float),
        abs_term=column("abs", 2),
        target_index=np.array([i for i, _, _, _ in point_targets], dtype=int),
        target_W=np.array([c for _, c, _, _ in point_targets]).reshape(-1, 3),
        target_weight=weights / weights.sum() if len(weights) else weights,
        target_pinned=np.array([pinned for _, _, _, pinned in point_targets], dtype=bool),
        axis_targets=tuple(axis_targets),
        approach_offset_W=approach_offset,
    )


def minus_skew(N: np.ndarray) -> np.ndarray:
    """(K, 3, 3): -[n_k]x for each row n_k of N."""
    S = np.zeros((len(N), 3, 3))
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = N[:, 2], -N[:, 1], N[:, 0]
    return S - S.transpose(0, 2, 1)


def keypoint_matrix(problem: KpamProblem, keypoints_W: Mapping[str, Any]) -> np.ndarray:
    """The (M, 3) world positions of the problem's keypoints, in its order; checks every one."""
    try:
        P = np.array([keypoints_W[name] for name in problem.keypoints], dtype=float)
        # a sum of squares is finite when every entry is (else one is not, or one is above 1e154)
        ok = P.shape == (len(problem.keypoints), 3) and (math.isfinite(np.vdot(P, P)) or bool(np.isfinite(P).all()))
    except (KeyError, ValueError, TypeError):
        ok = False
    if ok:
        return P
    problems = []
    missing = [name for name in problem.keypoints if name not in keypoints_W]
    if missing:
        problems.append(f"keypoints: missing {', '.join(missing)} (the spec uses {', '.join(problem.keypoints)})")
    for name in problem.keypoints:
        if name in keypoints_W:
            try:
                value = np.asarray(keypoints_W[name], dtype=float)
            except (ValueError, TypeError):
                value = np.zeros(0)
            if value.shape != (3,) or not np.all(np.isfinite(value)):
                problems.append(f"keypoints.{name}: {keypoints_W[name]!r} is not a finite [x, y, z]")
    raise KeypointsError(problems)


def approach_transform(problem: KpamProblem, T_action: np.ndarray) -> np.ndarray:
    """T_approach: T_action followed by the spec's approach offset (a world-frame translation).

    The object at T_approach sits `distance_m` away from its target along the approach
    direction; a straight-line motion to T_action completes the placement (paper, Sec. 5.3).
    """
    if problem.approach_offset_W is None:
        raise UserInputError(f"the {problem.spec.category} spec has no approach")
    T_approach = np.array(T_action, dtype=float)
    T_approach[:3, 3] += problem.approach_offset_W
    return T_approach
