"""Procedural shoes with exact keypoints.

Keypoints (object frame O, metres), p1..p6 as in the kPAM paper:

- p1 ``toe_bottom``: front tip of the sole (raised by the toe spring).
- p2 ``ball_bottom``: sole bottom on the centre line under the ball of the foot (x = 0.72 L).
- p3 ``arch_bottom``: sole bottom on the centre line under the arch (x = 0.42 L).
- p4 ``heel_bottom``: back of the sole, on its bottom; the origin of O.
- p5 ``heel_top``: top of the heel counter at the back of the opening, in the middle of the wall
  (a parallel gripper closing along x there pinches the wall).
- p6 ``toe_top``: top of the toe box, on the centre line at x = 0.85 L.

Frame O: +x from heel to toe, +z up, the sole's bottom on the plane z = 0, y to the shoe's left;
origin at the back end of the sole's bottom (``heel_bottom``). L is the sole length.

Styles: ``sneaker``, ``boot`` (a tall shaft closed in front), ``kids`` (16-21 cm) and ``flat``
(thin sole, low sides, a long opening). Built from convex pieces, exactly: the sole as slabs
between stations along x, the upper's wall as a ring of thin segments around the outline
(inset from the sole's edge), the toe box roof as a grid of arched shell pieces; the visual
mesh is their union.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import shapely
import trimesh
from scipy.interpolate import PchipInterpolator

from kpam_bt.world.objects.category import Category, Split
from kpam_bt.world.objects.instance import GeneratedInstance, instance_rng, sampled_instance, write_instance
from kpam_bt.world.objects.pieces import hull

KEYPOINT_NAMES = ("toe_bottom", "ball_bottom", "arch_bottom", "heel_bottom", "heel_top", "toe_top")
STYLES = ("sneaker", "boot", "kids", "flat")
BALL_X, ARCH_X, TOE_TOP_X = 0.72, 0.42, 0.85  # keypoint stations, fractions of the length
WALL_SEGMENTS = 24  # wall pieces around the outline
ROOF_ARCS = 4  # roof pieces across the foot per station interval
INSET_M = 0.003  # the upper's outer surface sits this far inside the sole's edge


@dataclass(frozen=True)
class ShoeParams:
    style: str
    length_m: float  # sole length L
    ball_width_m: float  # sole width at the ball
    heel_width_m: float
    arch_width_m: float
    sole_heel_m: float  # sole thickness at the heel
    sole_fore_m: float  # sole thickness under the forefoot
    toe_spring_m: float  # how far the sole's tip is lifted off the ground
    wall_m: float  # upper wall thickness
    collar_back_m: float  # heel counter top above the ground (boots: the shaft top)
    collar_dip_m: float  # how far the collar dips at the ankle
    throat_x_m: float  # front of the opening
    side_height_m: float  # height of the upper's sides under the roof, above the sole top
    instep_rise_m: float  # roof top above the side walls at the throat
    toe_rise_m: float  # roof top above the side walls at the toe box (x = 0.85 L)
    density_kg_m3: float


_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "sneaker": dict(length=(0.24, 0.31), ball=(0.36, 0.40), sole_heel=(0.025, 0.035), sole_fore=(0.015, 0.022),
                    spring=(0.006, 0.012), collar=(0.065, 0.085), dip=(0.010, 0.020), throat=(0.50, 0.58),
                    side=(0.025, 0.035), instep_rise=(0.035, 0.050), toe_rise=(0.012, 0.022), density=(550, 700)),
    "boot": dict(length=(0.25, 0.31), ball=(0.36, 0.40), sole_heel=(0.025, 0.040), sole_fore=(0.015, 0.025),
                 spring=(0.003, 0.008), collar=(0.14, 0.24), dip=(0.0, 0.005), throat=(0.38, 0.45),
                 side=(0.030, 0.040), instep_rise=(0.035, 0.050), toe_rise=(0.012, 0.022), density=(500, 650)),
    "kids": dict(length=(0.16, 0.21), ball=(0.38, 0.42), sole_heel=(0.018, 0.025), sole_fore=(0.012, 0.016),
                 spring=(0.004, 0.008), collar=(0.050, 0.065), dip=(0.005, 0.012), throat=(0.50, 0.58),
                 side=(0.020, 0.028), instep_rise=(0.025, 0.035), toe_rise=(0.010, 0.016), density=(650, 800)),
    "flat": dict(length=(0.22, 0.27), ball=(0.33, 0.37), sole_heel=(0.008, 0.014), sole_fore=(0.006, 0.009),
                 spring=(0.001, 0.004), collar=(0.040, 0.055), dip=(0.003, 0.010), throat=(0.60, 0.68),
                 side=(0.018, 0.025), instep_rise=(0.012, 0.020), toe_rise=(0.008, 0.014), density=(800, 1000)),
}


def sample_params(split: Split, index: int) -> ShoeParams:
    """The parameters of shoe `index` of `split` (deterministic; train and test use separate streams)."""
    rng = instance_rng("shoe", split, index)
    style = STYLES[rng.integers(len(STYLES))]
    r = {key: rng.uniform(*bounds) for key, bounds in _RANGES[style].items()}
    length = r["length"]
    ball = r["ball"] * length
    return ShoeParams(
        style=style,
        length_m=length,
        ball_width_m=ball,
        heel_width_m=ball * rng.uniform(0.66, 0.78),
        arch_width_m=ball * rng.uniform(0.72, 0.86),
        sole_heel_m=r["sole_heel"],
        sole_fore_m=min(r["sole_fore"], r["sole_heel"]),
        toe_spring_m=r["spring"],
        wall_m=rng.uniform(0.003, 0.006),
        collar_back_m=r["collar"],
        collar_dip_m=r["dip"],
        throat_x_m=r["throat"] * length,
        side_height_m=r["side"],
        instep_rise_m=r["instep_rise"],
        toe_rise_m=r["toe_rise"],
        density_kg_m3=r["density"],
    )


class _Profile:
    """Outline and heights of one shoe, as functions of x along the sole."""

    def __init__(self, params: ShoeParams):
        self.params = params
        L = params.length_m
        self.heel_r = params.heel_width_m / 2
        self.toe_start = 0.84 * L
        self._width = PchipInterpolator(
            [self.heel_r, ARCH_X * L, BALL_X * L, self.toe_start],
            [params.heel_width_m / 2, params.arch_width_m / 2, params.ball_width_m / 2, 0.44 * params.ball_width_m],
        )

    def half_width(self, x: float) -> float:
        L = self.params.length_m
        if x <= self.heel_r:
            return self.heel_r * np.sqrt(max(0.0, 1 - ((self.heel_r - x) / self.heel_r) ** 2))
        if x >= self.toe_start:
            return float(self._width(self.toe_start)) * np.sqrt(max(0.0, 1 - ((x - self.toe_start) / (L - self.toe_start)) ** 2))
        return float(self._width(x))

    def sole_bottom(self, x: float) -> float:
        L, ball = self.params.length_m, BALL_X * self.params.length_m
        return 0.0 if x <= ball else self.params.toe_spring_m * ((x - ball) / (L - ball)) ** 2

    def sole_top(self, x: float) -> float:
        L, p = self.params.length_m, self.params
        thickness = float(np.interp(x, [0.0, 0.3 * L, 0.65 * L, L], [p.sole_heel_m, p.sole_heel_m, p.sole_fore_m, p.sole_fore_m]))
        return self.sole_bottom(x) + thickness

    def side_top(self, x: float) -> float:
        """Top of the upper's side wall where the roof covers it."""
        return self.sole_top(x) + self.params.side_height_m

    def collar(self, x: float) -> float:
        """Top of the wall around the opening (x < throat)."""
        p = self.params
        if p.style == "boot":
            return p.collar_back_m
        return float(np.interp(x, [0.0, 0.22 * p.length_m, p.throat_x_m], [p.collar_back_m, p.collar_back_m - p.collar_dip_m, self.side_top(p.throat_x_m)]))

    def crown(self, x: float) -> float:
        """Top of the roof on the centre line (x >= throat)."""
        p, L = self.params, self.params.length_m
        rise = np.interp(x, [p.throat_x_m, TOE_TOP_X * L, L - INSET_M], [p.instep_rise_m, p.toe_rise_m, 0.004])
        return self.side_top(x) + float(rise)


