"""Reading the files a user writes, checking their values, and checking the paths a command will write.

Every reader of a user file goes through `read_yaml` or `read_json`, which read bytes and turn each
way a file can be unreadable into one `UserInputError` line naming the file, and the line where it
is known: a file that cannot be opened, bytes that are not UTF-8, a YAML or JSON syntax error, a key
given twice in one mapping (YAML and JSON parsers keep the last one without a word).

The value checks give a problem text, or None when the value is fine, so a loader can report every
field at once. A number is a YAML or JSON number: never a boolean (YAML reads ``yes`` as true), never
a numeric string, always finite and small enough to be a float. `shown` prints a value the way every
message quotes it: a short repr on one line, however large or deeply nested the value is.

`output_file_problem` and `output_dir_problem` check a path a command will write before the
command starts its work, so a bad ``--out`` or ``--rerun`` costs nothing and leaves nothing.
"""

from __future__ import annotations

import json
import math
import reprlib
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml

from kpam_bt.errors import UserInputError

# The size (largest extent, or keypoint spread) of any object a user can describe: a category
# object smaller than a centimetre or larger than a metre is a mistake, most often of units.
OBJECT_SIZE_RANGE_M = (0.01, 1.0)

_REPR = reprlib.Repr()
_REPR.maxstring = _REPR.maxother = _REPR.maxlong = 48
_REPR.maxlist = _REPR.maxtuple = _REPR.maxdict = 6
_REPR.maxlevel = 3


def shown(value: Any) -> str:
    """`value` as messages quote it: its repr, shortened, on one line."""
    return _REPR.repr(value)


def read_text(path: Path, error: Callable[[str], UserInputError] = UserInputError, name: str | None = None) -> str:
    """The UTF-8 text of `path` (a byte-order mark is dropped); `name` is how messages name the file."""
    name = name or str(path)
    try:
        data = path.read_bytes()
    except OSError as failure:
        raise error(f"{path}: cannot be read ({failure.strerror or failure})") from failure
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as failure:
        before = data[: failure.start]
        line, column = before.count(b"\n") + 1, failure.start - (before.rfind(b"\n") + 1) + 1
        raise error(
            f"{name}: not UTF-8 text (byte 0x{data[failure.start]:02x} at line {line}, column {column})"
        ) from failure


class _UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader, refusing a key given twice in one mapping (a merge ``<<`` may override)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
        seen: set = set()
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=True)
            try:
                duplicate = key in seen
            except TypeError:  # a list or mapping as a key
                raise yaml.constructor.ConstructorError(
                    None, None, f"a key must be a name, not {shown(key)}", key_node.start_mark
                ) from None
            if duplicate:
                raise yaml.constructor.ConstructorError(
                    None, None, f"the key {shown(key)} is given twice", key_node.start_mark
                )
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def read_yaml(path: Path, error: Callable[[str], UserInputError] = UserInputError, name: str | None = None) -> Any:
    """The YAML document in `path` (JSON is YAML); every way it can fail is one `error` line."""
    name = name or str(path)
    text = read_text(path, error, name)
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.MarkedYAMLError as failure:
        mark = failure.problem_mark or failure.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        what = " ".join(str(part) for part in (failure.context, failure.problem) if part)
        raise error(f"{name}: not valid YAML ({where}{_one_line(what)})") from failure
    except yaml.reader.ReaderError as failure:
        raise error(f"{name}: not valid YAML (character #x{failure.character:04x} at offset {failure.position} "
                    f"is not allowed in YAML)") from failure
    except (yaml.YAMLError, ValueError, OverflowError) as failure:  # e.g. an integer of 5000 digits
        raise error(f"{name}: not valid YAML ({_one_line(str(failure))})") from failure
    except RecursionError as failure:
        raise error(f"{name}: not valid YAML (nested too deeply)") from failure


