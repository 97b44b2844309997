"""Object asset directories: ``object.yaml`` beside its meshes, loaded and checked into an ObjectAsset.

``object.yaml`` fields (docs/architecture.md, Object asset): ``category`` (an installed category), ``name`` (default:
the folder name), ``keypoints`` (exactly the category's names, object frame O, metres),
``visual`` (a mesh file), ``collision`` (optional list of OBJ files, each one or more convex
``o`` groups; omitted -> the visual mesh is decomposed with CoACD on load, cached by mesh hash),
``mass_kg`` (> 0), optional ``tags`` (list of strings), ``color`` (RGB or RGBA in [0, 1]) and
``generator`` (the parameters a built-in generator used; informational).

Centre of mass and inertia come from the geometry at uniform density scaled to ``mass_kg``:
from the visual mesh when it is a closed volume, else from the collision pieces.

Checks beyond the types, each one line naming the file and field: a mesh must be an OBJ or STL
file the parser reads (corrupt bytes are "not a mesh"), with finite vertices, at least `FLAT_M`
thick along every axis, and every collision piece must enclose a volume. The asset must be
plausible (`plausibility_problems`): `OBJECT_SIZE_RANGE_M` across (a mesh in millimetres is
not), `MASS_RANGE_KG`, a density in `DENSITY_RANGE_KG_M3`, and keypoints within
`KEYPOINT_MARGIN_M` of the mesh's bounding box.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from kpam_bt.errors import AssetError, RegistryError, choices
from kpam_bt.inputs import OBJECT_SIZE_RANGE_M, name_problem, number_problem, read_yaml, shown, vector_problem
from kpam_bt.world.objects.pieces import combined_mass_properties, read_obj_pieces

FIELDS = ("category", "name", "keypoints", "visual", "collision", "mass_kg", "tags", "color", "generator")
DEFAULT_COLOR = (0.7, 0.7, 0.7, 1.0)
MESH_FORMATS = ("obj", "stl")  # what pybullet's createVisualShape reads
# Plausibility bounds, generous around the generators' instances (mugs 0.12-0.57 kg at 1900-2400
# kg/m^3, shoes 0.12-0.79 kg at 500-1000 kg/m^3, keypoints within 0.6 mm of the mesh's box).
MASS_RANGE_KG = (0.001, 3.0)  # up to the Panda's payload
DENSITY_RANGE_KG_M3 = (50.0, 8000.0)  # foam to steel
FLAT_M = 0.001  # a mesh thinner than this along an axis is flat, not a solid
MAX_VERTEX_M = 1000.0  # farther from the origin, a vertex is not of an object in metres (and its products overflow)
KEYPOINT_MARGIN_M = 0.03  # how far outside the mesh's bounding box a keypoint may lie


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


class _NotAMesh(Exception):
    """A mesh file's bytes are not a usable mesh; the message says why."""


def _read_mesh(path: Path) -> trimesh.Trimesh:
    """The visual mesh in `path` (OBJ or STL), checked to be a finite, non-flat triangle mesh; raises _NotAMesh."""
    kind = path.suffix.lower().lstrip(".")
    if kind not in MESH_FORMATS:
        raise _NotAMesh(f"not a mesh file format the simulator reads ({', '.join(MESH_FORMATS)})")
    if kind == "obj":
        _obj_text(path)
    try:
        # process=False: merging close vertices can break a closed mesh
        loaded = trimesh.load(path, file_type=kind, force="mesh", process=False)
    except Exception as error:  # noqa: BLE001 - any failure of the parser on these bytes means "not a mesh"
        raise _NotAMesh(f"not a {kind.upper()} mesh ({_parser_error(error)})") from error
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise _NotAMesh("not a mesh: no triangles")
    if loaded.vertices.ndim != 2 or loaded.vertices.shape[1] != 3 or loaded.faces.shape[1] != 3:
        raise _NotAMesh("not a mesh: a vertex without 3 coordinates, or a face without 3 corners")
    _check_geometry(loaded, FLAT_M)
    return loaded


def _read_pieces(path: Path) -> list[trimesh.Trimesh]:
    """The convex pieces of a collision OBJ, each checked to enclose a volume; raises _NotAMesh."""
    if path.suffix.lower() != ".obj":
        raise _NotAMesh("not an OBJ file (collision pieces are OBJ files of convex 'o' groups)")
    _obj_text(path)
    try:
        pieces = read_obj_pieces(path)
    except (ValueError, IndexError) as error:
        raise _NotAMesh(f"not a mesh ({error})") from error
    for index, piece in enumerate(pieces):
        try:
            _check_geometry(piece, 0.0)
            spread = piece.vertices - piece.vertices.mean(axis=0)
            if len(piece.vertices) < 4 or np.linalg.matrix_rank(spread, tol=1e-9) < 3:
                raise _NotAMesh("flat: its vertices lie in one plane, so it encloses no volume")
            piece.convex_hull  # noqa: B018 - what the mass properties take; Qhull fails on near-flat points
        except _NotAMesh as error:
            raise _NotAMesh(f"piece {index}: {error}") from error
        except Exception as error:  # noqa: BLE001 - Qhull on degenerate points
            raise _NotAMesh(f"piece {index}: not a solid (its convex hull fails: {_parser_error(error)})") from error
    return pieces


