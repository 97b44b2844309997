"""Scoring one grasp candidate on a segmented point cloud (no mesh).

A candidate is a nominal grasp frame X_WG0 and a search window along its closing axis. The
evaluation, all in G:

1. The closing volume is the space the fingers sweep when they close from the full stroke:
   |x| <= pad_width / 2, -finger_length <= z <= tip, |y| <= max_opening / 2.
2. Its points, projected on y, are split into clusters wherever two neighbours are more than
   `min_gap_m` apart (a gap a finger fits in). The clusters that overlap the window
   |y| <= window_half_m are what the grasp closes on; their extent [y_lo, y_hi] (robust
   percentiles, so a few noisy points do not widen it) gives width_m = y_hi - y_lo, and G is
   moved along y to the middle of it. The fingers open to width_m + 2 * approach_clearance_m,
   capped by the stroke, and at least min_clearance_m must remain on each side.
3. Contacts: the points of those clusters inside the pads (|z| <= pad_depth / 2) within
   `contact_band_m` of y_hi (one finger) and of y_lo (the other). Each side needs
   `min_contact_points`; the antipodal quality is min over the sides of median |n . y_G|, i.e.
   the cosine of the angle between the closing axis and the surface normals at the contacts (the
   median, so that a few points of an edge in the band do not spoil a good contact).
4. Clearance: no more than `max_collision_points` points inside the fingers or the hand body,
   and every corner of those boxes above the table plane by `table_margin_m`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kpam_bt.motion.grasp_hand import HandGeometry, body_boxes, box_corners, count_inside
from kpam_bt.transforms import inv, make_X, transform_points


@dataclass(frozen=True)
class EvaluationConfig:
    min_gap_m: float = 0.02  # a gap in the closing volume a finger (and some clearance) fits in
    approach_clearance_m: float = 0.01  # open this much wider than the object on each side...
    min_clearance_m: float = 0.004  # ...or at least this much, where the stroke leaves no more
    extent_percentile: float = 2.0  # [%] robust extent of the grasped part along y
    contact_band_m: float = 0.006
    min_contact_points: int = 4
    min_normal_alignment: float = float(np.cos(np.deg2rad(35.0)))  # min mean |n . y_G| per side
    max_collision_points: int = 3  # tolerated outliers (depth noise) inside the hand's boxes
    table_margin_m: float = 0.005
    min_width_m: float = 0.002


@dataclass(frozen=True)
class Candidate:
    """A nominal grasp from a category strategy; `window_half_m` says what part to close on."""

    X_WG: np.ndarray
    kind: str
    window_half_m: float


@dataclass(frozen=True)
class Evaluation:
    """A candidate that passed every check, re-centred on the part it closes on."""

    X_WG: np.ndarray
    kind: str
    width_m: float
    opening_m: float
    normal_alignment: float  # min over the two contact sides of median |n . y_G|, in [0, 1]
    contact_points: int  # the smaller contact side's point count
    contacts_W: tuple[np.ndarray, np.ndarray]  # centroids of the two contact regions


def _clusters(y_sorted: np.ndarray, min_gap_m: float) -> list[tuple[int, int]]:
    """Index ranges [start, stop) of `y_sorted` separated by gaps wider than `min_gap_m`."""
    breaks = np.flatnonzero(np.diff(y_sorted) > min_gap_m) + 1
    starts = np.concatenate([[0], breaks])
    stops = np.concatenate([breaks, [len(y_sorted)]])
    return list(zip(starts.tolist(), stops.tolist()))


def evaluate_candidate(
    candidate: Candidate,
    points_W: np.ndarray,
    normals_W: np.ndarray,
    *,
    table_z_m: float,
    hand: HandGeometry,
    config: EvaluationConfig,
) -> Evaluation | None:
    """The candidate re-centred and measured, or None when any check fails (see the module doc)."""
    p_G = transform_points(inv(candidate.X_WG), points_W)
    in_closing = (
        (np.abs(p_G[:, 0]) <= hand.pad_width_m / 2)
        & (p_G[:, 2] >= -hand.finger_length_m)
        & (p_G[:, 2] <= hand.tip_z_m)
        & (np.abs(p_G[:, 1]) <= hand.max_opening_m / 2)
    )
    index = np.flatnonzero(in_closing)
    if len(index) < 2 * config.min_contact_points:
        return None
    order = index[np.argsort(p_G[index, 1])]
    y_sorted = p_G[order, 1]
    chosen = [
        order[start:stop]
        for start, stop in _clusters(y_sorted, config.min_gap_m)
        if y_sorted[stop - 1] >= -candidate.window_half_m and y_sorted[start] <= candidate.window_half_m
    ]
    if not chosen:
        return None
    grasped = np.concatenate(chosen)
    y_lo, y_hi = np.percentile(p_G[grasped, 1], [config.extent_percentile, 100.0 - config.extent_percentile])
    width_m = float(y_hi - y_lo)
    if not config.min_width_m <= width_m <= hand.max_opening_m - 2 * config.min_clearance_m:
        return None
    opening_m = min(width_m + 2 * config.approach_clearance_m, hand.max_opening_m)

    y_mid = (y_lo + y_hi) / 2
    X_WG = candidate.X_WG @ make_X(p=[0.0, y_mid, 0.0])
    p_G = p_G - np.array([0.0, y_mid, 0.0])
    half = width_m / 2
    in_pads = np.abs(p_G[grasped, 2]) <= hand.pad_depth_m / 2
    y_grasped = p_G[grasped, 1]
    sides = (
        grasped[in_pads & (y_grasped >= half - config.contact_band_m)],
        grasped[in_pads & (y_grasped <= -half + config.contact_band_m)],
    )
    if min(len(side) for side in sides) < config.min_contact_points:
        return None
    y_W = X_WG[:3, 1]
    alignment = min(float(np.median(np.abs(normals_W[side] @ y_W))) for side in sides)
    if not alignment >= config.min_normal_alignment:  # NaN normals (too few points) fail too
        return None

    boxes = body_boxes(hand, opening_m)
    if count_inside(p_G, boxes) > config.max_collision_points:
        return None
    lowest_z_W = transform_points(X_WG, box_corners(boxes))[:, 2].min()
    if lowest_z_W < table_z_m + config.table_margin_m:
        return None
    return Evaluation(
        X_WG=X_WG,
        kind=candidate.kind,
        width_m=width_m,
        opening_m=opening_m,
        normal_alignment=alignment,
        contact_points=min(len(side) for side in sides),
        contacts_W=(points_W[sides[0]].mean(axis=0), points_W[sides[1]].mean(axis=0)),
    )
