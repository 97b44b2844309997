"""Scripted mock skills with the data-flow contract of the real ones (shared by the tree, executive and registry tests).

The inputs the real PlanGrasp and Grasp added to the first contracts (the cloud, the keypoints for the held
object) are optional here, so that the miswiring test of test_trees.py counts the problems it was written for.

A mock's per-tick outcomes come from ``Resources.extras["script"]``: a mapping of tree node
name -> list of outcomes (a Status, or an ErrorCode to fail with), consumed one per update;
an exhausted or missing script means SUCCESS. On SUCCESS a mock writes every declared output
(a fresh value of the port's type); on every update it reads its required inputs, so a data
flow the tree gets wrong fails loudly. Lifecycle events go to ``Resources.extras["log"]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import pytest
from py_trees.blackboard import Blackboard
from py_trees.common import Status
from py_trees.ports import PortInformation

from kpam_bt.skills.base import Resources, Skill
from kpam_bt.skills.codes import ErrorCode as E
from kpam_bt.trees import mug_on_rack, mug_on_shelf, shoe_on_rack


class Keypoints:
    """Stands in for KeypointEstimate."""


class Solution:
    """Stands in for KpamSolution."""


class HeldGrasp:
    """Stands in for the executed grasp."""


class Pose:
    """Stands in for a 4x4 pose."""


class Points:
    """Stands in for an (N, 3) point cloud."""


@dataclass(frozen=True)
class Task:
    """The minimal task a builder needs."""

    name: str
    category: str


class Scripted(Skill):
    """A mock skill: outcomes from the run's script, lifecycle to the run's log."""

    def setup(self, **kwargs: Any) -> None:
        super().setup(**kwargs)
        self.script = self.resources.extras.get("script", {}).get(self.name, [])
        self.log = self.resources.extras.get("log", [])
        self.log.append((self.name, "setup"))

    def initialise(self) -> None:
        self.log.append((self.name, "initialise"))

    def update(self) -> Status:
        for port, info in self.input_ports().items():
            if info.required:
                self.get_input(port)
        outcome = self.script.pop(0) if self.script else Status.SUCCESS
        self.log.append((self.name, "update"))
        if isinstance(outcome, E):
            return self.fail(outcome, f"scripted {outcome.name}")
        if outcome == Status.SUCCESS:
            for port, info in self.output_ports().items():
                if port != "error":
                    self._set_output(port, info.data_type())
        return outcome

    def terminate(self, new_status: Status) -> None:
        self.log.append((self.name, f"terminate {new_status.name}"))

    def shutdown(self) -> None:
        self.log.append((self.name, "shutdown"))


def _port(data_type: type, doc: str, **kwargs: Any) -> PortInformation:
    return PortInformation(data_type, description=doc, **kwargs)


_CONTRACTS: dict[str, tuple[str, dict, dict, set]] = {
    "Perceive": (
        "Capture a view and detect keypoints.",
        {},
        {"keypoints_view": _port(Keypoints, "this view's keypoints"), "object_points": _port(Points, "the round's cloud")},
        {E.NO_OBJECT},
    ),
    "FuseKeypoints": (
        "Fuse this round's views.",
        {"keypoints_view": _port(Keypoints, "this view's keypoints")},
        {"keypoint_views": _port(tuple, "this round's views"), "keypoints": _port(Keypoints, "fused keypoints")},
        set(),
    ),
    "CheckKeypointConfidence": ("Check confidence.", {"keypoints": _port(Keypoints, "fused keypoints")}, {}, {E.LOW_CONFIDENCE}),
    "MoveToViewpoint": (
        "Move the camera.",
        {"object_points": _port(Points, "the cloud", required=False), "keypoint_views": _port(tuple, "views", required=False)},
        {"viewpoint_index": _port(int, "viewpoints used")},
        {E.EXHAUSTED, E.UNREACHABLE, E.COLLISION, E.TIMEOUT},
    ),
    "SolveKpam": (
        "Solve kPAM.",
        {"keypoints": _port(Keypoints, "fused keypoints"), "kpam_solution_index": _port(int, "which solution", default_value=0)},
        {"kpam_solution": _port(Solution, "the action")},
        {E.INFEASIBLE, E.EXHAUSTED, E.LOW_CONFIDENCE},
    ),
    "PlanGrasp": (
        "Plan grasps.",
        {
            "keypoints": _port(Keypoints, "fused keypoints"),
            "kpam_solution": _port(Solution, "the action"),
            "object_points": _port(Points, "the cloud", required=False),
        },
        {"grasp_candidates": _port(tuple, "candidates")},
        {E.NO_GRASP, E.LOW_CONFIDENCE},
    ),
    "Grasp": (
        "Grasp and lift.",
        {
            "grasp_candidates": _port(tuple, "candidates"),
            "grasp_index": _port(int, "which candidate", default_value=0),
            "keypoints": _port(Keypoints, "fused keypoints", required=False),
            "object_points": _port(Points, "the cloud", required=False),
        },
        {"grasp": _port(HeldGrasp, "the executed grasp")},
        {E.UNREACHABLE, E.GRASP_FAILED, E.EXHAUSTED, E.COLLISION, E.TIMEOUT},
    ),
    "RePerceive": (
        "Look at the object in the hand.",
        {"kpam_solution": _port(Solution, "the action"), "grasp": _port(HeldGrasp, "the grasp")},
        {"action": _port(Solution, "corrected action")},
        {E.GRASP_LOST, E.NO_OBJECT, E.UNREACHABLE, E.COLLISION, E.TIMEOUT, E.INFEASIBLE},
    ),
    "Approach": (
        "Move to the pre-place pose.",
        {"action": _port(Solution, "the action"), "grasp": _port(HeldGrasp, "the grasp")},
        {"place_pose": _port(Pose, "X_WG goal")},
        {E.UNREACHABLE, E.GRASP_LOST, E.COLLISION, E.TIMEOUT},
    ),
    "Place": (
        "Move straight to the goal.",
        {"place_pose": _port(Pose, "X_WG goal"), "grasp": _port(HeldGrasp, "the grasp")},
        {},
        {E.UNREACHABLE, E.GRASP_LOST, E.COLLISION, E.TIMEOUT},
    ),
    "Release": ("Open the gripper.", {}, {}, {E.COLLISION, E.TIMEOUT}),
    "Retreat": ("Back off.", {}, {}, {E.UNREACHABLE, E.COLLISION, E.TIMEOUT}),
}

MOCK_SKILLS: dict[str, type[Skill]] = {
    name: type(name, (Scripted,), {"__doc__": doc, "INPUT_PORTS": inputs, "OUTPUT_PORTS": outputs, "errors": frozenset(errors)})
    for name, (doc, inputs, outputs, errors) in _CONTRACTS.items()
}
globals().update(MOCK_SKILLS)  # importable by name, for fake entry points: test_trees_mocks:Perceive

TASKS = {"mug_on_shelf": Task("mug_on_shelf", "mug"), "mug_on_rack": Task("mug_on_rack", "mug"), "shoe_on_rack": Task("shoe_on_rack", "shoe")}
BUILDERS = {builder.name: builder for module in (mug_on_shelf, mug_on_rack, shoe_on_rack) for builder in module.__dict__.values() if hasattr(builder, "default_task")}


@pytest.fixture(autouse=True)
def clean_blackboard():
    """py_trees' blackboard is process-global: every test starts with an empty one."""
    Blackboard.clear()
    yield
    Blackboard.clear()


def resources(script: dict[str, list] | None = None, log: list | None = None) -> Resources:
    """Resources for a mock run; `script` and `log` are shared with the test (the log is filled in)."""
    return Resources(extras={"script": script if script is not None else {}, "log": log if log is not None else []})


def test_every_builtin_tree_builds_and_wires_with_the_mock_contracts():
    assert sorted(BUILDERS) == sorted(
        f"{task}{variant}" for task in TASKS for variant in ("", "_no_reperceive", "_single_view", "_no_recovery")
    )
    for name, builder in BUILDERS.items():
        root = builder(TASKS[builder.default_task], skills=MOCK_SKILLS)
        assert root.name == name


def test_a_mock_reads_its_inputs_and_fails_loudly_when_they_are_missing():
    from py_trees.ports import NoDataAvailable

    approach = MOCK_SKILLS["Approach"]("Approach", remap={"action": "nowhere"})
    approach.setup(resources=resources())
    with pytest.raises(NoDataAvailable):
        approach.tick_once()
