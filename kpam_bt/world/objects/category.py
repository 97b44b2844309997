"""An object category: its semantic keypoints and a generator of instances with exact keypoints."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

Split = Literal["train", "test"]


@dataclass(frozen=True)
class Category:
    """What a category plugin registers under ``kpam_bt.categories``.

    `generate(split, index, out_dir)` writes one instance as an asset directory (object.yaml
    beside its meshes, see docs/architecture.md) and returns that directory. It is deterministic: the same
    split and index always give the same instance, and no instance is in both splits.
    """

    name: str
    keypoint_names: tuple[str, ...]
    generate: Callable[[Split, int, Path], Path]
    description: str = ""
