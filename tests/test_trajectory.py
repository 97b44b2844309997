"""Joint trajectories: limits respected (measured numerically), waypoints reached, joints synchronised; dense paths
timed time-optimally (TOPP-RA): faster than one trapezoid where the path bends sharply in one place, the same geometry."""

from __future__ import annotations

import numpy as np
import pytest

from kpam_bt.motion.trajectory import (
    PANDA_ACCELERATION_LIMITS_RAD_S2,
    concatenate,
    panda_speed_limits,
    trajectory_along_path,
    trajectory_through_waypoints,
)

LIMITS = panda_speed_limits()
DT_S = 5e-4


def _measured(trajectory):
    """Sampled q, qd and the finite-difference acceleration of qd, on a fine clock."""
    t = np.arange(0.0, trajectory.duration_s + DT_S, DT_S)
    samples = [trajectory.sample(ti) for ti in t]
    q = np.array([s[0] for s in samples])
    qd = np.array([s[1] for s in samples])
    return t, q, qd, np.diff(qd, axis=0) / DT_S


def test_limits_come_from_the_urdf_and_the_datasheet():
    assert LIMITS.velocity_rad_s == pytest.approx((2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61))
    assert LIMITS.acceleration_rad_s2 == PANDA_ACCELERATION_LIMITS_RAD_S2


@pytest.mark.parametrize("speed_fraction", [1.0, 0.4])
def test_random_waypoints_respect_velocity_and_acceleration_limits(speed_fraction):
    rng = np.random.default_rng(7)
    limits = LIMITS.scaled(speed_fraction)
    for _ in range(4):
        waypoints = rng.uniform(-2.0, 2.0, size=(4, 7))
        trajectory = trajectory_through_waypoints(waypoints, LIMITS, speed_fraction)
        _, q, qd, qdd = _measured(trajectory)
        assert np.all(np.abs(qd).max(axis=0) <= np.array(limits.velocity_rad_s) * (1 + 1e-9))
        assert np.all(np.abs(qdd).max(axis=0) <= np.array(limits.acceleration_rad_s2) * (1 + 1e-6))
        # Time optimal per segment: some joint reaches its velocity or acceleration limit.
        assert max(np.max(np.abs(qd) / limits.velocity_rad_s), np.max(np.abs(qdd) / limits.acceleration_rad_s2)) > 0.99
        # The velocity is the derivative of the position.
        assert np.abs(np.diff(q, axis=0) / DT_S - qd[:-1]).max() < DT_S * max(limits.acceleration_rad_s2)
        for k, waypoint in enumerate(waypoints):
            t_k = trajectory.pieces[k - 1].end_s if k else 0.0
            q_k, qd_k = trajectory.sample(t_k)
            np.testing.assert_allclose(q_k, waypoint, atol=1e-12)
            np.testing.assert_allclose(qd_k, 0.0, atol=1e-9)


def test_joints_move_synchronised_on_straight_segments():
    q0, q1 = np.zeros(7), np.array([1.0, -0.2, 0.5, -1.5, 0.1, 2.0, -0.7])
    trajectory = trajectory_through_waypoints([q0, q1], LIMITS, 1.0)
    for t in np.linspace(0.0, trajectory.duration_s, 17):
        q, qd = trajectory.sample(t)
        assert np.ptp((q - q0) / (q1 - q0)) < 1e-12  # every joint the same fraction of its way ...
        assert np.ptp(qd / (q1 - q0)) < 1e-12  # ... at the same rate


def test_dense_path_is_smooth_through_its_points_and_within_limits():
    s = np.linspace(0.0, 1.0, 60)[:, None]
    path = np.hstack([0.8 * np.sin(2 * s), 0.3 * s, -0.5 * s**2, -1.5 + 0.4 * s, 0.2 * np.cos(3 * s), 1.5 + 0.2 * s, s])
    trajectory = trajectory_along_path(path, LIMITS, 1.0)
    _, q, qd, qdd = _measured(trajectory)
    assert np.all(np.abs(qd).max(axis=0) <= LIMITS.velocity_rad_s)
    assert np.all(np.abs(qdd).max(axis=0) <= LIMITS.acceleration_rad_s2)
    speed = np.linalg.norm(qd, axis=1)
    assert speed[1:-1].min() > 0.0  # no stop at the inner points
    np.testing.assert_allclose(trajectory.q_end, path[-1], atol=1e-12)
    # The spline passes through every point of the path.
    distance_to_samples = np.min(np.linalg.norm(q[:, None, :] - path[None, :, :], axis=2), axis=0)
    assert distance_to_samples.max() < 0.5 * np.linalg.norm(LIMITS.velocity_rad_s) * DT_S  # half a clock tick


