"""The skill contract: a py_trees behaviour with a frozen config, typed ports and declared error codes.

Lifecycle (py_trees', followed by every skill):

- ``__init__`` only stores the config and wires the ports: no simulator, no models, so a tree
  can be built and drawn offline (``kpam-bt show``).
- ``setup(resources=Resources(...))`` receives what the run needs (the robot interface, models, the
  recorder, the task); the executive calls it once on every node before the first tick.
- ``initialise()`` runs whenever the skill is ticked while not RUNNING (a new attempt).
- ``update()`` never blocks: a motion advances the robot a bounded number of control steps per tick and
  returns RUNNING.
- ``terminate(new_status)`` cleans up; ``new_status`` is INVALID when the skill was pre-empted.

Ports are py_trees' own (`py_trees.ports.PortsMixin`, BehaviorTree.CPP style): a skill class
declares ``INPUT_PORTS`` and ``OUTPUT_PORTS`` as ``{port name: PortInformation(type,
required=..., description=..., default_value=...)}``; every port needs a description. An
instance's blackboard client has exactly those keys (READ for inputs, WRITE for outputs) and a
skill reads with ``self.get_input(port)`` and writes with ``self._set_output(port, value)``,
both type-checked; an undeclared port is a KeyError. A port's blackboard key is its name (the
data-flow keys are in `kpam_bt.skills.dataflow`) unless the tree remaps it for that instance
(``remap={"keypoints": "keypoints_fused"}``). A skill that updates a value declares it as an
output only and reads the current value with ``self.get_last_output(port)``.

Failure is typed: a class lists the ``errors`` (`ErrorCode`) it can fail with, gets the
implicit output ``error`` (`ERROR_PORT`), and fails with ``return self.fail(code, message)``.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

import py_trees
from py_trees.blackboard import Blackboard
from py_trees.common import Status
from py_trees.ports import PortInformation, PortsMixin

from kpam_bt.errors import KpamBtError
from kpam_bt.skills.codes import ErrorCode, ErrorReport


class SkillContractError(KpamBtError):
    """A skill class, a skill instance or a tree broke the skill contract: a bug in that code (exit 1)."""


class MissingResourceError(SkillContractError):
    """A skill needs a resource (e.g. the robot) that the executive was not given."""


ERROR_KEY = "error"
"""The shared blackboard key holding the last `ErrorReport`; recovery branches gate on it."""

ERROR_PORT = PortInformation(ErrorReport, description="the last failure: its code, message and the skill that failed")
"""The implicit output of every skill that declares error codes, written by `Skill.fail`."""


@dataclass(frozen=True)
class Resources:
    """What a run hands to every skill's ``setup(resources=...)``; a field is None when the run has none.

    `robot` is the robot interface (kpam_bt/robot_interface.py), the skills' only way to the world;
    no field holds the simulator. `extras` carries anything else a plugin skill needs, by name.
    """

    task: Any = None
    robot: Any = None
    models: Any = None
    recorder: Any = None
    extras: Mapping[str, Any] = field(default_factory=dict)

    def require(self, name: str, skill: str) -> Any:
        """The resource `name` (a field or an extra); missing -> `MissingResourceError` naming the skill."""
        value = getattr(self, name) if name in _RESOURCE_FIELDS else self.extras.get(name)
        if value is None:
            raise MissingResourceError(f"skill '{skill}' needs resources.{name}, but the executive was given none")
        return value


_RESOURCE_FIELDS = frozenset(f.name for f in dataclasses.fields(Resources)) - {"extras"}


@dataclass(frozen=True)
class PortDescription:
    """One port as `kpam-bt skills` / `show` print it."""

    name: str
    type: str
    doc: str
    required: bool
    default: str | None

    def line(self, blackboard_key: str | None = None) -> str:
        """``name: Type -- meaning``, ``name->key`` when remapped, with optional / default marks."""
        where = self.name if blackboard_key in (None, self.name) else f"{self.name}->{blackboard_key}"
        extra = f" = {self.default}" if self.default is not None else ("" if self.required else " (optional)")
        return f"{where}: {self.type}{extra} -- {self.doc}"


@dataclass(frozen=True)
class ConfigField:
    name: str
    type: str
    default: str


@dataclass(frozen=True)
class SkillDescription:
    """A skill class's whole contract: name, one-line doc, config fields with defaults, ports, error codes."""

    name: str
    doc: str
    config: tuple[ConfigField, ...]
    inputs: tuple[PortDescription, ...]
    outputs: tuple[PortDescription, ...]
    errors: tuple[ErrorCode, ...]

    def lines(self, remap: Mapping[str, str] | None = None) -> list[str]:
        """One line per config field, port (with an instance's remaps, port -> key) and the error codes.

        The implicit ``error`` output is left out when the error codes are listed.
        """
        remap = remap or {}
        lines = [f"config  {f.name}: {f.type} = {f.default}" for f in self.config]
        lines += [f"in      {p.line(remap.get(p.name))}" for p in self.inputs]
        outputs = [p for p in self.outputs if not (p.name == ERROR_KEY and self.errors)]  # implied by "fails"
        lines += [f"out     {p.line(remap.get(p.name))}" for p in outputs]
        if self.errors:
            lines.append("fails   " + ", ".join(code.name for code in self.errors))
        return lines