def _obj_text(path: Path) -> None:
    """Raise _NotAMesh unless the OBJ file is UTF-8 text (trimesh would guess an encoding, or fail on a module)."""
    data = path.read_bytes()
    try:
        data.decode("utf-8")
    except UnicodeDecodeError as error:
        raise _NotAMesh(f"not a mesh: an OBJ file is text, and byte 0x{data[error.start]:02x} at offset "
                        f"{error.start} is not UTF-8") from error


def _parser_error(error: Exception) -> str:
    if isinstance(error, ImportError):  # trimesh reaches for an optional decoder on bytes it cannot parse
        return "its bytes cannot be parsed"
    return " ".join(str(error).split())[:120] or type(error).__name__


def _check_geometry(mesh: trimesh.Trimesh, thickness_m: float) -> None:
    """Raise _NotAMesh for a vertex that is not finite or farther than MAX_VERTEX_M, or an extent under `thickness_m`."""
    if not np.all(np.isfinite(mesh.vertices)):
        raise _NotAMesh("a vertex is not a finite number")
    farthest_m = float(np.abs(mesh.vertices).max())
    if farthest_m > MAX_VERTEX_M:
        raise _NotAMesh(f"a vertex is {farthest_m:.3g} m from the origin (meshes are in metres)")
    extents = mesh.extents
    if extents.min() < thickness_m:
        axis = "xyz"[int(np.argmin(extents))]
        raise _NotAMesh(f"flat: its extent along {axis} is {extents.min():.3g} m (at least {thickness_m:g} m)")


def plausibility_problems(extents_m: np.ndarray, volume_m3: float | None, mass_kg: float,
                          keypoints_O: dict[str, np.ndarray], bounds_O: np.ndarray) -> list[tuple[str, str]]:
    """(field, what is wrong) for each way the asset is physically implausible: size, mass, density, keypoints.

    The density is checked only when `volume_m3` is given. Every built-in generator's instances
    pass (tests/test_bad_input.py checks both splits).
    """
    problems = []
    smallest, largest = OBJECT_SIZE_RANGE_M
    size_m = float(np.max(extents_m))
    if not smallest <= size_m <= largest:
        problems.append(("visual", f"the mesh is {size_m:.4g} m across; an object is {1e2 * smallest:g} cm to "
                                   f"{largest:g} m (meshes are in metres, not millimetres)"))
    if not MASS_RANGE_KG[0] <= mass_kg <= MASS_RANGE_KG[1]:
        problems.append(("mass_kg", f"{mass_kg:.4g} kg is outside {MASS_RANGE_KG[0]:g} to {MASS_RANGE_KG[1]:g} kg "
                                    f"(the Panda carries at most {MASS_RANGE_KG[1]:g} kg)"))
    if volume_m3 is not None and volume_m3 <= 0:
        problems.append(("visual", "the mesh encloses no volume (are its faces inside out?)"))
    elif volume_m3 is not None:
        density = mass_kg / volume_m3
        if not DENSITY_RANGE_KG_M3[0] <= density <= DENSITY_RANGE_KG_M3[1]:
            problems.append(("mass_kg", f"{mass_kg:.4g} kg in {1e6 * volume_m3:.4g} cm^3 is a density of {density:.4g} "
                                        f"kg/m^3, outside {DENSITY_RANGE_KG_M3[0]:g} to {DENSITY_RANGE_KG_M3[1]:g} "
                                        f"(foam to steel)"))
    for name, p_O in keypoints_O.items():
        outside_m = float(np.max(np.maximum(np.maximum(bounds_O[0] - p_O, p_O - bounds_O[1]), 0.0)))
        if outside_m > KEYPOINT_MARGIN_M:
            problems.append((f"keypoints.{name}", f"{shown(p_O.tolist())} is {outside_m:.3g} m outside the mesh's "
                                                  f"bounding box (at most {1e2 * KEYPOINT_MARGIN_M:g} cm; object frame O, metres)"))
    return problems


