"""Physics judges: did a trial achieve its task? Measured on simulator ground truth.

Judges score a finished trial; the behaviour tree never calls them. Each one first checks that the
robot has let go (no robot geometry within `contact_distance_m` of the object), then steps the
simulation for `settle_s` of simulated time, checks the robot again, and reads the object's pose,
speed and contacts (pybullet closest points within `contact_distance_m`, so resting contact counts
whatever the solver's penetration). The criteria are the kPAM paper's (Sec. 5, Fig. 5d to 5f) and
the neural descriptor field evaluations':

- mug_on_shelf: upright (axis bottom_center -> top_center within `upright_tolerance_rad` of
  vertical), at rest, touching the shelf and neither the table nor the floor, and bottom_center
  within `shelf_distance_tolerance_m` of its target. Reported: `bottom_center_error_m` and its
  components `bottom_center_error_horizontal_m` (>= 0) and `bottom_center_error_vertical_m`
  (signed, + above the target), for the distribution of the paper's Fig. 5e.
- mug_on_rack: touching the rack and neither the table nor the floor after 2 s of settling, and
  hanging by the handle: handle_center within `hang_distance_m` of the peg's axis segment (so a
  mug standing on the rack's base plate does not count).
- shoe_on_rack: at rest on the shoe rack (touching it, not the table or floor), its sole down
  (the sole's up direction within `sole_tilt_tolerance_rad` of vertical), and placed where the
  spec asks: the toe (p1, toe_bottom) within `toe_horizontal_tolerance_m` and the heel (p4,
  heel_bottom) within `heel_horizontal_tolerance_m` of their targets, measured horizontally as the
  paper's marked rack did (Fig. 5d). A shoe anywhere else on the rack fails.

`execution_error` is not a judge but a pure measure beside them, on ground truth only: how far the
true keypoints ended from where T_action meant to move them, which separates execution (slip in the
hand, placing, release) from perception. The paper traces most of its shoe error to that slip and
says an exactly applied action would have left toe and heel within 1 cm (`EXECUTION_ERROR_GOAL_M`).

`bodies` maps 'floor', 'table', 'robot', the task's fixture ('shelf', 'rack' or 'shoe_rack') and
'object' to pybullet body ids. `keypoints_O` are the object's keypoints in its frame O.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from kpam_bt.errors import KpamBtError
from kpam_bt.transforms import transform_points
from kpam_bt.world.objects.spawn import object_pose


class JudgeInputError(KpamBtError):
    """A judge was called without a body or keypoint it needs (a bug in the calling trial code)."""


@dataclass(frozen=True)
class Verdict:
    success: bool
    reason: str | None  # None on success; otherwise every failed criterion, '; '-separated
    metrics: dict[str, float]


@dataclass(frozen=True)
class JudgeConfig:
    settle_s: float = 2.0  # simulated time stepped after release and retreat
    contact_distance_m: float = 0.003  # bodies closer than this touch
    at_rest_speed_m_per_s: float = 0.02
    upright_tolerance_rad: float = float(np.deg2rad(15.0))
    shelf_distance_tolerance_m: float = 0.05
    sole_tilt_tolerance_rad: float = float(np.deg2rad(30.0))
    toe_horizontal_tolerance_m: float = 0.05  # toe_bottom (p1) to its target, horizontally
    heel_horizontal_tolerance_m: float = 0.05  # heel_bottom (p4) to its target, horizontally
    hang_distance_m: float = 0.04  # half the largest handle opening plus the peg's radius, and some


EXECUTION_ERROR_GOAL_M = 0.01
"""[m] The goal for `execution_error`: the paper (shoe on rack, Sec. 5.1) blames most of its toe and heel error
on the shoe shifting as the gripper closed, and says an exactly applied T_action would almost always have left
them within 1 cm of their targets."""

Criteria = Callable[[np.ndarray, dict[str, bool], float], tuple[list[str], dict[str, float]]]
SUPPORTS = ("floor", "table")


def _touching(client: int, a: int, b: int, distance_m: float) -> bool:
    import pybullet as p

    return len(p.getClosestPoints(a, b, distance_m, physicsClientId=client)) > 0


def _settle(client: int, settle_s: float) -> None:
    import pybullet as p

    time_step_s = p.getPhysicsEngineParameters(physicsClientId=client)["fixedTimeStep"]
    for _ in range(int(round(settle_s / time_step_s))):
        p.stepSimulation(physicsClientId=client)


def _require(bodies: dict[str, int], keypoints_O: dict[str, np.ndarray], body_names, keypoint_names) -> None:
    problems = [f"bodies lacks '{name}'" for name in body_names if name not in bodies]
    problems += [f"keypoints_O lacks '{name}'" for name in keypoint_names if name not in keypoints_O]
    if problems:
        raise JudgeInputError("; ".join(problems))


def _judge(
    client: int,
    bodies: dict[str, int],
    fixture: str,
    keypoints_O: dict[str, np.ndarray],
    keypoint_names: tuple[str, ...],
    config: JudgeConfig,
    criteria: Criteria,
) -> Verdict:
    """Release check, settling, contacts; then the task's `criteria(X_WO, touching, speed)`."""
    import pybullet as p

    _require(bodies, keypoints_O, (*SUPPORTS, "robot", fixture, "object"), keypoint_names)
    obj = bodies["object"]
    if _touching(client, bodies["robot"], obj, config.contact_distance_m):
        reason = "the robot still touches the object (not released or not retreated)"
        return Verdict(False, reason, {"robot_contact": 1.0})
    _settle(client, config.settle_s)
    touching = {name: _touching(client, bodies[name], obj, config.contact_distance_m) for name in (*SUPPORTS, fixture)}
    speed = float(np.linalg.norm(p.getBaseVelocity(obj, physicsClientId=client)[0]))
    problems, metrics = criteria(object_pose(client, obj), touching, speed)
    robot_contact = _touching(client, bodies["robot"], obj, config.contact_distance_m)
    if robot_contact:
        problems.insert(0, "the object touches the robot after settling")
    if not touching[fixture]:
        problems.append(f"not on the {fixture}")
    problems += [f"touches the {name}" for name in SUPPORTS if touching[name]]
    metrics = {**metrics, "speed_m_per_s": speed, f"touches_{fixture}": float(touching[fixture])}
    metrics.update({f"touches_{name}": float(touching[name]) for name in SUPPORTS})
    metrics["robot_contact"] = float(robot_contact)
    return Verdict(not problems, "; ".join(problems) or None, metrics)


