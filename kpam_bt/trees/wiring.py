"""Check a tree's data flow before it runs (as MoveIt Task Constructor validates its pipeline).

Every required input without a default, of every skill, must be written by some skill of the
tree, and what a writer writes must be of a type the reader accepts. All problems are reported
at once.
"""

from __future__ import annotations

from collections import defaultdict
from types import UnionType
from typing import Any, Union, get_args, get_origin

from py_trees.behaviour import Behaviour
from py_trees.ports import PortInformation

from kpam_bt.skills.base import Skill, SkillContractError


class TreeWiringError(SkillContractError):
    """A tree's skills do not fit together: an input nobody writes, or a type that does not match."""

    def __init__(self, tree: str, problems: list[str]):
        self.problems = tuple(problems)
        super().__init__(f"tree '{tree}' is miswired: " + "; ".join(problems))


def check_wiring(root: Behaviour) -> None:
    """Raise `TreeWiringError` listing every unwritten required input and every type mismatch."""
    skills = [node for node in root.iterate() if isinstance(node, Skill)]
    writers: dict[str, list[tuple[Skill, PortInformation]]] = defaultdict(list)
    for skill in skills:
        for port, info in skill.output_ports().items():
            writers[skill.blackboard_key(port)].append((skill, info))
    problems = []
    for skill in skills:
        for port, info in skill.input_ports().items():
            key = skill.blackboard_key(port)
            if not writers[key] and info.required and not info.has_default:
                problems.append(f"{skill.name} reads '{key}' (port '{port}'), which no skill of the tree writes")
            for writer, written in writers[key]:
                if not _accepts(info.data_type, written.data_type):
                    problems.append(
                        f"{writer.name} writes '{key}' as {written.data_type}, {skill.name} reads it as {info.data_type}"
                    )
    if problems:
        raise TreeWiringError(root.name, problems)


def _accepts(reader: Any, writer: Any) -> bool:
    """Whether every value of type `writer` is a `reader` (plain classes, unions, equal generics)."""
    if reader is object or reader is Any or reader == writer:
        return True
    if get_origin(writer) in (Union, UnionType):
        return all(_accepts(reader, member) for member in get_args(writer))
    if get_origin(reader) in (Union, UnionType):
        return any(_accepts(member, writer) for member in get_args(reader))
    return isinstance(reader, type) and isinstance(writer, type) and issubclass(writer, reader)
