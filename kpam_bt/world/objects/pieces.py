"""Convex collision pieces: built as hulls of point sets, written as OBJ files, read back.

A piece file is a Wavefront OBJ holding one or more ``o`` groups, each one convex piece (this is
also what pybullet's ``createCollisionShape(GEOM_MESH, fileName=...)`` turns into one convex hull
per group, keeping every group, unlike ``createCollisionShapeArray`` which keeps only 16).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import trimesh


def hull(points: np.ndarray) -> trimesh.Trimesh:
    """The convex hull of `points` (N, 3) as a closed mesh with outward normals."""
    return trimesh.convex.convex_hull(np.asarray(points, dtype=float))


def obj_text(pieces: Sequence[trimesh.Trimesh], names: Sequence[str] | None = None) -> str:
    """One OBJ document with an ``o`` group per piece (1-based global vertex indices)."""
    lines: list[str] = []
    offset = 1
    for i, piece in enumerate(pieces):
        lines.append(f"o {names[i] if names else f'piece_{i:03d}'}")
        lines.extend(f"v {x:.7f} {y:.7f} {z:.7f}" for x, y, z in piece.vertices)
        lines.extend(f"f {a + offset} {b + offset} {c + offset}" for a, b, c in piece.faces)
        offset += len(piece.vertices)
    return "\n".join(lines) + "\n"


def read_obj_pieces(path: Path) -> list[trimesh.Trimesh]:
    """The ``o`` groups of an OBJ file as separate meshes (a file without groups is one piece).

    Raises ValueError when the file holds no faces or cannot be parsed.
    """
    groups: list[tuple[list[list[float]], list[list[int]]]] = []
    vertices: list[list[float]] = []
    faces: list[list[int]] = []
    for line in path.read_text().splitlines():
        fields = line.split()
        if not fields:
            continue
        if fields[0] in ("o", "g") and faces:
            groups.append((vertices, faces))
            vertices, faces = [], []
        elif fields[0] == "v":
            vertices.append([float(value) for value in fields[1:4]])
        elif fields[0] == "f":
            faces.append([int(token.split("/")[0]) for token in fields[1:]])
    if faces:
        groups.append((vertices, faces))
    if not groups:
        raise ValueError("no faces")
    pieces: list[trimesh.Trimesh] = []
    seen = 0
    for group_vertices, group_faces in groups:
        index = np.array([f[:3] for f in group_faces]) - 1 - seen  # OBJ indices are global and 1-based
        if index.min() < 0 or index.max() >= len(group_vertices):
            raise ValueError("face indices out of range")
        pieces.append(trimesh.Trimesh(np.array(group_vertices), index, process=False))
        seen += len(group_vertices)
    return pieces


def combined_mass_properties(meshes: Sequence[trimesh.Trimesh]) -> tuple[float, np.ndarray, np.ndarray]:
    """Volume [m^3], centre of mass (3,) and inertia tensor about it per unit density (3, 3).

    Closed meshes add (the divergence theorem is linear), so a set of disjoint convex pieces gives
    the solid they form; overlapping parts count twice.
    """
    properties = trimesh.util.concatenate(list(meshes)).mass_properties
    return float(properties.volume), np.asarray(properties.center_mass), np.asarray(properties.inertia)
