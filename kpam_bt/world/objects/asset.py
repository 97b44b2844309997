"""Object asset directories: ``object.yaml`` beside its meshes, loaded and checked into an ObjectAsset.

``object.yaml`` fields (docs/architecture.md, Object asset): ``category`` (an installed category), ``name`` (default:
the folder name), ``keypoints`` (exactly the category's names, object frame O, metres),
``visual`` (a mesh file), ``collision`` (optional list of OBJ files, each one or more convex
``o`` groups; omitted -> the visual mesh is decomposed with CoACD on load, cached by mesh hash),
``mass_kg`` (> 0), optional ``tags`` (list of strings), ``color`` (RGB or RGBA in [0, 1]) and
``generator`` (the parameters a built-in generator used; informational).

Centre of mass and inertia come from the geometry at uniform density scaled to ``mass_kg``:
from the visual mesh when it is a closed volume, else from the collision pieces.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
import yaml

from kpam_bt.errors import AssetError, RegistryError, choices
from kpam_bt.world.objects.pieces import combined_mass_properties, read_obj_pieces

FIELDS = ("category", "name", "keypoints", "visual", "collision", "mass_kg", "tags", "color", "generator")
DEFAULT_COLOR = (0.7, 0.7, 0.7, 1.0)


@dataclass(frozen=True, eq=False)
class ObjectAsset:
    """A loaded, checked asset: everything spawning, perception and judging need.

    The inertial frame I sits at the centre of mass ``com_O`` with principal axes ``R_OI``
    (columns, a proper rotation); ``inertia_diag_kgm2`` is the inertia about those axes.
    """

    category: str
    name: str
    directory: Path
    keypoints_O: dict[str, np.ndarray]
    visual_path: Path
    collision_paths: tuple[Path, ...]
    collision_piece_count: int
    mass_kg: float
    tags: tuple[str, ...]
    color: tuple[float, float, float, float]
    com_O: np.ndarray
    R_OI: np.ndarray
    inertia_diag_kgm2: np.ndarray
    bounds_O: np.ndarray  # (2, 3): min and max corner of the visual mesh

    @property
    def X_OI(self) -> np.ndarray:
        X = np.eye(4)
        X[:3, :3], X[:3, 3] = self.R_OI, self.com_O
        return X


def _category_keypoints() -> dict[str, tuple[str, ...] | None]:
    """Installed category names to their keypoint names (None where the entry point cannot load)."""
    from kpam_bt import registry

    found: dict[str, tuple[str, ...] | None] = {}
    for name, registration in registry.registrations("category").items():
        try:
            found[name] = tuple(registration.load().keypoint_names)
        except RegistryError:
            found[name] = None
    return found


def _load_mesh(path: Path) -> trimesh.Trimesh:
    loaded = trimesh.load(path, force="mesh", process=False)  # merging close vertices can break a closed mesh
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ValueError("no triangles")
    return loaded


def _vector3(value: object) -> np.ndarray | None:
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return None
    return array if array.shape == (3,) and np.all(np.isfinite(array)) else None


def load_asset(directory: str | Path) -> ObjectAsset:
    """Read and check ``directory/object.yaml`` and its meshes.

    Raises AssetError with one line per problem, each naming the file and field.
    """
    directory = Path(directory)
    spec_path = directory / "object.yaml"
    if not spec_path.is_file():
        raise AssetError(f"{spec_path}: missing file (an asset directory needs object.yaml)")
    try:
        spec = yaml.safe_load(spec_path.read_text())
    except yaml.YAMLError as error:
        raise AssetError(f"{spec_path}: not valid YAML ({str(error).splitlines()[0]})") from error
    if not isinstance(spec, dict):
        raise AssetError(f"{spec_path}: expected a mapping of fields {choices(FIELDS)}")
    problems: list[str] = []

    def problem(field: str, text: str) -> None:
        problems.append(f"{spec_path}: {field}: {text}")

    for unknown in sorted(set(spec) - set(FIELDS)):
        problem(unknown, f"unknown field {choices(FIELDS)}")
    for required in ("category", "keypoints", "visual", "mass_kg"):
        if required not in spec:
            problem(required, "missing field")

    category = spec.get("category")
    keypoints_O: dict[str, np.ndarray] = {}
    if "category" in spec:
        installed = _category_keypoints()
        if category not in installed:
            problem("category", f"unknown category '{category}' {choices(installed) if installed else '(none installed)'}")
        elif installed[category] is None:
            problem("category", f"category '{category}' is installed but cannot be loaded")
        elif isinstance(spec.get("keypoints"), dict):
            expected = installed[category]
            given = spec["keypoints"]
            missing = [k for k in expected if k not in given]
            extra = sorted(str(k) for k in given if k not in expected)
            if missing or extra:
                parts = ([f"missing {', '.join(missing)}"] if missing else []) + ([f"not of category {category}: {', '.join(extra)}"] if extra else [])
                problem("keypoints", f"{'; '.join(parts)} (the {category} keypoints are {', '.join(expected)})")
            for key in expected:
                if key in given:
                    vector = _vector3(given[key])
                    if vector is None:
                        problem(f"keypoints.{key}", f"expected [x, y, z] in metres, got {given[key]!r}")
                    else:
                        keypoints_O[key] = vector
    if "keypoints" in spec and not isinstance(spec["keypoints"], dict):
        problem("keypoints", "expected a mapping of keypoint name to [x, y, z]")

    mass_kg = spec.get("mass_kg")
    if "mass_kg" in spec and (isinstance(mass_kg, bool) or not isinstance(mass_kg, (int, float)) or not np.isfinite(mass_kg) or mass_kg <= 0):
        problem("mass_kg", f"expected a positive number of kilograms, got {mass_kg!r}")

    tags = spec.get("tags", []) or []
    if not isinstance(tags, list) or not all(isinstance(t, str) for t in tags):
        problem("tags", f"expected a list of strings, got {tags!r}")
        tags = []

    color = spec.get("color", DEFAULT_COLOR)
    color_array = np.asarray(color, dtype=float) if isinstance(color, (list, tuple)) and all(isinstance(c, (int, float)) for c in color) else None
    if color_array is None or color_array.shape not in ((3,), (4,)) or np.any((color_array < 0) | (color_array > 1)):
        problem("color", f"expected [r, g, b] or [r, g, b, a] in [0, 1], got {color!r}")
        color_array = np.asarray(DEFAULT_COLOR)
    rgba = tuple(float(c) for c in (color_array if color_array.shape == (4,) else np.append(color_array, 1.0)))

    visual_mesh = None
    visual_path = directory / str(spec.get("visual", ""))
    if "visual" in spec:
        if not isinstance(spec["visual"], str) or not visual_path.is_file():
            problem("visual", f"missing file {visual_path}")
        else:
            try:
                visual_mesh = _load_mesh(visual_path)
            except Exception as error:
                problem("visual", f"unreadable mesh {visual_path} ({error})")

    collision_paths: list[Path] = []
    pieces: list[trimesh.Trimesh] = []
    if "collision" in spec:
        entries = spec["collision"]
        if not isinstance(entries, list) or not entries or not all(isinstance(e, str) for e in entries):
            problem("collision", "expected a non-empty list of OBJ file names (or omit it to decompose the visual mesh)")
        else:
            for i, entry in enumerate(entries):
                path = directory / entry
                if not path.is_file():
                    problem(f"collision[{i}]", f"missing file {path}")
                    continue
                try:
                    pieces.extend(read_obj_pieces(path))
                except Exception as error:
                    problem(f"collision[{i}]", f"unreadable mesh {path} ({error})")
                    continue
                collision_paths.append(path)

    if problems:
        raise AssetError(problems)
    assert visual_mesh is not None
    if "collision" not in spec:
        from kpam_bt.world.objects.decompose import decompose_cached

        collision_paths = decompose_cached(visual_path)
        for path in collision_paths:
            pieces.extend(read_obj_pieces(path))

    source = [visual_mesh] if visual_mesh.is_volume else [p.convex_hull for p in pieces]
    volume_m3, com_O, inertia_unit = combined_mass_properties(source)
    inertia = inertia_unit * (float(mass_kg) / volume_m3)
    principal, R_OI = np.linalg.eigh(inertia)
    if np.linalg.det(R_OI) < 0:
        R_OI[:, 2] *= -1
    return ObjectAsset(
        category=str(category),
        name=str(spec.get("name", directory.name)),
        directory=directory,
        keypoints_O=keypoints_O,
        visual_path=visual_path,
        collision_paths=tuple(collision_paths),
        collision_piece_count=len(pieces),
        mass_kg=float(mass_kg),
        tags=tuple(tags),
        color=rgba,  # type: ignore[arg-type]
        com_O=com_O,
        R_OI=R_OI,
        inertia_diag_kgm2=np.maximum(principal, 1e-12),
        bounds_O=np.asarray(visual_mesh.bounds, dtype=float),
    )