def _angle_to_vertical_rad(v_W: np.ndarray) -> float:
    return float(np.arccos(np.clip(v_W[2] / np.linalg.norm(v_W), -1.0, 1.0)))


def judge_mug_on_shelf(
    client: int,
    bodies: dict[str, int],
    keypoints_O: dict[str, np.ndarray],
    *,
    bottom_center_target_W: np.ndarray,
    config: JudgeConfig = JudgeConfig(),
) -> Verdict:
    """Upright on the shelf, at rest, bottom_center within 5 cm of its target.

    Metrics: ``bottom_center_error_m`` = ||e||, ``bottom_center_error_horizontal_m`` = ||(e_x, e_y)||,
    ``bottom_center_error_vertical_m`` = e_z (+ above the target), ``tilt_rad``; e = p_bottom - p_target [m].
    """

    def criteria(X_WO, touching, speed):
        bottom_W, top_W = (transform_points(X_WO, keypoints_O[k]) for k in ("bottom_center", "top_center"))
        tilt_rad = _angle_to_vertical_rad(top_W - bottom_W)
        e_W = bottom_W - np.asarray(bottom_center_target_W, float)
        error_m = float(np.linalg.norm(e_W))
        problems = []
        if tilt_rad > config.upright_tolerance_rad:
            problems.append(
                f"not upright: axis {np.degrees(tilt_rad):.1f} deg from vertical "
                f"(> {np.degrees(config.upright_tolerance_rad):.0f})"
            )
        if error_m > config.shelf_distance_tolerance_m:
            tolerance_cm = 100 * config.shelf_distance_tolerance_m
            problems.append(f"bottom_center {100 * error_m:.1f} cm from its target (> {tolerance_cm:.0f})")
        if speed > config.at_rest_speed_m_per_s:
            problems.append(f"still moving at {speed:.3f} m/s after settling")
        metrics = {
            "bottom_center_error_m": error_m,
            "bottom_center_error_horizontal_m": float(np.linalg.norm(e_W[:2])),
            "bottom_center_error_vertical_m": float(e_W[2]),
            "tilt_rad": tilt_rad,
        }
        return problems, metrics

    return _judge(client, bodies, "shelf", keypoints_O, ("bottom_center", "top_center"), config, criteria)


def _distance_to_segment_m(p_W: np.ndarray, a_W: np.ndarray, b_W: np.ndarray) -> float:
    ab = b_W - a_W
    s = np.clip((p_W - a_W) @ ab / (ab @ ab), 0.0, 1.0)
    return float(np.linalg.norm(p_W - (a_W + s * ab)))


