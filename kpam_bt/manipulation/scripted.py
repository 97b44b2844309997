"""The scripted pick-and-place of issue 4's acceptance: plain Python, no tree, judged in physics.

One trial of a task on one test-split instance:

1. build the task's cell, generate the seed's test instance (for ``mug_on_rack``, the seed-th
   *regular* mug, as the paper hangs regular mugs only) and drop it in the start area;
2. perceive: the keypoints are the simulator's GROUND TRUTH (`ground_truth_keypoints`; this is
   the scripted acceptance, which isolates motion from perception), while the grasp planner sees
   only the wrist camera's segmented point cloud (no mesh);
3. solve kPAM for T_action, plan grasps filtered by IK on the grasp, place, pre-place and retreat
   poses (`carry.placeable`), and pick with the best one; a failed pick (GRASP_FAILED, or no plan)
   backs off and tries the next candidate, re-perceiving first, up to `max_grasp_attempts`;
4. re-measure the keypoints with the object in the hand, re-estimate the grasp (`HeldObject.moved`)
   and solve again for the gripper goal (`goal.gripper_goal`);
5. carry to the pre-place pose, place along the approach line, release, retreat back along the
   tool's approach axis, and let the task's judge settle the scene and score it.

`ScriptedOutcome.stage_failed` names the stage that failed (None on success, 'judge' when every
motion ran but the judge refused the result). Besides the judge's metrics, ground truth gives
``place_keypoint_error_m`` (how far the keypoints are, before release, from where T_action was to
put them) and ``release_shift_m`` (how far they then moved by the end of the judge's settling:
a released object that turned, slid or was dragged by the retreat).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from kpam_bt import registry
from kpam_bt.eval.judges import Verdict, judge_mug_on_rack, judge_mug_on_shelf, judge_shoe_on_rack
from kpam_bt.errors import UserInputError, choices
from kpam_bt.kpam.problem import approach_transform, build_problem
from kpam_bt.kpam.spec import KpamSpec, PointToPoint
from kpam_bt.manipulation.carry import move_tool_to, place_along, placeable, preplace_configuration, release, retreat
from kpam_bt.manipulation.goal import gripper_goal, solve_action
from kpam_bt.manipulation.held import held_object_from_points
from kpam_bt.manipulation.motion import MotionState, MotionStatus, PlanningError, run_to_end
from kpam_bt.manipulation.pick import pick
from kpam_bt.manipulation.stages import tool_pose_now
from kpam_bt.manipulation.toolbox import Toolbox, ToolboxConfig
from kpam_bt.motion.grasp import plan_grasps
from kpam_bt.motion.kinematics import TOOL_FRAME
from kpam_bt.perception.segmentation import ObjectNotFoundError, segment_object
from kpam_bt.skills.codes import ErrorCode
from kpam_bt.task import Task, load_task
from kpam_bt.transforms import transform_points
from kpam_bt.world.camera import CameraConfig, CameraIntrinsics
from kpam_bt.world.cell import Cell
from kpam_bt.world.layout import fixture_frames
from kpam_bt.world.objects.asset import ObjectAsset, load_asset
from kpam_bt.world.objects.cache import cache_dir
from kpam_bt.world.objects.instance import instance_name
from kpam_bt.world.robot import FINGER_MAX_OPENING_M, HOME_Q

PERCEPTION_MODES = ("ground_truth_keypoints",)
# The axis a category's grasps pinch a wall along (a mug's rim): after the release the fingers
# slide out along it, parallel to the wall, whatever the grasp's tilt. Other categories back off
# along the tool's approach axis.
EXIT_AXES: dict[str, tuple[str, str]] = {"mug": ("bottom_center", "top_center")}
# How far to open on release: a mug's rim pinch has the whole inside of the mug for the inner
# finger, so the hand opens fully and leaves the mug room to settle on its peg; a finger inside a
# shoe opened fully would slide under the upper and lift it on retreat (`release`'s default then).
FULL_RELEASE_CATEGORIES = ("mug",)
REGULAR_ONLY_TASKS = ("mug_on_rack",)


@dataclass(frozen=True)
class ScriptedConfig:
    toolbox: ToolboxConfig = ToolboxConfig()
    wrist_camera: CameraConfig = field(default_factory=lambda: CameraConfig(intrinsics=CameraIntrinsics.from_fov(320, 240, 42.5)))
    max_grasp_attempts: int = 3
    lift_m: float = 0.12
    retreat_m: float = 0.06  # out along the exit axis (EXIT_AXES) or the approach axis: the fingers clear the object
    retreat_up_m: float = 0.06  # then straight up
    motion_max_steps: int = 20 * 240  # per primitive: 20 s of simulated time
    grasp_cloud_height_m: float = 0.04  # where the object is expected: this far above the start area's centre


@dataclass(frozen=True)
class ScriptedOutcome:
    task: str
    seed: int
    object: str
    success: bool
    stage_failed: str | None  # None on success; the failing primitive's stage, or 'judge'
    code: str | None  # the ErrorCode name of a failed stage
    reason: str | None
    metrics: dict[str, float]
    timings: dict[str, float]  # seconds
    grasp_attempts: int
    attempt_failures: tuple[str, ...] = ()  # why each grasp tried before the last one failed


class _StageFailed(Exception):
    def __init__(self, stage: str, code: ErrorCode | None, reason: str | None):
        self.stage, self.code, self.reason = stage, code, reason
        super().__init__(f"{stage}: {reason}")


def acceptance_instance(task: Task, seed: int, out_dir: Path, tag: str | None = None, max_index: int = 10_000) -> Path:
    """The seed's test-split instance directory: the seed-th instance carrying `tag` (read from the
    instances' tags, e.g. 'small' for the small-handled mugs); tag None: the task's default, the
    seed-th regular mug for the rack and instance `seed` otherwise. Instances already in out_dir are
    reused. UserInputError when no instance up to max_index carries the tag."""
    category = registry.load("category", task.category)
    if tag is None and task.name not in REGULAR_ONLY_TASKS:
        return category.generate("test", seed, out_dir)
    wanted = "regular" if tag is None else tag
    found = -1
    for index in range(max_index):
        directory = out_dir / instance_name(task.category, "test", index)
        if not (directory / "object.yaml").is_file():
            directory = category.generate("test", index, out_dir)
        found += wanted in (yaml.safe_load((directory / "object.yaml").read_text()).get("tags") or [])
        if found == seed:
            return directory
    raise UserInputError(f"tag: fewer than {seed + 1} '{task.category}' test instances among the first {max_index} are tagged '{wanted}'")


def ground_truth_keypoints(cell: Cell) -> dict[str, np.ndarray]:
    """The object's keypoints in the world, READ FROM SIMULATOR GROUND TRUTH (scripted acceptance only)."""
    X_WO = cell.X_WO()
    return {name: transform_points(X_WO, p_O) for name, p_O in cell.asset.keypoints_O.items()}