def test_path_samples_are_dense_and_end_to_end():
    waypoints = np.array([np.zeros(7), np.full(7, 0.3), np.full(7, -0.2)])
    trajectory = trajectory_through_waypoints(waypoints, LIMITS)
    samples = trajectory.path_samples(0.01)
    np.testing.assert_allclose(samples[[0, -1]], waypoints[[0, -1]])
    assert np.abs(np.diff(samples, axis=0)).max() <= 0.01 + 1e-12


def test_concatenation_runs_pieces_back_to_back():
    a = trajectory_through_waypoints([np.zeros(7), np.full(7, 0.2)], LIMITS)
    b = trajectory_along_path(np.linspace(np.full(7, 0.2), np.full(7, 0.5), 10), LIMITS)
    both = concatenate([a, b])
    assert both.duration_s == pytest.approx(a.duration_s + b.duration_s)
    np.testing.assert_allclose(both.sample(a.duration_s + 0.5 * b.duration_s)[0], b.sample(0.5 * b.duration_s)[0])
    with pytest.raises(ValueError):
        concatenate([b, a])


def test_bad_speed_fraction_is_refused():
    with pytest.raises(ValueError):
        trajectory_through_waypoints([np.zeros(7), np.ones(7)], LIMITS, 1.5)


def _kinked_path(points: int = 40) -> np.ndarray:
    """A joint path like a tool line near a wrist singularity: smooth, but joints 4 and 6 swing fast over a short stretch."""
    s = np.linspace(0.0, 1.0, points)[:, None]
    swing = np.tanh((s - 0.6) / 0.03)
    return np.hstack([0.3 * s, 0.2 * s, -0.1 * s, -1.8 + 0.4 * swing, 0.1 * s, 1.6 - 0.5 * swing, 0.2 * s])


@pytest.mark.parametrize("speed_fraction", [1.0, 0.5, 0.25])
def test_random_smooth_paths_respect_the_limits(speed_fraction):
    rng = np.random.default_rng(3)
    limits = LIMITS.scaled(speed_fraction)
    s = np.linspace(0.0, 1.0, 30)[:, None]
    for _ in range(3):
        a, b, c = rng.uniform(-1.0, 1.0, size=(3, 7))
        path = a * s + b * np.sin(3 * s) + c * s**3
        _, q, qd, qdd = _measured(trajectory_along_path(path, LIMITS, speed_fraction))
        assert np.all(np.abs(qd).max(axis=0) <= np.array(limits.velocity_rad_s) * (1 + 1e-9))
        assert np.all(np.abs(qdd).max(axis=0) <= np.array(limits.acceleration_rad_s2) * (1 + 1e-6))
        np.testing.assert_allclose(qd[0], 0.0, atol=1e-12)
        np.testing.assert_allclose(qd[-1], 0.0, atol=1e-9)
        np.testing.assert_allclose(q[-1], path[-1], atol=1e-9)


def test_a_sharp_bend_slows_only_its_stretch():
    path = _kinked_path()
    fast = trajectory_along_path(path, LIMITS, 0.5)
    slow = trajectory_along_path(path, LIMITS, 0.5, timing="trapezoid")
    limits = LIMITS.scaled(0.5)
    for trajectory in (fast, slow):
        _, _, qd, qdd = _measured(trajectory)
        assert np.all(np.abs(qd).max(axis=0) <= np.array(limits.velocity_rad_s) * (1 + 1e-9))
        assert np.all(np.abs(qdd).max(axis=0) <= np.array(limits.acceleration_rad_s2) * (1 + 1e-6))
    assert fast.duration_s < 0.5 * slow.duration_s
    # Away from the bend some joint runs at its velocity or acceleration limit: the profile is not slowed everywhere.
    _, _, qd, qdd = _measured(fast)
    near_limit = np.maximum(np.abs(qd[:-1]) / limits.velocity_rad_s, np.abs(qdd) / limits.acceleration_rad_s2).max(axis=1)
    assert near_limit.max() > 0.95


def test_the_geometry_is_the_spline_through_the_points():
    path = _kinked_path()
    fast = trajectory_along_path(path, LIMITS, 0.5)
    slow = trajectory_along_path(path, LIMITS, 0.5, timing="trapezoid")
    np.testing.assert_allclose(fast.path_samples(0.01), slow.path_samples(0.01), atol=1e-12)
    _, q, _, _ = _measured(fast)
    distance_to_points = np.min(np.linalg.norm(q[:, None, :] - path[None, :, :], axis=2), axis=0)
    assert distance_to_points.max() < 0.5 * np.linalg.norm(LIMITS.velocity_rad_s) * DT_S  # within half a clock tick