def judge_mug_on_rack(
    client: int,
    bodies: dict[str, int],
    keypoints_O: dict[str, np.ndarray],
    *,
    peg_base_W: np.ndarray,
    peg_tip_W: np.ndarray,
    config: JudgeConfig = JudgeConfig(),
) -> Verdict:
    """Hanging by the handle: touching the rack, neither table nor floor (metric: handle to peg axis)."""

    def criteria(X_WO, touching, speed):
        handle_W = transform_points(X_WO, keypoints_O["handle_center"])
        distance_m = _distance_to_segment_m(handle_W, np.asarray(peg_base_W, float), np.asarray(peg_tip_W, float))
        problems = []
        if distance_m > config.hang_distance_m:
            problems.append(
                f"not hanging by the handle: handle_center {100 * distance_m:.1f} cm from the peg axis "
                f"(> {100 * config.hang_distance_m:.0f})"
            )
        return problems, {"handle_to_peg_axis_m": distance_m}

    return _judge(client, bodies, "rack", keypoints_O, ("handle_center",), config, criteria)


def judge_shoe_on_rack(
    client: int,
    bodies: dict[str, int],
    keypoints_O: dict[str, np.ndarray],
    *,
    toe_bottom_target_W: np.ndarray,
    heel_bottom_target_W: np.ndarray,
    config: JudgeConfig = JudgeConfig(),
) -> Verdict:
    """At rest on the shoe rack, sole down, toe and heel each within 5 cm of their targets horizontally.

    Metrics: ``toe_error_horizontal_m`` and ``heel_error_horizontal_m`` = ||(e_x, e_y)|| of toe_bottom
    and heel_bottom against their targets [m], ``sole_tilt_rad``.
    """
    names = ("toe_bottom", "heel_bottom", "heel_top")

    def criteria(X_WO, touching, speed):
        toe_W, heel_W, heel_top_W = (transform_points(X_WO, keypoints_O[k]) for k in names)
        forward = (toe_W - heel_W) / np.linalg.norm(toe_W - heel_W)
        up_W = (heel_top_W - heel_W) - ((heel_top_W - heel_W) @ forward) * forward  # the sole's normal
        sole_tilt_rad = _angle_to_vertical_rad(up_W)
        toe_error_m = float(np.linalg.norm((toe_W - np.asarray(toe_bottom_target_W, float))[:2]))
        heel_error_m = float(np.linalg.norm((heel_W - np.asarray(heel_bottom_target_W, float))[:2]))
        problems = []
        if sole_tilt_rad > config.sole_tilt_tolerance_rad:
            problems.append(
                f"sole not down: {np.degrees(sole_tilt_rad):.1f} deg from level "
                f"(> {np.degrees(config.sole_tilt_tolerance_rad):.0f})"
            )
        for keypoint, error_m, tolerance_m in (
            ("toe_bottom", toe_error_m, config.toe_horizontal_tolerance_m),
            ("heel_bottom", heel_error_m, config.heel_horizontal_tolerance_m),
        ):
            if error_m > tolerance_m:
                problems.append(
                    f"{keypoint} {100 * error_m:.1f} cm from its target horizontally (> {100 * tolerance_m:.0f})"
                )
        if speed > config.at_rest_speed_m_per_s:
            problems.append(f"still moving at {speed:.3f} m/s after settling")
        metrics = {
            "toe_error_horizontal_m": toe_error_m,
            "heel_error_horizontal_m": heel_error_m,
            "sole_tilt_rad": sole_tilt_rad,
        }
        return problems, metrics

    return _judge(client, bodies, "shoe_rack", keypoints_O, names, config, criteria)


def execution_error(
    T_action: np.ndarray,
    keypoints_at_solve_W: Mapping[str, np.ndarray],
    keypoints_final_W: Mapping[str, np.ndarray],
) -> dict[str, float]:
    """How far each keypoint ended from where the action meant to move it [m].

    ``execution_error_<name>_m`` = ||p_final - T_action p_at_solve|| for every keypoint in both
    mappings, and ``execution_error_max_m``, the largest of them; {} when they share no keypoint.
    Both inputs are ground truth: the runner passes the object's true keypoints at the capture the
    action was solved from and its true keypoints after the judge's settling. Perception error is
    thereby left out: what remains is execution (the object slipping in the hand as the gripper
    closes or carries it, placing, release, settling), which an exactly applied T_action would make 0.
    Held against `EXECUTION_ERROR_GOAL_M`.
    """
    T_action = np.asarray(T_action, float)
    if T_action.shape != (4, 4):
        raise JudgeInputError(f"T_action has shape {T_action.shape}, not (4, 4)")
    errors = {}
    for name, p_at_solve_W in keypoints_at_solve_W.items():
        if name in keypoints_final_W:
            p_meant_W = transform_points(T_action, p_at_solve_W)
            p_final_W = np.asarray(keypoints_final_W[name], float)
            errors[f"execution_error_{name}_m"] = float(np.linalg.norm(p_final_W - p_meant_W))
    return {**errors, "execution_error_max_m": max(errors.values())} if errors else {}
