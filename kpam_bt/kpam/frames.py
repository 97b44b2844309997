"""Fixture frame poses from a user's file (YAML or JSON), over the shipped cell's frames.

```yaml
rack/peg_base: [[1, 0, 0, 0.5], [0, 1, 0, 0.4], [0, 0, 1, 0.22], [0, 0, 0, 1]]   # X_WF, 4x4
shelf/surface: {position: [0.45, -0.38, 0.10], rpy_rad: [0.0, 0.0, 0.3]}        # or xyz + roll-pitch-yaw
```
A frame in the file moves the shipped frame of the same name. A name the cell does not have is
accepted only when the spec uses it (a frame of the user's own); any other is a misspelling and an
error that lists the cell's frames (`unused_frames`). ``world`` is the reference and cannot be
given. Positions are metres within `MAX_DISTANCE_M` of the robot's base; angles are radians
(at most 2 pi in size, so a file in degrees is caught).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from kpam_bt.errors import UserInputError, choices
from kpam_bt.inputs import number_problem, read_yaml, shown, vector_problem
from kpam_bt.kpam.spec import KpamSpec
from kpam_bt.transforms import make_X
from kpam_bt.world.layout import fixture_frames

MAX_DISTANCE_M = 10.0  # no fixture stands farther from the robot's base: the cell is 2 m across
_POSE_FIELDS = ("position", "rpy_rad")


class FixturesError(UserInputError):
    """A fixtures file is unreadable or gives a malformed pose."""


def _position_problem(where: str, p: np.ndarray) -> str | None:
    if np.abs(p).max() > MAX_DISTANCE_M or np.linalg.norm(p) > MAX_DISTANCE_M:  # the first keeps the norm finite
        return (f"{where}: {shown(p.tolist())} is more than {MAX_DISTANCE_M:g} m from the robot's base "
                f"(positions are in metres)")
    return None


def _pose(where: str, value: Any) -> tuple[np.ndarray | None, str | None]:
    if isinstance(value, Mapping):
        unknown = sorted(str(key) for key in value if key not in _POSE_FIELDS)
        if unknown:
            return None, f"{where}: unknown field {', '.join(unknown)} {choices(_POSE_FIELDS)}"
        position = value.get("position", [0.0, 0.0, 0.0])
        rpy = value.get("rpy_rad", [0.0, 0.0, 0.0])
        problem = vector_problem(f"{where}.position", position) or vector_problem(f"{where}.rpy_rad", rpy)
        if problem:
            return None, problem
        big = [angle for angle in rpy if abs(angle) > 2 * math.pi]
        if big:
            return None, f"{where}.rpy_rad: {shown(big[0])} is larger than 2 pi: angles are in radians"
        p = np.asarray(position, dtype=float)
        problem = _position_problem(f"{where}.position", p)
        if problem:
            return None, problem
        return make_X(Rotation.from_euler("xyz", np.asarray(rpy, dtype=float)).as_matrix(), p), None
    matrix_form = isinstance(value, list | tuple) and len(value) == 4 and all(
        isinstance(row, list | tuple) and len(row) == 4 for row in value
    )
    if not matrix_form:
        return None, f"{where}: {shown(value)} is neither a 4x4 matrix nor {{position, rpy_rad}}"
    for i, row in enumerate(value):
        for j, entry in enumerate(row):
            problem = number_problem(entry)
            if problem:
                return None, f"{where}[{i}][{j}]: {problem}"
    X = np.asarray(value, dtype=float)
    R = X[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0 or not np.allclose(X[3], [0, 0, 0, 1]):
        return None, f"{where}: the 4x4 matrix is not a rigid transform (rotation block orthonormal, last row 0 0 0 1)"
    problem = _position_problem(f"{where}: translation", X[:3, 3])
    return (None, problem) if problem else (X, None)


def read_fixture_poses(path: str | Path) -> dict[str, np.ndarray]:
    """The frames a fixtures file gives (X_WF, 4x4), checked; raises FixturesError listing every problem."""
    path = Path(path)
    data = read_yaml(path, FixturesError, path.name)  # JSON is YAML
    shipped = fixture_frames()
    if not isinstance(data, Mapping):
        raise FixturesError(f"{path.name}: must map frame names to poses {choices(set(shipped) - {'world'})}")
    problems, poses = [], {}
    for name, value in data.items():
        if not isinstance(name, str):
            problems.append(f"{path.name}: {shown(name)}: not a frame name {choices(set(shipped) - {'world'})}")
            continue
        if name == "world":
            problems.append(f"{path.name}: world: the world frame is the reference and cannot be moved")
            continue
        X, problem = _pose(f"{path.name}: {name}", value)
        if problem:
            problems.append(problem)
        else:
            poses[name] = X
    if problems:
        raise FixturesError(problems)
    return poses


def frames_used(spec: KpamSpec) -> set[str]:
    """Every frame a spec's terms and approach name."""
    used = {term.frame for term in spec.terms}
    if spec.approach is not None:
        used.add(spec.approach.frame)
    return used


def unused_frames(poses: Mapping[str, np.ndarray], spec: KpamSpec, source: str) -> list[str]:
    """A problem for each frame of a fixtures file that is neither the cell's nor used by the spec (a misspelling)."""
    shipped, used = fixture_frames(), frames_used(spec)
    return [
        f"{source}: {name}: not a frame of the cell {choices(set(shipped) - {'world'})}, and the spec does not use it"
        for name in poses if name not in shipped and name not in used
    ]

