"""The per-user cache folder for derived object files (combined collision OBJs, decompositions)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def cache_dir() -> Path:
    """``$KPAM_BT_CACHE`` if set, else ``~/.cache/kpam_bt``; created on demand."""
    path = Path(os.environ.get("KPAM_BT_CACHE", Path.home() / ".cache" / "kpam_bt"))
    path.mkdir(parents=True, exist_ok=True)
    return path


def write_atomic(path: Path, text: str) -> None:
    """Write `text` to `path` through a temporary file and a rename, so readers never see half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile("w", dir=path.parent, delete=False, suffix=".tmp") as handle:
        handle.write(text)
    os.replace(handle.name, path)
