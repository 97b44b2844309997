"""RePerceive: show the held object to the fixed camera and correct the action for how it sits in the hand."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
from py_trees.common import Status
from py_trees.ports import NoDataAvailable, PortInformation

from kpam_bt.kpam.solution import KpamSolution
from kpam_bt.perception.fusion import COVARIANCE_FLOOR_M
from kpam_bt.perception.keypoints import KeypointEstimate
from kpam_bt.skills.codes import ErrorCode
from kpam_bt.skills.grasp import ExecutedGrasp
from kpam_bt.skills.motion_skill import MotionSkill
from kpam_bt.skills.perception_stage import PERCEPTION_LOG_DOC
from kpam_bt.skills.solve_kpam import KPAM_SOLUTION_DOC
from kpam_bt.skills import dataflow as keys


class RePerceive(MotionSkill):
    """Carry the held object to the fixed camera's holding point, detect its keypoints there, re-solve kPAM.

    The hand keeps its orientation up to a turn about the vertical that shows the keypoints'
    side of the object (their centroid's offset from the object's centre) to the camera; other
    turns (``yaw_offsets_deg``) are tried when that one is out of reach. The keypoints seen with
    confidence >= ``threshold`` re-estimate how the object sits in the hand (a rigid fit when three
    or more are seen; unseen ones are predicted from the grasp). kPAM is solved again for the
    keypoints now, preferring the solution nearest the one planned before the grasp, and the
    corrected action is expressed for the tool pose at the grasp: with the tool at X_WT1 now and
    X_WT0 at the grasp, ``T_corrected = T_now X_WT1 X_WT0^-1``, so ``T_corrected X_WT0`` is the goal.
    """

    @dataclass(frozen=True)
    class Config(MotionSkill.Config):
        camera: str = "fixed"  # the camera that sees the holding point
        segmenter: str = "stage"  # 'stage' (the run's perception stage's), or learned | geometric (the fallback)
        detector: str = "stage"  # 'stage' (the run's perception stage's), or network | oracle (reads ground truth)
        threshold: float = 0.5  # [1] keypoints seen at least this confidently are measured
        max_slip_m: float = 0.04  # a measured keypoint farther than this from where the grasp predicts it is an outlier
        slip_sigma_m: float = 0.005  # [m] prior spread of the object's slip in the hand since the grasp
        in_hand_sigma_m: float = 0.012  # [m] isotropic error of an in-hand detection beyond its predicted spread
        covariance_floor_m: float = COVARIANCE_FLOOR_M  # [m] isotropic sigma added to each predicted covariance
        yaw_offsets_deg: tuple[float, ...] = (0.0, 45.0, -45.0, 90.0, -90.0, 180.0)  # turns tried, from the facing one

    INPUT_PORTS = {
        keys.KPAM_SOLUTION: PortInformation(KpamSolution, description="the action solved before the grasp: " + KPAM_SOLUTION_DOC),
        keys.GRASP: PortInformation(ExecutedGrasp, description="the executed grasp and the held object"),
        keys.KEYPOINTS: PortInformation(
            KeypointEstimate, required=False, description="the fused keypoints the action was solved from (their covariance)"
        ),
    }
    OUTPUT_PORTS = {
        keys.ACTION: PortInformation(KpamSolution, description="the corrected action: " + KPAM_SOLUTION_DOC),
        keys.PERCEPTION_LOG: PortInformation(tuple, description=PERCEPTION_LOG_DOC),
    }
    errors = frozenset(
        {
            ErrorCode.GRASP_LOST,
            ErrorCode.NO_OBJECT,
            ErrorCode.UNREACHABLE,
            ErrorCode.COLLISION,
            ErrorCode.TIMEOUT,
            ErrorCode.INFEASIBLE,
        }
    )

    def setup(self, **kwargs: Any) -> None:
        from kpam_bt.kpam.problem import build_problem
        from kpam_bt.skills.perception_stage import Perception
        from kpam_bt.world.layout import fixture_frames

        super().setup(**kwargs)
        self.task = self.resources.require("task", self.name)
        self.problem = build_problem(self.task.kpam, fixture_frames(self.robot.scene.layout))
        self.perception = Perception.for_skill(self.config.segmenter, self.config.detector, self.resources, self.name)
        self.holding_W = np.array(self.robot.scene.layout.holding_point_W)

    def start(self) -> Any:
        from kpam_bt.manipulation.stages import tool_pose_now

        self.grasp = self.get_input(keys.GRASP)
        held = self.grasp.held
        X_WT = tool_pose_now(self.toolbox)
        X_WO = X_WT @ held.X_TO
        center_W = X_WO[:3, :3] @ held.hull_O.mean(axis=0) + X_WO[:3, 3]
        side_W = X_WO[:3, 3] - center_W  # O's origin is the keypoints' centroid
        to_camera_W = self.robot.camera_pose(self.config.camera)[:3, 3] - self.holding_W
        facing_rad = np.arctan2(to_camera_W[1], to_camera_W[0]) - np.arctan2(side_W[1], side_W[0])
        self.yaws_rad = iter(facing_rad + np.deg2rad(self.config.yaw_offsets_deg))
        self.X_WT_start = X_WT
        self.center_T = (held.X_TO @ np.append(held.hull_O.mean(axis=0), 1.0))[:3]
        self.failures: list[str] = []
        return self._next_motion()

    def _next_motion(self) -> Any:
        from kpam_bt.manipulation.carry import move_tool_to
        from kpam_bt.transforms import make_X, rot_z

        yaw = next(self.yaws_rad, None)
        if yaw is None:
            reasons = "; ".join(self.failures[-2:])
            return self.fail(ErrorCode.UNREACHABLE, f"no hand turn reaches the holding point: {reasons}")
        R_WT = rot_z(yaw) @ self.X_WT_start[:3, :3]
        X_WT_goal = make_X(R_WT, self.holding_W - R_WT @ self.center_T)
        recorder = self.resources.recorder
        if recorder is not None:
            recorder.log_pose("holding", X_WT_goal)
        return move_tool_to(self.toolbox, X_WT_goal, held=self.grasp.held)

    def retry(self, failure: Any) -> Any:
        if self.motion.steps_taken > 0 or failure.code not in (ErrorCode.UNREACHABLE, ErrorCode.COLLISION):
            return None
        self.failures.append(failure.reason or failure.code.name)
        return self._next_motion()

    def _fused_with_prediction(
        self, view: KeypointEstimate, measured: dict[str, np.ndarray], predicted_W: dict[str, np.ndarray], X_W1W0: np.ndarray
    ) -> bool:
        """Replace each measured keypoint by its fusion with the grasp's prediction, in information form:

            p = (S_m^-1 + S_p^-1)^-1 (S_m^-1 p_m + S_p^-1 p_p),

        S_m the network's covariance of the in-hand view plus in_hand_sigma_m^2 I (the fixed camera sees the held
        object from 0.7 m, past the fingers: `kpam-bt bench perception` measures its in-hand errors at about a
        centimetre, more than the votes' spread says), S_p the covariance of the keypoints the action
        was solved from, turned with the hand since the grasp (R S R^T, R the rotation of X_W1W0), plus the
        slip prior; both get the isotropic floor. Whether it fused (both estimates carry covariances).
        """
        try:
            first = self.get_input(keys.KEYPOINTS)
        except NoDataAvailable:
            return False
        if view.covariance_W is None or first is None or first.covariance_W is None:
            return False
        R = X_W1W0[:3, :3]
        floor = self.config.covariance_floor_m**2 * np.eye(3)
        for name in measured:
            S_m = view.covariance_W[view.index(name)] + floor + self.config.in_hand_sigma_m**2 * np.eye(3)
            S_p = R @ first.covariance_W[first.index(name)] @ R.T + floor + self.config.slip_sigma_m**2 * np.eye(3)
            if not (np.all(np.isfinite(S_m)) and np.all(np.isfinite(S_p))):
                continue
            W_m, W_p = np.linalg.inv(S_m), np.linalg.inv(S_p)
            measured[name] = np.linalg.solve(W_m + W_p, W_m @ measured[name] + W_p @ predicted_W[name])
        return True

    def done(self) -> Status:
        from kpam_bt.manipulation.held import HeldObjectError
        from kpam_bt.manipulation.stages import tool_pose_now
        from kpam_bt.perception.segmentation import ObjectNotFoundError
        from kpam_bt.skills.perception_stage import perception_log_with, record_look
        from kpam_bt.skills.solve_kpam import solve_near
        from kpam_bt.transforms import inv

        try:
            view = self.perception.look(self.robot, self.config.camera, self.holding_W, self.task.scene.fixtures)
        except ObjectNotFoundError as error:
            return self.fail(ErrorCode.NO_OBJECT, f"the object in the hand: {error}")
        record_look(self.resources.recorder, f"{self.config.camera}_in_hand", self.task.category, view)
        X_WT1, X_WT0 = tool_pose_now(self.toolbox), self.grasp.X_WT_grasp
        held = self.grasp.held
        predicted_W = held.keypoints_W(X_WT1)
        confident = {
            name: p_W
            for name, p_W in view.keypoints.as_dict().items()
            if view.keypoints.confidence_of([name])[name] >= self.config.threshold and name in held.keypoints_O
        }
        # Validation gate: the object cannot have slipped in the closed hand by more than max_slip_m since the
        # grasp, so a keypoint measured farther than that from its prediction is a detection error (e.g. toe and
        # heel swapped), not a correction.
        measured = {
            name: p_W for name, p_W in confident.items() if np.linalg.norm(p_W - predicted_W[name]) <= self.config.max_slip_m
        }
        rejected = sorted(set(confident) - set(measured))
        fused = self._fused_with_prediction(view.keypoints, measured, predicted_W, X_WT1 @ inv(X_WT0))
        try:
            keypoints_W = held.moved(measured, X_WT1).keypoints_W(X_WT1)
            how = f"rigid fit to {len(measured)} keypoints"
        except HeldObjectError:
            keypoints_W = {**predicted_W, **measured}
            how = f"{len(measured)} keypoints measured, the rest predicted from the grasp"
        if fused:
            how += ", each fused with the grasp's prediction by covariance"
        if rejected:
            how += f" ({', '.join(rejected)} rejected: over {100 * self.config.max_slip_m:g} cm from the grasp's prediction)"
        confidence = {name: c for name, c in view.keypoints.confidence_of().items() if name in measured}
        self._set_output(keys.PERCEPTION_LOG, perception_log_with(self, "reperceived", keypoints_W, confidence))
        planned = self.get_input(keys.KPAM_SOLUTION)
        T_reference = planned.T_action @ X_WT0 @ inv(X_WT1)
        solution = solve_near(self.problem, keypoints_W, T_reference[:3, :3])
        if solution.status == "infeasible":
            return self.fail(ErrorCode.INFEASIBLE, f"kPAM for the object in the hand: {solution.message}")
        T_corrected = solution.T_action @ X_WT1 @ inv(X_WT0)
        self._set_output(keys.ACTION, dataclasses.replace(solution, T_action=T_corrected))
        shift_m = float(np.linalg.norm((T_corrected @ X_WT0)[:3, 3] - (planned.T_action @ X_WT0)[:3, 3]))
        recorder = self.resources.recorder
        if recorder is not None:
            targets_W = {self.problem.keypoints[i]: p for i, p in zip(self.problem.target_index, self.problem.target_W)}
            recorder.log_kpam(targets_W, solution.T_action, {name: keypoints_W[name] for name in self.problem.keypoints})
            recorder.log_scalar("reperceive/goal_shift_m", shift_m)
        self.feedback_message = f"{how}; the place goal moved {100 * shift_m:.1f} cm"
        return Status.SUCCESS
