"""PlanGrasp: ranked grasp candidates on the object's cloud, guided by its keypoints (kpam_bt.motion.grasp)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from py_trees.common import Status
from py_trees.ports import PortInformation

from kpam_bt.kpam.solution import KpamSolution
from kpam_bt.perception.keypoints import KeypointEstimate
from kpam_bt.skills.base import Skill
from kpam_bt.skills.codes import ErrorCode
from kpam_bt.skills.solve_kpam import KPAM_SOLUTION_DOC
from kpam_bt.skills import dataflow as keys


def closing_alignment(X_WT_place: np.ndarray, approach_W: np.ndarray) -> float:
    """|y_T . a| at the place pose, in [0, 1], for the place's approach direction a: 0 when the
    fingers close across it. A placed object settles along its approach (a mug slides down its peg,
    drops onto a shelf), and then slides along the finger pads instead of onto a finger. Rounded to
    0.1, so that the grasp planner's score decides among nearly equal ones."""
    return round(abs(float(X_WT_place[:3, 1] @ approach_W)), 1)


class PlanGrasp(Skill):
    """Plan grasps on the segmented cloud, best first, that the arm can reach and then place.

    A candidate is kept when IK reaches its grasp and pregrasp poses with the arm clear of the cell
    there and, applying the action to the grasp (not to the pregrasp, which is never placed from),
    its place and pre-place poses and the arm can follow the place line and Retreat's exit lines
    (kpam_bt.manipulation.carry.placeable, kpam_bt.skills.retreat.exit_lines). Placeable candidates
    are tried in increasing order of `closing_alignment` (the fingers closing across the place's
    approach direction first), the planner's score deciding among nearly equal ones. When no
    candidate can be placed, those the arm can merely reach are handed on: re-perception may
    correct the action, and the carry's recovery tries other kPAM solutions. It refuses
    (LOW_CONFIDENCE) to plan from a keypoint the category's planner reads (a mug's handle) below
    ``min_confidence``.
    """

    @dataclass(frozen=True)
    class Config:
        min_confidence: float = 0.25  # [1] a keypoint the grasp planner reads below this is not acted on

    INPUT_PORTS = {
        keys.KEYPOINTS: PortInformation(KeypointEstimate, description="the fused keypoints (which part to grasp)"),
        keys.KPAM_SOLUTION: PortInformation(KpamSolution, description=KPAM_SOLUTION_DOC),
        keys.OBJECT_POINTS: PortInformation(np.ndarray, description="(N, 3) [m] the object's segmented points"),
    }
    OUTPUT_PORTS = {
        keys.GRASP_CANDIDATES: PortInformation(tuple, description="kpam_bt.motion.grasp.Grasp candidates, best first"),
    }
    errors = frozenset({ErrorCode.NO_GRASP, ErrorCode.LOW_CONFIDENCE})

    def setup(self, **kwargs) -> None:
        from kpam_bt.kpam.problem import build_problem
        from kpam_bt.world.layout import fixture_frames

        super().setup(**kwargs)
        self.task = self.resources.require("task", self.name)
        self.robot = self.resources.require("robot", self.name)
        self.toolbox = self.resources.require("toolbox", self.name)
        self.problem = build_problem(self.task.kpam, fixture_frames(self.robot.scene.layout))

    def update(self) -> Status:
        from kpam_bt.kpam.problem import approach_transform
        from kpam_bt.manipulation.carry import placeable
        from kpam_bt.manipulation.pick import reachable
        from kpam_bt.motion.grasp import plan_grasps
        from kpam_bt.motion.grasp_candidates import MUG_KEYPOINTS, SHOE_KEYPOINTS
        from kpam_bt.skills.retreat import Retreat, exit_lines
        from kpam_bt.transforms import transform_points
        from kpam_bt.world.robot import HOME_Q

        estimate = self.get_input(keys.KEYPOINTS)
        needed = MUG_KEYPOINTS if self.task.category == "mug" else SHOE_KEYPOINTS
        low = estimate.low_confidence(self.config.min_confidence, [name for name in needed if name in estimate.names])
        if low:
            seen = ", ".join(f"{name} {c:.2f}" for name, c in estimate.confidence_of(low).items())
            return self.fail(ErrorCode.LOW_CONFIDENCE, f"the grasp planner needs keypoints below {self.config.min_confidence:g}: {seen}")
        T_action = self.get_input(keys.KPAM_SOLUTION).T_action
        T_approach = T_action if self.problem.approach_offset_W is None else approach_transform(self.problem, T_action)
        points_W = self.get_input(keys.OBJECT_POINTS)
        q_home = np.array(HOME_Q)  # where picks start from: IK seeded there picks the arm's usual branch
        rng = np.random.default_rng(self.resources.extras.get("seed", 0))
        config = self.toolbox.config.grasp_planner

        def plan(test, rank=None, pregrasp=None):
            return plan_grasps(
                self.task.category, points_W, estimate.as_dict(), reachable=test, pregrasp_reachable=pregrasp, rank=rank,
                config=config, rng=rng,
            )

        retreat = Retreat.Config()
        keypoints_placed_W = {name: transform_points(T_action, p_W) for name, p_W in estimate.as_dict().items()}

        def retreats_W(X_WT_place: np.ndarray) -> tuple[np.ndarray, ...]:
            return exit_lines(self.task.category, keypoints_placed_W, X_WT_place, retreat.exit_out_m, retreat.exit_up_m)

        alignment = None
        if self.problem.approach_offset_W is not None:
            approach_W = self.problem.approach_offset_W / np.linalg.norm(self.problem.approach_offset_W)

            def alignment(X_WG: np.ndarray) -> float:
                return closing_alignment(T_action @ X_WG, approach_W)

        # Ranked before the (costly) placeable test, so it runs only until max_grasps pass.
        # The grasp must be placeable; its pregrasp only reached with the arm clear (not placed from).
        pregrasp = reachable(self.toolbox, q_home, clear=True)
        grasps = plan(placeable(self.toolbox, q_home, T_action, T_approach, retreats_W), alignment, pregrasp)
        placed = bool(grasps)
        if not grasps:
            grasps = plan(reachable(self.toolbox, q_home))
        if not grasps:
            return self.fail(ErrorCode.NO_GRASP, f"no reachable grasp on the {len(points_W)} points of the object")
        self._set_output(keys.GRASP_CANDIDATES, tuple(grasps))
        recorder = self.resources.recorder
        if recorder is not None:
            recorder.log_pose("grasp", grasps[0].X_WG)
            recorder.log_pose("pregrasp", grasps[0].X_WGpregrasp)
            recorder.log_scalar("grasp/candidates", len(grasps))
        kind = "placeable" if placed else "reachable (none placeable)"
        self.feedback_message = f"{len(grasps)} {kind} grasps, best {grasps[0].kind} score {grasps[0].score:.2f}"
        return Status.SUCCESS
