"""An independent reference solver: SciPy's SLSQP on the spec's formulas, written out term by term.

It shares nothing with the SQP solver but the spec and the starting point: each term is evaluated
straight from its definition in `kpam_bt.kpam.spec` (no compiled rows, no linearisation), over
x = (v, w) with T(x) = [exp(w) R0, t0 + v]. By default SLSQP takes finite-difference gradients
(SciPy's default, as a user of `minimize` would run it); with `analytic=True` it gets each term's
gradient, written out by the chain rule below (a stronger baseline). Tests use it to check our
solver's optimum; the benchmark times both variants on the same problems.

Gradients: a point y = R q + t moves by dy = dv - [R q]x Jl(w) dw and a direction d = R a by
dd = -[R a]x Jl(w) dw, Jl the left Jacobian of SO(3) at w (exp(w + dw) = exp(Jl(w) dw) exp(w)).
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

Evaluator = Callable[[np.ndarray, np.ndarray], np.ndarray]  # (R, t) -> values
Jacobian = Callable[["_Pose"], np.ndarray]  # pose -> d values / d x, (n, 6)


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
    """The spec as plain functions of (R, t): the cost, and constraints as SLSQP wants them; and
    their derivatives in x (see the module docstring), one per function."""

    cost: Callable[[np.ndarray, np.ndarray], float]
    equalities: tuple[Evaluator, ...]  # = 0
    inequalities: tuple[Evaluator, ...]  # >= 0
    cost_gradient: Jacobian
    equality_jacobians: tuple[Jacobian, ...]
    inequality_jacobians: tuple[Jacobian, ...]


@dataclass(frozen=True)
class _Pose:
    """T(x) and what the chain rule needs: R, t and Jl(w)."""

    R: np.ndarray
    t: np.ndarray
    Jl: np.ndarray

    def point(self, q: np.ndarray) -> np.ndarray:
        """d (R q + t) / d x, 3 x 6."""
        return np.hstack([np.eye(3), -_skew(self.R @ q) @ self.Jl])

    def direction(self, a: np.ndarray) -> np.ndarray:
        """d (R a) / d x, 3 x 6."""
        return np.hstack([np.zeros((3, 3)), -_skew(self.R @ a) @ self.Jl])


def _frame(frames: Mapping[str, np.ndarray], term) -> tuple[np.ndarray, np.ndarray]:
    X_WF = np.asarray(frames[term.frame], float)
    return X_WF[:3, :3], X_WF[:3, 3]


def _axis(p: Mapping[str, np.ndarray], term) -> np.ndarray:
    a = p[term.axis[1]] - p[term.axis[0]]
    return a / np.linalg.norm(a)


def _cost_term(term: Term, p: Mapping[str, np.ndarray], frames) -> tuple[Callable[[np.ndarray, np.ndarray], float],
                                                                           Jacobian]:
    """A cost term's value and gradient (6,)."""
    R_WF, p_WF = _frame(frames, term)
    w = term.weight
    if isinstance(term, PointToPoint):
        c, q0 = R_WF @ np.asarray(term.target) + p_WF, p[term.keypoint]
        return (lambda R, t: w * float(np.sum((R @ q0 + t - c) ** 2)),
                lambda x: 2.0 * w * (x.R @ q0 + x.t - c) @ x.point(q0))
    if isinstance(term, PointToPlane):
        n = R_WF @ np.asarray(term.normal)
        b = term.offset_m + n @ p_WF
        Q = np.array([p[name] for name in term.keypoints])
        return (lambda R, t: w * float(np.sum((Q @ R.T @ n + t @ n - b) ** 2)),
                lambda x: sum(2.0 * w * (n @ (x.R @ q + x.t) - b) * (n @ x.point(q)) for q in Q))
    if isinstance(term, AxisAlignment):
        target, a = R_WF @ np.asarray(term.target_axis), _axis(p, term)
        return (lambda R, t: w * (1.0 - float(target @ R @ a)) ** 2,
                lambda x: -2.0 * w * (1.0 - float(target @ x.R @ a)) * (target @ x.direction(a)))
    raise TypeError(f"no reference formula for cost {term.kind}")


