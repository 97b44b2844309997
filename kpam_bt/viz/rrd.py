"""Checking a written .rrd file with the rerun command line that ships with rerun-sdk.

`rerun rrd verify` loads and interprets every chunk; `rerun rrd print` summarises each chunk as
``... - <entity path> - data columns: [<Archetype:component> ...]``, which `contents` parses.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

from kpam_bt.errors import KpamBtError

_CHUNK_LINE = re.compile(r" - (/\S*) - data columns: \[([^\]]*)\]")


class RecordingCheckError(KpamBtError):
    """The rerun CLI rejected a recording (or could not be run)."""


def rerun_cli() -> str:
    """The `rerun` executable beside this Python (the venv's), else the one on PATH."""
    found = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    if found is None:
        raise RecordingCheckError("the rerun command line is not installed (it comes with rerun-sdk)")
    return found


def _run(*args: str) -> str:
    result = subprocess.run([rerun_cli(), "rrd", *args], capture_output=True, text=True, timeout=120)
    if result.returncode != 0:
        raise RecordingCheckError(f"rerun rrd {' '.join(args)} failed: {result.stderr.strip() or result.stdout.strip()}")
    return result.stdout


def verify(path: str | Path) -> None:
    """Raise RecordingCheckError unless `rerun rrd verify` accepts the file."""
    _run("verify", str(path))


def contents(path: str | Path) -> dict[str, set[str]]:
    """Entity path (without the leading '/', '' for the root) -> the components logged there."""
    found: dict[str, set[str]] = {}
    for entity, columns in _CHUNK_LINE.findall(_run("print", str(path))):
        found.setdefault(entity.lstrip("/"), set()).update(columns.split())
    return found
