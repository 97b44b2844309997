"""Time-parameterised joint trajectories for the Panda, within its velocity and acceleration limits.

A trajectory is a chain of pieces. Each piece is a geometric path q(s), s in [0, 1], timed by a
path speed profile s(t) that starts and ends at rest:

    qd(t)  = q'(s) sd(t)
    qdd(t) = q''(s) sd(t)^2 + q'(s) sdd(t)

Two kinds of path, each with the fastest profile for it:
- `trajectory_through_waypoints`: straight joint-space segments, stopping at every waypoint
  (sparse waypoints: direct moves, planner output). A straight segment at rest at both ends is
  fastest with a trapezoid (`TrapezoidScaling`): accelerate at A, cruise at V, decelerate, with
  max|q_i'| V <= v_i and max|q_i'| A <= a_i for the joint that moves most against its limits.
  The executed path is exactly the polyline a collision checker sees.
- `trajectory_along_path`: one C2 cubic spline through a dense joint path with no stops (a
  Cartesian straight line solved by IK every few millimetres; lift-move-descend as one motion),
  timed time-optimally by TOPP-RA (`kpam_bt.motion.time_optimal`): the speed is limited only
  where the path bends. ``timing="trapezoid"`` instead times the whole spline with one
  trapezoid whose V and A satisfy the limits at the path's worst point,

      max|q_i'| V <= v_i    and    max|q_i''| V^2 + max|q_i'| A <= a_i,

  which is what every spline got before (kept for `kpam-bt bench trajectory`).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np
from scipy.interpolate import CubicSpline

from kpam_bt.motion.kinematics import ARM_JOINT_NAMES, panda_urdf_path
from kpam_bt.motion.time_optimal import TimeOptimalScaling

Timing = Literal["time_optimal", "trapezoid"]  # how a spline is timed (a straight segment always by its trapezoid)

# Franka Emika's datasheet (Panda, joint space): maximum joint accelerations [rad/s^2].
PANDA_ACCELERATION_LIMITS_RAD_S2 = (15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0)


@dataclass(frozen=True)
class JointSpeedLimits:
    """Per-joint speed limits of the 7 arm joints."""

    velocity_rad_s: tuple[float, ...]
    acceleration_rad_s2: tuple[float, ...]

    def scaled(self, speed_fraction: float) -> JointSpeedLimits:
        """Velocity limits times speed_fraction and acceleration limits times speed_fraction^2,
        so the motion keeps its shape and only slows down (0 < speed_fraction <= 1)."""
        if not 0.0 < speed_fraction <= 1.0:
            raise ValueError(f"speed_fraction must be in (0, 1], got {speed_fraction}")
        return JointSpeedLimits(
            tuple(v * speed_fraction for v in self.velocity_rad_s),
            tuple(a * speed_fraction**2 for a in self.acceleration_rad_s2),
        )


def panda_speed_limits(urdf_path: str | Path | None = None) -> JointSpeedLimits:
    """The Panda's velocity limits read from the URDF pybullet loads, and the datasheet's accelerations."""
    joints = {j.get("name"): j for j in ET.parse(urdf_path or panda_urdf_path()).getroot().iter("joint")}
    velocity = tuple(float(joints[name].find("limit").get("velocity")) for name in ARM_JOINT_NAMES)
    return JointSpeedLimits(velocity, PANDA_ACCELERATION_LIMITS_RAD_S2)


@dataclass(frozen=True)
class TrapezoidScaling:
    """s(t) from 0 to 1 at rest at both ends: accelerate at A, cruise at V, decelerate at A.

    When V^2 / A > 1 the cruise phase vanishes and the peak speed is sqrt(A) (a triangle).
    """

    peak_velocity_1_s: float  # V [1/s]
    acceleration_1_s2: float  # A [1/s^2]

    @property
    def accel_time_s(self) -> float:
        return min(self.peak_velocity_1_s / self.acceleration_1_s2, math.sqrt(1.0 / self.acceleration_1_s2))

    @property
    def duration_s(self) -> float:
        t_a = self.accel_time_s
        v = self.acceleration_1_s2 * t_a
        return 2 * t_a + (1.0 - v * t_a) / v

    def at_many(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(s, sd, sdd) at the times t [s] from the start (clamped to [0, duration])."""
        a, t_a, T = self.acceleration_1_s2, self.accel_time_s, self.duration_s
        v = a * t_a
        t = np.clip(np.asarray(t, float), 0.0, T)
        r = T - t
        accelerating, cruising = t < t_a, t <= T - t_a
        s = np.where(accelerating, 0.5 * a * t * t, np.where(cruising, 0.5 * v * t_a + v * (t - t_a), 1.0 - 0.5 * a * r * r))
        sd = np.where(accelerating, a * t, np.where(cruising, v, a * r))
        sdd = np.where(accelerating, a, np.where(cruising, 0.0, -a))
        return s, sd, sdd


