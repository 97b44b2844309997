"""Generated instances: the seed streams that make them, and writing one as an asset directory.

Each (category, split, index) has its own numpy seed stream, ``SeedSequence([crc32(category),
split id, index])``: the same triple always gives the same instance, and train and test draw from
separate streams. An instance is written atomically: into a temporary folder beside its target,
then renamed, so a failed write leaves nothing half-written.
"""

from __future__ import annotations

import colorsys
import os
import shutil
import tempfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
import yaml

from kpam_bt.world.objects.category import Split
from kpam_bt.world.objects.pieces import obj_text

SPLIT_IDS: dict[str, int] = {"train": 0, "test": 1}


def instance_rng(category: str, split: Split, index: int) -> np.random.Generator:
    """The seed stream of one instance."""
    if split not in SPLIT_IDS:
        raise ValueError(f"split must be one of {sorted(SPLIT_IDS)}, not {split!r}")
    if index < 0:
        raise ValueError(f"instance index must be >= 0, not {index}")
    return np.random.default_rng(np.random.SeedSequence([zlib.crc32(category.encode()), SPLIT_IDS[split], index]))


def instance_name(category: str, split: Split, index: int) -> str:
    return f"{category}_{split}_{index:04d}"


def sampled_instance(category: str, split: Split, index: int, sample_params: Any, build: Any) -> GeneratedInstance:
    """Instance `index` of `split`: parameters from `sample_params`, a colour from its own seed stream, its name."""
    color = random_color(instance_rng(f"{category}/color", split, index))
    return build(sample_params(split, index), instance_name(category, split, index), color)


def random_color(rng: np.random.Generator) -> tuple[float, float, float, float]:
    """An RGBA colour, opaque, from a broad range of hues, saturations and values."""
    r, g, b = colorsys.hsv_to_rgb(rng.uniform(0.0, 1.0), rng.uniform(0.0, 0.85), rng.uniform(0.25, 0.95))
    return (round(r, 4), round(g, 4), round(b, 4), 1.0)


@dataclass(frozen=True, eq=False)
class GeneratedInstance:
    """One instance before it is written: visual mesh, convex collision pieces, exact keypoints (frame O)."""

    category: str
    name: str
    visual: trimesh.Trimesh
    pieces: tuple[trimesh.Trimesh, ...]
    keypoints_O: dict[str, np.ndarray]
    mass_kg: float
    color: tuple[float, float, float, float]
    tags: tuple[str, ...] = ()
    params: dict[str, Any] = field(default_factory=dict)


def write_instance(instance: GeneratedInstance, out_dir: Path) -> Path:
    """Write `instance` as ``out_dir/<name>/`` (object.yaml, visual.obj, collision_NN.obj); returns that folder.

    An existing folder of the same name is replaced only once the new one is complete.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / instance.name
    staging = Path(tempfile.mkdtemp(prefix=f".{instance.name}.", dir=out_dir))
    try:
        instance.visual.export(staging / "visual.obj", file_type="obj", include_normals=False, include_texture=False)
        collision = [f"collision_{i:02d}.obj" for i in range(len(instance.pieces))]
        for file_name, piece in zip(collision, instance.pieces):
            (staging / file_name).write_text(obj_text([piece], [file_name[:-4]]))
        document = {
            "category": instance.category,
            "name": instance.name,
            "keypoints": {k: [round(float(v), 6) for v in p] for k, p in instance.keypoints_O.items()},
            "visual": "visual.obj",
            "collision": collision,
            "mass_kg": round(float(instance.mass_kg), 4),
            "tags": list(instance.tags),
            "color": list(instance.color),
            "generator": _plain(instance.params),
        }
        (staging / "object.yaml").write_text(yaml.safe_dump(document, sort_keys=False, default_flow_style=None, width=100))
        if target.exists():
            retired = Path(tempfile.mkdtemp(prefix=f".{instance.name}.old.", dir=out_dir))
            os.replace(target, retired / instance.name)
            os.replace(staging, target)
            shutil.rmtree(retired)
        else:
            os.replace(staging, target)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return target


def _plain(value: Any) -> Any:
    """Numpy scalars and tuples as plain YAML-safe values."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return round(float(value), 6)
    if isinstance(value, (np.integer,)):
        return int(value)
    return value
