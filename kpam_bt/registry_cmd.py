"""`kpam-bt trees`, `kpam-bt skills` and `kpam-bt show TREE`: what is installed, and a tree drawn offline.

Nothing here touches the simulator: listing loads the registered objects (skill classes, tree
builders), and `show` builds a tree (skills' ``__init__`` is cheap by contract) and draws it
with py_trees' unicode renderer, followed by the contract of every skill in it.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Iterator
from typing import Any

import py_trees
from py_trees.behaviour import Behaviour

from kpam_bt import registry
from kpam_bt.errors import RegistryError
from kpam_bt.executive import preorder
from kpam_bt.skills.base import Skill, first_line
from kpam_bt.trees.idioms import PLUMBING


def main_trees(args: argparse.Namespace) -> int:
    """List installed trees: name, distribution, one-line description."""
    _print_listing("tree", _tree_doc)
    return 0


def main_skills(args: argparse.Namespace) -> int:
    """List installed skills: name, distribution, one-line description, then their ports and error codes."""

    def describe(cls: Any) -> str:
        if not (isinstance(cls, type) and issubclass(cls, Skill)):
            raise TypeError(f"{cls!r} is not a kpam_bt Skill subclass")
        return "\n".join([cls.describe().doc, *(f"    {line}" for line in cls.describe().lines())])

    _print_listing("skill", describe)
    return 0


def main_show(args: argparse.Namespace) -> int:
    """Draw tree `args.tree` built for task `args.task` (default: the shipped task the tree is made for)."""
    builder = registry.load("tree", args.tree)
    task_name = args.task or getattr(builder, "default_task", args.tree)
    root = builder(_load_task(task_name))
    print(f"{args.tree} (for task {task_name}): {_tree_doc(builder)}")
    print()
    print(py_trees.display.unicode_tree(root), end="")
    print()
    print("Skills in this tree:")
    for line in skill_legend(root):
        print(f"  {line}")
    return 0


def skill_legend(root: Behaviour) -> Iterator[str]:
    """Each skill class used in `root` (the idioms' plumbing last): its contract, then its remapped instances."""
    instances: dict[type[Skill], list[Skill]] = {}
    for node in preorder(root):
        if isinstance(node, Skill):
            instances.setdefault(type(node), []).append(node)
    for cls, nodes in sorted(instances.items(), key=lambda item: issubclass(item[0], PLUMBING)):
        description = cls.describe()
        yield f"{description.name}: {description.doc}"
        yield from (f"    {line}" for line in description.lines())
        for node in nodes:
            moved = {port: key.lstrip("/") for port, key in node.remap.items() if key.lstrip("/") != port}
            if moved:
                yield f"    as '{node.name}': " + ", ".join(f"{port}->{key}" for port, key in moved.items())


def _load_task(name: str) -> Any:
    from kpam_bt.task import load_task

    return load_task(name)


def _print_listing(kind: str, describe: Callable[[Any], str]) -> None:
    """Print name, distribution and description of everything in a group; report every broken entry at once."""
    found = registry.registrations(kind)
    if not found:
        print(f"(no {kind}s installed)")
        return
    width = max(len(name) for name in found)
    source_width = max(len(found[name].distribution) for name in found)
    problems = []
    for name in sorted(found):
        registration = found[name]
        try:
            text = describe(registration.load())
        except RegistryError as error:
            problems.extend(error.problems)
            continue
        except TypeError as error:
            problems.append(f"{kind} '{name}' from {registration.distribution}: {error}")
            continue
        print(f"{name:<{width}}  {registration.distribution:<{source_width}}  {text}")
    if problems:
        raise RegistryError(problems)


def _tree_doc(builder: Any) -> str:
    return getattr(builder, "doc", None) or first_line(builder.__doc__)
