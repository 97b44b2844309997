"""The kPAM action solver: sequential QP over SE(3) on proxsuite (paper eq. 5).

    minimise_T  f(T) = sum_i w_i ||r_i(T p)||^2   s.t.  g(T p) = 0,  h(T p) <= 0.

Each iteration linearises the problem at T in a left twist xi = (v, w) about a centre c (the
keypoints held by point equalities, else all keypoints; T <- X_Wc exp6(xi) X_cW T), scaled to
zeta = (v, size w) so every coordinate is metres of keypoint motion: the costs by Gauss-Newton
(H = 2 J^T J, gradient 2 J^T r), the constraints to first order, and solves

    min_zeta  1/2 zeta^T H zeta + grad^T zeta
    s.t.      g + G zeta = 0,  h + C zeta <= 0,  |zeta|_inf <= Delta

with proxsuite's dense solver: one QP object per problem, initialised at each solve's first
iteration (so a result depends on its input only) and updated after, each QP warm-started at the
zero step with the previous iteration's multipliers (its active set). Steps are
accepted by the ratio of actual to predicted decrease of the l1 merit f + rho (|g|_1 + |h|_+)
(after a second-order correction when a step drifts off curved constraints); the trust radius
Delta adapts. Tolerance balls (point_to_point with tolerance_m > 0) add their curvature to H,
weighted by their multipliers. It stops on step size, or on the KKT residual with a small step.
A QP without a feasible point triggers a restoration phase (Gauss-Newton on the squared
violation); if that cannot reach feasibility the spec is infeasible for these keypoints and the
solution names the constraints that stay violated.

Initial guess: see `initial_guesses`. A secondary preference is minimised afterwards, only along
the directions the spec leaves free (`_prefer`).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import proxsuite

from kpam_bt.kpam.preference import Preference, twist_about
from kpam_bt.kpam.problem import KeypointsError, KpamProblem, build_problem, keypoint_matrix, minus_skew
from kpam_bt.kpam.spec import KpamSpec

_INF = 1e20


@dataclass(frozen=True)
class SolverSettings:
    max_iterations: int = 60
    step_tol: float = 1e-7  # [m, rad]: stop when the step's largest component is below
    kkt_tol: float = 1e-10  # [cost / rad]: stop when the Lagrangian's gradient is below (and feasible) ...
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


@dataclass(frozen=True)
class KpamSolution:
    """The action and how well it meets the spec.

    `cost` is the spec's cost (preferences excluded); `residuals` maps each term's place in the
    spec (``costs[0]``, ``constraints[1]``) to its cost (costs) or its violation (constraints);
    `conflicting` describes the constraints an infeasible spec cannot meet together.
    """

    T_action: np.ndarray
    cost: float
    residuals: dict[str, float]
    max_violation: float
    iterations: int
    status: str  # 'optimal' | 'infeasible' | 'max_iterations'
    solve_time_s: float
    conflicting: tuple[str, ...] = ()

    @property
    def message(self) -> str:
        if self.status == "infeasible":
            return f"infeasible: {' conflicts with '.join(self.conflicting)}"
        return self.status


class _Blocks:
    """Per-problem constants of the evaluation: row blocks as slices, and Jacobian parts that never change."""

    def __init__(self, problem: KpamProblem):
        C, E, I, G = problem.n_cost, problem.n_eq, problem.n_ineq, problem.n_norm
        self.cost = slice(0, C)
        self.eq = slice(C, C + E)
        self.ineq = slice(C + E, C + E + I)
        self.norm = slice(C + E + I, C + E + I + 3 * G)
        self.abs = slice(C + E + I + 3 * G, len(problem.delta))
        self.has_norm, self.has_abs = G > 0, problem.n_abs > 0
        self.delta = problem.delta[:, None]
        self.J_translation = self.delta * problem.normal_W
        self.cost_scale = problem.cost_sqrt_weight[:, None]
        self.unit_rows = np.flatnonzero(problem.unit)
        self.has_units = len(self.unit_rows) > 0
        self.N = problem.normal_W
        # The twist's centre: keypoints held by point equalities if any (rotating about them leaves
        # them in place to every order, so steps do not drift off those constraints), else all.
        held = problem.select[self.eq][problem.delta[self.eq] == 1.0]
        pivot = np.abs(held).sum(axis=0) if len(held) else np.ones(problem.select.shape[1])
        self.pivot_weights = pivot / pivot.sum()


class _Model:
    """Evaluates every row, residual and Jacobian of one problem for one set of keypoints."""

    def __init__(self, problem: KpamProblem, P: np.ndarray):
        blocks = problem.workspace.get("blocks")
        if blocks is None:
            blocks = problem.workspace["blocks"] = _Blocks(problem)
        self.__dict__.update(blocks.__dict__)
        self.p = problem
        self.P = P
        X = problem.select @ P
        if self.has_units:
            axes = X[self.unit_rows]
            lengths = np.sqrt(np.einsum("ij,ij->i", axes, axes))
            if lengths.min() < 1e-9:
                raise KeypointsError("keypoints: an axis of the spec joins two keypoints at the same position")
            X[self.unit_rows] = axes / lengths[:, None]
        self.X = X
        self.pivot_O = self.pivot_weights @ P
        # Jacobians are taken in the scaled twist zeta = xi / scale = (v, size w), size the keypoints'
        # RMS spread: every coordinate is metres of keypoint motion, which conditions the QP.
        spread = P - P.sum(axis=0) / len(P)
        self.size_m = max(float(np.sqrt(np.einsum("ij,ij->", spread, spread) / len(P))), 0.01)
        self.scale = np.ones(6)
        self.scale[3:] = 1.0 / self.size_m
        self.minus_skew_N = problem.minus_skew_normal_W * (1.0 / self.size_m)  # rotation columns, scaled

    def twist(self, zeta: np.ndarray, e: dict) -> np.ndarray:
        """e's transform moved by the scaled twist zeta about e's centre."""
        return twist_about(zeta * self.scale, e["c"]) @ e["T"]

    def evaluate(self, T: np.ndarray) -> dict:
        p = self.p
        R, t = T[:3, :3], T[:3, 3]
        Y = self.X @ R.T + self.delta * t
        f = np.einsum("ij,ij->i", Y, self.N)
        c = R @ self.pivot_O + t
        J = np.empty((len(Y), 6))
        J[:, :3] = self.J_translation
        J[:, 3:] = np.einsum("kij,kj->ki", self.minus_skew_N, Y - self.delta * c)  # (y - delta c) x n / size
        value = f - p.offset_W
        r = p.cost_sqrt_weight * value[self.cost]
        g, Jg = value[self.eq], J[self.eq]
        h, Jh = value[self.ineq], J[self.ineq]
        if self.has_norm or self.has_abs:
            h_parts, Jh_parts = [h], [Jh]
            if self.has_norm:
                d = value[self.norm].reshape(-1, 3)
                length = np.linalg.norm(d, axis=1)
                h_parts.append(length - p.norm_tol)
                unit_d = d / np.maximum(length, 1e-12)[:, None]
                Jh_parts.append(np.einsum("gi,gij->gj", unit_d, J[self.norm].reshape(-1, 3, 6)))
            if self.has_abs:
                sign = np.where(f[self.abs] >= 0.0, 1.0, -1.0)
                h_parts.append(p.abs_bound - sign * f[self.abs])
                Jh_parts.append(-sign[:, None] * J[self.abs])
            h, Jh = np.concatenate(h_parts), np.vstack(Jh_parts)
        violation = float(np.abs(g).sum() + np.maximum(h, 0.0).sum())
        e = dict(T=T, c=c, Y=Y, r=r, Jr=self.cost_scale * J[self.cost], g=g, Jg=Jg, h=h, Jh=Jh,
                 cost=float(r @ r), violation=violation)
        if self.has_norm:
            # Curvature of ||d|| through d's linearisation, for the Lagrangian's Hessian.
            J_d = J[self.norm].reshape(-1, 3, 6)
            projector = np.eye(3) - unit_d[:, :, None] * unit_d[:, None, :]
            curvature = np.einsum("gia,gij,gjb->gab", J_d, projector, J_d)
            e["norm_curvature"] = curvature / np.maximum(length, 1e-12)[:, None, None]
        return e

    def merits(self, Ts: np.ndarray, rho: float) -> np.ndarray:
        """The merit cost + rho * violation of each of the (n, 4, 4) transforms `Ts`, in one pass."""
        p = self.p
        Y = np.einsum("kj,nij->nki", self.X, Ts[:, :3, :3]) + self.delta * Ts[:, None, :3, 3]
        f = np.einsum("nki,ki->nk", Y, self.N)
        value = f - p.offset_W
        cost = ((p.cost_sqrt_weight * value[:, self.cost]) ** 2).sum(axis=1)
        violation = np.abs(value[:, self.eq]).sum(axis=1) + np.maximum(value[:, self.ineq], 0.0).sum(axis=1)
        if self.has_norm:
            length = np.linalg.norm(value[:, self.norm].reshape(len(Ts), -1, 3), axis=2)
            violation += np.maximum(length - p.norm_tol, 0.0).sum(axis=1)
        if self.has_abs:
            violation += np.maximum(p.abs_bound - np.abs(f[:, self.abs]), 0.0).sum(axis=1)
        return cost + rho * violation

    def kept(self, e: dict) -> tuple[np.ndarray, np.ndarray]:
        """What a secondary preference must not change, and its Jacobian: every cost row (an
        axis cost as its vector R a, whose zero set is the cost's but which, unlike the cost, is
        first-order in the rotation), every equality and every active inequality."""
        axis = self.p.unit[self.cost]
        u = e["Y"][self.cost][axis]
        J_axis = np.zeros((len(u), 3, 6))
        J_axis[:, :, 3:] = minus_skew(u) / self.size_m  # d(R a)/dw = w x u = -[u]x w
        active = e["h"] > -1e-9
        values = np.concatenate([e["r"][~axis], u.ravel(), e["g"], e["h"][active]])
        jacobian = np.vstack([e["Jr"][~axis], J_axis.reshape(-1, 6), e["Jg"], e["Jh"][active]])
        return values, jacobian


def _kabsch(source: np.ndarray, target: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """The T minimising sum w ||T s_i - t_i||^2 (Kabsch), how well the rotation is determined
    (second over first singular value of the weighted cross-covariance, 0 when the points are
    collinear) and the targets' principal direction (the axis a poorly determined fit rolls about).
    """
    s0, t0 = weights @ source, weights @ target  # weights sum to 1
    U, sigma, Vt = np.linalg.svd(((target - t0) * weights[:, None]).T @ (source - s0))
    R = U @ Vt
    if np.dot(np.cross(R[:, 0], R[:, 1]), R[:, 2]) < 0.0:  # a reflection: flip the weakest direction
        U[:, 2] = -U[:, 2]
        R = U @ Vt
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t0 - R @ s0
    return T, float(sigma[1] / max(sigma[0], 1e-300)), U[:, 0]


def _rotations_about(axis: np.ndarray, angles_rad: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotations by each angle about one unit axis (Rodrigues)."""
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(angles_rad)[:, None, None] * K + (1.0 - np.cos(angles_rad))[:, None, None] * (K @ K)


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a to unit vector b."""
    (a0, a1, a2), (b0, b1, b2) = a.tolist(), b.tolist()
    v0, v1, v2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    cos = a0 * b0 + a1 * b1 + a2 * b2
    if cos < -1.0 + 1e-12:
        axis = np.cross(a, [1.0, 0.0, 0.0] if abs(a0) < 0.9 else [0.0, 1.0, 0.0])
        return _rotations_about(axis / np.linalg.norm(axis), np.array([np.pi]))[0]
    K = np.array([[0.0, -v2, v1], [v2, 0.0, -v0], [-v1, v0, 0.0]])
    return np.eye(3) + K + K @ K / (1.0 + cos)


_HALF_TURNS = (np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0]))
_ROLL_ANGLES = np.arange(1, 8) * np.pi / 4
_WELL_DETERMINED = 0.05  # singular value ratio above which a rigid fit fixes the rotation


def initial_guesses(problem: KpamProblem, P: np.ndarray) -> np.ndarray:
    """Candidate starts (n, 4, 4), of which the solver takes the one with the lowest merit.

    With three or more point targets: their rigid (Kabsch) fit, and when the points are nearly
    collinear (the fit leaves the roll about their line to noise) that fit rolled by multiples
    of 45 degrees about the line. Otherwise: the rotations aligning each target axis, or the
    identity and the three half turns, translated to fit the point targets (or keeping the
    keypoints' centroid in place).
    """
    index, goals, weights = problem.target_index, problem.target_W, problem.target_weight
    if len(set(index.tolist())) >= 3:
        T, determined, line = _kabsch(P[index], goals, weights)
        if determined >= _WELL_DETERMINED:
            return T[None]
        center = weights @ goals
        rolls = np.tile(np.eye(4), (len(_ROLL_ANGLES) + 1, 1, 1))
        rolls[1:, :3, :3] = _rotations_about(line, _ROLL_ANGLES)
        rolls[1:, :3, 3] = center - rolls[1:, :3, :3] @ center
        return rolls @ T
    rotations = [_rotation_between((P[end] - P[start]) / np.linalg.norm(P[end] - P[start]), t_W)
                 for start, end, t_W in problem.axis_targets]
    rotations = np.array(rotations or _HALF_TURNS)
    source, goal = (weights @ P[index], weights @ goals) if len(index) else (P.mean(axis=0), P.mean(axis=0))
    guesses = np.tile(np.eye(4), (len(rotations), 1, 1))
    guesses[:, :3, :3] = rotations
    guesses[:, :3, 3] = goal - rotations @ source
    return guesses


class _QP:
    """One proxsuite dense QP in the six (scaled) twist coordinates, initialised once and then updated.

    The trust region is six rows of the inequality block (-box <= zeta <= box) after the
    linearised inequalities. Each solve is warm-started at the zero step with the previous
    solve's multipliers (its active set); the previous step is no guess for a new linearisation.
    """

    def __init__(self, n_eq: int, n_in: int, settings: SolverSettings):
        self.qp = proxsuite.proxqp.dense.QP(6, n_eq, n_in + 6)
        qp_settings = self.qp.settings
        qp_settings.eps_abs = settings.qp_eps_abs
        qp_settings.eps_rel = 0.0
        # The default certificates (1e-4) fire on feasible QPs whose data is millimetres.
        qp_settings.eps_primal_inf = qp_settings.eps_dual_inf = 1e-14
        qp_settings.max_iter = 500
        qp_settings.check_duality_gap = True
        qp_settings.eps_duality_gap_abs = settings.qp_eps_abs
        qp_settings.eps_duality_gap_rel = 0.0
        qp_settings.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START
        self.n_eq, self.n_in = n_eq, n_in
        self.C = np.vstack([np.zeros((n_in, 6)), np.eye(6)])
        self.lower = np.full(n_in + 6, -_INF)
        self.upper = np.zeros(n_in + 6)
        self.zero = np.zeros(6)
        self.y = np.zeros(n_eq)
        self.z = np.zeros(n_in + 6)
        self.initialised = False

    def solve(self, H, grad, G, g, C, h, box) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The step, equality and inequality multipliers; None when the linearised constraints conflict.

        A failed warm-started solve is retried once from scratch (fresh preconditioner, no guess).
        """
        n_in = self.n_in
        self.C[:n_in] = C
        self.lower[n_in:] = -box
        self.upper[:n_in], self.upper[n_in:] = -h, box
        A, b = (G, -g) if self.n_eq else (None, None)
        for cold in (not self.initialised, True):
            if cold:
                self.qp.init(H, grad, A, b, self.C, self.lower, self.upper)
                self.initialised = True
                self.y[:], self.z[:] = 0.0, 0.0
            else:
                self.qp.update(H, grad, A, b, self.C, self.lower, self.upper, update_preconditioner=False)
            self.qp.solve(self.zero, self.y, self.z)
            results = self.qp.results
            if results.info.status == proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED:
                self.y, self.z = results.y.copy(), results.z.copy()
                return results.x, results.y, results.z[:n_in]
            if cold:
                return None
        return None


def _workspace_qp(problem: KpamProblem, settings: SolverSettings) -> _QP:
    key = ("qp", settings.qp_eps_abs)
    if key not in problem.workspace:
        problem.workspace[key] = _QP(problem.n_eq, problem.n_in, settings)
    return problem.workspace[key]


def _merit(e: dict, rho: float) -> float:
    return e["cost"] + rho * e["violation"]


def _restore(model: _Model, e: dict, settings: SolverSettings) -> dict:
    """Gauss-Newton with damping on ||g||^2 + ||max(h, 0)||^2, from the current iterate."""
    damping = 1e-6
    for _ in range(40):
        active = e["h"] > 0.0
        residual = np.concatenate([e["g"], e["h"][active]])
        if residual.size == 0 or np.abs(residual).max() <= settings.feasibility_tol:
            break
        J = np.vstack([e["Jg"], e["Jh"][active]])
        step = -np.linalg.solve(J.T @ J + damping * np.eye(6), J.T @ residual)
        limit = settings.restoration_rotation_rad * model.size_m
        step[3:] *= min(1.0, limit / max(np.abs(step[3:]).max(), 1e-300))
        trial = model.evaluate(model.twist(step, e))
        trial_residual = np.concatenate([trial["g"], np.maximum(trial["h"], 0.0)])
        if trial_residual @ trial_residual < residual @ residual:
            e, damping = trial, max(damping / 3.0, 1e-9)
        else:
            damping *= 10.0
            if damping > 1e6:
                break
    return e


def _second_order_correction(model: _Model, e: dict) -> dict:
    """e moved by the least-norm twist that zeroes its violated constraints to first order."""
    active = e["h"] > 0.0
    residual = np.concatenate([e["g"], e["h"][active]])
    J = np.vstack([e["Jg"], e["Jh"][active]])
    correction = -np.linalg.lstsq(J, residual, rcond=1e-10)[0]
    return model.evaluate(model.twist(correction, e))


def _violations(problem: KpamProblem, e: dict) -> np.ndarray:
    """Each term's largest violation (zero for costs)."""
    per_term = np.zeros(len(problem.terms))
    h_terms = np.concatenate([problem.ineq_term, problem.norm_term, problem.abs_term])
    np.maximum.at(per_term, problem.eq_term, np.abs(e["g"]))
    np.maximum.at(per_term, h_terms, np.maximum(e["h"], 0.0))
    return per_term


def _finish(problem: KpamProblem, e: dict, status: str, iterations: int, start_s: float,
            settings: SolverSettings) -> KpamSolution:
    violations = _violations(problem, e)
    costs = np.bincount(problem.cost_term, weights=e["r"] ** 2, minlength=len(problem.terms))
    n_costs = len(problem.spec.costs)
    residuals = {term.where: float(costs[i] if i < n_costs else violations[i])
                 for i, term in enumerate(problem.terms)}
    max_violation = float(violations.max()) if len(violations) else 0.0
    conflicting: tuple[str, ...] = ()
    if max_violation > settings.violation_tol:
        status = "infeasible"
        conflicting = tuple(problem.terms[i].describe() for i in np.flatnonzero(violations > settings.violation_tol))
    return KpamSolution(
        T_action=e["T"].copy(),
        cost=e["cost"],
        residuals=residuals,
        max_violation=max_violation,
        iterations=iterations,
        status=status,
        solve_time_s=time.perf_counter() - start_s,
        conflicting=conflicting,
    )


def _sqp(model: _Model, e: dict, qp: _QP, settings: SolverSettings) -> tuple[dict, str, int]:
    """The trust-region SQP from iterate `e`: the final iterate, its status and the iterations used.

    Everything is in the scaled twist zeta (see `_Model`); the QP's objective is also normalised
    so that its absolute tolerances mean the same near convergence (tiny gradients) as far from
    it, and its multipliers are scaled back.
    """
    qp.initialised = False  # a fresh preconditioner and zero multipliers: a solve depends on its input only
    if e["cost"] <= 1e-24 and e["violation"] <= settings.feasibility_tol:
        return e, "optimal", 0  # a sum of squares at zero (to rounding), feasible: nothing is better
    rho, radius, restored = 1.0, settings.trust_radius_m, False
    box = np.empty(6)
    rotation_cap = settings.max_rotation_rad * model.size_m
    damping = settings.damping * np.eye(6)
    norm_multipliers = np.zeros(model.p.n_norm)
    norm_rows = slice(model.p.n_ineq, model.p.n_ineq + model.p.n_norm)
    scale = model.scale
    for iteration in range(1, settings.max_iterations + 1):
        Jr = e["Jr"]
        H = 2.0 * (Jr.T @ Jr) + damping
        if model.has_norm:  # the norm constraints' curvature, weighted by their last multipliers
            H += np.einsum("g,gab->ab", norm_multipliers, e["norm_curvature"])
        grad = 2.0 * (Jr.T @ e["r"])
        box[:3], box[3:] = radius, min(radius, rotation_cap)
        normaliser = 1.0 / float(H.max())  # the largest |entry| of a positive semi-definite matrix
        result = qp.solve(normaliser * H, normaliser * grad, e["Jg"], e["g"], e["Jh"], e["h"], box)
        if result is None:
            if restored or e["violation"] <= settings.feasibility_tol:
                return e, "max_iterations", iteration
            e, restored = _restore(model, e, settings), True
            continue
        zeta, y, z = result
        y, z = y / normaliser, z / normaliser
        if model.has_norm:
            norm_multipliers = np.maximum(z[norm_rows], 0.0)
        feasible = e["violation"] <= settings.feasibility_tol
        step = float(np.abs(zeta * scale).max())
        if feasible and (step <= settings.step_tol or (
                step <= settings.kkt_step_tol
                and float(np.abs((grad + e["Jg"].T @ y + e["Jh"].T @ z) * scale).max()) <= settings.kkt_tol)):
            return e, "optimal", iteration
        if y.size:
            rho = max(rho, 2.0 * float(np.abs(y).max()))
        if z.size:
            rho = max(rho, 2.0 * float(np.abs(z).max()))
        # The QP meets the linearised constraints, so the model's violation after the step is zero.
        predicted = -(grad @ zeta + 0.5 * zeta @ H @ zeta) + rho * e["violation"]
        merit = _merit(e, rho)
        if predicted <= 1e-10 * merit + 1e-20:  # a relative decrease the optimum is not worth
            if feasible:
                return e, "optimal", iteration
            predicted = 1e-300
        trial = model.evaluate(model.twist(zeta, e))
        ratio = (merit - _merit(trial, rho)) / predicted
        if ratio < 0.25 and trial["violation"] > e["violation"]:
            # Second-order correction: the step's drift off curved constraints, undone to first order.
            corrected = _second_order_correction(model, trial)
            corrected_ratio = (merit - _merit(corrected, rho)) / predicted
            if corrected_ratio > ratio:
                trial, ratio = corrected, corrected_ratio
        zeta_step = float(np.abs(zeta).max())
        if ratio < 0.25:
            radius = max(0.25 * zeta_step, 1e-12)
        elif ratio > 0.75 and zeta_step > 0.8 * radius:
            radius = min(2.0 * radius, settings.max_trust_radius_m)
        if ratio > 1e-4:
            e = trial
            if step <= settings.step_tol and e["violation"] <= settings.feasibility_tol:
                return e, "optimal", iteration
    return e, "max_iterations", settings.max_iterations


def _prefer(model: _Model, e: dict, preference: Preference, settings: SolverSettings) -> tuple[dict, int]:
    """Lexicographic second phase: Gauss-Newton on the preference within the directions that keep
    every cost row, equality and active inequality where the first phase left them (the null space
    of their Jacobian), each step corrected back onto those values to first order."""
    kept_values, _ = model.kept(e)
    cost_limit = e["cost"] + 1e-10 + 1e-8 * e["cost"]
    violation_limit = max(e["violation"], settings.feasibility_tol)
    radius = settings.max_rotation_rad * model.size_m
    rp, Jp = preference(e["T"], e["c"])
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
        rp_trial, Jp_trial = preference(trial["T"], trial["c"])
        if trial["cost"] <= cost_limit and trial["violation"] <= violation_limit and rp_trial @ rp_trial < rp @ rp:
            e, rp, Jp = trial, rp_trial, Jp_trial
            if float(np.abs(zeta * model.scale).max()) <= settings.step_tol:
                break
        else:
            radius = 0.25 * min(radius, zeta_step)
            if radius < settings.step_tol:
                break
    return e, iteration


def _best_guess(problem: KpamProblem, model: _Model) -> np.ndarray:
    guesses = initial_guesses(problem, model.P)
    return guesses[int(np.argmin(model.merits(guesses, 1.0)))] if len(guesses) > 1 else guesses[0]


def initial_guess(problem: KpamProblem, keypoints_W: Mapping[str, Sequence[float] | np.ndarray]) -> np.ndarray:
    """The start the solver uses: the candidate of `initial_guesses` with the lowest merit (4x4)."""
    return _best_guess(problem, _Model(problem, keypoint_matrix(problem, keypoints_W)))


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
    e = model.evaluate(np.asarray(initial_T, float) if initial_T is not None else _best_guess(problem, model))
    e, status, iterations = _sqp(model, e, _workspace_qp(problem, settings), settings)
    if preference is not None and status == "optimal":
        e, more = _prefer(model, e, preference, settings)
        iterations += more
    return _finish(problem, e, status, iterations, start_s, settings)


def solve_kpam(
    problem_or_spec: KpamProblem | KpamSpec,
    keypoints_W: Mapping[str, Sequence[float] | np.ndarray],
    *,
    frames: Mapping[str, np.ndarray] | None = None,
    preference: Preference | None = None,
    initial_T: np.ndarray | None = None,
    settings: SolverSettings = DEFAULT_SETTINGS,
) -> KpamSolution:
    """Solve a built problem, or build one from a spec (frames default to the shipped cell) and solve it.

    Build once with `build_problem` and call `solve_problem` to solve many keypoint sets fast.
    """
    problem = problem_or_spec if isinstance(problem_or_spec, KpamProblem) else build_problem(problem_or_spec, frames)
    return solve_problem(problem, keypoints_W, preference=preference, initial_T=initial_T, settings=settings)
