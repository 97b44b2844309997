"""Time-optimal timing of a geometric joint path within per-joint velocity and acceleration limits (TOPP-RA).

toppra (Pham and Pham, *A New Approach to Time-Optimal Path Parameterization based on
Reachability Analysis*, 2018) finds the fastest path speed sd(s) along a fixed path q(s), s in
[0, 1], at rest at both ends, subject to

    |q_i'(s) sd| <= v_i    and    |q_i''(s) sd^2 + q_i'(s) sdd| <= a_i    for every joint i,

at N gridpoints (the constraints are imposed at both ends of every grid interval: toppra's
interpolation discretisation). Between two gridpoints the path acceleration sdd is constant, so
sd^2 is linear in s and the time across an interval is 2 ds / (sd_k + sd_k+1). Unlike a single
trapezoid over the whole path, the speed is limited only where the path bends: a joint path that
curves sharply in one place (near a singularity of a straight tool line) slows down there alone.

toppra enforces the limits at the gridpoints; between them they can be exceeded by a little
(sd^2 and q'' vary inside an interval). `TimeOptimalScaling.fit` therefore samples the timed path
densely (`check_samples`) and, where a joint comes closer than CHECK_MARGIN to a limit or exceeds
it, slows the whole profile down uniformly (time times c: qd / c, qdd / c^2) until every sample is
that far within the limits.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import toppra
import toppra.algorithm
import toppra.constraint
from scipy.interpolate import CubicSpline

from kpam_bt.errors import KpamBtError

logging.getLogger("toppra").setLevel(logging.ERROR)  # toppra logs every parameterisation at INFO and a failure at WARNING; failures raise here

GRIDPOINTS_PER_KNOT = 4  # toppra's grid: this many intervals per spline interval ...
MIN_GRIDPOINTS = 60  # ... and at least this many gridpoints over the path
CHECK_SAMPLES = 2000  # the timed path is checked against the limits at this many instants ...
CHECK_MARGIN = 1e-3  # ... and held this fraction inside them there, for what lies between two samples


class TimingError(KpamBtError):
    """toppra found no parameterisation (it should always find one at rest-to-rest; a path with NaNs will not)."""


class _ToppraPath(toppra.interpolator.AbstractGeometricPath):
    """Our spline as toppra's geometric path, so that toppra times exactly the path that is checked and run."""

    def __init__(self, spline: CubicSpline):
        self._spline = spline

    def __call__(self, path_positions: float | np.ndarray, order: int = 0) -> np.ndarray:
        return self._spline(path_positions, order)

    @property
    def dof(self) -> int:
        return int(self._spline.c.shape[2])

    @property
    def path_interval(self) -> np.ndarray:
        return np.array([self._spline.x[0], self._spline.x[-1]])


@dataclass(frozen=True, eq=False)
class TimeOptimalScaling:
    """s(t) from 0 to 1, at rest at both ends: constant path acceleration between gridpoints.

    s_grid (K+1,) the gridpoints, sd_grid (K+1,) the path speed there [1/s], t_grid (K+1,) when
    each is reached [s].
    """

    s_grid: np.ndarray
    sd_grid: np.ndarray
    t_grid: np.ndarray

    @classmethod
    def fit(
        cls,
        spline: CubicSpline,
        velocity_rad_s: np.ndarray,
        acceleration_rad_s2: np.ndarray,
        check_samples: int = CHECK_SAMPLES,
    ) -> TimeOptimalScaling:
        """The time-optimal profile of the spline q(s) (s in [0, 1]) within the limits (7,), checked densely."""
        v_lim, a_lim = np.asarray(velocity_rad_s, float), np.asarray(acceleration_rad_s2, float)
        v_check, a_check = (1.0 - CHECK_MARGIN) * v_lim, (1.0 - CHECK_MARGIN) * a_lim
        knots = spline.x
        count = max(MIN_GRIDPOINTS, GRIDPOINTS_PER_KNOT * (len(knots) - 1) + 1)
        gridpoints = np.unique(np.concatenate([knots, np.linspace(knots[0], knots[-1], count)]))
        constraints = [
            toppra.constraint.JointVelocityConstraint(v_lim),
            toppra.constraint.JointAccelerationConstraint(
                a_lim, discretization_scheme=toppra.constraint.DiscretizationType.Interpolation
            ),
        ]
        solver = toppra.algorithm.TOPPRA(constraints, _ToppraPath(spline), gridpoints=gridpoints, solver_wrapper="seidel")
        solver.compute_parameterization(0.0, 0.0)
        sd = solver.problem_data.sd_vec
        if solver.problem_data.return_code != toppra.algorithm.ParameterizationReturnCode.Ok or sd is None:
            raise TimingError(f"toppra found no time parameterisation ({solver.problem_data.return_code})")
        sd = np.maximum(np.asarray(sd, float), 0.0)
        scaling = cls._from_speeds(gridpoints, sd)
        t = np.linspace(0.0, scaling.duration_s, check_samples)
        s, s_d, s_dd = scaling.at_many(t)
        q_d, q_dd = spline(s, 1), spline(s, 2)
        velocity_ratio = float(np.max(np.abs(q_d * s_d[:, None]) / v_check))
        acceleration_ratio = float(np.max(np.abs(q_dd * s_d[:, None] ** 2 + q_d * s_dd[:, None]) / a_check))
        slow_down = max(1.0, velocity_ratio, math.sqrt(acceleration_ratio))
        return cls._from_speeds(gridpoints, sd / slow_down) if slow_down > 1.0 else scaling

    @classmethod
    def _from_speeds(cls, s_grid: np.ndarray, sd_grid: np.ndarray) -> TimeOptimalScaling:
        speeds = sd_grid[:-1] + sd_grid[1:]
        with np.errstate(divide="ignore"):
            dt = np.where(speeds > 0.0, 2.0 * np.diff(s_grid) / speeds, 0.0)
        return cls(s_grid, sd_grid, np.concatenate([[0.0], np.cumsum(dt)]))

    @property
    def duration_s(self) -> float:
        return float(self.t_grid[-1])

    def at_many(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s, sd, sdd) at the times t [s] (clamped to [0, duration])."""
        t = np.clip(np.asarray(t, float), 0.0, self.duration_s)
        k = np.clip(np.searchsorted(self.t_grid, t, side="right") - 1, 0, len(self.t_grid) - 2)
        tau = t - self.t_grid[k]
        dt = self.t_grid[k + 1] - self.t_grid[k]
        sd0, sd1 = self.sd_grid[k], self.sd_grid[k + 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            sdd = np.where(dt > 0.0, (sd1 - sd0) / dt, 0.0)
        s = np.minimum(self.s_grid[k] + sd0 * tau + 0.5 * sdd * tau**2, self.s_grid[k + 1])
        return s, sd0 + sdd * tau, sdd