def _sole_stations(profile: _Profile) -> np.ndarray:
    L, r = profile.params.length_m, profile.heel_r
    heel = r * (1 - np.cos(np.linspace(0, np.pi / 2, 4)))
    middle = np.linspace(r, profile.toe_start, 6)[1:]
    toe = profile.toe_start + (L - profile.toe_start) * np.sin(np.linspace(0, np.pi / 2, 4))[1:]
    return np.concatenate([heel, middle, toe, [ARCH_X * L, BALL_X * L]]).round(9)


def _sole_pieces(profile: _Profile) -> list[trimesh.Trimesh]:
    stations = np.unique(_sole_stations(profile))
    pieces = []
    for x0, x1 in zip(stations[:-1], stations[1:]):
        points = []
        for x in (x0, x1):
            w = profile.half_width(x)
            for y in (-w, w):
                points += [[x, y, profile.sole_bottom(x)], [x, y, profile.sole_top(x)]]
        pieces.append(hull(np.array(points)))
    return pieces


def _upper_outline(profile: _Profile) -> shapely.Polygon:
    """The upper's outer surface seen from above: the sole outline moved INSET_M inwards."""
    xs = np.unique(np.concatenate([_sole_stations(profile), np.linspace(0, profile.params.length_m, 80)]))
    left = [(x, profile.half_width(x)) for x in xs]
    right = [(x, -profile.half_width(x)) for x in xs[::-1]]
    shrunk = shapely.Polygon(left + right).buffer(-INSET_M, quad_segs=16)
    return max(getattr(shrunk, "geoms", [shrunk]), key=lambda part: part.area)  # a toe sliver may split off