@dataclass(frozen=True)
class SkillTiming:
    """Time spent in one skill instance's ticks (initialise + update + terminate), summed since setup."""

    ticks: int = 0
    total_s: float = 0.0


class Skill(PortsMixin, py_trees.behaviour.Behaviour):
    """Base of every skill; a subclass's docstring's first line is its one-line description.

    A subclass sets ``Config`` (a frozen dataclass whose fields all have defaults),
    ``INPUT_PORTS``, ``OUTPUT_PORTS`` and ``errors``, implements ``update()``, and overrides
    ``setup``/``initialise``/``terminate`` as it needs (calling ``super().setup(**kwargs)``).
    """

    @dataclass(frozen=True)
    class Config:
        """No configuration."""

    INPUT_PORTS: ClassVar[dict[str, PortInformation]] = {}
    OUTPUT_PORTS: ClassVar[dict[str, PortInformation]] = {}
    errors: ClassVar[frozenset[ErrorCode]] = frozenset()

    def __init_subclass__(cls, **kwargs: Any) -> None:
        if cls.errors and ERROR_KEY not in cls.OUTPUT_PORTS:
            cls.OUTPUT_PORTS = {**cls.OUTPUT_PORTS, ERROR_KEY: ERROR_PORT}
        # Skills are found through the kpam_bt.skills entry points, not py_trees' tag registry.
        super().__init_subclass__(register=False, **kwargs)
        problems = _class_problems(cls)
        if problems:
            raise SkillContractError(f"skill class {cls.__qualname__}: " + "; ".join(problems))

    def __init__(self, name: str | None = None, *, config: Any = None, remap: Mapping[str, str] | None = None):
        super().__init__(name=name or type(self).__name__)
        config = type(self).Config() if config is None else config
        if type(config) is not type(self).Config:
            raise SkillContractError(
                f"{self.name}: config is a {type(config).__qualname__}, expected {type(self).Config.__qualname__}"
            )
        self.config = config
        ports = [*self.input_ports(), *self.output_ports()]
        remap = dict(remap or {})
        unknown = sorted(set(remap) - set(ports))
        if unknown:
            raise SkillContractError(f"{self.name}: remap names undeclared port(s) {unknown}; ports are {sorted(ports)}")
        self.remap: Mapping[str, str] = {
            port: Blackboard.absolute_name("/", remap.get(port, port)) for port in ports
        }
        self.setup_ports(port_remappings=dict(self.remap))
        self.resources = Resources()
        self.timing = SkillTiming()

    @classmethod
    def describe(cls) -> SkillDescription:
        """This class's contract: name, one-line doc, config fields with defaults, ports, error codes."""
        config = tuple(ConfigField(f.name, _type_name(f.type), _default_repr(f)) for f in dataclasses.fields(cls.Config))
        return SkillDescription(
            cls.__name__,
            first_line(cls.__doc__),
            config,
            tuple(_port_description(name, info) for name, info in cls.input_ports().items()),
            tuple(_port_description(name, info) for name, info in cls.output_ports().items()),
            tuple(sorted(cls.errors, key=lambda code: code.name)),
        )

    def blackboard_key(self, port: str) -> str:
        """The absolute blackboard key behind a port of this instance (after remapping), e.g. ``/keypoints``."""
        return self.remap[port]

    def setup(self, **kwargs: Any) -> None:
        """Keep the run's `Resources` (``resources=``); a subclass acquires what it needs from them."""
        resources = kwargs.get("resources", Resources())
        if not isinstance(resources, Resources):
            raise SkillContractError(f"{self.name}: setup(resources=...) takes a Resources, not {type(resources).__name__}")
        self.resources = resources
        self.timing = SkillTiming()

    def fail(self, code: ErrorCode, message: str) -> Status:
        """Report a typed failure: write ``ErrorReport(code, message, self.name)`` to ``error``; return FAILURE."""
        if code not in type(self).errors:
            declared = sorted(c.name for c in type(self).errors)
            raise SkillContractError(f"{self.name} fails with undeclared error code {code.name}; declared: {declared}")
        self._set_output(ERROR_KEY, ErrorReport(code, message, self.name))
        self.feedback_message = f"{code.name}: {message}"
        return Status.FAILURE

    def tick(self) -> Iterator[py_trees.behaviour.Behaviour]:
        """py_trees' tick, timed: the time to initialise, update and (on a terminal status) terminate."""
        start = time.perf_counter()
        for node in super().tick():
            self.timing = SkillTiming(self.timing.ticks + 1, self.timing.total_s + time.perf_counter() - start)
            yield node


