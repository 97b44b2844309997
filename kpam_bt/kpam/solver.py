"""The kPAM action solver: sequential QP over SE(3) on proxsuite (paper eq. 5).

    minimise_T  f(T) = sum_i w_i ||r_i(T p)||^2   s.t.  g(T p) = 0,  h(T p) <= 0.

Each iteration linearises the problem at T in a left twist xi = (v, w) about a centre c (the
keypoints held by point equalities, else all keypoints; T <- X_Wc exp6(xi) X_cW T), scaled to
zeta = (v, size w) so every coordinate is metres of keypoint motion: the costs by Gauss-Newton
(H = 2 J^T J, gradient 2 J^T r) plus the second-order terms of the Lagrangian (each row's
Hessian along the twist, weighted by 2 r for cost rows and by the last multipliers for
constraints; `_Model.curvature`) when that sum is positive definite (else Gauss-Newton alone;
the shoe's large residuals make Gauss-Newton converge only linearly), the constraints to first
order, and solves

    min_zeta  1/2 zeta^T H zeta + grad^T zeta
    s.t.      g + G zeta = 0,  h + C zeta <= 0,  |zeta|_inf <= Delta

with proxsuite's dense solver: one QP object per problem, initialised once and updated, with no
preconditioner (the data is scaled already, and none carries state between solves, so a result
depends on its input only). Each QP is
warm-started with a primal-dual guess: the KKT solution (one small linear solve, `_kkt_guess`)
with the previous QP's active set held, corrected by up to three active-set changes; proxsuite
accepts a right guess without iterating and iterates from a wrong one. Every step the SQP takes
is proxsuite's solution. The guess is also the stopping test: when it satisfies every KKT
condition of the QP it is that QP's solution, so an iterate whose QP step is below `step_tol`
(and changes the cost negligibly), or below `kkt_step_tol` with a Lagrangian gradient below
`kkt_tol`, stops without calling proxsuite; after a small accepted step the last QP's
multipliers may certify the new iterate the same way (`_stationary`). `iterations` counts the
QPs proxsuite solved: 0 when the initial guess is already optimal.

Steps are accepted by the ratio of actual to predicted decrease of the l1 merit
f + rho (|g|_1 + |h|_+) (after a second-order correction when a step drifts off curved
constraints); the trust radius Delta adapts. Tolerance balls (point_to_point with
tolerance_m > 0) add their curvature to H, weighted by their multipliers. A QP without a feasible
point triggers a restoration phase (Gauss-Newton on the squared violation); if that cannot reach
feasibility the spec is infeasible for these keypoints and the solution names the constraints
that stay violated.

Every row value and Jacobian entry is affine in the entries of T (`kpam_bt.kpam.problem`: f_k =
n_k . (R x_k + delta_k t), d f_k / d w = (R (x_k - delta_k p_c)) x n_k with c = R p_c + t), so one
matrix built per solve (`_Model.M`) turns T.ravel() into all of them in one product. The
problems are tiny (6 unknowns, tens of rows), so a solve's time is the count of NumPy calls
(microseconds each), not arithmetic: the code keeps that count low (one product per
evaluation, LAPACK called directly, Python floats for 3-vectors).

Initial guess: the best of `initial_guesses`, refined by Newton steps on the cost (`_start`).
Where that guess is the closed-form optimum (point costs about at most one held point:
`_Compiled.fit_is_optimum`) it is the solution, with no SQP. A
secondary preference is minimised afterwards, only along the directions the spec leaves free
(`_prefer`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import proxsuite
from scipy.linalg.lapack import dgesdd, dgesv, dpotrf, dsyevd

from kpam_bt.kpam.preference import Preference, twist_about
from kpam_bt.kpam.problem import KeypointsError, KpamProblem, build_problem, keypoint_matrix, minus_skew
from kpam_bt.kpam.solution import KpamSolution  # re-exported: its home is the light kpam_bt.kpam.solution
from kpam_bt.kpam.spec import KpamSpec, PointToPoint

_INF = 1e20
_KKT_GUESS_TOL = 1e-11  # [normalised QP units]: slack and multiplier sign error a KKT guess may have
_EYE4, _EYE6 = np.eye(4), np.eye(6)
_NEGLIGIBLE = 1e-10  # a relative change of the merit not worth a step
_CERTIFY_AFTER_STEP = 3e-5  # [m, rad]: after an accepted step this small, try `_stationary`
_SOLVED = proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
_ROW = 11  # outputs per row of `_Model.M`: Jacobian (6), value, u / size (3), delta
_BOX_ROWS = np.concatenate([np.eye(6), -np.eye(6)])  # zeta <= box, -zeta <= box


def _curvature_map() -> np.ndarray:
    """The linear map (36, 12) from [a m] (3 x 4, row-major) to size times `_Model.curvature`:
    1/2 [m]x between v and w, sym(a) - trace(a) I in w."""
    L = np.zeros((6, 6, 3, 4))
    for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):  # [m]x[i, j] = -m_k, [m]x[j, i] = m_k
        for row, column, sign in ((i, 3 + j, -0.5), (j, 3 + i, 0.5), (3 + j, i, -0.5), (3 + i, j, 0.5)):
            L[row, column, k, 3] = sign
    for i in range(3):
        for j in range(3):
            L[3 + i, 3 + j, i, j] += 0.5
            L[3 + i, 3 + j, j, i] += 0.5
        L[3 + i, 3 + i, range(3), range(3)] -= 1.0
    return L.reshape(36, 12)


_CURVATURE_MAP = _curvature_map()


def _solve(A: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """A^-1 b by LAPACK's dgesv (numpy.linalg.solve's checks cost several times the work at these
    sizes); None when A is singular."""
    _, _, x, info = dgesv(A, b)
    return x if info == 0 else None


@dataclass(frozen=True)
class SolverSettings:
    max_iterations: int = 60
    step_tol: float = 1e-7  # [m, rad]: stop when the step's largest component is below
    kkt_tol: float = 1e-8  # [cost / m or rad]: stop when the Lagrangian's gradient is below (and feasible) ...
    kkt_step_tol: float = 1e-6  # [m, rad] ... and the step too: an axis cost is quartic at its zero
    feasibility_tol: float = 1e-9  # [m or 1]: the violation a converged iterate may keep
    violation_tol: float = 1e-6  # [m or 1]: more than this after restoration -> infeasible
    # The trust region is a box on the scaled twist zeta = (v, size * w), size the keypoints' RMS
    # spread: translation and rotation both in metres of keypoint motion.
    trust_radius_m: float = 0.05
    max_trust_radius_m: float = 2.0
    max_rotation_rad: float = 1.0  # no step rotates more than this
    restoration_rotation_rad: float = 0.5
    damping: float = 1e-9  # Levenberg-Marquardt term on H, for directions the spec leaves free
    qp_eps_abs: float = 1e-10


DEFAULT_SETTINGS = SolverSettings()


class _Compiled:
    """Per-problem constants: row blocks, the output layout of `_Model.M` and the report's reductions.

    The output of M @ T.ravel() is, in order: K rows of 7 (the row's Jacobian in zeta, then its
    value f - b; cost rows scaled by sqrt(weight)), the twist centre c (3), then the linear
    violation rows +g, -g, h (whose positive parts sum to |g|_1 + |h|_+).
    """

    def __init__(self, problem: KpamProblem):
        C, Q, I, G = problem.n_cost, problem.n_eq, problem.n_ineq, problem.n_norm
        K = len(problem.delta)
        self.K, self.C, self.Q, self.I = K, C, Q, I
        self.eq = slice(C, C + Q)
        self.ineq = slice(C + Q, C + Q + I)
        self.norm = slice(C + Q + I, C + Q + I + 3 * G)
        self.abs = slice(C + Q + I + 3 * G, K)
        self.has_norm, self.has_abs = G > 0, problem.n_abs > 0
        self.nonlinear = self.has_norm or self.has_abs
        row_scale = np.ones(K)
        row_scale[:C] = problem.cost_sqrt_weight
        self.delta = problem.delta
        self.sN = row_scale[:, None] * problem.normal_W
        self.sS = row_scale[:, None, None] * problem.minus_skew_normal_W
        self.sN_delta = self.sN * problem.delta[:, None]
        self.constant = np.zeros((K, _ROW))
        self.constant[:, :3] = self.sN_delta
        self.constant[:, 6] = -row_scale * problem.offset_W
        self.constant[:, 10] = problem.delta
        self.sN_T = np.ascontiguousarray(self.sN.T)
        self.unit_rows = np.flatnonzero(problem.unit).tolist()
        self.cost_axis_rows = np.flatnonzero(problem.unit[:C])
        self.cost_point_rows = np.flatnonzero(~problem.unit[:C])
        # The twist's centre: keypoints held by point equalities if any (rotating about them leaves
        # them in place to every order, so steps do not drift off those constraints), else all.
        held = problem.select[self.eq][problem.delta[self.eq] == 1.0]
        pivot = np.abs(held).sum(axis=0) if len(held) else np.ones(problem.select.shape[1])
        self.point_weights = np.stack([pivot / pivot.sum(), np.full(len(pivot), 1.0 / len(pivot))])  # centre, mean
        select_centered = problem.select - problem.delta[:, None] * self.point_weights[0]
        # `_Model.M`, one per problem: its constant entries set here, the keypoints' entries rewritten
        # by each `_Model` (a fresh copy of a template cost more than the solve's arithmetic). Like
        # the QP object and `kkt`, scratch: a problem serves one solve at a time.
        M = np.zeros((_ROW * K + 3, 4, 4))
        constant_rows = M[: _ROW * K].reshape(K, _ROW, 4, 4)
        constant_rows[:, 6, :3, 3] = self.sN_delta
        constant_rows[:, :, 3, 3] = self.constant
        M[_ROW * K + np.arange(3), np.arange(3), 3] = 1.0  # c = R p_c + t
        self.M_flat, self.M = M.ravel(), M.reshape(_ROW * K + 3, 16)
        self._compile_point_entries(K)
        value_rows = _ROW * np.arange(K) + 6
        self.cost_values = slice(6, _ROW * C, _ROW)
        self.eq_values, self.ineq_values = value_rows[self.eq], value_rows[self.ineq]
        self.constraint_values = slice(_ROW * C + 6, _ROW * (C + Q + I), _ROW)  # g, then the linear h
        # Each row's term, for the report: cost rows, then g, linear h, norm and absolute h.
        self.cost_term = problem.cost_term.tolist()
        self.constraint_term = np.concatenate([problem.eq_term, problem.ineq_term, problem.norm_term,
                                               problem.abs_term]).tolist()
        self.is_cost_term = [i < len(problem.spec.costs) for i in range(len(problem.terms))]
        self.no_multipliers = (np.zeros(Q), np.zeros(problem.n_in))  # read only
        self.row_weights = np.zeros(K)  # scratch: `_sqp`'s weights of the rows' curvature
        self.ones = np.ones(K)  # read only: sums by a product
        self.kkt = {}  # scratch: KKT matrices by size, their lower right block zero
        self.wheres = [term.where for term in problem.terms]
        guess_rows = self._compile_guesses(problem)
        # keypoint_map @ P: X (before unit rows are normalised), x - delta p_c, p_c, the keypoints' mean, then
        # the initial guess's rows (`_compile_guesses`), in one product.
        self.keypoint_map = np.concatenate([problem.select, select_centered, self.point_weights, guess_rows])

    def _compile_point_entries(self, K: int) -> None:
        """`_Model.M`'s entries that the keypoints set, each a constant times one coordinate of
        [X; X_t; p_c] (the first 2 K + 1 rows of keypoint_map @ P, X_t = (x - delta p_c) / size), as
        flat indices into M, into those rows, and the constants: M[k-th row's output o, a, j] is
        sS[k, o - 3, a] X_t[k, j] (the Jacobian's rotation part), delta_(o - 7, a) X_t[k, j] (u / size)
        and sN[k, a] X[k, j] (the value); the centre's output a is p_c[j] at [a, j]."""
        k, o, a, j = np.meshgrid(np.arange(K), np.arange(3), np.arange(3), np.arange(3), indexing="ij")
        output = _ROW * k
        jacobian = ((output + 3 + o) * 16 + a * 4 + j, 3 * (K + k) + j, self.sS[k, o, a])
        k, a, j = k[:, 0], a[:, 0], j[:, 0]
        u = ((output[:, 0] + 7 + a) * 16 + a * 4 + j, 3 * (K + k) + j, np.ones(k.shape))
        value = ((output[:, 0] + 6) * 16 + a * 4 + j, 3 * k + j, self.sN[k, a])
        center = ((_ROW * K + a[0]) * 16 + a[0] * 4 + j[0], 6 * K + j[0], np.ones(a[0].shape))
        index, source, constant = (np.concatenate([part[i].ravel() for part in (jacobian, u, value, center)])
                                   for i in range(3))
        used = constant != 0.0  # zeros in M always
        self.M_index, self.M_source, self.M_constant = index[used], source[used], constant[used]

    def _compile_guesses(self, problem: KpamProblem) -> np.ndarray:
        """The constants of `initial_guesses`, and its rows on the keypoints (`_Model.guess_points`):
        the rigid fit's cross-covariance (3 rows) and source point, and its target point; or the
        point to translate, the rows of X holding each target axis and their targets."""
        index, goals, weights = problem.target_index, problem.target_W, problem.target_weight
        selection = np.eye(len(problem.keypoints))[index]  # (targets, keypoints)
        self.fits = len(set(index.tolist())) >= 3
        # Point costs about at most one held point: the fit is the optimum (orthogonal Procrustes).
        spec = problem.spec
        self.fit_is_optimum = self.fits and all(isinstance(t, PointToPoint) for t in spec.terms) and (
            len(spec.constraints) == 0 or (len(spec.constraints) == 1 and spec.constraints[0].tolerance_m == 0.0))
        if self.fits:
            pinned = np.flatnonzero(problem.target_pinned)
            source = selection[pinned[0]] if len(pinned) else weights @ selection
            self.fit_target = goals[pinned[0]] if len(pinned) else weights @ goals
            return np.vstack([((goals - self.fit_target) * weights[:, None]).T @ (selection - source), source])
        rows = []
        for start, end, t_W in problem.axis_targets:
            pattern = np.zeros(len(problem.keypoints))
            pattern[start], pattern[end] = -1.0, 1.0
            rows.append(next(i for i in self.unit_rows if np.array_equal(problem.select[i], pattern)))
        self.axis_rows, self.axis_goals = rows, [t_W.tolist() for _, _, t_W in problem.axis_targets]
        self.guess_goal = weights @ goals if len(index) else None  # None: keep the source in place
        n_keypoints = len(problem.keypoints)
        return (weights @ selection if len(index) else np.full(n_keypoints, 1.0 / n_keypoints))[None]


class _Iterate:
    """One T with its evaluation: `out` is M @ T.ravel() (see `_Compiled`), E its (K, _ROW) rows."""

    __slots__ = ("T", "out", "E", "c", "cost", "linear_values", "violation", "nonlinear", "_constraints")

    def __init__(self, T: np.ndarray, out: np.ndarray, K: int):
        self.T, self.out = T, out
        self.E = out[: _ROW * K].reshape(K, _ROW)
        self.c = out[_ROW * K: _ROW * K + 3]
        self._constraints = None


class _Model:
    """Evaluates every row, residual and Jacobian of one problem for one set of keypoints."""

    def __init__(self, problem: KpamProblem, P: np.ndarray):
        b = problem.workspace.get("compiled")
        if b is None:
            b = problem.workspace["compiled"] = _Compiled(problem)
        self.b, self.p, self.P = b, problem, P
        points = b.keypoint_map.dot(P)  # see `_Compiled.keypoint_map`
        K = b.K
        X, Xt = points[:K], points[K: 2 * K]
        self.guess_points = points[2 * K + 2:]
        for row in b.unit_rows:  # a few rows: Python floats beat NumPy's per-call cost
            a0, a1, a2 = X[row].tolist()
            square = a0 * a0 + a1 * a1 + a2 * a2
            if square < 1e-18:
                raise KeypointsError("keypoints: an axis of the spec joins two keypoints at the same position")
            inverse = 1.0 / math.sqrt(square)
            X[row] = Xt[row] = (a0 * inverse, a1 * inverse, a2 * inverse)  # directions: x - delta p_c = x
        self.X = X
        mean_square = float(np.vdot(P, P)) / len(P)
        m0, m1, m2 = points[2 * K + 1].tolist()
        # Jacobians are taken in the scaled twist zeta = xi / scale = (v, size w), size the keypoints'
        # RMS spread: every coordinate is metres of keypoint motion, which conditions the QP.
        self.size_m = max(math.sqrt(max(mean_square - (m0 * m0 + m1 * m1 + m2 * m2), 0.0)), 0.01)
        inverse_size = 1.0 / self.size_m
        Xt *= inverse_size
        # [output, a, j] flat: the coefficient of T[a, j]; see `_compile_point_entries`
        b.M_flat[b.M_index] = b.M_constant * points[: 2 * K + 1].ravel()[b.M_source]
        self.M = b.M

    @cached_property
    def scale(self) -> np.ndarray:
        """xi = scale * zeta (built when first needed: a start that is the optimum never needs it)."""
        inverse_size = 1.0 / self.size_m
        return np.array([1.0, 1.0, 1.0, inverse_size, inverse_size, inverse_size])

    def evaluate(self, T: np.ndarray) -> _Iterate:
        b = self.b
        e = _Iterate(T, self.M.dot(T.ravel()), b.K)
        r = e.out[b.cost_values]
        e.cost = float(r.dot(r))
        e.linear_values = values = e.out[b.constraint_values].tolist()  # g, then the linear h
        e.violation = sum(map(abs, values[: b.Q])) + sum(v for v in values[b.Q:] if v > 0.0)
        if b.nonlinear:
            e.nonlinear = self._nonlinear(e.E)
            e.violation += sum(v for v in e.nonlinear[0].tolist() if v > 0.0)
        return e

    def curvature(self, e: _Iterate, weights: np.ndarray) -> np.ndarray:
        """sum_k weights_k * (Hessian of row k's value in zeta along the twist), 6 x 6.

        To second order the twist moves u = y - delta c to u + w x u + 1/2 w x (w x u) and adds
        delta (v + 1/2 w x v), so n . (...) has the Hessian 1/2 (n u^T + u n^T) - (n . u) I in w
        and 1/2 delta [n]x between v and w (u = R (x - delta p_c)).
        """
        # [a m] = [sum w n u^T / size, sum w delta n] (the rows' scale is in sN), mapped by `_CURVATURE_MAP`
        am = (self.b.sN_T * weights).dot(e.E[:, 7:])
        return (_CURVATURE_MAP.dot(am.ravel()) * (1.0 / self.size_m)).reshape(6, 6)

    def _nonlinear(self, E: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
        """The norm and absolute-value inequalities h <= 0, their Jacobian, the norms' curvature
        through their rows' linearisation, and d h / d (row value) for each of their rows."""
        b, p = self.b, self.p
        h_parts, J_parts, coefficients, curvature = [], [], [], None
        if b.has_norm:
            d = E[b.norm, 6].reshape(-1, 3)
            J_d = E[b.norm, :6].reshape(-1, 3, 6)
            length = np.linalg.norm(d, axis=1)
            h_parts.append(length - p.norm_tol)
            unit_d = d / np.maximum(length, 1e-12)[:, None]
            J_parts.append(np.einsum("gi,gij->gj", unit_d, J_d))
            coefficients.append(unit_d.ravel())
            # Curvature of ||d|| through d's linearisation, for the Lagrangian's Hessian.
            projector = np.eye(3) - unit_d[:, :, None] * unit_d[:, None, :]
            curvature = np.einsum("gia,gij,gjb->gab", J_d, projector, J_d) / np.maximum(length, 1e-12)[:, None, None]
        if b.has_abs:
            f = E[b.abs, 6]
            sign = np.where(f >= 0.0, 1.0, -1.0)
            h_parts.append(p.abs_bound - sign * f)
            J_parts.append(-sign[:, None] * E[b.abs, :6])
            coefficients.append(-sign)
        return np.concatenate(h_parts), np.vstack(J_parts), curvature, np.concatenate(coefficients)

    def constraints(self, e: _Iterate) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(Jg, g, Jh, h) at e: the equalities and all inequalities (linear, then norm and absolute)."""
        if e._constraints is None:
            b, E = self.b, e.E
            Jh, h = E[b.ineq, :6], E[b.ineq, 6]
            if b.nonlinear:
                Jh, h = np.vstack([Jh, e.nonlinear[1]]), np.concatenate([h, e.nonlinear[0]])
            e._constraints = (E[b.eq, :6], E[b.eq, 6], Jh, h)
        return e._constraints

    def residuals(self, e: _Iterate) -> tuple[np.ndarray, np.ndarray]:
        """The cost residuals r (sqrt(w) (f - b)) and their Jacobian in zeta."""
        return e.E[: self.b.C, 6], e.E[: self.b.C, :6]

    def twist(self, zeta: np.ndarray, e: _Iterate) -> np.ndarray:
        """e's transform moved by the scaled twist zeta about e's centre."""
        return twist_about(zeta * self.scale, e.c).dot(e.T)

    def merits(self, Ts: np.ndarray, rho: float) -> np.ndarray:
        """The merit cost + rho * violation of each of the (n, 4, 4) transforms `Ts`, in one pass."""
        return self.merit_rows(Ts.reshape(len(Ts), 16) @ self.M.T, rho)

    def merit_rows(self, out: np.ndarray, rho: float) -> np.ndarray:
        """The merits of outputs `out` (n, outputs) of M."""
        b = self.b
        cost = (out[:, b.cost_values] ** 2).sum(axis=1)
        violation = np.abs(out[:, b.eq_values]).sum(axis=1) + np.maximum(out[:, b.ineq_values], 0.0).sum(axis=1)
        if b.nonlinear:
            violation += np.array([np.maximum(self._nonlinear(o[: _ROW * b.K].reshape(b.K, _ROW))[0], 0.0).sum()
                                   for o in out])
        return cost + rho * violation

    def kept(self, e: _Iterate) -> tuple[np.ndarray, np.ndarray]:
        """What a secondary preference must not change, and its Jacobian: every cost row (an
        axis cost as its vector R a, whose zero set is the cost's but which, unlike the cost, is
        first-order in the rotation), every equality and every active inequality."""
        b = self.b
        r, Jr = self.residuals(e)
        Jg, g, Jh, h = self.constraints(e)
        u = self.X[b.cost_axis_rows] @ e.T[:3, :3].T
        J_axis = np.zeros((len(u), 3, 6))
        J_axis[:, :, 3:] = minus_skew(u) / self.size_m  # d(R a)/dw = w x u = -[u]x w
        active = h > -1e-9
        values = np.concatenate([r[b.cost_point_rows], u.ravel(), g, h[active]])
        jacobian = np.vstack([Jr[b.cost_point_rows], J_axis.reshape(-1, 6), Jg, Jh[active]])
        return values, jacobian


def _rigid_fit(model: _Model) -> tuple[np.ndarray, float, np.ndarray]:
    """The T minimising sum w ||T s_i - t_i||^2 over the point targets (Kabsch), with the first
    exact point equality's keypoint held on its target when there is one; how well the rotation is
    determined (second over first singular value of the weighted cross-covariance, 0 when the
    points are collinear) and the targets' principal direction (the axis a poorly determined fit
    rolls about)."""
    U, sigma, Vt, _ = dgesdd(model.guess_points[:3])
    R = U.dot(Vt).tolist()
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    if r00 * (r11 * r22 - r12 * r21) - r01 * (r10 * r22 - r12 * r20) + r02 * (r10 * r21 - r11 * r20) < 0.0:
        U[:, 2] = -U[:, 2]  # a reflection: flip the weakest direction
        R = U.dot(Vt).tolist()
    sigma_0, sigma_1, _ = sigma.tolist()
    return _transform(R, model.b.fit_target, model.guess_points[3]), sigma_1 / max(sigma_0, 1e-300), U[:, 0]


def _transform(R: Sequence[Sequence[float]], goal: np.ndarray, source: np.ndarray) -> np.ndarray:
    """The 4x4 [R, goal - R source], R's rows as Python floats."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R
    (g0, g1, g2), (s0, s1, s2) = goal.tolist(), source.tolist()
    return np.array([[r00, r01, r02, g0 - r00 * s0 - r01 * s1 - r02 * s2],
                     [r10, r11, r12, g1 - r10 * s0 - r11 * s1 - r12 * s2],
                     [r20, r21, r22, g2 - r20 * s0 - r21 * s1 - r22 * s2],
                     [0.0, 0.0, 0.0, 1.0]])


def _rotations_about(axis: np.ndarray, angles_rad: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotations by each angle about one unit axis (Rodrigues)."""
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(angles_rad)[:, None, None] * K + (1.0 - np.cos(angles_rad))[:, None, None] * (K @ K)


def _rotation_between(a: np.ndarray, b: Sequence[float]) -> list[list[float]]:
    """The smallest rotation (rows) taking unit vector a to unit vector b: I + [v]x + [v]x^2 / (1 + a.b),
    v = a x b, written out ([v]x^2 = v v^T - |v|^2 I)."""
    (a0, a1, a2), (b0, b1, b2) = a.tolist(), b
    v0, v1, v2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    cos = a0 * b0 + a1 * b1 + a2 * b2
    if cos < -1.0 + 1e-12:
        axis = np.cross(a, [1.0, 0.0, 0.0] if abs(a0) < 0.9 else [0.0, 1.0, 0.0])
        return _rotations_about(axis / np.linalg.norm(axis), np.array([np.pi]))[0].tolist()
    k = 1.0 / (1.0 + cos)
    return [[1.0 - k * (v1 * v1 + v2 * v2), k * v0 * v1 - v2, k * v0 * v2 + v1],
            [k * v0 * v1 + v2, 1.0 - k * (v0 * v0 + v2 * v2), k * v1 * v2 - v0],
            [k * v0 * v2 - v1, k * v1 * v2 + v0, 1.0 - k * (v0 * v0 + v1 * v1)]]


_HALF_TURNS = (np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0]))
_ROLL_STEP_RAD = np.pi / 36
_ROLL_ANGLES = np.arange(72) * _ROLL_STEP_RAD  # 0 (the fit itself) and every 5 degrees round
_WELL_DETERMINED = 0.05  # singular value ratio above which a rigid fit fixes the rotation


def _roll_generators(line: np.ndarray, center: np.ndarray) -> np.ndarray:
    """I, G1, G2 (3, 4, 4) with Roll(theta) = I + sin(theta) G1 + (1 - cos(theta)) G2 for the rotation
    about the line through `center` along unit `line` (Rodrigues: G1 = [[K, -K c], [0, 0]], G2 = G1^2,
    K = [a]x and K^2 = a a^T - I)."""
    (a0, a1, a2), (c0, c1, c2) = line.tolist(), center.tolist()
    K2 = ((a0 * a0 - 1.0, a0 * a1, a0 * a2), (a0 * a1, a1 * a1 - 1.0, a1 * a2), (a0 * a2, a1 * a2, a2 * a2 - 1.0))
    return np.array([
        _EYE4,
        [[0.0, -a2, a1, a2 * c1 - a1 * c2], [a2, 0.0, -a0, a0 * c2 - a2 * c0],
         [-a1, a0, 0.0, a1 * c0 - a0 * c1], [0.0, 0.0, 0.0, 0.0]],
        [[*row, -(row[0] * c0 + row[1] * c1 + row[2] * c2)] for row in K2] + [[0.0, 0.0, 0.0, 0.0]],
    ])


def _rolled(T: np.ndarray, line: np.ndarray, center: np.ndarray, angles_rad: np.ndarray) -> np.ndarray:
    """T rolled by each angle about the line through `center` along unit `line` (n, 4, 4)."""
    _, G1, G2 = _roll_generators(line, center)
    return T + np.sin(angles_rad)[:, None, None] * (G1 @ T) + (1.0 - np.cos(angles_rad))[:, None, None] * (G2 @ T)


def _candidates(model: _Model) -> tuple[np.ndarray, tuple | None]:
    """`initial_guesses` but for the rolls of a poorly determined fit, which are left to the caller:
    then the fit alone and (fit, line, centre), else None."""
    b = model.b
    if b.fits:
        T, determined, line = _rigid_fit(model)
        return T[None], (None if determined >= _WELL_DETERMINED else (T, line, b.fit_target))
    source = model.guess_points[0]
    goal = source if b.guess_goal is None else b.guess_goal
    if len(b.axis_rows) == 1:
        return _transform(_rotation_between(model.X[b.axis_rows[0]], b.axis_goals[0]), goal, source)[None], None
    rotations = np.array([_rotation_between(model.X[row], t_W) for row, t_W in zip(b.axis_rows, b.axis_goals)]
                         or _HALF_TURNS)
    guesses = np.zeros((len(rotations), 4, 4))
    guesses[:, :3, :3] = rotations
    guesses[:, :3, 3] = goal - rotations @ source
    guesses[:, 3, 3] = 1.0
    return guesses, None


def initial_guesses(problem: KpamProblem, P: np.ndarray) -> np.ndarray:
    """Candidate starts (n, 4, 4), of which the solver takes the one with the lowest merit.

    With three or more point targets: their rigid (Kabsch) fit, holding the first exact point
    equality's keypoint on its target when there is one (for costs on points around one held
    point, such as the mug's handle on the peg, this fit is the optimum); when the points are
    nearly collinear (the fit leaves the roll about their line to the other terms) that fit
    rolled about the line by every multiple of 5 degrees. Otherwise: the rotations aligning each
    target axis, or the identity and the three half turns, translated to fit the point targets
    (or keeping the keypoints' centroid in place).
    """
    guesses, roll = _candidates(_Model(problem, P))
    return guesses if roll is None else _rolled(*roll, _ROLL_ANGLES)


_ROLL_BASIS = np.stack([np.ones_like(_ROLL_ANGLES), np.sin(_ROLL_ANGLES), 1.0 - np.cos(_ROLL_ANGLES)])
_PAIRS = [(i, j) for i in range(3) for j in range(3)]
_ROLL_PRODUCTS = np.stack([_ROLL_BASIS[i] * _ROLL_BASIS[j] for i, j in _PAIRS], axis=1)  # beta_i beta_j


def _best_guess(problem: KpamProblem, model: _Model) -> np.ndarray:
    """The candidate start with the lowest merit.

    Between rolls of a fit, every row value is a + b sin(theta) + c (1 - cos(theta)) in the roll
    angle, so three evaluations give all 72 merits; the best roll is then refined to the vertex of
    the parabola through its merit and its neighbours' when that is lower still.
    """
    guesses, roll = _candidates(model)
    if roll is None:
        return guesses[0] if len(guesses) == 1 else guesses[int(np.argmin(model.merits(guesses, 1.0)))]
    T, line, center = roll
    b = model.b
    V = _roll_generators(line, center).dot(T).reshape(3, 16)  # T's coefficients of 1, sin, 1 - cos
    coefficients = V.dot(model.M.T)  # (3, outputs)
    if b.nonlinear:
        merits = model.merit_rows(_ROLL_BASIS.T.dot(coefficients), 1.0)
        cost_form = None
    else:  # the cost is the quadratic form beta^T Q beta in the basis beta
        cost_rows = coefficients[:, b.cost_values]
        cost_form = cost_rows.dot(cost_rows.T)
        merits = _ROLL_PRODUCTS.dot(cost_form.ravel())
        if b.Q or b.I:
            values = _ROLL_BASIS.T.dot(coefficients[:, b.constraint_values])  # (angles, g then linear h)
            if b.Q:
                merits += np.abs(values[:, : b.Q]).dot(b.ones[: b.Q])
            if b.I:
                merits += np.maximum(values[:, b.Q:], 0.0).dot(b.ones[: b.I])
    merit_list = merits.tolist()
    at = min(merit_list)
    best = merit_list.index(at)
    before, after = merit_list[best - 1], merit_list[(best + 1) % len(merit_list)]
    curvature = before - 2.0 * at + after
    basis = _ROLL_BASIS[:, best]
    if curvature > 0.0:
        angle = (best + 0.5 * (before - after) / curvature) * _ROLL_STEP_RAD
        refined = np.array([1.0, math.sin(angle), 1.0 - math.cos(angle)])
        if cost_form is None:
            merit = model.merit_rows(refined.dot(coefficients)[None], 1.0)[0]
        else:
            constraint_values = refined.dot(coefficients[:, b.constraint_values]).tolist()
            merit = (float(refined.dot(cost_form).dot(refined))
                     + sum(map(abs, constraint_values[: b.Q])) + sum(v for v in constraint_values[b.Q:] if v > 0.0))
        if merit < at:
            basis = refined
    return basis.dot(V).reshape(4, 4)


def _newton(model: _Model, e: _Iterate, H: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """H plus the rows' second-order terms weighted by `weights` (`_Model.curvature`) where that
    sum is positive definite, else H."""
    H_newton = H + model.curvature(e, weights)
    return H_newton if dpotrf(H_newton)[1] == 0 else H


_NEWTON_STARTS = 2  # Newton steps on the cost that refine a start which is not the optimum


def _start(problem: KpamProblem, model: _Model, settings: SolverSettings) -> _Iterate:
    """The SQP's first iterate: the best candidate (`_best_guess`) refined by up to `_NEWTON_STARTS`
    Newton steps on the cost alone, unless that candidate is the optimum (`_Compiled.fit_is_optimum`).

    The candidates fit the point targets and leave the other costs to the roll (the shoe's
    point-to-plane terms pull its optimum a millimetre or so off the fit), so the SQP would spend
    its first QPs on the cost. One Newton step costs an evaluation and a 6 x 6 solve: the
    Hessian is Gauss-Newton plus the residuals' curvature where positive definite (as in
    `_sqp`), the constraints are left out, and a step is kept only when it stays inside the
    SQP's first trust region and lowers the SQP's first merit, cost + |g|_1 + |h|_+. A kept step
    that leaves a constraint violated ends the refinement: that constraint binds, and further
    steps on the cost alone would only take the start away from the constrained optimum.
    """
    e = model.evaluate(_best_guess(problem, model))
    b = model.b
    if b.fit_is_optimum or e.cost <= 1e-24:
        return e
    weights = b.row_weights
    weights[b.C:] = 0.0  # no constraint's curvature: their multipliers are the SQP's to find
    damping = settings.damping * _EYE6
    for _ in range(_NEWTON_STARTS):
        Jr_r = e.E[: b.C, :7]
        normal = Jr_r.T.dot(Jr_r)
        H = 2.0 * normal[:6, :6] + damping
        weights[: b.C] = 2.0 * Jr_r[:, 6]
        zeta = _solve(_newton(model, e, H, weights), -2.0 * normal[:6, 6])
        if zeta is None or max(map(abs, zeta.tolist())) > settings.trust_radius_m:
            break
        trial = model.evaluate(model.twist(zeta, e))
        if trial.cost + trial.violation >= e.cost + e.violation:
            break
        e = trial
        if e.violation > settings.feasibility_tol or e.cost <= 1e-24:
            break
    return e


def initial_guess(problem: KpamProblem, keypoints_W: Mapping[str, Sequence[float] | np.ndarray],
                  settings: SolverSettings = DEFAULT_SETTINGS) -> np.ndarray:
    """The start the solver uses (`_start`, 4x4)."""
    return _start(problem, _Model(problem, keypoint_matrix(problem, keypoints_W)), settings).T


class _QP:
    """One proxsuite dense QP in the six (scaled) twist coordinates, initialised once and then updated.

    The trust region is six rows of the inequality block (-box <= zeta <= box) after the
    linearised inequalities. No preconditioner: the data is already scaled (zeta in metres of
    keypoint motion, H normalised to a largest diagonal entry of 1, unit row normals), Ruiz
    equilibration cost more than the solve, and without it no state carries over between
    updates, so a result depends on its QP only.
    """

    def __init__(self, n_eq: int, n_in: int, settings: SolverSettings):
        self.qp = proxsuite.proxqp.dense.QP(6, n_eq, n_in + 6)
        qp_settings = self.qp.settings
        qp_settings.eps_abs = settings.qp_eps_abs
        qp_settings.eps_rel = 0.0
        # The default certificates (1e-4) fire on feasible QPs whose data is millimetres.
        qp_settings.eps_primal_inf = qp_settings.eps_dual_inf = 1e-14
        qp_settings.max_iter = 500
        # No duality-gap test (proxsuite's default): with it, proxsuite iterates once even from an
        # exact primal-dual guess; the SQP checks each step's optimality itself (`_converged`).
        qp_settings.check_duality_gap = False
        qp_settings.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START
        self.n_eq, self.n_in = n_eq, n_in
        self.C = np.vstack([np.zeros((n_in, 6)), np.eye(6)])
        self.lower = np.full(n_in + 6, -_INF)
        self.upper = np.zeros(n_in + 6)
        self.zeros = (np.zeros(6), np.zeros(n_eq), np.zeros(n_in + 6))
        self.initialised = False
        self.damping = settings.damping * _EYE6  # the Levenberg-Marquardt term of the QP's Hessian

    def solve(self, H, grad, G, g, C, h, box,
              guess: tuple[np.ndarray, np.ndarray, np.ndarray] | None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The step, equality and inequality multipliers (trust-region rows last); None when the
        linearised constraints conflict. Starts from `guess` (x, y, z) when given, else from zero.

        A failed solve is retried once from scratch (a new initialisation, no guess).
        """
        n_in = self.n_in
        self.C[:n_in] = C
        self.lower[n_in:] = -box
        self.upper[:n_in], self.upper[n_in:] = -h, box
        A, b = (G, -g) if self.n_eq else (None, None)
        for retry in (False, True):
            if retry or not self.initialised:
                self.qp.init(H, grad, A, b, self.C, self.lower, self.upper, compute_preconditioner=False)
                self.initialised = True
            else:
                self.qp.update(H, grad, A, b, self.C, self.lower, self.upper, update_preconditioner=False)
            self.qp.solve(*(self.zeros if retry or guess is None else guess))
            results = self.qp.results
            if results.info.status == _SOLVED:  # views into proxsuite's results, valid until its next solve
                return results.x, results.y, results.z
        return None


def _workspace_qp(problem: KpamProblem, settings: SolverSettings) -> _QP:
    key = ("qp", settings.qp_eps_abs)
    if key not in problem.workspace:
        problem.workspace[key] = _QP(problem.n_eq, problem.n_in, settings)
    return problem.workspace[key]


def _kkt_guess(H: np.ndarray, grad: np.ndarray, Jg: np.ndarray, g: np.ndarray, Jh: np.ndarray, h: np.ndarray,
               box: np.ndarray, working: list[int], kkt_buffers: dict[int, np.ndarray]
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """The QP's solution (x, y, z in proxsuite's convention) if found by at most three active-set
    changes from `working`, else None.

    Inequality rows are Jh (n_in), then +I and -I (the trust region, z's last six entries taking
    the difference of their multipliers). Each candidate solves the KKT system (in a buffer of
    `kkt_buffers`, dgesv copying it) with the working rows held as equalities; a negative
    multiplier leaves the set, else the most violated row joins it, until the candidate meets
    every condition.
    """
    n_eq, n_in = len(g), len(h)
    box_list = box.tolist()
    working = list(working)
    fixed = [-v for v in grad.tolist()] + [-v for v in g.tolist()]  # the right-hand side without held rows
    rows = bounds = None  # every constraint row (equalities first) and each inequality's bound, once needed
    for _ in range(4):
        if working:
            if rows is None:
                rows = np.concatenate([Jg, Jh, _BOX_ROWS])
                bounds = [-v for v in h.tolist()] + box_list + box_list
            A = rows.take(list(range(n_eq)) + [n_eq + i for i in working], axis=0)  # take: a third of rows[list]
            rhs = np.array(fixed + [bounds[i] for i in working])
        else:
            A, rhs = Jg, np.array(fixed)
        m = len(A)
        if m:
            kkt = kkt_buffers.get(m)
            if kkt is None:
                kkt = kkt_buffers[m] = np.zeros((6 + m, 6 + m))
            kkt[:6, :6], kkt[:6, 6:], kkt[6:, :6] = H, A.T, A
            solution = _solve(kkt, rhs)
        else:
            solution = _solve(H, rhs)
        if solution is None:
            return None
        x = solution[:6]
        held = solution[6 + n_eq:].tolist()
        if held and min(held) < -_KKT_GUESS_TOL:
            del working[held.index(min(held))]
            continue
        x_list = x.tolist()
        slack = ((Jh.dot(x) + h).tolist() if n_in else []) + [xi - bi for xi, bi in zip(x_list, box_list)] + [
            -xi - bi for xi, bi in zip(x_list, box_list)]
        worst = max(slack)
        if worst > _KKT_GUESS_TOL:
            working.append(slack.index(worst))
            continue
        z = [0.0] * (n_in + 6)
        for row, multiplier in zip(working, held):
            if row < n_in + 6:
                z[row] += multiplier
            else:
                z[row - 6] -= multiplier
        return x, solution[6: 6 + n_eq], np.array(z)
    return None


def _working_set(z: np.ndarray, n_in: int) -> list[int]:
    """The rows of `_kkt_guess`'s inequality block that a QP's multipliers z hold active."""
    values = z.tolist()
    return ([i for i, v in enumerate(values) if v > _KKT_GUESS_TOL]
            + [n_in + 6 + i for i, v in enumerate(values[n_in:]) if v < -_KKT_GUESS_TOL])


def _restore(model: _Model, e: _Iterate, settings: SolverSettings) -> _Iterate:
    """Gauss-Newton with damping on ||g||^2 + ||max(h, 0)||^2, from the current iterate."""
    damping = 1e-6
    for _ in range(40):
        Jg, g, Jh, h = model.constraints(e)
        active = h > 0.0
        residual = np.concatenate([g, h[active]])
        if residual.size == 0 or np.abs(residual).max() <= settings.feasibility_tol:
            break
        J = np.vstack([Jg, Jh[active]])
        step = -np.linalg.solve(J.T @ J + damping * np.eye(6), J.T @ residual)
        limit = settings.restoration_rotation_rad * model.size_m
        step[3:] *= min(1.0, limit / max(np.abs(step[3:]).max(), 1e-300))
        trial = model.evaluate(model.twist(step, e))
        _, trial_g, _, trial_h = model.constraints(trial)
        trial_residual = np.concatenate([trial_g, np.maximum(trial_h, 0.0)])
        if trial_residual @ trial_residual < residual @ residual:
            e, damping = trial, max(damping / 3.0, 1e-9)
        else:
            damping *= 10.0
            if damping > 1e6:
                break
    return e


def _second_order_correction(model: _Model, e: _Iterate) -> _Iterate:
    """e moved by the least-norm twist that zeroes its violated constraints to first order."""
    Jg, g, Jh, h = model.constraints(e)
    active = h > 0.0
    residual = np.concatenate([g, h[active]])
    J = np.vstack([Jg, Jh[active]])
    correction = -np.linalg.lstsq(J, residual, rcond=1e-10)[0]
    return model.evaluate(model.twist(correction, e))


def _finish(model: _Model, e: _Iterate, status: str, iterations: int, start_s: float,
            settings: SolverSettings) -> KpamSolution:
    b = model.b
    values = [0.0] * len(b.wheres)  # each term's cost, or its largest violation
    for term, r in zip(b.cost_term, e.out[b.cost_values].tolist()):
        values[term] += r * r
    per_row = [abs(v) for v in e.linear_values[: b.Q]] + e.linear_values[b.Q:]
    if b.nonlinear:
        per_row += e.nonlinear[0].tolist()
    for term, v in zip(b.constraint_term, per_row):
        values[term] = max(values[term], v)
    max_violation = max([0.0, *per_row])  # each constraint term's value is its rows' largest, from 0
    conflicting: tuple[str, ...] = ()
    if max_violation > settings.violation_tol:
        status = "infeasible"
        conflicting = tuple(term.describe() for term, v, is_cost in zip(model.p.terms, values, b.is_cost_term)
                            if not is_cost and v > settings.violation_tol)
    return KpamSolution(
        T_action=e.T,  # every iterate's T is a new array
        cost=e.cost,
        residuals=dict(zip(b.wheres, values)),
        max_violation=max_violation,
        iterations=iterations,
        status=status,
        solve_time_s=time.perf_counter() - start_s,
        conflicting=conflicting,
    )


def _sqp(model: _Model, e: _Iterate, qp: _QP, settings: SolverSettings) -> tuple[_Iterate, str, int]:
    """The trust-region SQP from iterate `e`: the final iterate, its status and the QPs solved.

    The QP's Hessian is the Lagrangian's (Gauss-Newton plus the rows' second-order terms) where
    that is positive definite, else Gauss-Newton.

    Everything is in the scaled twist zeta (see `_Model`); the QP's objective is also normalised
    so that its absolute tolerances mean the same near convergence (tiny gradients) as far from
    it, and its multipliers are scaled back.
    """
    if e.cost <= 1e-24 and e.violation <= settings.feasibility_tol:
        return e, "optimal", 0  # a sum of squares at zero (to rounding), feasible: nothing is better
    b = model.b
    rho, radius, restored = 1.0, settings.trust_radius_m, False
    rotation_cap = settings.max_rotation_rad * model.size_m
    scale = model.scale
    n_in = model.p.n_in
    working: list[int] = []
    y, z = b.no_multipliers  # the last QP's multipliers
    row_weights = b.row_weights
    iteration = 0
    while True:
        Jg, g, Jh, h = model.constraints(e)
        Jr_r = e.E[: b.C, :7]
        normal = Jr_r.T.dot(Jr_r)  # [Jr r]^T [Jr r]: J^T J, J^T r (and r^T r)
        H = 2.0 * normal[:6, :6] + qp.damping
        if b.has_norm:  # the norm constraints' curvature, weighted by their last multipliers
            H += np.einsum("g,gab->ab", np.maximum(z[b.I: b.I + model.p.n_norm], 0.0), e.nonlinear[2])
        # The Lagrangian's second-order terms: each cost residual's times 2 r, each
        # constraint's times its last multiplier; kept when the sum stays positive definite.
        row_weights[: b.C] = 2.0 * Jr_r[:, 6]
        row_weights[b.eq], row_weights[b.ineq] = y, z[: b.I]
        if b.nonlinear:
            row_weights[b.norm.start:] = e.nonlinear[3] * np.concatenate(
                [np.repeat(z[b.I: b.I + model.p.n_norm], 3), z[b.I + model.p.n_norm:]])
        H = _newton(model, e, H, row_weights)
        grad = 2.0 * normal[:6, 6]
        rotation_box = min(radius, rotation_cap)
        box = np.array([radius, radius, radius, rotation_box, rotation_box, rotation_box])
        feasible = e.violation <= settings.feasibility_tol
        normaliser = 1.0 / max(H.ravel()[::7].tolist())  # the largest |entry| of a positive definite matrix
        H_n, grad_n = normaliser * H, normaliser * grad
        guess = _kkt_guess(H_n, grad_n, Jg, g, Jh, h, box, working, b.kkt)
        if guess is not None and feasible and _converged(guess, normaliser, grad, Jg, Jh, scale, e.cost, settings):
            return e, "optimal", iteration
        if iteration == settings.max_iterations:
            return e, "max_iterations", iteration
        iteration += 1
        result = qp.solve(H_n, grad_n, Jg, g, Jh, h, box, guess)
        if result is None:
            if restored or feasible:
                return e, "max_iterations", iteration
            e, restored = _restore(model, e, settings), True
            continue
        if feasible and _converged(result, normaliser, grad, Jg, Jh, scale, e.cost, settings):
            return e, "optimal", iteration
        zeta, y, z = result
        working = _working_set(z, n_in)
        y, z = y / normaliser, z[:n_in] / normaliser
        step = max(map(abs, (zeta * scale).tolist()))
        rho = max(rho, 2.0 * max(map(abs, y.tolist()), default=0.0), 2.0 * max(map(abs, z.tolist()), default=0.0))
        # The QP meets the linearised constraints, so the model's violation after the step is zero.
        predicted = -(grad.dot(zeta) + 0.5 * zeta.dot(H.dot(zeta))) + rho * e.violation
        merit = e.cost + rho * e.violation
        if predicted <= _NEGLIGIBLE * merit + 1e-20:  # a relative decrease the optimum is not worth
            if feasible:
                return e, "optimal", iteration
            predicted = 1e-300
        trial = model.evaluate(model.twist(zeta, e))
        ratio = (merit - trial.cost - rho * trial.violation) / predicted
        if ratio < 0.25 and trial.violation > e.violation:
            # Second-order correction: the step's drift off curved constraints, undone to first order.
            corrected = _second_order_correction(model, trial)
            corrected_ratio = (merit - corrected.cost - rho * corrected.violation) / predicted
            if corrected_ratio > ratio:
                trial, ratio = corrected, corrected_ratio
        zeta_step = max(map(abs, zeta.tolist()))
        if ratio < 0.25:
            radius = max(0.25 * zeta_step, 1e-12)
        elif ratio > 0.75 and zeta_step > 0.8 * radius:
            radius = min(2.0 * radius, settings.max_trust_radius_m)
        if ratio > 1e-4:
            e = trial
            if e.violation <= settings.feasibility_tol and (
                    (step <= settings.step_tol and predicted <= _NEGLIGIBLE * merit + 1e-20)
                    or (step <= _CERTIFY_AFTER_STEP and _stationary(model, e, y, z, H, settings))):
                return e, "optimal", iteration


def _converged(qp_solution: tuple[np.ndarray, np.ndarray, np.ndarray], normaliser: float, grad: np.ndarray,
               Jg: np.ndarray, Jh: np.ndarray, scale: np.ndarray, cost: float, settings: SolverSettings) -> bool:
    """Whether a QP solution (normalised multipliers, trust-region entries of z ignored) stops the
    SQP at a feasible iterate: its step is below `step_tol` and changes the cost by a negligible
    fraction (a tiny step along a steep gradient still pays, e.g. onto an active constraint), or
    it is below `kkt_step_tol` with the Lagrangian's gradient below `kkt_tol`."""
    zeta, y, z = qp_solution
    step = max(map(abs, (zeta * scale).tolist()))
    if step <= settings.step_tol and abs(float(grad.dot(zeta))) <= _NEGLIGIBLE * cost + 1e-20:
        return True
    if step > settings.kkt_step_tol:
        return False
    lagrangian = grad + (Jg.T.dot(y) + Jh.T.dot(z[: len(Jh)])) / normaliser
    return max(map(abs, (lagrangian * scale).tolist())) <= settings.kkt_tol


def _stationary(model: _Model, e: _Iterate, y: np.ndarray, z: np.ndarray, H: np.ndarray,
                settings: SolverSettings) -> bool:
    """Whether the last QP's multipliers y, z certify the feasible iterate e that its step reached,
    as the next QP would: the Lagrangian's gradient below `kkt_tol`, z >= 0 and nonzero only on
    active inequalities, and the next step (at most |gradient| / lambda_min(H) in zeta, H the last
    QP's Hessian) below `kkt_step_tol`. After a Newton step the gradient is second-order in the
    step, so this saves the QP that would only confirm a zero step."""
    Jg, _, Jh, h = model.constraints(e)
    Jr_r = e.E[: model.b.C, :7]
    lagrangian = 2.0 * Jr_r[:, :6].T.dot(Jr_r[:, 6]) + Jg.T.dot(y) + Jh.T.dot(z)
    values = lagrangian.tolist()
    if max(abs(v * s) for v, s in zip(values, model.scale.tolist())) > settings.kkt_tol:
        return False
    if not all(zi >= -_KKT_GUESS_TOL and (zi <= _KKT_GUESS_TOL or hi >= -settings.feasibility_tol)
               for zi, hi in zip(z.tolist(), h.tolist())):
        return False
    lowest = float(dsyevd(H, compute_v=0)[0][0])
    next_step = math.sqrt(sum(v * v for v in values)) / lowest * max(model.scale.tolist()) if lowest > 0.0 else _INF
    return next_step <= settings.kkt_step_tol


def _prefer(model: _Model, e: _Iterate, preference: Preference, settings: SolverSettings) -> tuple[_Iterate, int]:
    """Lexicographic second phase: Gauss-Newton on the preference within the directions that keep
    every cost row, equality and active inequality where the first phase left them (the null space
    of their Jacobian), each step corrected back onto those values to first order."""
    kept_values, _ = model.kept(e)
    cost_limit = e.cost + 1e-10 + 1e-8 * e.cost
    violation_limit = max(e.violation, settings.feasibility_tol)
    radius = settings.max_rotation_rad * model.size_m
    rp, Jp = preference(e.T, e.c)
    iteration = 0
    for iteration in range(1, settings.max_iterations + 1):
        values, J = model.kept(e)
        _, sigma, Vt = np.linalg.svd(J, full_matrices=True)
        rank = int((sigma > 1e-7 * max(sigma[0], 1e-300)).sum()) if sigma.size else 0
        if rank == 6:
            break
        free = Vt[rank:].T  # scaled twists that keep the first phase's values
        correction = -np.linalg.lstsq(J, values - kept_values, rcond=1e-7)[0]
        A = (Jp * model.scale) @ free
        eta = -np.linalg.solve(A.T @ A + 1e-12 * np.eye(A.shape[1]), A.T @ (rp + (Jp * model.scale) @ correction))
        zeta = correction + free @ eta
        zeta_step = float(np.abs(zeta).max())
        if zeta_step > radius:
            zeta *= radius / zeta_step
        trial = model.evaluate(model.twist(zeta, e))
        rp_trial, Jp_trial = preference(trial.T, trial.c)
        if trial.cost <= cost_limit and trial.violation <= violation_limit and rp_trial @ rp_trial < rp @ rp:
            e, rp, Jp = trial, rp_trial, Jp_trial
            if float(np.abs(zeta * model.scale).max()) <= settings.step_tol:
                break
        else:
            radius = 0.25 * min(radius, zeta_step)
            if radius < settings.step_tol:
                break
    return e, iteration


def solve_problem(
    problem: KpamProblem,
    keypoints_W: Mapping[str, Sequence[float] | np.ndarray],
    *,
    preference: Preference | None = None,
    initial_T: np.ndarray | None = None,
    settings: SolverSettings = DEFAULT_SETTINGS,
) -> KpamSolution:
    """T_action for world-frame keypoints on a built problem (see the module docstring).

    `preference` (e.g. `MinimalRotation()`) chooses among the solutions of equal cost: after the
    SQP converges, it is minimised only along the directions the spec leaves free, so the spec's
    cost and constraints are unchanged. `initial_T` replaces the initial guess.
    """
    start_s = time.perf_counter()
    model = _Model(problem, keypoint_matrix(problem, keypoints_W))
    if initial_T is None:
        e = _start(problem, model, settings)
        # The start is then the closed-form optimum: the SQP would only certify it.
        e, status, iterations = (e, "optimal", 0) if model.b.fit_is_optimum else _sqp(
            model, e, _workspace_qp(problem, settings), settings)
    else:
        e = model.evaluate(np.ascontiguousarray(np.array(initial_T, float)))
        e, status, iterations = _sqp(model, e, _workspace_qp(problem, settings), settings)
    if preference is not None and status == "optimal":
        e, more = _prefer(model, e, preference, settings)
        iterations += more
    return _finish(model, e, status, iterations, start_s, settings)


def solve_kpam(
    problem_or_spec: KpamProblem | KpamSpec,
    keypoints_W: Mapping[str, Sequence[float] | np.ndarray],
    *,
    frames: Mapping[str, np.ndarray] | None = None,
    preference: Preference | None = None,
    initial_T: np.ndarray | None = None,
    settings: SolverSettings = DEFAULT_SETTINGS,
) -> KpamSolution:
    """Solve a built problem, or build one from a spec against `frames` (required with a spec) and solve it.

    Build once with `build_problem` and call `solve_problem` to solve many keypoint sets fast.
    """
    if isinstance(problem_or_spec, KpamProblem):
        problem = problem_or_spec
    elif frames is None:
        raise TypeError("solve_kpam: a spec needs the fixture frames it refers to (frames=...)")
    else:
        problem = build_problem(problem_or_spec, frames)
    return solve_problem(problem, keypoints_W, preference=preference, initial_T=initial_T, settings=settings)