def _wall_ring(profile: _Profile, outline: shapely.Polygon) -> tuple[np.ndarray, np.ndarray]:
    """WALL_SEGMENTS points on the upper's outer surface (counter-clockwise from above, starting at the
    back on the centre line) and the matching inner-surface points one wall thickness inwards."""
    ring = shapely.LineString(outline.exterior.coords)
    start = ring.project(shapely.Point(INSET_M, 0.0))
    distances = (start + np.linspace(0.0, ring.length, WALL_SEGMENTS, endpoint=False)) % ring.length
    outer = np.array([ring.interpolate(d).coords[0] for d in distances])
    outer[0] = ring.interpolate(start).coords[0]
    step = 1e-4
    ahead = np.array([ring.interpolate((d + step) % ring.length).coords[0] for d in distances])
    behind = np.array([ring.interpolate((d - step) % ring.length).coords[0] for d in distances])
    tangent = ahead - behind
    normal = np.column_stack([tangent[:, 1], -tangent[:, 0]])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    if not outline.contains(shapely.Point(*(outer[5] - 0.001 * normal[5]))):
        normal = -normal  # keep the normals pointing out of the shoe
    return outer, outer - profile.params.wall_m * normal


def _wall_top(profile: _Profile, x: float) -> float:
    return profile.collar(x) if x < profile.params.throat_x_m else profile.side_top(x)


def _wall_pieces(profile: _Profile, outer: np.ndarray, inner: np.ndarray) -> list[trimesh.Trimesh]:
    pieces = []
    n = len(outer)
    for j in range(n):
        k = (j + 1) % n
        points = []
        for p2 in (outer[j], outer[k], inner[j], inner[k]):
            x = float(p2[0])
            points += [[*p2, profile.sole_top(x) - 0.003], [*p2, _wall_top(profile, x)]]
        pieces.append(hull(np.array(points)))
    return pieces


def _roof_stations(profile: _Profile) -> np.ndarray:
    p, L = profile.params, profile.params.length_m
    tip = L - INSET_M
    return np.array([p.throat_x_m, (p.throat_x_m + TOE_TOP_X * L) / 2, TOE_TOP_X * L, (TOE_TOP_X * L + tip) / 2, tip - 0.006])