def _unique_pairs(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    found: dict[str, Any] = {}
    for key, value in pairs:
        if key in found:
            raise _DuplicateKey(key)
        found[key] = value
    return found


class _DuplicateKey(Exception):
    pass


def read_json(path: Path, error: Callable[[str], UserInputError] = UserInputError, name: str | None = None) -> Any:
    """The JSON document in `path`; every way it can fail is one `error` line.

    ``NaN`` and ``Infinity`` parse (as Python's json does), so that the field checks name the field.
    """
    name = name or str(path)
    text = read_text(path, error, name)
    try:
        return json.loads(text, object_pairs_hook=_unique_pairs)
    except json.JSONDecodeError as failure:
        raise error(f"{name}: not valid JSON (line {failure.lineno}, column {failure.colno}: {failure.msg})") from failure
    except _DuplicateKey as failure:
        raise error(f"{name}: not valid JSON (the key {shown(failure.args[0])} is given twice)") from failure
    except (ValueError, OverflowError) as failure:  # e.g. an integer of 5000 digits
        raise error(f"{name}: not valid JSON ({_one_line(str(failure))})") from failure
    except RecursionError as failure:
        raise error(f"{name}: not valid JSON (nested too deeply)") from failure


def _one_line(text: str) -> str:
    return " ".join(text.split())


def number_problem(value: Any) -> str | None:
    """Why `value` is not a finite number a float can hold, or None."""
    if isinstance(value, bool):
        return f"{value!r} is a boolean, not a number"
    if isinstance(value, str):
        try:
            float(value)
        except ValueError:
            return f"{shown(value)} is a string, not a number"
        return (f"{shown(value)} is a string, not a number (quoted, or an exponent without a point or sign, "
                f"which YAML reads as text: write 1.0e-3 or 1.0e+3)")
    if not isinstance(value, int | float):
        return f"{shown(value)} is not a number"
    try:
        number = float(value)
    except OverflowError:
        return f"{shown(value)} is too large to be a number here"
    if not math.isfinite(number):
        return f"{shown(value)} is not a finite number"
    return None


def vector_problem(field: str, value: Any, length: int = 3) -> str | None:
    """Why `value` (the field `field`) is not a list of `length` finite numbers, as ``<field>: ...``, or None."""
    if not isinstance(value, list | tuple) or len(value) != length:
        return f"{field}: {shown(value)} is not a list of {length} numbers"
    for index, item in enumerate(value):
        problem = number_problem(item)
        if problem:
            return f"{field}[{index}]: {problem}"
    return None


def name_problem(value: Any) -> str | None:
    """Why `value` is not a name (a non-empty string), or None."""
    if not isinstance(value, str) or not value.strip():
        return f"{shown(value)} is not a name"
    return None


MAX_SEED = 2**32 - 1  # numpy's legacy generators and torch take seeds below 2^32


def seed_problem(seed: int, flag: str = "--seed") -> str | None:
    """Why `seed` is not a usable seed (an integer from 0 to MAX_SEED), or None."""
    if not 0 <= seed <= MAX_SEED:
        return f"{flag}: {shown(seed)} is not a seed (an integer from 0 to {MAX_SEED})"
    return None


def _nearest_existing(path: Path) -> Path:
    for candidate in (path, *path.parents):
        if candidate.exists():
            return candidate
    return Path(".")


def _can_create_in(folder: Path) -> bool:
    """Whether a file can be created in `folder`: tried with an unnamed temporary file, which leaves nothing."""
    try:
        with tempfile.TemporaryFile(dir=folder):
            return True
    except OSError:
        return False


def _creatable(path: Path, flag: str) -> str | None:
    ancestor = _nearest_existing(path.parent.absolute())
    if not ancestor.is_dir():
        return f"{flag}: {path}: cannot be created, {ancestor} is a file, not a folder"
    if not _can_create_in(ancestor):
        return f"{flag}: {path}: cannot be created, the folder {ancestor} is not writable"
    return None


def output_file_problem(path: str | Path, flag: str) -> str | None:
    """Why a command could not write the file `path` (given as `flag`), or None; checked before any work.

    A file is written beside its target and renamed over it, so what counts is its folder.
    """
    path = Path(path)
    if path.is_dir():
        return f"{flag}: {path} is a folder (name a file to write)"
    if path.exists() and not path.is_file():
        return f"{flag}: {path} exists and is not a regular file"
    return _creatable(path, flag)


def output_dir_problem(path: str | Path, flag: str) -> str | None:
    """Why a command could not write into the folder `path` (given as `flag`), or None; checked before any work."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        return f"{flag}: {path} exists and is not a folder"
    if path.is_dir():
        return None if _can_create_in(path) else f"{flag}: {path} is not writable"
    return _creatable(path, flag)
