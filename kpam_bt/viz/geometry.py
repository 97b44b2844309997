"""The visual geometry of pybullet bodies as triangle meshes, for drawing them in rerun.

pybullet reports each visual shape of a body per link: a primitive (box, cylinder, sphere,
capsule) or a mesh file with a scale, posed by a local frame relative to the link's URDF frame
(for a base: the body's base frame, whatever its centre-of-mass offset). This module turns those
into one coloured trimesh per link, expressed in that link frame.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pybullet as p
import trimesh

from kpam_bt.transforms import from_pos_quat


@lru_cache(maxsize=64)
def _mesh_file(path: str) -> trimesh.Trimesh:
    """A mesh file as one triangle mesh with per-vertex colours (its materials', or white)."""
    mesh = trimesh.load(path, force="mesh", process=False)
    if isinstance(mesh.visual, trimesh.visual.TextureVisuals):
        mesh.visual = mesh.visual.to_color()
    return mesh


def _primitive(shape_type: int, dimensions: tuple[float, ...]) -> trimesh.Trimesh:
    """pybullet's primitive visual shapes; dimensions are full box extents, or (length, radius) / (radius)."""
    if shape_type == p.GEOM_BOX:
        return trimesh.creation.box(extents=dimensions)
    if shape_type == p.GEOM_CYLINDER:
        return trimesh.creation.cylinder(radius=dimensions[1], height=dimensions[0], sections=32)
    if shape_type == p.GEOM_CAPSULE:
        return trimesh.creation.capsule(height=dimensions[0], radius=dimensions[1])
    if shape_type == p.GEOM_SPHERE:
        return trimesh.creation.icosphere(subdivisions=2, radius=dimensions[0])
    raise ValueError(f"pybullet visual shape type {shape_type} has no mesh here")


def link_meshes(client: int, body: int) -> dict[int, trimesh.Trimesh]:
    """Link index (-1 = base) -> the link's visual geometry in its own frame, coloured per vertex."""
    parts: dict[int, list[trimesh.Trimesh]] = {}
    for row in p.getVisualShapeData(body, physicsClientId=client):
        link, shape_type, dimensions, file_name, position, quat, rgba = row[1:8]
        if shape_type == p.GEOM_MESH:
            mesh = _mesh_file(file_name.decode()).copy()
            mesh.apply_scale(dimensions)
            colors = mesh.visual.vertex_colors.astype(float) / 255
            if not np.allclose(rgba, 1.0):
                colors = np.tile(rgba, (len(mesh.vertices), 1))
        else:
            mesh = _primitive(shape_type, dimensions)
            colors = np.tile(rgba, (len(mesh.vertices), 1))
        mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=(np.clip(colors, 0, 1) * 255).astype(np.uint8))
        mesh.apply_transform(from_pos_quat(position, quat))
        parts.setdefault(link, []).append(mesh)
    return {link: trimesh.util.concatenate(meshes) for link, meshes in parts.items()}