def _point_target_W(spec: KpamSpec, keypoint: str) -> np.ndarray:
    """The world position a point-to-point term of the spec puts `keypoint` at."""
    for term in spec.terms:
        if isinstance(term, PointToPoint) and term.keypoint == keypoint:
            return transform_points(fixture_frames()[term.frame], np.array(term.target))
    raise UserInputError(f"{spec.category} spec: no point_to_point term on '{keypoint}' to judge against")


def _keypoint_error_m(keypoints_W: Mapping[str, np.ndarray], T_action: np.ndarray, solved_W: Mapping[str, np.ndarray]) -> float:
    """The largest distance [m] between the keypoints now and where T_action was to put them."""
    return max(float(np.linalg.norm(keypoints_W[n] - transform_points(T_action, p))) for n, p in solved_W.items())


def _closing_alignment(X_WT_place: np.ndarray, approach_W: np.ndarray) -> float:
    """|y_T . a| at the place pose, in [0, 1], for the place's approach direction a: 0 when the
    fingers close across it. A placed object settles along its approach (a mug slides down its
    peg, drops onto a shelf), and then slides along the finger pads instead of onto a finger;
    grasps are tried in increasing order of it, rounded so that the planner's score decides among
    nearly equal ones."""
    return round(abs(float(X_WT_place[:3, 1] @ approach_W)), 1)


def judge(task: Task, cell: Cell) -> Verdict:
    """The task's physics judge, its targets read from the task's spec and the cell's fixture frames."""
    keypoints_O, bodies = cell.asset.keypoints_O, cell.bodies
    if task.name == "mug_on_shelf":
        return judge_mug_on_shelf(cell.client, bodies, keypoints_O, bottom_center_target_W=_point_target_W(task.kpam, "bottom_center"))
    if task.name == "mug_on_rack":
        frames = fixture_frames()
        return judge_mug_on_rack(
            cell.client, bodies, keypoints_O, peg_base_W=frames["rack/peg_base"][:3, 3], peg_tip_W=frames["rack/peg_tip"][:3, 3]
        )
    if task.name == "shoe_on_rack":
        return judge_shoe_on_rack(
            cell.client,
            bodies,
            keypoints_O,
            toe_bottom_target_W=_point_target_W(task.kpam, "toe_bottom"),
            heel_bottom_target_W=_point_target_W(task.kpam, "heel_bottom"),
        )
    raise UserInputError(f"task '{task.name}' has no judge {choices(('mug_on_rack', 'mug_on_shelf', 'shoe_on_rack'))}")


