"""The torque collision detector: thresholds per joint, the expected-contact window, and a held
load identified from the static external torques (a point mass at the flange)."""

from __future__ import annotations

import numpy as np
import pytest

from kpam_bt.motion.collision_detector import CollisionConfig, CollisionDetector, PointMassLoad, _load_regressor
from kpam_bt.motion.execution import TrajectoryExecution
from kpam_bt.motion.kinematics import panda_model
from kpam_bt.motion.trajectory import panda_speed_limits, trajectory_through_waypoints
from kpam_bt.world.cell import Cell
from kpam_bt.world.robot import HOME_Q
from kpam_bt.world.sim_robot import SimRobot

Q_HOME = np.array(HOME_Q)
CONFIG = CollisionConfig()


def _detector(**kwargs) -> CollisionDetector:
    kwargs = {"holding": False, "q_start": Q_HOME, "tau_ext_start": np.zeros(7), **kwargs}
    return CollisionDetector(panda_model(), CONFIG, 1 / 240, **kwargs)


def test_a_torque_over_a_joint_threshold_is_a_collision_naming_the_joint():
    detector = _detector()
    tau = np.zeros(7)
    tau[1] = -0.9 * CONFIG.thresholds_Nm[1]
    assert detector.update(0.1, Q_HOME, np.zeros(7), tau, contact_expected=False) is None
    assert detector.peak_ratio == pytest.approx(0.9)
    tau[1] = -1.2 * CONFIG.thresholds_Nm[1]
    collision = detector.update(0.2, Q_HOME, np.zeros(7), tau, contact_expected=False)
    assert (collision.joint, collision.torque_Nm, collision.threshold_Nm) == (2, tau[1], CONFIG.thresholds_Nm[1])
    assert collision.describe() == f"external torque {abs(tau[1]):.1f} N m on joint 2 (threshold {CONFIG.thresholds_Nm[1]:.3g})"


def test_in_the_expected_contact_window_torque_does_not_fail_but_is_reported():
    detector = _detector()
    tau = np.zeros(7)
    tau[6] = 3.0 * CONFIG.thresholds_Nm[6]
    assert detector.update(0.1, Q_HOME, np.zeros(7), tau, contact_expected=True) is None
    assert detector.peak_ratio == 0.0 and detector.peak_contact_ratio == pytest.approx(3.0)
    assert detector.update(0.2, Q_HOME, np.zeros(7), tau, contact_expected=False).joint == 7
    assert detector.peak_ratio == pytest.approx(3.0)


def test_a_point_mass_is_identified_from_its_static_torques_and_compensated():
    panda = panda_model()
    truth = PointMassLoad(0.4, 0.4 * np.array([0.03, -0.02, 0.16]))  # 0.4 kg 16 cm beyond the flange
    Y = _load_regressor(panda, panda.model.createData(), Q_HOME, np.zeros(7), np.zeros(7))
    tau_static = Y @ truth.parameters()
    identified = PointMassLoad.identify(panda, Q_HOME, tau_static)
    assert identified.mass_kg == pytest.approx(0.4, rel=1e-6)
    detector = _detector(holding=True, tau_ext_start=tau_static)
    assert np.max(np.abs(detector.compensated(Q_HOME, np.zeros(7), tau_static))) < 1e-9
    # Moved (the arm reaching out, the hand tilting a little), the load's torques change and are still predicted.
    q = Q_HOME + np.array([0.6, 0.45, 0.0, 0.7, 0.0, -0.25, 0.0])
    tau_moved = _load_regressor(panda, panda.model.createData(), q, np.zeros(7), np.zeros(7)) @ truth.parameters()
    assert np.max(np.abs(tau_moved - tau_static)) > 0.5  # N m: what the start bias would miss
    assert np.max(np.abs(detector.compensated(q, np.zeros(7), tau_moved))) < 0.05  # the height of the mass along gravity was not seen


def test_the_expected_contact_window_is_a_fraction_of_the_duration_and_after_the_end_counts_as_one():
    with Cell.build() as cell:
        robot = SimRobot(cell)
        trajectory = trajectory_through_waypoints([Q_HOME, Q_HOME + 0.3], panda_speed_limits())
        duration = trajectory.duration_s
        execution = TrajectoryExecution(robot, trajectory, expected_contact=(0.5, 1.0))
        assert not execution.contact_expected(0.45 * duration)
        assert execution.contact_expected(0.55 * duration)
        assert execution.contact_expected(duration + 1.0)
        early = TrajectoryExecution(robot, trajectory, expected_contact=(0.0, 0.3))
        assert early.contact_expected(0.0) and not early.contact_expected(duration + 1.0)
        assert not TrajectoryExecution(robot, trajectory).contact_expected(0.5 * duration)
