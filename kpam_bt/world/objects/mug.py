"""Procedural mugs with exact keypoints.

Keypoints (object frame O, metres):

- ``bottom_center``: centre of the outer bottom face, the origin of O.
- ``top_center``: centre of the rim opening, on the mug axis at rim height.
- ``handle_center``: centre of the handle's inner opening (the hole a peg goes through).

Frame O: origin at ``bottom_center``, +z along the mug axis (bottom -> top), the handle on +x,
the handle loop in the xz-plane so its hole axis is y.

Shape: a tapered cylindrical cup (outer radius linear in z, horizontal wall thickness, a solid
bottom) and a handle swept along a closed loop: ``D`` (half ellipse against the wall),
``square`` (half superellipse, exponent 5) or ``ring`` (a full elliptic ring touching the wall).
The handle's inner opening is a box ``hole_width_m`` (along x, from the wall or the ring's inner
edge) by ``hole_height_m`` (along z). Mugs whose opening has a minimum dimension under 2 cm are
tagged ``small`` (the kPAM paper's definition), the others ``regular``. As in the paper, the
train split holds regular mugs only; in the test split every fifth index (index % 5 == 4) is small.

Collision geometry is built exactly from convex pieces: the wall as a ring of wedges, the bottom
as one prism, the handle as a chain of hulls of consecutive tube cross-sections.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import trimesh

from kpam_bt.world.objects.category import Category, Split
from kpam_bt.world.objects.instance import GeneratedInstance, instance_rng, sampled_instance, write_instance
from kpam_bt.world.objects.pieces import hull

KEYPOINT_NAMES = ("top_center", "bottom_center", "handle_center")
HANDLE_SHAPES = ("D", "square", "ring")
SMALL_HOLE_M = 0.02  # an opening whose smaller side is under this is "small" (kPAM paper)
WALL_SEGMENTS = 24  # wedges in the wall's collision ring
HANDLE_SAMPLES = 15  # tube cross-sections along the handle loop (ring: around it)
SECTION_POINTS = 12  # vertices of one tube cross-section


@dataclass(frozen=True)
class MugParams:
    radius_bottom_m: float  # outer radius at z = 0
    radius_top_m: float  # outer radius at the rim
    height_m: float
    wall_m: float  # horizontal wall thickness
    bottom_m: float  # thickness of the bottom
    handle_shape: str  # one of HANDLE_SHAPES
    hole_width_m: float  # inner opening along x
    hole_height_m: float  # inner opening along z
    hole_center_z_m: float
    handle_thickness_m: float  # tube thickness in the loop plane
    handle_width_m: float  # tube width along y
    density_kg_m3: float
    small: bool

    def outer_radius(self, z: float | np.ndarray) -> float | np.ndarray:
        return self.radius_bottom_m + (self.radius_top_m - self.radius_bottom_m) * np.asarray(z) / self.height_m

    @property
    def hole_min_m(self) -> float:
        return min(self.hole_width_m, self.hole_height_m)


def is_small(split: Split, index: int) -> bool:
    """Whether instance `index` of `split` is a small-handled mug (test split only, 1 in 5)."""
    return split == "test" and index % 5 == 4


def sample_params(split: Split, index: int) -> MugParams:
    """The parameters of mug `index` of `split` (deterministic; train and test use separate streams)."""
    rng = instance_rng("mug", split, index)
    small = is_small(split, index)
    if small:  # kids' and espresso mugs
        radius_m, height_m = rng.uniform(0.028, 0.040), rng.uniform(0.060, 0.090)
        hole_min = rng.uniform(0.014, 0.0185)
        hole_other = rng.uniform(hole_min, 0.032)
        thickness_m, width_m = rng.uniform(0.005, 0.008), rng.uniform(0.007, 0.012)
    else:
        radius_m, height_m = rng.uniform(0.036, 0.050), rng.uniform(0.080, 0.120)
        hole_min = rng.uniform(0.024, 0.034)
        hole_other = rng.uniform(hole_min, 0.052)
        thickness_m, width_m = rng.uniform(0.006, 0.011), rng.uniform(0.008, 0.016)
    taper = rng.uniform(-0.25, 0.25)  # > 0: wider at the rim
    shape = HANDLE_SHAPES[rng.integers(len(HANDLE_SHAPES))]
    tall_hole = rng.random() < 0.7  # most handles are taller than deep
    hole_height = hole_other if tall_hole else hole_min
    hole_width = hole_min if tall_hole else hole_other
    margin_m = 0.006
    hole_height = min(hole_height, height_m - 2 * (thickness_m + margin_m))  # never below hole_min for these ranges
    half_reach = hole_height / 2 + thickness_m + margin_m
    center_z = rng.uniform(half_reach, height_m - half_reach)  # the clamp above keeps this range non-empty
    return MugParams(
        radius_bottom_m=radius_m * (1 - taper / 2),
        radius_top_m=radius_m * (1 + taper / 2),
        height_m=height_m,
        wall_m=rng.uniform(0.003, 0.006),
        bottom_m=rng.uniform(0.005, 0.009),
        handle_shape=shape,
        hole_width_m=hole_width,
        hole_height_m=hole_height,
        hole_center_z_m=center_z,
        handle_thickness_m=thickness_m,
        handle_width_m=width_m,
        density_kg_m3=rng.uniform(1900.0, 2400.0),  # stoneware to porcelain
        small=small,
    )


def _inner_edge(params: MugParams) -> tuple[np.ndarray, np.ndarray, bool]:
    """The handle opening's outline in the xz-plane (dense, evenly spaced), its centre, and whether it is closed.

    D and square: a half superellipse from the wall at the top round to the wall at the bottom.
    Ring: a full ellipse whose near side sits in the mug wall.
    """
    a, b, zc = params.hole_width_m, params.hole_height_m / 2, params.hole_center_z_m
    wall_x = float(params.outer_radius(zc))
    if params.handle_shape == "ring":
        x0 = wall_x - params.wall_m / 2 + params.handle_thickness_m
        center = np.array([x0 + a / 2, zc])
        phi = np.linspace(0.0, 2 * np.pi, 721)[:-1]
        points = center + np.column_stack([a / 2 * np.cos(phi), b * np.sin(phi)])
        return points, center, True
    exponent = 2.0 if params.handle_shape == "D" else 5.0
    phi = np.linspace(np.pi / 2, -np.pi / 2, 721)
    c, s = np.cos(phi), np.sin(phi)
    points = np.column_stack([wall_x + a * np.abs(c) ** (2 / exponent), zc + b * np.sign(s) * np.abs(s) ** (2 / exponent)])
    return points, np.array([wall_x + a / 2, zc]), False


def _resample(points: np.ndarray, count: int, closed: bool) -> np.ndarray:
    """`count` points evenly spaced by arc length along a polyline (closed: around the loop)."""
    path = np.vstack([points, points[:1]]) if closed else points
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    targets = np.linspace(0.0, s[-1], count + 1)[:-1] if closed else np.linspace(0.0, s[-1], count)
    return np.column_stack([np.interp(targets, s, path[:, 0]), np.interp(targets, s, path[:, 1])])


def _handle_sections(params: MugParams) -> tuple[list[np.ndarray], bool]:
    """Tube cross-sections (each SECTION_POINTS x 3, in O) along the handle, and whether the loop is closed.

    Each section's inner edge lies on the opening's outline, so the opening is exactly the
    designed box; open loops get one extra section at each end, pushed into the middle of the wall.
    """
    edge, center, closed = _inner_edge(params)
    edge = _resample(edge, HANDLE_SAMPLES, closed)
    tangent = np.gradient(np.vstack([edge[-1:], edge, edge[:1]]) if closed else edge, axis=0)
    tangent = tangent[1:-1] if closed else tangent
    normal = np.column_stack([tangent[:, 1], -tangent[:, 0]])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    normal *= np.sign(np.sum(normal * (edge - center), axis=1, keepdims=True))  # away from the opening
    half_t, half_w = params.handle_thickness_m / 2, params.handle_width_m / 2
    middles = edge + half_t * normal
    normals = list(normal)
    if not closed:  # run both ends horizontally into the wall, to mid-thickness
        ends = []
        for middle in (middles[0], middles[-1]):
            ends.append(np.array([float(params.outer_radius(middle[1])) - params.wall_m / 2, middle[1]]))
        middles = np.vstack([ends[0], middles, ends[1]])
        normals = [normals[0], *normals, normals[-1]]
    angle = np.linspace(0.0, 2 * np.pi, SECTION_POINTS, endpoint=False)
    u = np.sign(np.cos(angle)) * np.abs(np.cos(angle)) ** 0.5  # a rounded rectangle (superellipse, exponent 4)
    v = np.sign(np.sin(angle)) * np.abs(np.sin(angle)) ** 0.5
    sections = []
    for middle, n in zip(middles, normals):
        x = middle[0] + half_t * u * n[0]
        z = middle[1] + half_t * u * n[1]
        sections.append(np.column_stack([x, half_w * v, z]))
    return sections, closed


def _tube_mesh(sections: list[np.ndarray], closed: bool) -> trimesh.Trimesh:
    """A watertight tube through the cross-sections (capped at both ends unless closed)."""
    k = SECTION_POINTS
    vertices = np.vstack(sections)
    faces = []
    count = len(sections)
    for i in range(count if closed else count - 1):
        j = (i + 1) % count
        for m in range(k):
            a, b = i * k + m, i * k + (m + 1) % k
            c, d = j * k + (m + 1) % k, j * k + m
            faces += [[a, b, c], [a, c, d]]
    if not closed:
        caps = [vertices[:k].mean(axis=0), vertices[-k:].mean(axis=0)]
        first, last = len(vertices), len(vertices) + 1
        vertices = np.vstack([vertices, caps])
        end = (count - 1) * k
        for m in range(k):
            faces.append([first, (m + 1) % k, m])
            faces.append([last, end + m, end + (m + 1) % k])
    mesh = trimesh.Trimesh(vertices, np.array(faces), process=True)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _body_pieces(params: MugParams) -> list[trimesh.Trimesh]:
    """The wall as WALL_SEGMENTS wedges (outer and inner surfaces as chords) and the bottom as one prism."""
    h, t = params.height_m, params.wall_m
    r_out = np.array([params.radius_bottom_m, params.radius_top_m])
    r_in = r_out - t
    r_in_floor = float(params.outer_radius(params.bottom_m)) - t
    theta = np.linspace(0.0, 2 * np.pi, WALL_SEGMENTS + 1)
    pieces = []
    for t0, t1 in zip(theta[:-1], theta[1:]):
        points = []
        for angle in (t0, t1):
            c, s = np.cos(angle), np.sin(angle)
            for r, z in ((r_out[0], 0.0), (r_out[1], h), (r_in[0], 0.0), (r_in[1], h)):
                points.append([r * c, r * s, z])
        pieces.append(hull(np.array(points)))
    ring = np.column_stack([np.cos(theta[:-1]), np.sin(theta[:-1])])
    floor = [np.column_stack([r_in[0] * ring, np.zeros(WALL_SEGMENTS)]), np.column_stack([r_in_floor * ring, np.full(WALL_SEGMENTS, params.bottom_m)])]
    pieces.append(hull(np.vstack(floor)))
    return pieces


def _body_mesh(params: MugParams) -> trimesh.Trimesh:
    """The cup as a solid of revolution (smooth visual mesh)."""
    h, t, tb = params.height_m, params.wall_m, params.bottom_m
    profile = np.array(
        [
            [0.0, 0.0],
            [params.radius_bottom_m, 0.0],
            [params.radius_top_m, h],
            [params.radius_top_m - t, h],
            [float(params.outer_radius(tb)) - t, tb],
            [0.0, tb],
        ]
    )
    return trimesh.creation.revolve(profile, sections=64)


def build(params: MugParams, name: str, color: tuple[float, float, float, float]) -> GeneratedInstance:
    """Meshes, convex pieces, keypoints and mass of one mug."""
    sections, closed = _handle_sections(params)
    handle_pieces = [hull(np.vstack([a, b])) for a, b in zip(sections, sections[1:] + (sections[:1] if closed else []))]
    visual = trimesh.boolean.union([_body_mesh(params), _tube_mesh(sections, closed)], engine="manifold")
    _, hole_center, _ = _inner_edge(params)
    keypoints = {
        "top_center": np.array([0.0, 0.0, params.height_m]),
        "bottom_center": np.zeros(3),
        "handle_center": np.array([hole_center[0], 0.0, hole_center[1]]),
    }
    return GeneratedInstance(
        category="mug",
        name=name,
        visual=visual,
        pieces=tuple(_body_pieces(params) + handle_pieces),
        keypoints_O=keypoints,
        mass_kg=float(visual.volume * params.density_kg_m3),
        color=color,
        tags=("small",) if params.small else ("regular",),
        params=asdict(params),
    )


def make(split: Split, index: int) -> GeneratedInstance:
    """Mug `index` of `split`, in memory."""
    return sampled_instance("mug", split, index, sample_params, build)


def generate(split: Split, index: int, out_dir: Path) -> Path:
    """Write mug `index` of `split` as an asset directory under `out_dir`; returns that directory."""
    return write_instance(make(split, index), Path(out_dir))


CATEGORY = Category(name="mug", keypoint_names=KEYPOINT_NAMES, generate=generate, description="procedural mugs")
