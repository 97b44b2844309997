"""Drake's MathematicalProgram on the spec, as the kPAM authors solved it (optional: needs pydrake).

Decision variables are a 3x3 matrix R and a translation t, with R^T R = I as quadratic equality
constraints; every term is added as a symbolic expression and the program goes to Drake's
default solver for a nonconvex program (SNOPT or IPOPT, whichever the build has). Used only by
the benchmark, and only where pydrake imports (the `bench` extra); costs are scored with the
SLSQP reference's formulas so both baselines are judged alike.
"""

from __future__ import annotations

import time
from collections.abc import Mapping

import numpy as np
from pydrake.solvers import MathematicalProgram, Solve

from kpam_bt.kpam.slsqp import ReferenceSolution, max_violation, reference_problem
from kpam_bt.kpam.spec import (
    AxisAlignment,
    AxisOrthogonal,
    AxisParallel,
    HalfSpace,
    KpamSpec,
    PointToPlane,
    PointToPoint,
    RelativePosition,
)


def solve_drake(spec: KpamSpec, keypoints_W: Mapping[str, np.ndarray], initial_T: np.ndarray,
                frames: Mapping[str, np.ndarray]) -> ReferenceSolution:
    start_s = time.perf_counter()
    p = {name: np.asarray(keypoints_W[name], float) for name in spec.keypoints}
    prog = MathematicalProgram()
    R = prog.NewContinuousVariables(3, 3, "R")
    t = prog.NewContinuousVariables(3, "t")

    def world(term, vector, is_point: bool):
        X_WF = np.asarray(frames[term.frame], float)
        return X_WF[:3, :3] @ np.asarray(vector) + (X_WF[:3, 3] if is_point else 0.0)

    def axis(term):
        a = p[term.axis[1]] - p[term.axis[0]]
        return R.dot(a / np.linalg.norm(a))

    def plane(term):
        n = world(term, term.normal, False)
        return n, term.offset_m + n @ np.asarray(frames[term.frame], float)[:3, 3]

    for term in spec.costs:
        if isinstance(term, PointToPoint):
            d = R.dot(p[term.keypoint]) + t - world(term, term.target, True)
            prog.AddCost(term.weight * d.dot(d))
        elif isinstance(term, PointToPlane):
            n, b = plane(term)
            for name in term.keypoints:
                prog.AddCost(term.weight * (n.dot(R.dot(p[name]) + t) - b) ** 2)
        elif isinstance(term, AxisAlignment):
            prog.AddCost(term.weight * (1.0 - world(term, term.target_axis, False).dot(axis(term))) ** 2)
    for term in spec.constraints:
        if isinstance(term, PointToPoint):
            d = R.dot(p[term.keypoint]) + t - world(term, term.target, True)
            if term.tolerance_m == 0.0:
                for component in d:
                    prog.AddConstraint(component == 0.0)
            else:
                prog.AddConstraint(d.dot(d) <= term.tolerance_m**2)
        elif isinstance(term, HalfSpace):
            n, b = plane(term)
            for name in term.keypoints:
                prog.AddConstraint(n.dot(R.dot(p[name]) + t) <= b)
        elif isinstance(term, RelativePosition):
            n = world(term, term.normal, False)
            prog.AddConstraint(n.dot(R.dot(p[term.keypoint] - p[term.relative_to])) <= term.offset_m)
        else:
            dot = world(term, term.target_axis, False).dot(axis(term))
            if isinstance(term, AxisAlignment):
                prog.AddConstraint(dot >= 1.0 - term.tolerance)
            elif isinstance(term, AxisParallel):
                prog.AddConstraint(dot * dot >= (1.0 - term.tolerance) ** 2)
            elif isinstance(term, AxisOrthogonal):
                prog.AddConstraint(dot <= term.tolerance)
                prog.AddConstraint(dot >= -term.tolerance)
    for i in range(3):
        for j in range(i, 3):
            prog.AddConstraint(R[:, i].dot(R[:, j]) == (1.0 if i == j else 0.0))
    prog.SetInitialGuess(R, initial_T[:3, :3])
    prog.SetInitialGuess(t, initial_T[:3, 3])
    result = Solve(prog)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = result.GetSolution(R), result.GetSolution(t)
    reference = reference_problem(spec, keypoints_W, frames)
    iterations_unknown = -1  # Drake's result does not report a solver-independent iteration count
    cost = float(reference.cost(T[:3, :3], T[:3, 3]))
    return ReferenceSolution(T, cost, max_violation(reference, T), iterations_unknown, bool(result.is_success()),
                             time.perf_counter() - start_s)
