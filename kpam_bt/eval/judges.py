"""Physics judges: did a trial achieve its task? Measured on simulator ground truth.

Judges score a finished trial; the behaviour tree never calls them. Each one first checks that the
robot has let go (no robot geometry within `contact_distance_m` of the object), then steps the
simulation for `settle_s` of simulated time, checks the robot again, and reads the object's pose,
speed and contacts (pybullet closest points within `contact_distance_m`, so resting contact counts
whatever the solver's penetration). The criteria are the kPAM paper's and the neural descriptor
field evaluations':

- mug_on_shelf: upright (axis bottom_center -> top_center within `upright_tolerance_rad` of
  vertical), at rest, touching the shelf and neither the table nor the floor, and bottom_center
  within `shelf_distance_tolerance_m` of its target.
- mug_on_rack: touching the rack and neither the table nor the floor after 2 s of settling, and
  hanging by the handle: handle_center within `hang_distance_m` of the peg's axis segment (so a
  mug standing on the rack's base plate does not count).
- shoe_on_rack: at rest on the shoe rack (touching it, not the table or floor) with its sole
  down (the sole's up direction within `sole_tilt_tolerance_rad` of vertical); the horizontal
  toe (p1, toe_bottom) and heel (p4, heel_bottom) errors against their targets are reported.

`bodies` maps 'floor', 'table', 'robot', the task's fixture ('shelf', 'rack' or 'shoe_rack') and
'object' to pybullet body ids. `keypoints_O` are the object's keypoints in its frame O.
"""

from __future__ import annotations

from collections.abc import Callable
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
    hang_distance_m: float = 0.04  # half the largest handle opening plus the peg's radius, and some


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
    """Upright on the shelf, at rest, bottom_center within 5 cm of its target (metrics: error, tilt)."""

    def criteria(X_WO, touching, speed):
        bottom_W, top_W = (transform_points(X_WO, keypoints_O[k]) for k in ("bottom_center", "top_center"))
        tilt_rad = _angle_to_vertical_rad(top_W - bottom_W)
        error_m = float(np.linalg.norm(bottom_W - np.asarray(bottom_center_target_W, float)))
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
        return problems, {"bottom_center_error_m": error_m, "tilt_rad": tilt_rad}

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
    """At rest on the shoe rack, sole down (metrics: horizontal toe and heel errors, sole tilt)."""
    names = ("toe_bottom", "heel_bottom", "heel_top")

    def criteria(X_WO, touching, speed):
        toe_W, heel_W, heel_top_W = (transform_points(X_WO, keypoints_O[k]) for k in names)
        forward = (toe_W - heel_W) / np.linalg.norm(toe_W - heel_W)
        up_W = (heel_top_W - heel_W) - ((heel_top_W - heel_W) @ forward) * forward  # the sole's normal
        sole_tilt_rad = _angle_to_vertical_rad(up_W)
        problems = []
        if sole_tilt_rad > config.sole_tilt_tolerance_rad:
            problems.append(
                f"sole not down: {np.degrees(sole_tilt_rad):.1f} deg from level "
                f"(> {np.degrees(config.sole_tilt_tolerance_rad):.0f})"
            )
        if speed > config.at_rest_speed_m_per_s:
            problems.append(f"still moving at {speed:.3f} m/s after settling")
        metrics = {
            "toe_error_horizontal_m": float(np.linalg.norm((toe_W - np.asarray(toe_bottom_target_W, float))[:2])),
            "heel_error_horizontal_m": float(np.linalg.norm((heel_W - np.asarray(heel_bottom_target_W, float))[:2])),
            "sole_tilt_rad": sole_tilt_rad,
        }
        return problems, metrics

    return _judge(client, bodies, "shoe_rack", keypoints_O, names, config, criteria)