def _fit_scaling(d1_max: np.ndarray, d2_max: np.ndarray, limits: JointSpeedLimits) -> TrapezoidScaling:
    """The fastest trapezoid with max|q'| V <= v and max|q''| V^2 + max|q'| A <= a for every joint."""
    v_lim = np.asarray(limits.velocity_rad_s)
    a_lim = np.asarray(limits.acceleration_rad_s2)
    with np.errstate(divide="ignore"):
        V = float(np.min(v_lim / d1_max))
        # Leave at least half of each joint's acceleration budget for speeding up along the path.
        V = min(V, float(np.min(np.sqrt(0.5 * a_lim / d2_max))))
        A = float(np.min((a_lim - d2_max * V**2) / d1_max))
    return TrapezoidScaling(V, A)


@dataclass(frozen=True)
class LinearPath:
    """q(s) = q_from + s (q_to - q_from)."""

    q_from: np.ndarray
    q_to: np.ndarray

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(q, dq/ds) at the path parameters s (M,): (M, 7) each."""
        dq = self.q_to - self.q_from
        return self.q_from + np.multiply.outer(s, dq), np.broadcast_to(dq, (len(s), len(dq)))

    def derivative_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(max|q'|, max|q''|) per joint over s in [0, 1]."""
        return np.abs(self.q_to - self.q_from), np.zeros_like(self.q_from)


