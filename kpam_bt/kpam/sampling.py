"""Random world-frame keypoint sets, mug- and shoe-like, for solver tests and the benchmark.

Sizes span the procedural categories' ranges (kpam_bt.world.objects.mug and .shoe: kids' and
espresso mugs to large ones, kids' shoes to boots); each set is placed at a uniformly random
orientation and a random position over the table, and perturbed by detection noise, so the
solver sees what a keypoint detector hands it rather than an exactly rigid template.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from kpam_bt.errors import UserInputError, choices

NOISE_M = 0.003  # per-coordinate detection noise (standard deviation)


def mug_keypoints_O(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """A mug in its own frame: origin at bottom_center, +z up the axis, handle along +x."""
    radius, height = rng.uniform(0.028, 0.050), rng.uniform(0.060, 0.120)
    hole_width, hole_z = rng.uniform(0.014, 0.050), rng.uniform(0.3, 0.7) * height
    return {
        "bottom_center": np.zeros(3),
        "top_center": np.array([0.0, 0.0, height]),
        "handle_center": np.array([radius + hole_width / 2, 0.0, hole_z]),
    }


def shoe_keypoints_O(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """A shoe in its own frame: origin at heel_bottom, +x to the toe, sole on z = 0."""
    length = rng.uniform(0.16, 0.31)
    return {
        "toe_bottom": np.array([length, 0.0, rng.uniform(0.001, 0.012)]),
        "ball_bottom": np.array([0.72 * length, 0.0, 0.0]),
        "arch_bottom": np.array([0.42 * length, 0.0, 0.0]),
        "heel_bottom": np.zeros(3),
        "heel_top": np.array([rng.uniform(0.008, 0.030), 0.0, rng.uniform(0.040, 0.240)]),
        "toe_top": np.array([0.85 * length, 0.0, rng.uniform(0.035, 0.075)]),
    }


SAMPLERS = {"mug": mug_keypoints_O, "shoe": shoe_keypoints_O}


def random_keypoints_W(category: str, rng: np.random.Generator, noise_m: float = NOISE_M) -> dict[str, np.ndarray]:
    """One keypoint set of `category` at a random pose over the table, with detection noise."""
    if category not in SAMPLERS:
        raise UserInputError(f"no keypoint sampler for category '{category}' {choices(SAMPLERS)}")
    keypoints_O = SAMPLERS[category](rng)
    R_WO = Rotation.random(random_state=rng).as_matrix()
    p_WO = rng.uniform([0.25, -0.35, 0.02], [0.70, 0.35, 0.35])
    return {name: R_WO @ p + p_WO + rng.normal(0.0, noise_m, 3) for name, p in keypoints_O.items()}
