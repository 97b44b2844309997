"""The pick-and-place tree every task shares, its ablation variants, and the registered builder objects.

Data flow (docs/architecture.md, One trial; keys in `kpam_bt.skills.dataflow`), recoveries from the inside out::

    mug_on_rack {-}
        Pick and place (recoveries <= R)      regrasp on GRASP_FAILED | GRASP_LOST | UNREACHABLE:
            Pick and place attempt {-}          set down what the hand still holds where it was
                                                picked (SetDown), open, back off,
                                                next grasp candidate, then all again;
                                              look again on COLLISION | NO_GRASP (the object is not
                                                where, or not how, it was seen: touched before it was
                                                reached, no grasp leads to a place): set down, open,
                                                back off, then all again
                Forget earlier views and clouds,
                Start from the best kPAM solution
                Perception (recoveries <= V)  next viewpoint on LOW_CONFIDENCE | NO_OBJECT;
                    Perceive, FuseKeypoints,    none left (EXHAUSTED): the LOW_CONFIDENCE stands
                    CheckKeypointConfidence
                SolveKpam                     INFEASIBLE escalates with the solver's reason
                Pick (recoveries <= G)        next grasp candidate on UNREACHABLE
                    PlanGrasp, Grasp
                Carry (recoveries <= K)       next kPAM solution (free DoF), solved again, on UNREACHABLE;
                    RePerceive, Approach, Place   none left (EXHAUSTED): the UNREACHABLE stands
        Release                               COLLISION when the fingers do not let go
        Retreat

SolveKpam does not know the arm: it fails INFEASIBLE (the spec), LOW_CONFIDENCE or EXHAUSTED (no
such alternative), never UNREACHABLE, so no recovery guards it; whether an action is reachable
shows in the carry, where the next solution along the free degree of freedom is tried, and when
the spec has none (or all fail) the regrasp tries the next grasp candidate.

Skills are looked up by registry name (``kpam_bt.skills``), so a plugin can add or replace
one; a builder's ``skills=`` mapping overrides the registry per name (tests inject mocks).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple, Protocol

import py_trees
from py_trees.behaviour import Behaviour

from kpam_bt import registry
from kpam_bt.errors import RegistryError
from kpam_bt.skills.base import Skill
from kpam_bt.skills.codes import ErrorCode
from kpam_bt.skills import dataflow as keys
from kpam_bt.trees.idioms import forget, next_alternative, recovery, with_recoveries
from kpam_bt.trees.wiring import check_wiring


class TaskLike(Protocol):
    """What a tree builder reads from a task: its name and its object category."""

    name: str
    category: str


@dataclass(frozen=True)
class TreeOptions:
    """The shape of the pick-and-place tree. A ``max_*`` of 0 removes that recovery branch."""

    max_new_views: int = 3  # viewpoint recoveries per perception round
    max_kpam_solutions: int = 2  # other kPAM solutions tried when the carry is unreachable
    max_next_grasps: int = 2  # next grasp candidates tried when a grasp is unreachable
    max_regrasps: int = 2  # re-perceive-and-regrasp rounds after GRASP_FAILED / GRASP_LOST / UNREACHABLE
    reperceive: bool = True  # correct the action for how the object sits in the hand (fixed camera)
    single_view: bool = False  # one view: no fusion, no confidence check, no viewpoint recovery

    def __post_init__(self) -> None:
        negative = [name for name, value in vars(self).items() if isinstance(value, int) and value < 0]
        if negative:
            raise ValueError(f"TreeOptions: {negative} must not be negative")


@dataclass(frozen=True)
class SkillSource:
    """Skill classes by registry name, with per-name overrides (a mapping name -> Skill subclass)."""

    overrides: Mapping[str, type[Skill]] = field(default_factory=dict)

    def make(self, skill: str, name: str | None = None, remap: Mapping[str, str] | None = None) -> Skill:
        """An instance of the skill registered as `skill`, named `name` (default: the registry name)."""
        cls = self.overrides[skill] if skill in self.overrides else registry.load("skill", skill)
        if not (isinstance(cls, type) and issubclass(cls, Skill)):
            raise RegistryError(f"skill '{skill}' is registered as {cls!r}, which is not a kpam_bt Skill subclass")
        return cls(name or skill, remap=remap)


def pick_and_place(name: str, options: TreeOptions, skills: SkillSource) -> Behaviour:
    """The whole tree (see the module docstring) for `options`, named `name`."""
    attempt = py_trees.composites.Sequence(
        "Pick and place attempt",
        memory=True,
        children=[
            *([] if options.single_view else [forget("Forget earlier views", keys.KEYPOINT_VIEWS)]),
            forget("Forget earlier clouds", keys.OBJECT_POINTS),
            forget("Start from the best kPAM solution", keys.KPAM_SOLUTION_INDEX),
            _perceive(options, skills),
            skills.make("SolveKpam"),
            _grasp(options, skills),
            _carry(options, skills),
        ],
    )
    regrasp = recovery(
        "regrasp",
        {ErrorCode.GRASP_FAILED, ErrorCode.GRASP_LOST, ErrorCode.UNREACHABLE},
        [
            skills.make("SetDown", "Set down what the hand holds"),
            skills.make("Release", "Open gripper"),
            skills.make("Retreat", "Back off"),
            next_alternative("Next grasp candidate", keys.GRASP_INDEX),
        ],
    )
    look_again = recovery(
        "look again",
        {ErrorCode.COLLISION, ErrorCode.NO_GRASP},
        [
            skills.make("SetDown", "Set down what the hand holds (look again)"),
            skills.make("Release", "Open gripper (look again)"),
            skills.make("Retreat", "Back off (look again)"),
        ],
    )
    return py_trees.composites.Sequence(
        name,
        memory=True,
        children=[
            with_recoveries("Pick and place", attempt, [regrasp, look_again], options.max_regrasps),
            skills.make("Release"),
            skills.make("Retreat"),
        ],
    )


def _perceive(options: TreeOptions, skills: SkillSource) -> Behaviour:
    if options.single_view:
        return skills.make("Perceive", remap={"keypoints_view": keys.KEYPOINTS})
    look = py_trees.composites.Sequence(
        "Perceive and check",
        memory=True,
        children=[skills.make("Perceive"), skills.make("FuseKeypoints"), skills.make("CheckKeypointConfidence")],
    )
    new_view = recovery(
        "next viewpoint", {ErrorCode.LOW_CONFIDENCE, ErrorCode.NO_OBJECT}, [skills.make("MoveToViewpoint")]
    )
    return with_recoveries("Perception", look, [new_view], options.max_new_views)


def _grasp(options: TreeOptions, skills: SkillSource) -> Behaviour:
    plan_and_grasp = py_trees.composites.Sequence(
        "Plan and grasp", memory=True, children=[skills.make("PlanGrasp"), skills.make("Grasp")]
    )
    next_grasp = recovery(
        "next grasp", {ErrorCode.UNREACHABLE}, [next_alternative("Next grasp candidate to reach", keys.GRASP_INDEX)]
    )
    return with_recoveries("Pick", plan_and_grasp, [next_grasp], options.max_next_grasps)


def _carry(options: TreeOptions, skills: SkillSource) -> Behaviour:
    if options.reperceive:
        moves = [skills.make("RePerceive"), skills.make("Approach")]
    else:
        moves = [skills.make("Approach", remap={"action": keys.KPAM_SOLUTION})]
    carry = py_trees.composites.Sequence("Carry to place", memory=True, children=[*moves, skills.make("Place")])
    other_solution = recovery(
        "other kPAM solution",
        {ErrorCode.UNREACHABLE},
        [
            next_alternative("Next kPAM solution for the carry", keys.KPAM_SOLUTION_INDEX),
            skills.make("SolveKpam", "SolveKpam (next solution)"),
        ],
    )
    return with_recoveries("Carry", carry, [other_solution], options.max_kpam_solutions)


@dataclass(frozen=True)
class TreeBuilder:
    """A registered tree: ``builder(task, skills=None, **options) -> py_trees root``.

    `default_task` is the shipped task it is made for (what ``kpam-bt show`` builds it for);
    `category` the object category it handles; keyword options override `options` fields.
    """

    name: str
    default_task: str
    category: str
    doc: str
    options: TreeOptions

    def __call__(self, task: TaskLike, *, skills: Mapping[str, type[Skill]] | None = None, **options: Any) -> Behaviour:
        if task.category != self.category:
            raise RegistryError(
                f"tree '{self.name}' handles {self.category} tasks; task '{task.name}' is a {task.category} task"
            )
        root = pick_and_place(self.name, replace(self.options, **options), SkillSource(dict(skills or {})))
        check_wiring(root)
        return root


class TreeVariants(NamedTuple):
    """One task's builders: the full tree and its ablations (registered as ``<task>`` and ``<task>_<variant>``)."""

    build: TreeBuilder
    build_no_reperceive: TreeBuilder
    build_single_view: TreeBuilder
    build_no_recovery: TreeBuilder


_VARIANTS: dict[str, tuple[str, Callable[[TreeOptions], TreeOptions]]] = {
    "build": ("", lambda o: o),
    "build_no_reperceive": (
        "without re-perceiving the object in the hand (the action is applied as solved before the grasp)",
        lambda o: replace(o, reperceive=False),
    ),
    "build_single_view": (
        "from a single view (no fusion, no confidence check, no viewpoint recovery)",
        lambda o: replace(o, single_view=True),
    ),
    "build_no_recovery": (
        "without any recovery branch (the first failure ends the trial)",
        lambda o: replace(o, max_new_views=0, max_kpam_solutions=0, max_next_grasps=0, max_regrasps=0),
    ),
}


def tree_variants(task: str, category: str, doc: str, options: TreeOptions) -> TreeVariants:
    """The builders of one task's tree and its ablation variants."""
    builders = {}
    for attribute, (variant_doc, change) in _VARIANTS.items():
        suffix = attribute.removeprefix("build")
        builders[attribute] = TreeBuilder(
            name=task + suffix,
            default_task=task,
            category=category,
            doc=f"{doc}, {variant_doc}" if variant_doc else doc,
            options=change(options),
        )
    return TreeVariants(**builders)