def _constraint_term(term: Term, p: Mapping[str, np.ndarray], frames
                     ) -> tuple[list[tuple[Evaluator, Jacobian]], list[tuple[Evaluator, Jacobian]]]:
    """(equalities, inequalities >= 0) of one constraint, each with its Jacobian."""
    R_WF, p_WF = _frame(frames, term)
    if isinstance(term, PointToPoint):
        c, q0 = R_WF @ np.asarray(term.target) + p_WF, p[term.keypoint]
        if term.tolerance_m == 0.0:
            return [(lambda R, t: R @ q0 + t - c, lambda x: x.point(q0))], []
        return [], [(lambda R, t: np.array([term.tolerance_m**2 - np.sum((R @ q0 + t - c) ** 2)]),
                     lambda x: (-2.0 * (x.R @ q0 + x.t - c) @ x.point(q0))[None])]
    if isinstance(term, HalfSpace):
        n = R_WF @ np.asarray(term.normal)
        b = term.offset_m + n @ p_WF
        Q = np.array([p[name] for name in term.keypoints])
        return [], [(lambda R, t: b - (Q @ R.T + t) @ n, lambda x: np.array([-n @ x.point(q) for q in Q]))]
    if isinstance(term, RelativePosition):
        n, d = R_WF @ np.asarray(term.normal), p[term.keypoint] - p[term.relative_to]
        return [], [(lambda R, t: np.array([term.offset_m - n @ R @ d]), lambda x: (-n @ x.direction(d))[None])]
    target, a = R_WF @ np.asarray(term.target_axis), _axis(p, term)
    if isinstance(term, AxisAlignment):
        return [], [(lambda R, t: np.array([target @ R @ a - (1.0 - term.tolerance)]),
                     lambda x: (target @ x.direction(a))[None])]
    if isinstance(term, AxisParallel):
        return [], [(lambda R, t: np.array([(target @ R @ a) ** 2 - (1.0 - term.tolerance) ** 2]),
                     lambda x: (2.0 * (target @ x.R @ a) * (target @ x.direction(a)))[None])]
    if isinstance(term, AxisOrthogonal):
        if term.tolerance == 0.0:
            return [(lambda R, t: np.array([target @ R @ a]), lambda x: (target @ x.direction(a))[None])], []
        return [], [(lambda R, t: np.array([term.tolerance - target @ R @ a, term.tolerance + target @ R @ a]),
                     lambda x: np.array([-1.0, 1.0])[:, None] * (target @ x.direction(a)))]
    raise TypeError(f"no reference formula for constraint {term.kind}")


def reference_problem(spec: KpamSpec, keypoints_W: Mapping[str, np.ndarray],
                      frames: Mapping[str, np.ndarray]) -> ReferenceProblem:
    p = {name: np.asarray(keypoints_W[name], float) for name in spec.keypoints}
    costs = [_cost_term(term, p, frames) for term in spec.costs]
    equalities: list[tuple[Evaluator, Jacobian]] = []
    inequalities: list[tuple[Evaluator, Jacobian]] = []
    for term in spec.constraints:
        eq, ineq = _constraint_term(term, p, frames)
        equalities += eq
        inequalities += ineq
    return ReferenceProblem(
        cost=lambda R, t: sum(c(R, t) for c, _ in costs),
        equalities=tuple(f for f, _ in equalities),
        inequalities=tuple(f for f, _ in inequalities),
        cost_gradient=lambda x: sum((g(x) for _, g in costs), np.zeros(6)),
        equality_jacobians=tuple(J for _, J in equalities),
        inequality_jacobians=tuple(J for _, J in inequalities),
    )


def _skew(u: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])


def _left_jacobian(w: np.ndarray) -> np.ndarray:
    """Jl(w) = I + (1 - cos a) / a^2 [w]x + (a - sin a) / a^3 [w]x^2, a = |w|."""
    angle, K = float(np.linalg.norm(w)), _skew(w)
    if angle < 1e-8:
        return np.eye(3) + 0.5 * K
    return np.eye(3) + (1.0 - np.cos(angle)) / angle**2 * K + (angle - np.sin(angle)) / angle**3 * K @ K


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
                ftol: float = 1e-12, analytic: bool = False) -> ReferenceSolution:
    """Minimise the reference problem with SLSQP from `initial_T`; with `analytic`, SLSQP gets the
    gradients of the cost and constraints instead of differencing them."""
    start_s = time.perf_counter()
    R0, t0 = initial_T[:3, :3], initial_T[:3, 3]

    def pose(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return _rotation(x[3:]) @ R0, t0 + x[:3]

    def at(x: np.ndarray) -> _Pose:
        R, t = pose(x)
        return _Pose(R, t, _left_jacobian(x[3:]))

    def stacked(functions: tuple[Evaluator, ...]) -> Callable[[np.ndarray], np.ndarray]:
        return lambda x: np.concatenate([np.atleast_1d(f(*pose(x))) for f in functions])

    def stacked_jacobian(jacobians: tuple[Jacobian, ...]) -> Callable[[np.ndarray], np.ndarray]:
        return lambda x: np.vstack([J(pose_x) for pose_x in (at(x),) for J in jacobians])

    constraints = []
    for kind, functions, jacobians in (("eq", reference.equalities, reference.equality_jacobians),
                                       ("ineq", reference.inequalities, reference.inequality_jacobians)):
        if functions:
            constraints.append({"type": kind, "fun": stacked(functions)}
                               | ({"jac": stacked_jacobian(jacobians)} if analytic else {}))
    result = minimize(lambda x: reference.cost(*pose(x)), np.zeros(6), method="SLSQP", constraints=constraints,
                      jac=(lambda x: reference.cost_gradient(at(x))) if analytic else None,
                      options={"maxiter": max_iterations, "ftol": ftol})
    R, t = pose(result.x)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return ReferenceSolution(T, float(reference.cost(R, t)), max_violation(reference, T), int(result.nit),
                             bool(result.success), time.perf_counter() - start_s)