def load_asset(directory: str | Path) -> ObjectAsset:
    """Read and check ``directory/object.yaml`` and its meshes.

    Raises AssetError with one line per problem, each naming the file and field.
    """
    directory = Path(directory)
    spec_path = directory / "object.yaml"
    if not spec_path.is_file():
        raise AssetError(f"{spec_path}: missing file (an asset directory needs object.yaml)")
    spec = read_yaml(spec_path, AssetError)
    if not isinstance(spec, dict):
        raise AssetError(f"{spec_path}: expected a mapping of fields {choices(FIELDS)}")
    problems: list[str] = []

    def problem(field: str, text: str) -> None:
        problems.append(f"{spec_path}: {field}: {text}")

    for unknown in sorted(str(key) for key in spec if key not in FIELDS):
        problem(unknown, f"unknown field {choices(FIELDS)}")
    for required in ("category", "keypoints", "visual", "mass_kg"):
        if required not in spec:
            problem(required, "missing field")

    category = spec.get("category")
    keypoints_O: dict[str, np.ndarray] = {}
    if "category" in spec:
        installed = _category_keypoints()
        if not isinstance(category, str) or category not in installed:
            problem("category", f"unknown category {shown(category)} {choices(installed) if installed else '(none installed)'}")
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
                    vector = vector_problem(f"keypoints.{key}", given[key])
                    if vector is not None:
                        problems.append(f"{spec_path}: {vector} (expected [x, y, z] in metres)")
                    else:
                        keypoints_O[key] = np.asarray(given[key], dtype=float)
    if "keypoints" in spec and not isinstance(spec["keypoints"], dict):
        problem("keypoints", "expected a mapping of keypoint name to [x, y, z]")

    if "name" in spec and name_problem(spec["name"]):
        problem("name", f"{name_problem(spec['name'])} (default: the folder name)")

    mass_kg = spec.get("mass_kg")
    if "mass_kg" in spec and (number_problem(mass_kg) or mass_kg <= 0):
        problem("mass_kg", f"expected a positive number of kilograms, got {shown(mass_kg)}")
        mass_kg = None

    tags = spec.get("tags", []) or []
    if not isinstance(tags, list) or not all(isinstance(t, str) for t in tags):
        problem("tags", f"expected a list of strings, got {shown(tags)}")
        tags = []

    color = spec.get("color", DEFAULT_COLOR)
    color_ok = isinstance(color, list | tuple) and len(color) in (3, 4) and not any(number_problem(c) for c in color)
    if not color_ok or not all(0 <= c <= 1 for c in color):
        problem("color", f"expected [r, g, b] or [r, g, b, a] in [0, 1], got {shown(color)}")
        color = DEFAULT_COLOR
    rgba = tuple(float(c) for c in color) + (() if len(color) == 4 else (1.0,))

    if "generator" in spec and not isinstance(spec["generator"], dict):
        problem("generator", f"expected a mapping of parameters, got {shown(spec['generator'])}")

    visual_mesh = None
    visual_path = directory / str(spec.get("visual", ""))
    if "visual" in spec:
        if not isinstance(spec["visual"], str) or not visual_path.is_file():
            problem("visual", f"missing file {visual_path}")
        else:
            try:
                visual_mesh = _read_mesh(visual_path)
            except (_NotAMesh, OSError) as error:
                problem("visual", f"unreadable mesh {visual_path}: {error}")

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
                    pieces.extend(_read_pieces(path))
                except (_NotAMesh, OSError) as error:
                    problem(f"collision[{i}]", f"unreadable mesh {path}: {error}")
                    continue
                collision_paths.append(path)

    if problems:
        raise AssetError(problems)
    assert visual_mesh is not None
    bounds_O = np.asarray(visual_mesh.bounds, dtype=float)

    def check_plausible(volume_m3: float | None) -> None:
        found = plausibility_problems(visual_mesh.extents, volume_m3, float(mass_kg), keypoints_O, bounds_O)
        if found:
            raise AssetError([f"{spec_path}: {field}: {text}" for field, text in found])

    # Before a decomposition is computed and cached; an open mesh's volume (for the density) comes after.
    check_plausible(float(visual_mesh.volume) if visual_mesh.is_volume else None)
    if "collision" not in spec:
        from kpam_bt.world.objects.decompose import decompose_cached

        collision_paths = decompose_cached(visual_path)
        for path in collision_paths:
            pieces.extend(read_obj_pieces(path))

    source = [visual_mesh] if visual_mesh.is_volume else [p.convex_hull for p in pieces]
    volume_m3, com_O, inertia_unit = combined_mass_properties(source)
    if not visual_mesh.is_volume:
        check_plausible(volume_m3)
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
        bounds_O=bounds_O,
    )
