"""Names to plugins: the entry-point groups that built-ins and plugin distributions register in.

Three groups (docs/architecture.md, Extension points): ``kpam_bt.skills`` (name -> Skill subclass), ``kpam_bt.trees``
(name -> builder(task, **kwargs) -> py_trees root) and ``kpam_bt.categories`` (name -> Category).
A name registered twice is an error naming both distributions; an unknown name is an error
listing the installed ones.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from importlib.metadata import EntryPoint, entry_points
from typing import Any

from kpam_bt.errors import RegistryError, choices

GROUPS = {"skill": "kpam_bt.skills", "tree": "kpam_bt.trees", "category": "kpam_bt.categories"}


@dataclass(frozen=True)
class Registration:
    name: str
    distribution: str
    entry_point: EntryPoint

    def load(self) -> Any:
        try:
            return self.entry_point.load()
        except (ImportError, AttributeError) as error:
            raise RegistryError(
                f"{self.name} from {self.distribution}: entry point '{self.entry_point.value}' cannot be loaded ({error})"
            ) from error


def registrations_from(kind: str, points: list[EntryPoint]) -> dict[str, Registration]:
    """Index entry points by name; a name claimed twice is an error that names both distributions."""
    found: dict[str, Registration] = {}
    for point in points:
        distribution = point.dist.name if point.dist is not None else "<unknown distribution>"
        if point.name in found:
            raise RegistryError(
                f"{kind} '{point.name}' is registered twice: by {found[point.name].distribution} "
                f"({found[point.name].entry_point.value}) and by {distribution} ({point.value})"
            )
        found[point.name] = Registration(point.name, distribution, point)
    return found


@cache
def registrations(kind: str) -> dict[str, Registration]:
    """Everything installed in one group (`kind` is 'skill', 'tree' or 'category')."""
    return registrations_from(kind, sorted(entry_points(group=GROUPS[kind]), key=lambda p: p.value))


def load(kind: str, name: str) -> Any:
    """The object registered under `name`; an unknown name lists the installed ones."""
    found = registrations(kind)
    if name not in found:
        raise RegistryError(f"unknown {kind} '{name}' {choices(found) if found else '(none installed)'}")
    return found[name].load()


def category_keypoints() -> dict[str, tuple[str, ...]]:
    """Every installed category's keypoint names (e.g. for a recording's AnnotationContext)."""
    return {name: tuple(registration.load().keypoint_names) for name, registration in registrations("category").items()}
