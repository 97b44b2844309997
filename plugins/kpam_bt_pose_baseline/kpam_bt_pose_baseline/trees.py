"""The pose-baseline trees: each task's tree without re-perception, with the pose baseline where SolveKpam was.

They compare with the kPAM trees' ``<task>_no_reperceive`` variants: RePerceive re-solves kPAM
for the keypoints seen in the hand, which would replace the baseline's action with kPAM's, so
the pose trees carry the action out as the baseline made it before the grasp.

No tree structure is copied: a `SkillSwapTree` is the task's registered `TreeBuilder` (same
options, same recoveries) under a new name, building with some of the tree's skills replaced by
other registered skills, looked up by registry name when the tree is built. A caller's
``skills=`` mapping still overrides any name, the replacements' included (tests inject mocks).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

from py_trees.behaviour import Behaviour

from kpam_bt import registry
from kpam_bt.skills.base import Skill
from kpam_bt.trees import mug_on_rack, mug_on_shelf, shoe_on_rack
from kpam_bt.trees.compose import TaskLike, TreeBuilder


@dataclass(frozen=True)
class SkillSwapTree(TreeBuilder):
    """A `TreeBuilder` whose tree uses registered skill `to` wherever the base tree uses skill `role`.

    `swaps` holds the (role, to) pairs, both registry names (``("SolveKpam", "PoseBaselineAction")``).
    """

    swaps: tuple[tuple[str, str], ...] = ()

    def __call__(self, task: TaskLike, *, skills: Mapping[str, type[Skill]] | None = None, **options: Any) -> Behaviour:
        given = dict(skills or {})
        swapped = {role: given[to] if to in given else registry.load("skill", to) for role, to in self.swaps}
        return super().__call__(task, skills={**given, **swapped}, **options)


def swap_skills(base: TreeBuilder, name: str, doc: str, swaps: Mapping[str, str]) -> SkillSwapTree:
    """`base`'s tree, named `name` and described by `doc`, with the skills in `swaps` (role -> replacement) replaced."""
    fields = {field: getattr(base, field) for field in ("default_task", "category", "options")}
    return SkillSwapTree(name=name, doc=doc, swaps=tuple(swaps.items()), **fields)


def _pose_tree(base: TreeBuilder, scaled: bool) -> SkillSwapTree:
    skill = "PoseBaselineActionScaled" if scaled else "PoseBaselineAction"
    fit = "a rigid-plus-scale (Umeyama) fit" if scaled else "a rigid (Kabsch) fit"
    return swap_skills(
        replace(base, options=replace(base.options, reperceive=False)),
        f"{base.name}_pose{'_scaled' if scaled else ''}",
        f"{base.doc}, by the pose baseline (kPAM paper, Sec. 5): {fit} of the reference instance, its target "
        "pose, no re-perception",
        {"SolveKpam": skill},
    )


mug_on_rack_pose = _pose_tree(mug_on_rack.build, scaled=False)
mug_on_rack_pose_scaled = _pose_tree(mug_on_rack.build, scaled=True)
mug_on_shelf_pose = _pose_tree(mug_on_shelf.build, scaled=False)
mug_on_shelf_pose_scaled = _pose_tree(mug_on_shelf.build, scaled=True)
shoe_on_rack_pose = _pose_tree(shoe_on_rack.build, scaled=False)
shoe_on_rack_pose_scaled = _pose_tree(shoe_on_rack.build, scaled=True)
