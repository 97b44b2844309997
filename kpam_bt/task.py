"""Task files: the task's name, object category, default tree, scene, and kPAM spec (YAML).

```yaml
name: mug_on_rack
category: mug              # a name in the kpam_bt.categories entry-point group
tree: mug_on_rack          # the default tree (a name in kpam_bt.trees)
scene:
  fixtures: [rack]         # fixtures the cell builds (kpam_bt.world.layout.FIXTURE_NAMES)
  object_pose: upright     # how the object starts on the table: upright | lying | any
kpam: {keypoints: [...], costs: [...], constraints: [...], approach: {...}}
```
A bare kPAM spec file (``category`` plus the kpam mapping's fields at the top level) is also
accepted by `load_kpam_spec`, for `kpam-bt solve`. Every problem in a file is reported at once,
including the names checked against what is installed (``category``, ``tree``) and a fixture
listed twice. How terms name their frames is in `kpam_bt.kpam.spec`.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from kpam_bt import registry
from kpam_bt.errors import RegistryError, SpecError, choices
from kpam_bt.inputs import read_yaml, shown
from kpam_bt.kpam.spec import KpamSpec, parse_spec
from kpam_bt.world.layout import FIXTURE_NAMES, fixture_frames

TASKS_DIR = Path(__file__).parent / "tasks"
OBJECT_POSES = ("upright", "lying", "any")
_TASK_FIELDS = ("name", "category", "tree", "scene", "kpam")
_SCENE_FIELDS = ("fixtures", "object_pose")


@dataclass(frozen=True)
class SceneSpec:
    fixtures: tuple[str, ...]
    object_pose: str  # one of OBJECT_POSES


@dataclass(frozen=True)
class Task:
    name: str
    category: str
    tree: str
    scene: SceneSpec
    kpam: KpamSpec
    source: Path


def shipped_tasks() -> tuple[str, ...]:
    """The names of the task files that ship with the package."""
    return tuple(sorted(path.stem for path in TASKS_DIR.glob("*.yaml")))


def task_path(name_or_path: str | Path) -> Path:
    """A shipped task's file for a bare name, else the given path; an unknown one lists the shipped tasks."""
    if isinstance(name_or_path, str) and name_or_path in shipped_tasks():
        return TASKS_DIR / f"{name_or_path}.yaml"
    path = Path(name_or_path)
    if not path.is_file():
        raise SpecError(f"task '{name_or_path}' is neither a shipped task {choices(shipped_tasks())} nor a file")
    return path


def _read_yaml(path: Path) -> Mapping[str, Any]:
    data = read_yaml(path, SpecError, path.name)
    if not isinstance(data, Mapping):
        raise SpecError(f"{path.name}: the file must hold a mapping, not {type(data).__name__} (fields "
                        f"{', '.join(_TASK_FIELDS)})")
    return data


def _check_tree(name: Any, source: str, problems: list[str]) -> None:
    """Record a problem unless `name` is an installed tree (its module is not imported)."""
    if not isinstance(name, str):
        problems.append(f"{source}: tree: missing or not a name")
        return
    try:
        installed = registry.registrations("tree")
    except RegistryError as error:
        problems.append(f"{source}: tree: {error}")
        return
    if name not in installed:
        problems.append(f"{source}: tree: unknown tree {shown(name)} {choices(installed) if installed else '(none installed)'}")


def _category_keypoints(category: Any, source: str, problems: list[str]) -> tuple[str, ...] | None:
    if not isinstance(category, str):
        problems.append(f"{source}: category: missing or not a name {choices(registry.registrations('category'))}")
        return None
    try:
        return tuple(registry.load("category", category).keypoint_names)
    except RegistryError as error:
        problems.append(f"{source}: category: {error}")
        return None


def _spec(data: Mapping[str, Any], category: Any, source: str, prefix: str,
          frame_names: Collection[str] | None, problems: list[str]) -> KpamSpec | None:
    keypoint_names = _category_keypoints(category, source, problems)
    if keypoint_names is None:
        return None
    spec, spec_problems = parse_spec(
        data,
        category=category,
        category_keypoints=keypoint_names,
        frame_names=fixture_frames().keys() if frame_names is None else frame_names,
        source=source,
        path_prefix=prefix,
    )
    problems.extend(spec_problems)
    return spec


def _scene(data: Any, source: str, problems: list[str]) -> SceneSpec | None:
    if not isinstance(data, Mapping):
        problems.append(f"{source}: scene: missing or not a mapping (fields {', '.join(_SCENE_FIELDS)})")
        return None
    before = len(problems)
    for key in data:
        if key not in _SCENE_FIELDS:
            problems.append(f"{source}: scene.{key}: unknown field {choices(_SCENE_FIELDS)}")
    fixtures = data.get("fixtures", [])
    if not isinstance(fixtures, list):
        problems.append(f"{source}: scene.fixtures: {shown(fixtures)} is not a list {choices(FIXTURE_NAMES)}")
        fixtures = []
    for index, name in enumerate(fixtures):
        if not isinstance(name, str) or name not in FIXTURE_NAMES:
            problems.append(f"{source}: scene.fixtures[{index}]: {shown(name)} is not a fixture {choices(FIXTURE_NAMES)}")
        elif name in fixtures[:index]:
            problems.append(f"{source}: scene.fixtures[{index}]: {name!r} is listed twice (a cell has one of each "
                            f"fixture {choices(FIXTURE_NAMES)})")
    pose = data.get("object_pose", "upright")
    if not isinstance(pose, str) or pose not in OBJECT_POSES:
        problems.append(f"{source}: scene.object_pose: {shown(pose)} is not an object pose {choices(OBJECT_POSES)}")
    return SceneSpec(tuple(fixtures), pose) if len(problems) == before else None


def load_task(name_or_path: str | Path, frame_names: Collection[str] | None = None) -> Task:
    """Load and validate a task file (a shipped name or a path); raises SpecError listing every problem.

    `frame_names` are the frames terms may refer to (default: the shipped cell's fixture frames).
    """
    path = task_path(name_or_path)
    data = _read_yaml(path)
    source = path.name
    problems: list[str] = []
    for key in data:
        if key not in _TASK_FIELDS:
            problems.append(f"{source}: {key}: unknown field {choices(_TASK_FIELDS)}")
    if not isinstance(data.get("name"), str):
        problems.append(f"{source}: name: missing or not a name")
    _check_tree(data.get("tree"), source, problems)
    scene = _scene(data.get("scene"), source, problems)
    kpam = data.get("kpam")
    spec = None
    if kpam is None:
        problems.append(f"{source}: kpam: missing (required)")
    else:
        spec = _spec(kpam, data.get("category"), source, "kpam.", frame_names, problems)
    if problems:
        raise SpecError(problems)
    return Task(data["name"], data["category"], data["tree"], scene, spec, path)


def load_kpam_spec(name_or_path: str | Path, frame_names: Collection[str] | None = None) -> KpamSpec:
    """The kPAM spec of a task file (its ``kpam`` part) or of a bare spec file (``category`` + kpam fields)."""
    path = task_path(name_or_path)
    data = _read_yaml(path)
    if "kpam" in data:
        return load_task(path, frame_names).kpam
    problems: list[str] = []
    body = {key: value for key, value in data.items() if key != "category"}
    spec = _spec(body, data.get("category"), path.name, "", frame_names, problems)
    if problems:
        raise SpecError(problems)
    return spec