@dataclass(frozen=True)
class SplinePath:
    """A C2 cubic spline through dense joint waypoints, knots at normalised joint-space chord length."""

    spline: CubicSpline

    @classmethod
    def through(cls, waypoints: np.ndarray) -> SplinePath:
        chord = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(chord)]) / chord.sum()
        return cls(CubicSpline(s, waypoints, axis=0))

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(q, dq/ds) at the path parameters s (M,): (M, 7) each."""
        return self.spline(s), self.spline(s, 1)

    def derivative_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Exact maxima: per interval q' is quadratic (check its ends and its vertex), q'' is linear."""
        c = self.spline.c  # (4, intervals, joints): c0 x^3 + c1 x^2 + c2 x + c3 on local x in [0, h]
        h = np.diff(self.spline.x)[:, None]
        c0, c1, c2 = c[0], c[1], c[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x_vertex = np.where(c0 != 0.0, -c1 / (3 * c0), 0.0)
        x_vertex = np.clip(x_vertex, 0.0, h)
        candidates = [np.zeros_like(c0), np.broadcast_to(h, c0.shape), x_vertex]
        d1 = np.max([np.abs(3 * c0 * x**2 + 2 * c1 * x + c2) for x in candidates], axis=(0, 1))
        d2 = np.max([np.abs(2 * c1), np.abs(6 * c0 * h + 2 * c1)], axis=(0, 1))
        return d1, d2


@dataclass(frozen=True)
class TrajectoryPiece:
    """One path timed rest to rest, starting at start_s on the trajectory's clock."""

    path: LinearPath | SplinePath
    scaling: TrapezoidScaling | TimeOptimalScaling
    start_s: float

    @classmethod
    def timed(
        cls, path: LinearPath | SplinePath, limits: JointSpeedLimits, start_s: float, timing: Timing = "time_optimal"
    ) -> TrajectoryPiece:
        """A straight segment by its trapezoid; a spline time-optimally (or by one trapezoid, `timing`)."""
        if isinstance(path, SplinePath) and timing == "time_optimal":
            scaling = TimeOptimalScaling.fit(path.spline, np.asarray(limits.velocity_rad_s), np.asarray(limits.acceleration_rad_s2))
            return cls(path, scaling, start_s)
        return cls(path, _fit_scaling(*path.derivative_bounds(), limits), start_s)

    @property
    def end_s(self) -> float:
        return self.start_s + self.scaling.duration_s

    def sample_many(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(q, qd) at the trajectory's times t (M,): (M, 7) each."""
        s, sd, _ = self.scaling.at_many(t - self.start_s)
        q, dq_ds = self.path.at(s)
        return q, dq_ds * sd[:, None]

    def path_samples(self, max_step_rad: float) -> np.ndarray:
        """Configurations along the path, no joint moving more than max_step_rad between two."""
        d1, _ = self.path.derivative_bounds()
        n = max(1, math.ceil(float(d1.max()) / max_step_rad))
        return self.path.at(np.linspace(0.0, 1.0, n + 1))[0]


@dataclass(frozen=True)
class JointTrajectory:
    """q(t) and qd(t) of the 7 arm joints for t in [0, duration_s]; at rest at both ends."""

    q_start: np.ndarray
    pieces: tuple[TrajectoryPiece, ...]

    @property
    def duration_s(self) -> float:
        return self.pieces[-1].end_s if self.pieces else 0.0

    @property
    def q_end(self) -> np.ndarray:
        return self.sample(self.duration_s)[0]

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(q [rad], qd [rad/s]) at time t [s]; held at the ends outside [0, duration_s]."""
        q, qd = self.sample_many(np.array([t], dtype=float))
        return q[0], qd[0]

    def sample_many(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(q, qd) at the times t (M,) [s], (M, 7) each: what `sample` gives at each, in one pass."""
        t = np.asarray(t, dtype=float)
        q = np.tile(self.q_start, (len(t), 1))
        qd = np.zeros_like(q)
        if not self.pieces:
            return q, qd
        ends = np.array([piece.end_s for piece in self.pieces])
        owner = np.minimum(np.searchsorted(ends, t, side="left"), len(self.pieces) - 1)  # the first piece ending at or after t
        for index, piece in enumerate(self.pieces):
            mine = owner == index
            if mine.any():
                q[mine], qd[mine] = piece.sample_many(t[mine])
        return q, qd

    def path_samples(self, max_step_rad: float = 0.01) -> np.ndarray:
        """The geometric path, densely: (M, 7), no joint moving more than max_step_rad between rows.

        This is what a collision checker should test, since it is the path that is executed.
        """
        if not self.pieces:
            return self.q_start[None, :].copy()
        return np.concatenate([self.q_start[None, :]] + [pc.path_samples(max_step_rad)[1:] for pc in self.pieces])


def _as_waypoints(waypoints: np.ndarray | list) -> np.ndarray:
    q = np.asarray(waypoints, dtype=float)
    if q.ndim != 2 or q.shape[1] != len(ARM_JOINT_NAMES) or len(q) < 1:
        raise ValueError(f"waypoints must have shape (N >= 1, 7), got {q.shape}")
    keep = np.concatenate([[True], np.abs(np.diff(q, axis=0)).max(axis=1) > 1e-9])
    return q[keep]


def trajectory_through_waypoints(
    waypoints: np.ndarray | list, limits: JointSpeedLimits, speed_fraction: float = 0.5
) -> JointTrajectory:
    """Straight joint-space segments between consecutive waypoints (N, 7), stopping at each."""
    q = _as_waypoints(waypoints)
    scaled = limits.scaled(speed_fraction)
    pieces: list[TrajectoryPiece] = []
    for q_from, q_to in zip(q[:-1], q[1:]):
        pieces.append(TrajectoryPiece.timed(LinearPath(q_from, q_to), scaled, pieces[-1].end_s if pieces else 0.0))
    return JointTrajectory(q[0], tuple(pieces))


def trajectory_along_path(
    path: np.ndarray | list, limits: JointSpeedLimits, speed_fraction: float = 0.5, timing: Timing = "time_optimal"
) -> JointTrajectory:
    """One smooth pass through a dense joint path (N, 7) without stopping at its points."""
    q = _as_waypoints(path)
    if len(q) == 1:
        return JointTrajectory(q[0], ())
    shape = LinearPath(q[0], q[1]) if len(q) == 2 else SplinePath.through(q)
    return JointTrajectory(q[0], (TrajectoryPiece.timed(shape, limits.scaled(speed_fraction), 0.0, timing),))


def concatenate(trajectories: list[JointTrajectory]) -> JointTrajectory:
    """One trajectory running the given ones back to back (each must start where the last ended)."""
    pieces: list[TrajectoryPiece] = []
    for trajectory in trajectories:
        offset = pieces[-1].end_s if pieces else 0.0
        if pieces and np.max(np.abs(trajectory.q_start - pieces[-1].sample_many(np.array([pieces[-1].end_s]))[0][0])) > 1e-6:
            raise ValueError("trajectories to concatenate must start where the previous one ends")
        pieces.extend(replace(piece, start_s=piece.start_s + offset) for piece in trajectory.pieces)
    return JointTrajectory(trajectories[0].q_start, tuple(pieces))
