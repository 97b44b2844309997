"""Convex decomposition of a user's visual mesh (CoACD), cached by the mesh file's hash.

Used when an asset's ``object.yaml`` omits ``collision``. The pieces land in
``<cache>/decomposed/<sha256 of the mesh file and settings>/pieces.obj`` (one ``o`` group per
piece), written atomically, so the second load of the same mesh costs a file read.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import trimesh

from kpam_bt.world.objects.cache import cache_dir, write_atomic
from kpam_bt.world.objects.pieces import hull, obj_text

CONCAVITY_THRESHOLD = 0.04  # CoACD's concavity bound, relative to the mesh size
MAX_PIECES = 64


def decompose_cached(mesh_path: Path, seed: int = 0) -> list[Path]:
    """The convex-piece file for `mesh_path`, computing it with CoACD on a cache miss."""
    settings = f"coacd threshold={CONCAVITY_THRESHOLD} max={MAX_PIECES} seed={seed}".encode()
    digest = hashlib.sha256(Path(mesh_path).read_bytes() + settings).hexdigest()[:32]
    target = cache_dir() / "decomposed" / digest / "pieces.obj"
    if not target.is_file():
        write_atomic(target, obj_text(decompose(trimesh.load(mesh_path, force="mesh"), seed)))
    return [target]


def decompose(mesh: trimesh.Trimesh, seed: int = 0) -> list[trimesh.Trimesh]:
    """Approximate convex decomposition of `mesh` (each piece a convex hull)."""
    import coacd

    coacd.set_log_level("error")
    parts = coacd.run_coacd(
        coacd.Mesh(np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64)),
        threshold=CONCAVITY_THRESHOLD,
        max_convex_hull=MAX_PIECES,
        seed=seed,
    )
    return [hull(vertices) for vertices, _ in parts]
