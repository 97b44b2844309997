"""Training data in memory: frames from `kpam-bt data generate` folders, split by instance.

HOLDOUT_FRACTION of the training instances (by instance index, the same for every seed) are held
out: they measure validation error and fit the confidence calibration, and no step trains on them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kpam_bt.perception.data.format import CATEGORY_IDS, DatasetError, depth_from_mm, iter_shards, read_manifest
from kpam_bt.perception.learned.inputs import Frame, mask_statistics, masked_centroid_C, segmenter_frame

HOLDOUT_FRACTION = 0.15
SPLIT_SEED = 20261217  # fixed: the held-out instances do not change with the training seed
STORE_SCALE = 1.8  # a keypoint sample keeps the window STORE_SCALE x its mask box (crop jitter stays inside)
CLASSES = ("background", *sorted(CATEGORY_IDS, key=CATEGORY_IDS.get))


def class_of_semantic(semantic: np.ndarray) -> np.ndarray:
    """The class index (CLASSES order) of each semantic id."""
    lookup = np.zeros(256, np.uint8)
    for index, name in enumerate(CLASSES[1:], start=1):
        lookup[CATEGORY_IDS[name]] = index
    return lookup[semantic]


def dataset_summary(data_dirs: Sequence[str | Path]) -> list[dict]:
    """What the card records of each folder: path, category, split, seed, count, generator version."""
    summary = []
    for directory in data_dirs:
        manifest = read_manifest(directory)
        summary.append(
            {
                "dir": str(directory),
                "category": manifest.get("category"),
                "split": manifest.get("split"),
                "seed": manifest.get("seed"),
                "count": manifest.get("count"),
                "frames": int(sum(entry.get("frames", 0) for entry in manifest.get("shards", []))),
                "generator_version": manifest.get("generator_version"),
            }
        )
    return summary


def check_datasets(data_dirs: Sequence[str | Path], category: str | None) -> list[dict]:
    """The folders' summaries; DatasetError for a test split, another category, or no complete shard."""
    summary = dataset_summary(data_dirs)
    problems = []
    for entry in summary:
        where = f"{Path(entry['dir']) / 'manifest.json'}"
        if entry["split"] not in (None, "train"):
            problems.append(f"{where}: split '{entry['split']}': training reads only train-split data")
        if category is not None and entry["category"] != category:
            problems.append(f"{where}: category '{entry['category']}', training keypoints for '{category}'")
        if entry["category"] not in CATEGORY_IDS:
            problems.append(f"{where}: category {entry['category']!r} is none of {sorted(CATEGORY_IDS)}")
    if problems:
        raise DatasetError(problems)
    return summary


def holdout_instances(instances: np.ndarray) -> set[int]:
    """The held-out instance indices: a fixed random HOLDOUT_FRACTION of the distinct ones (at least one of two)."""
    distinct = np.unique(instances)
    if len(distinct) < 2:
        return set()
    count = max(1, int(round(HOLDOUT_FRACTION * len(distinct))))
    return set(np.random.default_rng(SPLIT_SEED).permutation(distinct)[:count].tolist())


@dataclass(frozen=True, eq=False)
class SegmentationFrames:
    """Frames for the segmenter: `frames` at its input resolution with `labels` (N, h, w) class indices;
    `full_labels` row -> (H, W) at the network resolution, of held-out rows (validation IoU); `held_out` (N,) bool."""

    frames: list[Frame]
    labels: np.ndarray
    full_labels: dict[int, np.ndarray]
    held_out: np.ndarray


def load_segmentation_frames(data_dirs: Sequence[str | Path]) -> SegmentationFrames:
    frames, labels, full, held, instance_keys = [], [], [], [], []
    for directory in data_dirs:
        category = read_manifest(directory)["category"]
        for shard in iter_shards(directory):
            a = shard.arrays
            for i in range(len(shard)):
                frame = Frame(a["rgb"][i], depth_from_mm(a["depth_mm"][i]), a["K"][i], a["X_WC"][i])
                classes = class_of_semantic(a["semantic"][i])
                small = segmenter_frame(frame)
                frames.append(small)
                labels.append(classes[1::2, 1::2][: small.depth_m.shape[0], : small.depth_m.shape[1]])
                full.append(classes)
                instance_keys.append((category, int(a["instance"][i])))
    held = np.zeros(len(frames), bool)
    for category in {c for c, _ in instance_keys}:
        rows = np.array([k for k, (c, _) in enumerate(instance_keys) if c == category])
        out = holdout_instances(np.array([instance_keys[k][1] for k in rows]))
        held[rows] = [instance_keys[k][1] in out for k in rows]
    if not frames:
        raise DatasetError(f"{', '.join(map(str, data_dirs))}: no frames")
    return SegmentationFrames(frames, np.stack(labels), {r: full[r] for r in np.flatnonzero(held)}, held)


@dataclass(frozen=True, eq=False)
class KeypointSample:
    """One labelled object view, kept as the window around it (frame K shifted to the window).

    keypoints_rel: (P, 3) the keypoints minus the masked points' centroid, camera frame [m];
    keypoints_uv: (P, 2) in window pixels; mask_pixels, border_fraction: inputs.mask_statistics of the
    full frame's mask; instance, pose, view as stored.
    """

    frame: Frame
    mask: np.ndarray
    centroid_C: np.ndarray
    keypoints_rel: np.ndarray
    keypoints_uv: np.ndarray
    mask_pixels: int
    border_fraction: float
    instance: int
    pose: int
    view: int


def load_keypoint_samples(data_dirs: Sequence[str | Path]) -> list[KeypointSample]:
    samples = []
    for directory in data_dirs:
        for shard in iter_shards(directory):
            a = shard.arrays
            for i in range(len(shard)):
                mask = a["target"][i]
                depth = depth_from_mm(a["depth_mm"][i])
                if not np.any(mask & (depth > 0)):
                    continue
                frame = Frame(a["rgb"][i], depth, a["K"][i], a["X_WC"][i])
                samples.append(_window_sample(frame, mask, a, i))
    if not samples:
        raise DatasetError(f"{', '.join(map(str, data_dirs))}: no frame shows its object with valid depth")
    return samples


def _window_sample(frame: Frame, mask: np.ndarray, a: dict, i: int) -> KeypointSample:
    rows, cols = np.nonzero(mask)
    side = STORE_SCALE * max(cols.max() - cols.min() + 1, rows.max() - rows.min() + 1)
    height, width = mask.shape
    u_mid, v_mid = 0.5 * (cols.min() + cols.max() + 1), 0.5 * (rows.min() + rows.max() + 1)
    u0, v0 = max(int(u_mid - side / 2), 0), max(int(v_mid - side / 2), 0)
    u1, v1 = min(int(np.ceil(u_mid + side / 2)), width), min(int(np.ceil(v_mid + side / 2)), height)
    K = frame.K.copy()
    K[0, 2] -= u0
    K[1, 2] -= v0
    window = Frame(frame.rgb[v0:v1, u0:u1].copy(), frame.depth_m[v0:v1, u0:u1].copy(), K, frame.X_WC)
    centroid_C = masked_centroid_C(frame, mask)
    pixels, border = mask_statistics(mask)
    return KeypointSample(
        window,
        mask[v0:v1, u0:u1].copy(),
        centroid_C,
        a["keypoints_C"][i].astype(float) - centroid_C,
        a["keypoints_uv"][i].astype(float) - [u0, v0],
        pixels,
        border,
        int(a["instance"][i]),
        int(a["pose"][i]),
        int(a["view"][i]),
    )
