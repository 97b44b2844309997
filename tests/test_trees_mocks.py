"""Scripted mock skills with the data-flow contract of the real ones (shared by the tree, executive and registry tests).

Each mock is made from the installed skill class of its name: the same ports (required flags and defaults
included) and error codes, with stand-ins for the port types a mock cannot make from nothing.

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

import numpy as np

from kpam_bt.kpam.solution import KpamSolution
from kpam_bt.perception.keypoints import KeypointEstimate
from kpam_bt.registry import registrations
from kpam_bt.skills.base import Resources, Skill, first_line
from kpam_bt.skills.codes import RECOVERIES_KEY
from kpam_bt.skills.codes import ErrorCode as E
from kpam_bt.skills.grasp import ExecutedGrasp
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
                if port not in ("error", RECOVERIES_KEY):  # a real skill appends to recoveries only on a fallback
                    self._set_output(port, info.data_type())
        return outcome

    def terminate(self, new_status: Status) -> None:
        self.log.append((self.name, f"terminate {new_status.name}"))

    def shutdown(self) -> None:
        self.log.append((self.name, "shutdown"))


STAND_INS: dict[type, type] = {KeypointEstimate: Keypoints, KpamSolution: Solution, ExecutedGrasp: HeldGrasp, np.ndarray: Points}
"""The real port types a mock cannot make from nothing, and what stands in for them (the same stand-in
on both ends of a key, so the wiring check sees the types agree wherever the real ones do)."""

REAL_SKILLS: dict[str, type[Skill]] = {
    name: registration.load() for name, registration in registrations("skill").items() if registration.distribution == "kpam-bt"
}


def _stand_in(info: PortInformation) -> PortInformation:
    kwargs = {"default_value": info.default_value} if info.has_default else {}
    return PortInformation(STAND_INS.get(info.data_type, info.data_type), required=info.required, description=info.description, **kwargs)


def _mock(name: str, real: type[Skill]) -> type[Skill]:
    """A scripted mock with exactly the real skill's ports (types stood in for) and error codes."""
    inputs = {port: _stand_in(info) for port, info in real.INPUT_PORTS.items()}
    outputs = {port: _stand_in(info) for port, info in real.OUTPUT_PORTS.items() if port != "error"}
    return type(name, (Scripted,), {"__doc__": first_line(real.__doc__), "INPUT_PORTS": inputs, "OUTPUT_PORTS": outputs, "errors": real.errors})


MOCK_SKILLS: dict[str, type[Skill]] = {name: _mock(name, real) for name, real in REAL_SKILLS.items()}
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