def _outline_half_width(outline: shapely.Polygon, x: float) -> float:
    """Half the upper's outer width at station x."""
    section = outline.intersection(shapely.LineString([(x, -1.0), (x, 1.0)]))
    return (section.bounds[3] - section.bounds[1]) / 2


def _roof_arch(profile: _Profile, outline: shapely.Polygon, x: float) -> np.ndarray:
    """Outer-surface points of the roof across the foot at station x: ROOF_ARCS + 1 points, left to right."""
    half = _outline_half_width(outline, x)
    side, crown = profile.side_top(x), profile.crown(x)
    s = np.linspace(-1.0, 1.0, ROOF_ARCS + 1)
    z = side + (crown - side) * (1 - np.abs(s) ** 2.5) ** (1 / 2.5)
    return np.column_stack([np.full_like(s, x), half * s, z])


def _roof_pieces(profile: _Profile, outline: shapely.Polygon) -> list[trimesh.Trimesh]:
    arches = [_roof_arch(profile, outline, x) for x in _roof_stations(profile)]
    down = np.array([0.0, 0.0, profile.params.wall_m])
    pieces = []
    for a, b in zip(arches[:-1], arches[1:]):
        for i in range(ROOF_ARCS):
            outer = np.array([a[i], a[i + 1], b[i], b[i + 1]])
            pieces.append(hull(np.vstack([outer, outer - down])))
    return pieces


def _shaft_front(profile: _Profile, outline: shapely.Polygon) -> list[trimesh.Trimesh]:
    """A boot's shaft closed in front: a plate across the throat from the roof's sides to the shaft top."""
    p = profile.params
    if p.style != "boot":
        return []
    x1 = p.throat_x_m
    half = _outline_half_width(outline, x1)
    points = [[x, y, z] for x in (x1 - p.wall_m, x1) for y in (-half, half) for z in (profile.side_top(x1), p.collar_back_m)]
    return [hull(np.array(points))]


def build(params: ShoeParams, name: str, color: tuple[float, float, float, float]) -> GeneratedInstance:
    """Convex pieces, their union as the visual mesh, keypoints and mass of one shoe."""
    profile = _Profile(params)
    outline = _upper_outline(profile)
    outer, inner = _wall_ring(profile, outline)
    pieces = _sole_pieces(profile) + _wall_pieces(profile, outer, inner) + _roof_pieces(profile, outline) + _shaft_front(profile, outline)
    visual = trimesh.boolean.union(pieces, engine="manifold")
    L = params.length_m
    heel_mid = (outer[0] + inner[0]) / 2
    keypoints = {
        "toe_bottom": np.array([L, 0.0, profile.sole_bottom(L)]),
        "ball_bottom": np.array([BALL_X * L, 0.0, 0.0]),
        "arch_bottom": np.array([ARCH_X * L, 0.0, 0.0]),
        "heel_bottom": np.zeros(3),
        "heel_top": np.array([heel_mid[0], 0.0, params.collar_back_m]),
        "toe_top": np.array([TOE_TOP_X * L, 0.0, profile.crown(TOE_TOP_X * L)]),
    }
    return GeneratedInstance(
        category="shoe",
        name=name,
        visual=visual,
        pieces=tuple(pieces),
        keypoints_O=keypoints,
        mass_kg=float(visual.volume * params.density_kg_m3),
        color=color,
        tags=(params.style,),
        params=asdict(params),
    )


def make(split: Split, index: int) -> GeneratedInstance:
    """Shoe `index` of `split`, in memory."""
    return sampled_instance("shoe", split, index, sample_params, build)


def generate(split: Split, index: int, out_dir: Path) -> Path:
    """Write shoe `index` of `split` as an asset directory under `out_dir`; returns that directory."""
    return write_instance(make(split, index), Path(out_dir))


CATEGORY = Category(name="shoe", keypoint_names=KEYPOINT_NAMES, generate=generate, description="procedural shoes")
