"""The project's exceptions: one root, and user-facing errors that the CLI turns into exit code 2."""

from __future__ import annotations

from collections.abc import Iterable, Sequence


class KpamBtError(Exception):
    """Root of every error this package raises on purpose."""


class UserInputError(KpamBtError):
    """A user's mistake (a bad file, field, name or option): reported as one line per problem, exit 2.

    `problems` holds every problem found, each already phrased as
    ``<where>: <what is wrong> (<valid choices>)``, so a validator can report all of them at once.
    A problem is kept to one line: a character that would break it (a newline in a field name a
    user wrote, say) is written as its escape, ``\\n``.
    """

    def __init__(self, problems: str | Sequence[str]):
        given = (problems,) if isinstance(problems, str) else tuple(problems)
        self.problems: tuple[str, ...] = tuple(_one_line(problem) for problem in given)
        super().__init__("\n".join(self.problems))


class AssetError(UserInputError):
    """An object asset directory is unusable: missing file, unknown category, bad keypoints, unreadable mesh."""


class SpecError(UserInputError):
    """A task or kPAM spec file failed validation."""


class RegistryError(UserInputError):
    """An unknown or doubly registered skill, tree or category name."""


def choices(names: Iterable[str]) -> str:
    """The valid choices, as a user reads them in an error message: ``(a, b, c)``."""
    return "(" + ", ".join(sorted(names)) + ")"


def _one_line(problem: str) -> str:
    """`problem` with every unprintable character (newlines, line separators, controls) escaped."""
    if problem.isprintable():
        return problem
    return "".join(character if character.isprintable() else repr(character)[1:-1] for character in problem)
