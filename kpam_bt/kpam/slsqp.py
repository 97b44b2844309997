"""An independent reference solver: SciPy's SLSQP on the spec's formulas, written out term by term.

It shares nothing with the SQP solver but the spec and the starting point: each term is evaluated
straight from its definition in `kpam_bt.kpam.spec` (no compiled rows, no linearisation), over
x = (v, w) with T(x) = [exp(w) R0, t0 + v], and SLSQP takes finite-difference gradients. Tests
use it to check our solver's optimum; the benchmark times it on the same problems.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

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
from kpam_bt.world.layout import fixture_frames

Evaluator = Callable[[np.ndarray, np.ndarray], np.ndarray]  # (R, t) -> values


@dataclass(frozen=True)
class ReferenceSolution:
    T_action: np.ndarray
    cost: float
    max_violation: float
    iterations: int
    success: bool
    solve_time_s: float


@dataclass(frozen=True)
class ReferenceProblem:
    """The spec as plain functions of (R, t): the cost, and constraints as SLSQP wants them."""

    cost: Callable[[np.ndarray, np.ndarray], float]
    equalities: tuple[Evaluator, ...]  # = 0
    inequalities: tuple[Evaluator, ...]  # >= 0


def _frame(frames: Mapping[str, np.ndarray], term) -> tuple[np.ndarray, np.ndarray]:
    X_WF = np.asarray(frames[term.frame], float)
    return X_WF[:3, :3], X_WF[:3, 3]


def _axis(p: Mapping[str, np.ndarray], term) -> np.ndarray:
    a = p[term.axis[1]] - p[term.axis[0]]
    return a / np.linalg.norm(a)


def _cost_term(term: Term, p: Mapping[str, np.ndarray], frames) -> Callable[[np.ndarray, np.ndarray], float]:
    R_WF, p_WF = _frame(frames, term)
    if isinstance(term, PointToPoint):
        c, q0 = R_WF @ np.asarray(term.target) + p_WF, p[term.keypoint]
        return lambda R, t: term.weight * float(np.sum((R @ q0 + t - c) ** 2))
    if isinstance(term, PointToPlane):
        n = R_WF @ np.asarray(term.normal)
        b = term.offset_m + n @ p_WF
        Q = np.array([p[name] for name in term.keypoints])
        return lambda R, t: term.weight * float(np.sum((Q @ R.T @ n + t @ n - b) ** 2))
    if isinstance(term, AxisAlignment):
        target, a = R_WF @ np.asarray(term.target_axis), _axis(p, term)
        return lambda R, t: term.weight * (1.0 - float(target @ R @ a)) ** 2
    raise TypeError(f"no reference formula for cost {term.kind}")


def _constraint_term(term: Term, p: Mapping[str, np.ndarray], frames) -> tuple[list[Evaluator], list[Evaluator]]:
    """(equalities, inequalities >= 0) of one constraint."""
    R_WF, p_WF = _frame(frames, term)
    if isinstance(term, PointToPoint):
        c, q0 = R_WF @ np.asarray(term.target) + p_WF, p[term.keypoint]
        if term.tolerance_m == 0.0:
            return [lambda R, t: R @ q0 + t - c], []
        return [], [lambda R, t: np.array([term.tolerance_m**2 - np.sum((R @ q0 + t - c) ** 2)])]
    if isinstance(term, HalfSpace):
        n = R_WF @ np.asarray(term.normal)
        b = term.offset_m + n @ p_WF
        Q = np.array([p[name] for name in term.keypoints])
        return [], [lambda R, t: b - (Q @ R.T + t) @ n]
    if isinstance(term, RelativePosition):
        n, d = R_WF @ np.asarray(term.normal), p[term.keypoint] - p[term.relative_to]
        return [], [lambda R, t: np.array([term.offset_m - n @ R @ d])]
    target, a = R_WF @ np.asarray(term.target_axis), _axis(p, term)
    if isinstance(term, AxisAlignment):
        return [], [lambda R, t: np.array([target @ R @ a - (1.0 - term.tolerance)])]
    if isinstance(term, AxisParallel):
        return [], [lambda R, t: np.array([(target @ R @ a) ** 2 - (1.0 - term.tolerance) ** 2])]
    if isinstance(term, AxisOrthogonal):
        if term.tolerance == 0.0:
            return [lambda R, t: np.array([target @ R @ a])], []
        return [], [lambda R, t: np.array([term.tolerance - target @ R @ a, term.tolerance + target @ R @ a])]
    raise TypeError(f"no reference formula for constraint {term.kind}")


def reference_problem(spec: KpamSpec, keypoints_W: Mapping[str, np.ndarray],
                      frames: Mapping[str, np.ndarray] | None = None) -> ReferenceProblem:
    frames = fixture_frames() if frames is None else frames
    p = {name: np.asarray(keypoints_W[name], float) for name in spec.keypoints}
    costs = [_cost_term(term, p, frames) for term in spec.costs]
    equalities: list[Evaluator] = []
    inequalities: list[Evaluator] = []
    for term in spec.constraints:
        eq, ineq = _constraint_term(term, p, frames)
        equalities += eq
        inequalities += ineq
    return ReferenceProblem(lambda R, t: sum(c(R, t) for c in costs), tuple(equalities), tuple(inequalities))


def _rotation(w: np.ndarray) -> np.ndarray:
    """exp(w) by Rodrigues' formula."""
    angle = float(np.linalg.norm(w))
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if angle < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + np.sin(angle) / angle * K + (1.0 - np.cos(angle)) / angle**2 * K @ K


def max_violation(reference: ReferenceProblem, T: np.ndarray) -> float:
    R, t = T[:3, :3], T[:3, 3]
    values = [np.abs(np.atleast_1d(g(R, t))).max() for g in reference.equalities]
    values += [np.maximum(-np.atleast_1d(h(R, t)), 0.0).max() for h in reference.inequalities]
    return float(max(values, default=0.0))


def solve_slsqp(reference: ReferenceProblem, initial_T: np.ndarray, max_iterations: int = 200,
                ftol: float = 1e-12) -> ReferenceSolution:
    """Minimise the reference problem with SLSQP from `initial_T`."""
    start_s = time.perf_counter()
    R0, t0 = initial_T[:3, :3], initial_T[:3, 3]

    def pose(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return _rotation(x[3:]) @ R0, t0 + x[:3]

    def stacked(functions: tuple[Evaluator, ...]) -> Callable[[np.ndarray], np.ndarray]:
        return lambda x: np.concatenate([np.atleast_1d(f(*pose(x))) for f in functions])

    constraints = [{"type": kind, "fun": stacked(functions)}
                   for kind, functions in (("eq", reference.equalities), ("ineq", reference.inequalities)) if functions]
    result = minimize(lambda x: reference.cost(*pose(x)), np.zeros(6), method="SLSQP", constraints=constraints,
                      options={"maxiter": max_iterations, "ftol": ftol})
    R, t = pose(result.x)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return ReferenceSolution(T, float(reference.cost(R, t)), max_violation(reference, T), int(result.nit),
                             bool(result.success), time.perf_counter() - start_s)