def _class_problems(cls: type[Skill]) -> list[str]:
    problems = []
    if not first_line(cls.__doc__):
        problems.append("needs a docstring (its first line is the skill's one-line description)")
    if not (dataclasses.is_dataclass(cls.Config) and cls.Config.__dataclass_params__.frozen):  # type: ignore[attr-defined]
        problems.append("Config must be a frozen dataclass")
    for kind in ("INPUT_PORTS", "OUTPUT_PORTS"):
        ports = getattr(cls, kind)
        if not all(isinstance(info, PortInformation) and info.description for info in ports.values()):
            problems.append(f"{kind} must map names to PortInformation with a description")
        if not all(isinstance(name, str) and name.isidentifier() for name in ports):
            problems.append(f"{kind} names must be identifiers")
    if not isinstance(cls.errors, frozenset) or not all(isinstance(c, ErrorCode) for c in cls.errors):
        problems.append("errors must be a frozenset of ErrorCode")
    return problems


def _port_description(name: str, info: PortInformation) -> PortDescription:
    default = repr(info.default_value) if info.has_default else None
    return PortDescription(name, _type_name(info.data_type), info.description, info.required, default)


def first_line(doc: str | None) -> str:
    """The first line of a docstring (a one-line description), or '' when there is none."""
    return (doc or "").strip().split("\n", 1)[0].strip()


def _type_name(annotation: Any) -> str:
    if isinstance(annotation, str):
        return annotation
    if annotation is object or annotation is Any:
        return "any"
    return annotation.__name__ if isinstance(annotation, type) else str(annotation).replace("typing.", "")


def _default_repr(config_field: dataclasses.Field) -> str:
    if config_field.default is not dataclasses.MISSING:
        return repr(config_field.default)
    if config_field.default_factory is not dataclasses.MISSING:
        return repr(config_field.default_factory())
    return "(required)"
