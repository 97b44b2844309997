"""The baseline's action and result: a `KpamSolution` (so every downstream skill takes it unchanged) plus the pose fit.

`pose_baseline_action` is the whole method for given keypoints: fit the reference, move the fit
to the reference's goal, T_action = X_WO_goal inv(X_WO_fit), and evaluate the spec there.

Its fields mean what they mean for kPAM, evaluated at the baseline's action: `cost`, `residuals`
and `max_violation` are the task spec's cost, per-term cost or violation, and largest violation
at T_action, computed by the kPAM solver's own evaluation, so a baseline run and a kPAM run
report comparable numbers (a small mug's handle off the peg shows as a violated
``constraints[0]``). The baseline acts on none of them. `status` is 'optimal' (the fit is solved
in closed form), `iterations` 0, `conflicting` empty (the spec is not infeasible; the baseline
just does not try to meet it).

This module imports the kPAM solver (proxsuite, Pinocchio); the skill imports it only when it runs.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np

from kpam_bt.kpam.problem import KpamProblem
from kpam_bt.kpam.solver import DEFAULT_SETTINGS, KpamSolution, solve_problem
from kpam_bt.transforms import inv
from kpam_bt_pose_baseline.fit import fit_pose
from kpam_bt_pose_baseline.reference import ReferenceInstance


@dataclass(frozen=True)
class PoseBaselineSolution(KpamSolution):
    """A `KpamSolution` from the pose baseline: T_action = X_WO_goal inv(X_WO_fit), and the fit behind it.

    `X_WO_fit` is the reference instance's frame fitted to the detected keypoints, `scale` the
    fitted uniform scale (1.0 for a rigid fit), `fit_rms_m` the fit's weighted RMS keypoint
    residual [m], `reference` the reference instance's name, `fitted` the keypoints used.
    """

    X_WO_fit: np.ndarray | None = None
    scale: float = 1.0
    fit_rms_m: float = 0.0
    reference: str = ""
    fitted: tuple[str, ...] = ()


def evaluate_action(problem: KpamProblem, keypoints_W: Mapping[str, np.ndarray], T_action: np.ndarray) -> KpamSolution:
    """The spec's cost, per-term residuals and violations at `T_action`, as the solver reports them.

    A solve with no iterations started at `T_action`: the solver evaluates its start and takes no
    step (the plugin's tests check that T_action comes back unchanged). Its status is
    'infeasible' when a constraint is violated, else 'max_iterations' (or 'optimal' when the
    start is exact).
    """
    return solve_problem(problem, keypoints_W, initial_T=T_action, settings=replace(DEFAULT_SETTINGS, max_iterations=0))


def pose_baseline_action(
    reference: ReferenceInstance,
    problem: KpamProblem,
    keypoints_W: Mapping[str, np.ndarray],
    weights: Mapping[str, float],
    *,
    with_scale: bool = False,
) -> PoseBaselineSolution:
    """The baseline's action for world keypoints `keypoints_W`, fitting the keypoints named in `weights` (name -> w > 0).

    Raises `kpam_bt_pose_baseline.fit.DegenerateFitError` when those cannot fix a pose.
    """
    start_s = time.perf_counter()
    fitted = tuple(weights)
    fit = fit_pose(
        reference.points_O(fitted),
        np.array([keypoints_W[name] for name in fitted]),
        np.array([weights[name] for name in fitted]),
        with_scale=with_scale,
    )
    T_action = reference.X_WO_goal @ inv(fit.X_WO)
    at_action = evaluate_action(problem, keypoints_W, T_action)
    return PoseBaselineSolution(
        T_action=T_action,
        cost=at_action.cost,
        residuals=at_action.residuals,
        max_violation=at_action.max_violation,
        iterations=0,
        status="optimal",
        solve_time_s=time.perf_counter() - start_s,
        X_WO_fit=fit.X_WO,
        scale=fit.scale,
        fit_rms_m=fit.rms_m,
        reference=reference.name,
        fitted=fitted,
    )
