"""The skill contract: ports only, remapping, typed failure, class validation, lifecycle on pre-emption."""

from __future__ import annotations

from dataclasses import dataclass

import py_trees
import pytest
from py_trees.blackboard import Blackboard
from py_trees.common import Status
from py_trees.ports import PortInformation
from test_trees_mocks import MOCK_SKILLS, clean_blackboard, resources  # noqa: F401 - clean_blackboard is autouse

from kpam_bt.skills.base import ERROR_KEY, MissingResourceError, Resources, Skill, SkillContractError
from kpam_bt.skills.codes import ErrorCode, ErrorReport


class Scale(Skill):
    """Multiply a number by the configured factor."""

    @dataclass(frozen=True)
    class Config:
        factor: float = 2.0  # [1]

    INPUT_PORTS = {"number": PortInformation(float, description="the number to scale")}
    OUTPUT_PORTS = {"scaled": PortInformation(float, description="number * factor")}
    errors = frozenset({ErrorCode.INFEASIBLE})

    def update(self) -> Status:
        number = self.get_input("number")
        if number < 0:
            return self.fail(ErrorCode.INFEASIBLE, f"cannot scale {number} < 0")
        self._set_output("scaled", number * self.config.factor)
        return Status.SUCCESS


class Snoop(Skill):
    """Reads a key it never declared."""

    def update(self) -> Status:
        return Status.SUCCESS if self.get_input("secret") else Status.FAILURE


def put(key: str, value: object) -> None:
    Blackboard.set(Blackboard.absolute_name("/", key), value)


def get(key: str) -> object:
    return Blackboard.get(Blackboard.absolute_name("/", key))


def test_a_skill_reads_and_writes_its_declared_ports_with_its_config():
    put("number", 1.5)
    scale = Scale(config=Scale.Config(factor=3.0))
    scale.tick_once()
    assert scale.status == Status.SUCCESS
    assert get("scaled") == 4.5
    client = scale.blackboard_client
    assert client.read == {"/number"}
    assert client.write == {"/scaled", "/" + ERROR_KEY}


def test_remapping_moves_a_port_to_another_key_for_one_instance_only():
    put("number", 1.0)
    put("number_fused", 10.0)
    fused = Scale("Scale fused", remap={"number": "number_fused", "scaled": "scaled_fused"})
    plain = Scale()
    fused.tick_once()
    plain.tick_once()
    assert get("scaled_fused") == 20.0
    assert get("scaled") == 2.0
    assert fused.blackboard_key("number") == "/number_fused"


def test_a_remap_of_an_undeclared_port_is_refused_naming_the_ports():
    with pytest.raises(SkillContractError, match=r"undeclared port\(s\) \['numbr'\].*'number'"):
        Scale(remap={"numbr": "x"})


def test_undeclared_blackboard_access_is_refused():
    put("secret", True)
    with pytest.raises(KeyError, match="secret"):
        Snoop().tick_once()
    scale = Scale()
    with pytest.raises(KeyError, match="nonsense"):
        scale._set_output("nonsense", 1.0)
    with pytest.raises(AttributeError, match="does not have read/write access"):
        scale.blackboard_client.get("secret")


def test_a_value_of_the_wrong_type_is_refused_on_read_and_on_write():
    put("number", "1.0")
    with pytest.raises(TypeError, match="not of type"):
        Scale().tick_once()
    with pytest.raises(TypeError, match="not of type"):
        Scale()._set_output("scaled", "1.0")


def test_fail_writes_a_typed_report_to_the_shared_error_key():
    put("number", -1.0)
    scale = Scale("Scaler")
    scale.tick_once()
    assert scale.status == Status.FAILURE
    assert get(ERROR_KEY) == ErrorReport(ErrorCode.INFEASIBLE, "cannot scale -1.0 < 0", "Scaler")
    assert "INFEASIBLE" in scale.feedback_message


def test_failing_with_an_undeclared_error_code_is_a_contract_error():
    with pytest.raises(SkillContractError, match="undeclared error code GRASP_LOST"):
        Scale().fail(ErrorCode.GRASP_LOST, "no")


def test_a_wrong_config_type_is_refused():
    @dataclass(frozen=True)
    class Other:
        factor: float = 1.0

    with pytest.raises(SkillContractError, match="expected"):
        Scale(config=Other())


@pytest.mark.parametrize(
    ("body", "problem"),
    [
        ({"update": lambda self: Status.SUCCESS}, "needs a docstring"),
        ({"__doc__": "x.", "Config": type("Config", (), {}), "update": lambda self: Status.SUCCESS}, "frozen dataclass"),
        (
            {"__doc__": "x.", "INPUT_PORTS": {"a": PortInformation(int)}, "update": lambda self: Status.SUCCESS},
            "with a description",
        ),
        ({"__doc__": "x.", "errors": {ErrorCode.TIMEOUT}, "update": lambda self: Status.SUCCESS}, "frozenset of ErrorCode"),
    ],
)
def test_a_skill_class_that_breaks_the_contract_is_refused_when_defined(body, problem):
    with pytest.raises(SkillContractError, match=problem):
        type("Broken", (Skill,), body)


def test_describe_lists_config_defaults_ports_and_error_codes():
    description = Scale.describe()
    assert description.name == "Scale"
    assert description.doc == "Multiply a number by the configured factor."
    assert [(f.name, f.default) for f in description.config] == [("factor", "2.0")]
    assert [p.name for p in description.inputs] == ["number"]
    assert [p.name for p in description.outputs] == ["scaled", "error"]
    assert description.errors == (ErrorCode.INFEASIBLE,)
    lines = description.lines(remap={"number": "number_fused"})
    assert "in      number->number_fused: float -- the number to scale" in lines
    assert lines[-1] == "fails   INFEASIBLE"


def test_setup_takes_the_run_resources_and_require_names_what_is_missing():
    scale = Scale()
    scale.setup(resources=Resources(robot="the robot"))
    assert scale.resources.require("robot", scale.name) == "the robot"
    with pytest.raises(MissingResourceError, match=r"skill 'Scale' needs resources.recorder"):
        scale.resources.require("recorder", scale.name)
    with pytest.raises(SkillContractError, match="takes a Resources"):
        scale.setup(resources={"robot": 1})


def test_a_running_skill_preempted_by_a_higher_priority_branch_is_terminated_with_invalid():
    log: list = []
    guard = MOCK_SKILLS["CheckKeypointConfidence"]("Guard")
    motion = MOCK_SKILLS["Retreat"]("Motion")
    root = py_trees.composites.Selector("Root", memory=False, children=[guard, motion])
    put("keypoints", MOCK_SKILLS["CheckKeypointConfidence"].INPUT_PORTS["keypoints"].data_type())
    py_trees.trees.setup(root, resources=resources({"Guard": [ErrorCode.LOW_CONFIDENCE], "Motion": [Status.RUNNING] * 5}, log))
    root.tick_once()
    assert (guard.status, motion.status) == (Status.FAILURE, Status.RUNNING)
    root.tick_once()
    assert (guard.status, motion.status) == (Status.SUCCESS, Status.INVALID)
    assert ("Motion", "terminate INVALID") in log
    assert motion.timing.ticks == 1


def test_the_skill_tick_is_timed():
    put("number", 1.0)
    scale = Scale()
    scale.tick_once()
    scale.tick_once()
    assert scale.timing.ticks == 2
    assert scale.timing.total_s > 0.0
