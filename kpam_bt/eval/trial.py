"""One trial: task -> cell -> object -> resources -> tree -> executive -> judge -> result.

    result = run_trial("mug_on_rack", seed=3)             # the task's own tree, test instance 3, learned perception
    result = run_trial("mug_on_rack", 3, perception="oracle")   # the ablation that reads ground truth
    result = run_trial("mug_on_shelf", 3, object_pose="lying")  # the task's mug, started on its side
    result = run_trial("mug_on_shelf", 3, fault="nudge:0.03")   # an injected fault (kpam_bt/eval/faults.py)
    result.as_dict()                                      # the run JSON of docs/architecture.md

The seed fixes everything: the object (the category's test-split instance with index = seed,
unless an asset directory is given), its start pose on the table, the cameras' depth noise, the
sampling planner's stream and the oracle detector's noise. The kind of start pose (``upright``,
``lying``, ``any``: kpam_bt.world.cell.OBJECT_POSES) is the task's ``scene.object_pose`` unless
`object_pose` overrides it, so one task runs from other starts without a new task file. The perception stage (``learned`` or
``oracle``, kpam_bt/skills/perception_stage.py) reaches the skills in ``Resources.extras``, so
one tree serves every stage. The tree reaches the world only through the robot interface
(`kpam_bt.world.sim_robot.SimRobot`, kpam_bt/robot_interface.py): ``Resources.robot``; the cell
stays here. The trial hands ground truth to the oracle stage only (as a callable in
``Resources.extras``) and uses it itself after the tree ends: the judge scores the physics, the
keypoints the skills acted on (their ``perception_log``) are compared with the true keypoints at
the capture they came from (SimRobot tells the runner of every capture, and the runner notes the
object's true pose then; the object does not move between a perception round and SolveKpam), and
the execution error compares where the final action was to put the true keypoints with where
they ended (`kpam_bt.eval.judges.execution_error`). Every step is watched for falls of the object
(`kpam_bt.eval.safety.FallWatch`: a release from height, an object off the table), whatever the
tree's outcome. An injected fault (`kpam_bt.eval.faults`) is installed here, in the simulator and
around the robot's components (SimRobot's hooks, the detector, the planner); the result records it.

A task failure is a result (``success`` false, ``failure_reason`` from the failing skill's error
report, or from the judge when the tree finished but the physics check fails; an object that
does not come to rest when dropped is the failure OBJECT_NOT_SETTLED of the runner). Bad input (an
unknown task, tree, start pose or asset directory, a tree for another category) raises a `UserInputError`.
A recording is written only when `rerun_path` is given, atomically (kpam_bt/viz/recorder.py).
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from contextlib import ExitStack
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from kpam_bt import registry
from kpam_bt.errors import AssetError, SpecError, UserInputError, choices
from kpam_bt.task import Task, load_task

DEFAULT_TICK_BUDGET = 4000  # ticks; a motion tick is 0.1 s of simulated time
DEFAULT_TIMEOUT_S = 600.0  # wall-clock seconds of ticking
WRIST_CAMERA_PX = (320, 240)  # the wrist camera's image; the fixed camera keeps the cell's default (640 x 480)
WRIST_FOV_Y_DEG = 42.5  # the cell's default field of view
JUDGE = "judge"
"""The ``failure_reason.skill`` (and ``code``) of a trial whose tree succeeded but whose physics check failed."""
RUNNER = "runner"
"""The ``failure_reason.skill`` of a trial the runner could not start (the object did not settle)."""


@dataclass(frozen=True)
class TrialResult:
    """One trial's run JSON (docs/architecture.md): what ran, whether it succeeded and why not, metrics, timings, recoveries.

    `start_pose` is the kind of start pose the object was dropped in (the task's own or the override).
    `failure_reason` is None on success, else ``{"code", "message", "skill"}``; `metrics` are the
    judge's (SI units); `timings` are seconds unless a key says ``_ms``; `recoveries` lists every
    recovery that fired (``{"name", "code", "skill", "message"}``), in order. `perception` is
    ``{"stage": NAME, "first": DETECTION, "reperceived": DETECTION}``: the first keypoints SolveKpam
    acted on and the first RePerceive measured or fitted in the hand, each ``{"skill",
    "keypoint_error_mm": {keypoint: mm}, "confidence": {keypoint: c}}`` (None when that never
    happened; an error is None for a keypoint without a position).
    """

    task: str
    seed: int
    tree: str
    object: str
    start_pose: str
    success: bool
    failure_reason: dict[str, str] | None
    metrics: dict[str, float]
    timings: dict[str, Any]
    recoveries: list[dict[str, str]]
    ticks: int
    perception: dict[str, Any]
    fault: dict[str, Any] | None = None
    safety: dict[str, Any] | None = None

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def with_start_pose(task: Task, object_pose: str | None, where: str = "--start-pose") -> Task:
    """`task` with its object dropped in `object_pose` (kpam_bt.world.cell.OBJECT_POSES; None keeps the task's own).

    An unknown pose is a UserInputError naming `where` and the choices."""
    if object_pose is None:
        return task
    from kpam_bt.world.cell import OBJECT_POSES

    if object_pose not in OBJECT_POSES:
        raise UserInputError(f"{where}: '{object_pose}' is not a start pose {choices(OBJECT_POSES)}")
    return replace(task, scene=replace(task.scene, object_pose=object_pose))


def trial_asset(task: Task, seed: int, object_dir: str | Path | None, scratch: Path):
    """The trial's object: the asset directory given (checked against the task's category), or the seed's test instance."""
    from kpam_bt.world.objects.asset import load_asset

    if object_dir is None:
        return load_asset(registry.load("category", task.category).generate("test", seed, scratch))
    asset = load_asset(object_dir)
    if asset.category != task.category:
        raise AssetError(
            f"{Path(object_dir) / 'object.yaml'}: category: '{asset.category}' does not fit task "
            f"'{task.name}', whose category is '{task.category}'"
        )
    return asset


def trial_cell(task: Task, asset: Any, seed: int):
    """The task's cell with the trial's cameras, `asset` dropped in the start area as the seed draws it (close it)."""
    from kpam_bt.world.camera import CameraConfig, CameraIntrinsics
    from kpam_bt.world.cell import Cell

    wrist = CameraConfig(intrinsics=CameraIntrinsics.from_fov(*WRIST_CAMERA_PX, WRIST_FOV_Y_DEG))
    cell = Cell.build(fixtures=task.scene.fixtures, camera_configs={"wrist": wrist}, noise_seed=seed)
    try:
        cell.drop_object(asset, np.random.default_rng(seed), pose=task.scene.object_pose)
    except BaseException:
        cell.close()
        raise
    return cell


def _point_target_W(task: Task, keypoint: str, frames: Mapping[str, np.ndarray]) -> np.ndarray:
    """Where the spec puts `keypoint`: the first point-to-point term on it, resolved in the world frame."""
    from kpam_bt.kpam.spec import PointToPoint
    from kpam_bt.transforms import transform_points

    for term in task.kpam.terms:
        if isinstance(term, PointToPoint) and term.keypoint == keypoint:
            return transform_points(frames[term.frame], np.asarray(term.target, float))
    raise SpecError(f"{task.source.name}: kpam: no point_to_point term on '{keypoint}', which the judge of this task needs")


def judge_trial(task: Task, cell: Any):
    """The physics judge of the task's (category, fixture) on the cell as the tree left it: a `Verdict`."""
    from kpam_bt.eval import judges
    from kpam_bt.world.layout import fixture_frames

    frames = fixture_frames(cell.layout)
    keypoints_O = cell.asset.keypoints_O
    fixtures = set(task.scene.fixtures)
    if task.category == "mug" and "rack" in fixtures:
        return judges.judge_mug_on_rack(
            cell.client, cell.bodies, keypoints_O,
            peg_base_W=frames["rack/peg_base"][:3, 3], peg_tip_W=frames["rack/peg_tip"][:3, 3],
        )
    if task.category == "mug" and "shelf" in fixtures:
        return judges.judge_mug_on_shelf(
            cell.client, cell.bodies, keypoints_O, bottom_center_target_W=_point_target_W(task, "bottom_center", frames)
        )
    if task.category == "shoe" and "shoe_rack" in fixtures:
        return judges.judge_shoe_on_rack(
            cell.client, cell.bodies, keypoints_O,
            toe_bottom_target_W=_point_target_W(task, "toe_bottom", frames),
            heel_bottom_target_W=_point_target_W(task, "heel_bottom", frames),
        )
    raise SpecError(
        f"{task.source.name}: no judge for a {task.category} task with fixtures {sorted(fixtures)} "
        "(judged: mug + rack, mug + shelf, shoe + shoe_rack)"
    )


def ground_truth_keypoints(cell: Any) -> Callable[[], dict[str, np.ndarray]]:
    """The oracle's ground truth: the object's true keypoints now, name -> p_W (3,) [m]."""
    from kpam_bt.transforms import transform_points

    def keypoints_W() -> dict[str, np.ndarray]:
        X_WO = cell.X_WO()
        return {name: transform_points(X_WO, p_O) for name, p_O in cell.asset.keypoints_O.items()}

    return keypoints_W


class CaptureLog:
    """The object's true pose at every capture of a run (SimRobot's ``on_capture``), to score perception."""

    def __init__(self, cell: Any):
        self.cell = cell
        self.X_WO_at: list[tuple[float, np.ndarray]] = []  # (sim_time_s, X_WO) per capture, in order

    def __call__(self, observation: Any) -> None:
        self.X_WO_at.append((float(observation.sim_time_s), self.cell.X_WO()))

    def X_WO_before(self, sim_time_s: float) -> np.ndarray | None:
        """The object's pose at the latest capture at or before `sim_time_s` (None before any capture)."""
        earlier = [X_WO for time_s, X_WO in self.X_WO_at if time_s <= sim_time_s]
        return earlier[-1] if earlier else None


def score_perception(stage: str, log: Sequence[Any], captures: CaptureLog, keypoints_O: Mapping[str, np.ndarray]) -> dict:
    """The run JSON's ``perception``: the first detection and the first re-perception of `log` (PerceivedKeypoints),
    each scored against the true keypoints at the latest capture before it was acted on."""
    from kpam_bt.transforms import transform_points

    def scored(record: Any) -> dict[str, Any]:
        X_WO = captures.X_WO_before(record.sim_time_s)
        errors: dict[str, float | None] = {}
        for name, p_W in record.keypoints_W.items():
            truth_W = None if X_WO is None or name not in keypoints_O else transform_points(X_WO, keypoints_O[name])
            finite = truth_W is not None and bool(np.all(np.isfinite(p_W)))
            errors[name] = float(1000.0 * np.linalg.norm(p_W - truth_W)) if finite else None
        return {"skill": record.skill, "keypoint_error_mm": errors, "confidence": dict(record.confidence)}

    perception: dict[str, Any] = {"stage": stage}
    for moment in ("first", "reperceived"):
        record = next((record for record in log if record.moment == moment), None)
        perception[moment] = None if record is None else scored(record)
    return perception


def _execution_error(action: Any, log: Sequence[Any], captures: CaptureLog, cell: Any) -> dict[str, float]:
    """`judges.execution_error` of the final action: the true keypoints at the capture the last
    SolveKpam came from (where the object stood when the action was planned from it), moved by T_action,
    against the true keypoints now (after the judge's settling); {} without an action."""
    from kpam_bt.eval.judges import execution_error
    from kpam_bt.transforms import transform_points

    first = next((record for record in reversed(log) if record.moment == "first"), None)
    X_WO_planned = None if first is None else captures.X_WO_before(first.sim_time_s)
    if action is None or X_WO_planned is None:
        return {}
    planned_from_W = {name: transform_points(X_WO_planned, p_O) for name, p_O in cell.asset.keypoints_O.items()}
    return execution_error(action.T_action, planned_from_W, ground_truth_keypoints(cell)())


class _TickRecorder:
    """The executive's per-tick callback when recording: robot and object poses, the tree's status."""

    def __init__(self, recorder: Any, cell: Any):
        self.recorder, self.cell = recorder, cell

    def start(self) -> None:
        cell, recorder = self.cell, self.recorder
        recorder.set_time(tick=0, sim_time_s=cell.sim_time_s)
        recorder.log_fixture("table", cell.client, cell.bodies["table"])
        for name in cell.bodies:
            if name not in ("floor", "table", "robot", "object"):
                recorder.log_fixture(name, cell.client, cell.bodies[name])
        self._log_state()
        recorder.set_time(tick=1, sim_time_s=cell.sim_time_s)

    def _log_state(self) -> None:
        cell, asset = self.cell, self.cell.asset
        self.recorder.log_robot(cell.robot)
        self.recorder.log_object(
            asset.name, cell.client, cell.bodies["object"], cell.X_WO(), asset.category, asset.keypoints_O
        )

    def finish(self, tick: int, metrics: Mapping[str, float], failure: Mapping[str, str] | None) -> None:
        """The scene as the judge left it (after its settling, which the cell's clock does not count), the verdict."""
        from kpam_bt.eval.judges import JudgeConfig

        self.recorder.set_time(tick=tick, sim_time_s=self.cell.sim_time_s + (JudgeConfig().settle_s if metrics else 0.0))
        self._log_state()
        for name, value in metrics.items():
            self.recorder.log_scalar(f"judge/{name}", value)
        if failure is None:
            self.recorder.log_status("success")
        else:
            self.recorder.log_status(f"failed: {failure['code']} from {failure['skill']}: {failure['message']}", "WARN")

    def __call__(self, snapshot: Any) -> None:
        self.recorder.set_time(tick=snapshot.tick, sim_time_s=self.cell.sim_time_s)
        self._log_state()
        self.recorder.log_status(f"tick {snapshot.tick}: {snapshot.status.name} at {snapshot.tip}")
        self.recorder.log_status(snapshot.text, level="DEBUG")
        self.recorder.set_time(tick=snapshot.tick + 1, sim_time_s=self.cell.sim_time_s)


def release_blackboard_clients(root: Any) -> None:
    """Unregister the blackboard client of every node of `root`, keeping the values written: py_trees keeps
    each client (in ``Blackboard.clients`` and its keys' metadata) for the life of the process, ~7 KiB per
    tree built, which a worker running hundreds of trials would otherwise accumulate."""
    for node in root.iterate():
        for client in node.blackboards:
            client.unregister(clear=False)


def run_trial(
    task_name_or_path: str | Path,
    seed: int,
    *,
    tree: str | None = None,
    object_dir: str | Path | None = None,
    rerun_path: str | Path | None = None,
    tick_budget: int = DEFAULT_TICK_BUDGET,
    timeout_s: float = DEFAULT_TIMEOUT_S,
    tree_options: Mapping[str, Any] | None = None,
    perception: str = "learned",
    object_pose: str | None = None,
    fault: str | None = None,
) -> TrialResult:
    """Run one trial of a task (a shipped name or a task file) with `tree` (default: the task's own).

    `object_pose` overrides the task's start pose (`with_start_pose`); the result records the one used.

    `tree_options` are passed to the tree builder (TreeOptions fields, e.g. ``max_new_views``).
    `perception` names the perception stage (kpam_bt.skills.perception_stage.STAGES); with
    networks, torch runs on one thread (trials run side by side, one per core). `fault` is a fault to
    inject, ``NAME[:PARAM]`` (kpam_bt.eval.faults.parse_fault; a bad one is a UserInputError).
    """
    from py_trees.blackboard import Blackboard

    from kpam_bt.executive import run_tree
    from kpam_bt.manipulation.toolbox import Toolbox, ToolboxConfig
    from kpam_bt.skills.base import Resources
    from kpam_bt.skills.perception_stage import (
        DETECTOR_WRAPPER, ORACLE_GROUND_TRUTH, PERCEPTION_STAGE, load_networks, perception_stage,
    )
    from kpam_bt.skills import dataflow as keys
    from kpam_bt.world.cell import ObjectNotSettled
    from kpam_bt.registry import category_keypoints
    from kpam_bt.world.sim_robot import SimRobot
    from kpam_bt.eval.faults import injection, parse_fault
    from kpam_bt.eval.safety import FallWatch

    start_s = time.perf_counter()
    fault_spec = None if fault is None else parse_fault(fault)
    stage = perception_stage(perception)
    if stage.uses_networks:
        import torch

        torch.set_num_threads(1)
    task = with_start_pose(load_task(task_name_or_path), object_pose)
    tree_name = tree or task.tree
    root = registry.load("tree", tree_name)(task, **dict(tree_options or {}))
    with ExitStack() as stack:
        stack.callback(release_blackboard_clients, root)
        scratch = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="kpam_bt_trial_")))
        asset = trial_asset(task, seed, object_dir, scratch)
        if stage.uses_networks:
            load_networks(task.category)  # once per process; a missing checkpoint is a user error before the cell
        try:
            cell = stack.enter_context(trial_cell(task, asset, seed))
        except ObjectNotSettled as error:
            failure = {"code": "OBJECT_NOT_SETTLED", "message": str(error), "skill": RUNNER}
            return TrialResult(
                task.name, seed, tree_name, asset.name, task.scene.object_pose, False, failure, {},
                {"total_s": time.perf_counter() - start_s}, [], 0, {"stage": stage.name, "first": None, "reperceived": None},
            )
        captures = CaptureLog(cell)
        falls = FallWatch(cell)
        injected = None if fault_spec is None else injection(fault_spec, cell, seed)

        def after_step() -> None:
            if injected is not None:
                injected.after_step()
            falls()

        robot = SimRobot(cell, on_capture=captures, on_step=after_step, fault=injected)
        toolbox = stack.enter_context(Toolbox(robot, ToolboxConfig(seed=seed)))
        recorder = None
        on_tick = None
        if rerun_path is not None:
            from kpam_bt.viz.recorder import Recorder

            recorder = stack.enter_context(Recorder(rerun_path, category_keypoints()))
            on_tick = _TickRecorder(recorder, cell)
            on_tick.start()
        extras = {PERCEPTION_STAGE: stage.name, "toolbox": toolbox, "seed": seed}
        if stage.reads_ground_truth:  # the named ablation, and only it, is handed ground truth
            extras[ORACLE_GROUND_TRUTH] = ground_truth_keypoints(cell)
        if injected is not None:  # the robot's components with the fault in them; the tree cannot tell
            extras[DETECTOR_WRAPPER] = injected.detector
            toolbox.plan_motion = injected.planner(toolbox.plan_motion)
        resources = Resources(task=task, robot=robot, recorder=recorder, extras=extras)
        log_key, action_key = (Blackboard.absolute_name("/", key) for key in (keys.PERCEPTION_LOG, keys.ACTION))
        for key in (log_key, action_key):
            Blackboard.unset(key)  # a tree without a writer must not see an earlier trial's
        build_s = time.perf_counter() - start_s
        execution = run_tree(root, resources, tick_budget=tick_budget, timeout_s=timeout_s, on_tick=on_tick)
        log = Blackboard.storage.get(log_key, ())
        scored = score_perception(stage.name, log, captures, asset.keypoints_O)
        judge_start_s = time.perf_counter()
        metrics: dict[str, float] = {}
        failure = None if execution.failure_reason is None else execution.failure_reason.as_dict()
        if execution.success:
            verdict = judge_trial(task, cell)
            metrics = dict(verdict.metrics)
            metrics.update(_execution_error(Blackboard.storage.get(action_key), log, captures, cell))
            if not verdict.success:
                failure = {"code": JUDGE.upper(), "message": verdict.reason or "", "skill": JUDGE}
        judge_s = time.perf_counter() - judge_start_s
        if on_tick is not None:
            on_tick.finish(execution.ticks + 1, metrics, failure)
        sim_time_s = cell.sim_time_s
        safety = falls.as_dict()
    run = execution.as_dict()
    timings = {
        "total_s": time.perf_counter() - start_s,
        "build_s": build_s,
        **{key: value for key, value in run["timings"].items() if key != "skills_s"},
        "judge_s": judge_s,
        "sim_time_s": sim_time_s,
        "skills_s": run["timings"]["skills_s"],
    }
    return TrialResult(
        task=task.name,
        seed=seed,
        tree=tree_name,
        object=asset.name,
        start_pose=task.scene.object_pose,
        success=failure is None,
        failure_reason=failure,
        metrics=metrics,
        timings=timings,
        recoveries=run["recoveries"],
        ticks=execution.ticks,
        perception=scored,
        fault=None if injected is None else injected.as_dict(),
        safety=safety,
    )