class _Trial:
    """One scripted trial's state: the cell, its toolbox, the timings."""

    def __init__(self, task: Task, cell: Cell, toolbox: Toolbox, config: ScriptedConfig):
        self.task, self.cell, self.toolbox, self.config = task, cell, toolbox, config
        self.problem = build_problem(task.kpam)
        self.timings: dict[str, float] = {}
        self.motion_steps = 0
        self.attempts = 0
        self.attempt_failures: list[str] = []
        self.place_error_m: float | None = None
        self.placed_W: dict[str, np.ndarray] | None = None  # ground-truth keypoints at the place pose, before release

    def timed(self, name: str, work: Callable[[], object]) -> object:
        start = time.perf_counter()
        try:
            return work()
        finally:
            self.timings[f"{name}_s"] = self.timings.get(f"{name}_s", 0.0) + time.perf_counter() - start

    def run(self, stage: str, motion) -> None:
        status: MotionStatus = self.timed(stage, lambda: run_to_end(motion, self.config.motion_max_steps))
        self.motion_steps += motion.steps_taken
        if status.state is not MotionState.DONE:
            raise _StageFailed(stage, status.code, status.reason)

    def perceive(self) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """Ground-truth keypoints, and the wrist camera's segmented cloud of the object."""
        keypoints_W = ground_truth_keypoints(self.cell)
        start = self.cell.layout.object_start
        expected_W = np.array([*start.center_xy, self.config.grasp_cloud_height_m])
        observation = self.cell.capture("wrist")
        try:
            segmentation = segment_object(observation, expected_W, layout=self.cell.layout, fixtures=self.task.scene.fixtures)
        except ObjectNotFoundError as error:
            raise _StageFailed("perceive", ErrorCode.NO_OBJECT, str(error)) from error
        return keypoints_W, segmentation.points_W

    def pick_and_place(self) -> None:
        """Every motion of the trial (`attempts` counts the grasps tried)."""
        toolbox, cell, config = self.toolbox, self.cell, self.config
        q_home = np.array(HOME_Q)
        failure: _StageFailed | None = None
        while self.attempts < config.max_grasp_attempts:
            keypoints_W, points_W = self.timed("perceive", self.perceive)
            try:
                solution = self.timed("kpam", lambda: solve_action(self.problem, keypoints_W))
            except PlanningError as error:
                raise _StageFailed("kpam", error.code, str(error)) from error
            T_approach = approach_transform(self.problem, solution.T_action)
            grasps = self.timed(
                "grasp_planning",
                lambda: plan_grasps(
                    self.task.category,
                    points_W,
                    keypoints_W,
                    reachable=placeable(toolbox, q_home, solution.T_action, T_approach, self.retreats_W(solution.T_action, keypoints_W)),
                    config=toolbox.config.grasp_planner,
                    rng=np.random.default_rng(self.attempts),
                ),
            )
            approach_W = self.problem.approach_offset_W / np.linalg.norm(self.problem.approach_offset_W)
            grasps = sorted(grasps, key=lambda g: _closing_alignment(solution.T_action @ g.X_WG, approach_W))
            if len(grasps) <= self.attempts:
                raise failure or _StageFailed("grasp_planning", ErrorCode.NO_GRASP, f"{len(grasps)} reachable grasps")
            grasp = grasps[self.attempts]
            self.attempts += 1
            try:
                self.run("pick", pick(toolbox, cell, grasp, lift_m=config.lift_m))
            except _StageFailed as error:
                failure = error
                self.attempt_failures.append(f"{error.code.name if error.code else None}: {error.reason}")
                self._back_off()
                continue
            held = held_object_from_points(points_W, keypoints_W, grasp.X_WG)
            keypoints_now = ground_truth_keypoints(cell)  # re-measured with the object in the hand
            X_WT_now = tool_pose_now(toolbox)
            held = held.moved(keypoints_now, X_WT_now)
            try:
                goal = self.timed("kpam", lambda: gripper_goal(self.problem, held.keypoints_W(X_WT_now), X_WT_now))
            except PlanningError as error:
                raise _StageFailed("kpam", error.code, str(error)) from error
            try:
                q_preplace = preplace_configuration(toolbox, goal.X_WT_preplace, goal.X_WT_place, (q_home, cell.robot.q()))
            except PlanningError as error:
                raise _StageFailed("carry", error.code, str(error)) from error
            self.run("carry", move_tool_to(toolbox, cell, goal.X_WT_preplace, held=held, q_seed=q_preplace))
            self.run("place", place_along(toolbox, cell, goal.X_WT_preplace, goal.X_WT_place, held=held))
            self.placed_W = ground_truth_keypoints(cell)
            self.place_error_m = _keypoint_error_m(self.placed_W, goal.T_action, held.keypoints_W(X_WT_now))
            full = self.task.category in FULL_RELEASE_CATEGORIES
            self.run("release", release(toolbox, cell, 2 * FINGER_MAX_OPENING_M if full else None))
            for displacement_W in self.retreats_W(goal.T_action, held.keypoints_W(X_WT_now))(tool_pose_now(toolbox)):
                self.run("retreat", retreat(toolbox, cell, displacement_W, float(np.linalg.norm(displacement_W))))
            return
        raise failure

    def retreats_W(
        self, T_action: np.ndarray, keypoints_W: Mapping[str, np.ndarray]
    ) -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]:
        """The retreat after placing with the tool at X_WT_place, as two world displacements: out
        along the exit axis the keypoints will have after T_action (else back along the tool's
        approach axis), then straight up."""

        def displacements(X_WT_place: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            if self.task.category in EXIT_AXES:
                start, end = EXIT_AXES[self.task.category]
                axis_W = T_action[:3, :3] @ (keypoints_W[end] - keypoints_W[start])
            else:
                axis_W = -X_WT_place[:3, 2]
            back_W = self.config.retreat_m * axis_W / np.linalg.norm(axis_W)
            return back_W, np.array([0.0, 0.0, self.config.retreat_up_m])

        return displacements

    def _back_off(self) -> None:
        """After a failed pick: let go, back off upwards and return home for another look."""
        toolbox, cell = self.toolbox, self.cell
        for motion in (
            release(toolbox, cell),
            retreat(toolbox, cell, np.array([0.0, 0.0, 1.0]), 0.08),
            move_tool_to(toolbox, cell, toolbox.panda.fk(np.array(HOME_Q), TOOL_FRAME)),
        ):
            run_to_end(motion, self.config.motion_max_steps)
            self.motion_steps += motion.steps_taken
        cell.settle(max_steps=480)


def scripted_pick_and_place(
    task_name: str,
    seed: int,
    *,
    object_dir: str | Path | None = None,
    perception: str = "ground_truth_keypoints",
    config: ScriptedConfig = ScriptedConfig(),
    tag: str | None = None,
) -> ScriptedOutcome:
    """One scripted trial of a shipped task (or task file) on the seed's test instance (or
    `object_dir`); `tag` picks the seed-th test instance with that tag instead (`acceptance_instance`:
    tag='small' runs the rack on the small-handled mugs the task skips by default)."""
    if perception not in PERCEPTION_MODES:
        raise UserInputError(f"perception: '{perception}' is not a perception mode {choices(PERCEPTION_MODES)}")
    start_s = time.perf_counter()
    task = load_task(task_name)
    if object_dir is None:
        object_dir = acceptance_instance(task, seed, cache_dir() / "instances", tag)
    asset: ObjectAsset = load_asset(object_dir)
    with ExitStack() as stack:
        cell = stack.enter_context(
            Cell.build(fixtures=task.scene.fixtures, camera_configs={"wrist": config.wrist_camera}, noise_seed=seed)
        )
        cell.drop_object(asset, np.random.default_rng(seed), pose=task.scene.object_pose)
        toolbox = stack.enter_context(Toolbox.for_cell(cell, config.toolbox))
        trial = _Trial(task, cell, toolbox, config)
        setup_s = time.perf_counter() - start_s
        try:
            trial.pick_and_place()
        except _StageFailed as failed:
            return _outcome(task, seed, asset, trial, setup_s, start_s, failed.stage, failed.code, failed.reason, {})
        verdict = trial.timed("judge", lambda: judge(task, cell))
        stage, reason = (None, None) if verdict.success else ("judge", verdict.reason)
        return _outcome(task, seed, asset, trial, setup_s, start_s, stage, None, reason, verdict.metrics)


def _outcome(
    task: Task,
    seed: int,
    asset: ObjectAsset,
    trial: _Trial,
    setup_s: float,
    start_s: float,
    stage: str | None,
    code: ErrorCode | None,
    reason: str | None,
    metrics: Mapping[str, float],
) -> ScriptedOutcome:
    sim_s = (trial.cell.steps + trial.motion_steps) * trial.cell.time_step_s
    if trial.place_error_m is not None:  # ground truth, measured before release: how well the hand delivered
        metrics = {**metrics, "place_keypoint_error_m": trial.place_error_m}
    if trial.placed_W is not None:  # ground truth: how far the object moved from the place pose by the end
        now_W = ground_truth_keypoints(trial.cell)
        metrics["release_shift_m"] = max(float(np.linalg.norm(now_W[n] - p_W)) for n, p_W in trial.placed_W.items())
    timings = {"setup_s": setup_s, **trial.timings, "total_s": time.perf_counter() - start_s, "sim_s": sim_s}
    return ScriptedOutcome(
        task.name, seed, asset.name, stage is None, stage, code.name if code else None, reason, dict(metrics), timings, trial.attempts,
        tuple(trial.attempt_failures),
    )
