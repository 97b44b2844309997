"""The on-disk format of labelled RGB-D frames (docs/perception.md describes it for users).

A dataset is a folder:

    DIR/manifest.json          what was generated, how, and which shards are complete
    DIR/shard_00000.npz        FRAMES_PER_SHARD frames each (the last one may hold fewer)
    ...

Every frame is stored at the network resolution (NETWORK_SIZE, 320 x 240): a wrist capture as
the trials take it, a fixed-camera capture (640 x 480 in the trials) reduced by
`at_network_resolution`, the same function the networks' inputs go through at run time. One
shard is a numpy ``.npz`` (no pickles: every array is numeric or fixed-width unicode) holding,
for F frames, H x W pixels and the category's P keypoints:

    rgb             (F, H, W, 3) uint8
    depth_mm        (F, H, W)    uint16   sensed depth (the cell's noise model) in mm, 0 = no reading
    K               (F, 3, 3)    float64  intrinsics at this resolution
    X_WC            (F, 4, 4)    float64  camera pose (OpenCV convention, kpam_bt/world/camera.py)
    semantic        (F, H, W)    uint8    0 background, else CATEGORY_IDS[category] of the object there
    target          (F, H, W)    bool     the labelled object's pixels (instance mask)
    keypoints_C     (F, P, 3)    float32  the labelled object's keypoints in the camera frame [m]
    keypoints_uv    (F, P, 2)    float32  their pixels (u, v) at this resolution
    keypoint_state  (F, P)       uint8    KEYPOINT_STATES index: visible, occluded, out_of_view
    view            (F,)         uint8    VIEW_KINDS index
    pose            (F,)         uint8    POSE_KINDS index (how the object came to rest)
    instance        (F,)         int32    the labelled object's instance index in the split
    scene           (F,)         int32    the scene index (frames of one scene share the object's pose)

The manifest's ``shards`` list holds only shards written completely (each one is written to a
temporary name and renamed); its sha256 lets a reader check the bytes.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kpam_bt.errors import UserInputError

FORMAT = "kpam_bt-frames"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
FRAMES_PER_SHARD = 64
NETWORK_SIZE = (320, 240)  # (width, height) of every stored frame and of the networks' full-image input
CATEGORY_IDS: dict[str, int] = {"mug": 1, "shoe": 2}
KEYPOINT_STATES = ("visible", "occluded", "out_of_view")
VIEW_KINDS = ("wrist_perceive", "wrist_viewpoint", "fixed_in_hand")
POSE_KINDS = ("upright", "lying", "any")
ARRAYS: dict[str, str] = {
    "rgb": "uint8",
    "depth_mm": "uint16",
    "K": "float64",
    "X_WC": "float64",
    "semantic": "uint8",
    "target": "bool",
    "keypoints_C": "float32",
    "keypoints_uv": "float32",
    "keypoint_state": "uint8",
    "view": "uint8",
    "pose": "uint8",
    "instance": "int32",
    "scene": "int32",
}


class DatasetError(UserInputError):
    """A dataset folder that is missing, incomplete, of another format or whose bytes do not match."""


def shard_name(index: int) -> str:
    return f"shard_{index:05d}.npz"


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        for block in iter(lambda: file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def at_network_resolution(rgb: np.ndarray, depth_m: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An RGB-D image (H x W x 3 uint8, H x W metres, 0 = invalid) and its K, reduced to NETWORK_SIZE.

    The size must be an integer multiple s of NETWORK_SIZE (1 passes through). RGB is averaged over
    each s x s block; depth takes the block's centre-most pixel (no mixing across depth edges, an
    invalid reading stays 0); K scales so that pixel centres stay at integers:
    f' = f / s, c' = (c + 0.5) / s - 0.5.
    """
    width, height = NETWORK_SIZE
    s = rgb.shape[1] // width
    if s < 1 or rgb.shape[1] != s * width or rgb.shape[0] != s * height or depth_m.shape != rgb.shape[:2]:
        raise ValueError(f"image {rgb.shape[1]}x{rgb.shape[0]} is not a multiple of {width}x{height}")
    if s == 1:
        return rgb, depth_m, np.asarray(K, float)
    # The block mean rounded half to even, in integers (as np.round of the float mean, ~50x faster).
    total = np.zeros((height, width, 3), np.uint16)  # s <= 16: s^2 * 255 fits
    for i in range(s):
        for j in range(s):
            total += rgb[i::s, j::s]
    n = s * s
    quotient, remainder = np.divmod(total, n)
    round_up = (2 * remainder > n) | ((2 * remainder == n) & (quotient % 2 == 1))
    small_rgb = (quotient + round_up).astype(np.uint8)
    small_depth = np.ascontiguousarray(depth_m[s // 2 :: s, s // 2 :: s])
    K_small = np.asarray(K, float).copy()
    K_small[0, 0] /= s
    K_small[1, 1] /= s
    K_small[0, 2] = (K_small[0, 2] + 0.5) / s - 0.5
    K_small[1, 2] = (K_small[1, 2] + 0.5) / s - 0.5
    return small_rgb, small_depth, K_small


def depth_to_mm(depth_m: np.ndarray) -> np.ndarray:
    return np.clip(np.round(np.nan_to_num(depth_m) * 1000.0), 0, 65535).astype(np.uint16)


def depth_from_mm(depth_mm: np.ndarray) -> np.ndarray:
    return depth_mm.astype(np.float32) / 1000.0


def write_shard(path: Path, arrays: Mapping[str, np.ndarray]) -> str:
    """Write one shard atomically (temporary file, then rename); returns its sha256."""
    missing = sorted(set(ARRAYS) - set(arrays))
    if missing:
        raise ValueError(f"shard lacks arrays {missing}")
    path = Path(path)
    handle, temporary = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".npz", dir=path.parent)
    os.close(handle)
    try:
        np.savez_compressed(temporary, **{name: np.asarray(arrays[name], ARRAYS[name]) for name in ARRAYS})
        digest = sha256_of(Path(temporary))
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    return digest


def write_manifest(directory: Path, manifest: Mapping[str, Any]) -> None:
    """Write manifest.json atomically."""
    directory = Path(directory)
    handle, temporary = tempfile.mkstemp(prefix=".manifest.", suffix=".json", dir=directory)
    with os.fdopen(handle, "w") as file:
        json.dump(manifest, file, indent=1)
    os.replace(temporary, directory / MANIFEST)


def read_manifest(directory: str | Path) -> dict[str, Any]:
    """The manifest of a dataset folder; DatasetError naming the file when it is missing or not this format."""
    path = Path(directory) / MANIFEST
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise DatasetError(f"{path}: no such file (a dataset folder from `kpam-bt data generate` holds one)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise DatasetError(f"{path}: not a readable manifest ({error})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise DatasetError(f"{path}: format: not a '{FORMAT}' manifest")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise DatasetError(f"{path}: format_version: {manifest.get('format_version')!r}, this code reads {FORMAT_VERSION}")
    return manifest


@dataclass(frozen=True, eq=False)
class Shard:
    """One shard's arrays (see the module docstring), loaded in full."""

    path: Path
    arrays: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.arrays["view"])


def iter_shards(directory: str | Path, verify: bool = False) -> Iterator[Shard]:
    """The complete shards of a dataset, in order; with verify, each one's sha256 is checked first."""
    directory = Path(directory)
    manifest = read_manifest(directory)
    for entry in manifest["shards"]:
        path = directory / entry["file"]
        if not path.is_file():
            raise DatasetError(f"{path}: listed in {directory / MANIFEST} but missing")
        if verify and sha256_of(path) != entry["sha256"]:
            raise DatasetError(f"{path}: sha256 differs from the manifest's (the file changed or is corrupt)")
        with np.load(path, allow_pickle=False) as data:
            yield Shard(path, {name: data[name] for name in ARRAYS})
