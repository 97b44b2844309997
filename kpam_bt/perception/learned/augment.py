"""Training-time augmentation that keeps the geometry: colour gains and offsets, depth dropout, mask edges.

No image flips for keypoints (a flip swaps handedness: a left shoe becomes a right one).
"""

from __future__ import annotations

import cv2
import numpy as np

COLOUR_GAIN = 0.15  # per-channel gain in 1 +- this
COLOUR_OFFSET = 12.0  # per-image brightness offset in +- this [0-255]
DEPTH_DROPOUT_MAX = 0.04  # fraction of pixels whose depth reading is removed
MASK_EDGE_PROBABILITY = 0.25  # each of: erode one pixel, dilate one pixel


def colour_jitter(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    gain = 1.0 + rng.uniform(-COLOUR_GAIN, COLOUR_GAIN, 3)
    offset = rng.uniform(-COLOUR_OFFSET, COLOUR_OFFSET)
    return np.clip(rgb.astype(np.float32) * gain + offset, 0, 255).astype(np.uint8)


def depth_dropout(depth_m: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    drop = rng.random(depth_m.shape) < rng.uniform(0.0, DEPTH_DROPOUT_MAX)
    return np.where(drop, np.float32(0.0), depth_m).astype(np.float32)


def mask_edges(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The mask eroded or dilated by one pixel now and then, as a segmenter's edge errors (never emptied)."""
    kernel = np.ones((3, 3), np.uint8)
    draw = rng.random()
    if draw < MASK_EDGE_PROBABILITY:
        eroded = cv2.erode(mask.astype(np.uint8), kernel).astype(bool)
        return eroded if eroded.sum() >= 20 else mask
    if draw < 2 * MASK_EDGE_PROBABILITY:
        return cv2.dilate(mask.astype(np.uint8), kernel).astype(bool)
    return mask
