"""Fixture frame poses from a user's file (YAML or JSON), over the shipped cell's frames.

```yaml
rack/peg_base: [[1, 0, 0, 0.5], [0, 1, 0, 0.4], [0, 0, 1, 0.22], [0, 0, 0, 1]]   # X_WF, 4x4
shelf/surface: {position: [0.45, -0.38, 0.10], rpy_rad: [0.0, 0.0, 0.3]}        # or xyz + roll-pitch-yaw
```
Frames in the file override the shipped ones of the same name and may add new ones.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from kpam_bt.errors import UserInputError
from kpam_bt.transforms import make_X
from kpam_bt.world.layout import fixture_frames


class FixturesError(UserInputError):
    """A fixtures file is unreadable or gives a malformed pose."""


def _pose(where: str, value: Any) -> tuple[np.ndarray | None, str | None]:
    if isinstance(value, dict):
        unknown = set(value) - {"position", "rpy_rad"}
        if unknown:
            return None, f"{where}: unknown fields {', '.join(sorted(unknown))} (position, rpy_rad)"
        try:
            position = np.asarray(value.get("position", [0.0, 0.0, 0.0]), dtype=float)
            rpy = np.asarray(value.get("rpy_rad", [0.0, 0.0, 0.0]), dtype=float)
        except (TypeError, ValueError):
            return None, f"{where}: position and rpy_rad must be lists of 3 numbers"
        if position.shape != (3,) or rpy.shape != (3,):
            return None, f"{where}: position and rpy_rad must be lists of 3 numbers"
        return make_X(Rotation.from_euler("xyz", rpy).as_matrix(), position), None
    try:
        X = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        X = np.zeros(0)
    if X.shape != (4, 4) or not np.all(np.isfinite(X)):
        return None, f"{where}: {value!r} is neither a 4x4 matrix nor {{position, rpy_rad}}"
    R = X[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0 or not np.allclose(X[3], [0, 0, 0, 1]):
        return None, f"{where}: the 4x4 matrix is not a rigid transform (rotation block orthonormal, last row 0 0 0 1)"
    return X, None


def load_fixture_frames(path: str | Path | None) -> dict[str, np.ndarray]:
    """The shipped cell's fixture frames, overridden (and extended) by the poses in `path` if given."""
    frames = fixture_frames()
    if path is None:
        return frames
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())  # JSON is YAML
    except OSError as error:
        raise FixturesError(f"{path}: cannot be read ({error.strerror})") from error
    except yaml.YAMLError as error:
        raise FixturesError(f"{path.name}: not valid YAML or JSON ({error})".replace("\n", " ")) from error
    if not isinstance(data, dict):
        raise FixturesError(f"{path.name}: must map frame names to poses")
    problems = []
    for name, value in data.items():
        X, problem = _pose(f"{path.name}: {name}", value)
        if problem:
            problems.append(problem)
        else:
            frames[str(name)] = X
    if problems:
        raise FixturesError(problems)
    return frames
