"""Network inputs from RGB-D frames: the one preparation that training and inference both call.

Every frame first goes to format.NETWORK_SIZE (320 x 240) with format.at_network_resolution, as the
stored training frames did. The robot knows the camera pose X_WC and the table plane (z = 0 in the
world), so the segmenter also sees each pixel's height above the table,

    h(u, v) = e_z . (R_WC z [(u - cx) / fx, (v - cy) / fy, 1] + t_WC).

The keypoint network sees a square crop around the object's mask: RGB, the mask, a valid-depth flag
and each pixel's camera-frame point minus the masked points' centroid c_C, in units of 1 / XYZ_SCALE_PER_M
metres. Crop pixels read their source pixel by nearest-neighbour lookup (no mixing across depth edges).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from kpam_bt.perception.data.format import NETWORK_SIZE, at_network_resolution
from kpam_bt.world.camera import Observation

NETWORK_WIDTH = NETWORK_SIZE[0]
RGB_MEAN = 0.5  # rgb / 255 - RGB_MEAN, for every network
DEPTH_OFFSET_M = 0.8  # the segmenter's depth channel is z - DEPTH_OFFSET_M [m]
HEIGHT_SCALE_PER_M = 10.0  # the segmenter's height channel, in decimetres
HEIGHT_CLIP_M = (-0.1, 0.6)
XYZ_SCALE_PER_M = 10.0  # crop points and keypoint targets in decimetres: an object spans about +-1
SEGMENTER_CHANNELS = 6  # rgb, depth, valid, height
SEGMENTER_STRIDE = 2  # the segmenter reads 160 x 120 (segmenter_frame)
BORDER_PIXELS = 2
CROP_SIZE = 64  # the keypoint network's input [pixels]
CROP_SCALE = 1.3  # the crop's side over the mask box's longer side
KEYPOINT_CHANNELS = 8  # rgb, mask, valid, xyz


@dataclass(frozen=True, eq=False)
class Frame:
    """One RGB-D frame at the network resolution: rgb HxWx3 uint8, depth_m HxW [m] (0 = invalid), K, X_WC."""

    rgb: np.ndarray
    depth_m: np.ndarray
    K: np.ndarray
    X_WC: np.ndarray


@dataclass(frozen=True)
class CropBox:
    """A square window of a frame: top-left corner (u0, v0) and side [network pixels], any of them fractional."""

    u0: float
    v0: float
    side: float

    def source_pixels(self, size: int) -> np.ndarray:
        """The frame coordinate of each of `size` crop pixel centres along one axis, from 0: (j + 0.5) side / size - 0.5."""
        return (np.arange(size) + 0.5) * self.side / size - 0.5


_LAST_FRAME: list[tuple[Observation, Frame]] = []  # the latest observation's frame: segmenter and detector share it


def network_frame(observation: Observation) -> Frame:
    """The observation at NETWORK_SIZE (a wrist capture passes through, the fixed camera's 640 x 480 halves).

    The latest observation's frame is kept, so the segmenter and then the detector of one look reduce it once.
    """
    if _LAST_FRAME and _LAST_FRAME[0][0] is observation:
        return _LAST_FRAME[0][1]
    depth = np.nan_to_num(np.asarray(observation.depth, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    rgb, depth_m, K = at_network_resolution(np.asarray(observation.rgb), depth, observation.K)
    frame = Frame(rgb, depth_m, K, np.asarray(observation.X_WC, float))
    _LAST_FRAME[:] = [(observation, frame)]
    return frame


def mask_at_network_resolution(mask: np.ndarray, frame: Frame) -> np.ndarray:
    """A mask at the observation's resolution reduced like its depth (each block's centre-most pixel)."""
    s = mask.shape[1] // frame.rgb.shape[1]
    return np.ascontiguousarray(np.asarray(mask, bool)[s // 2 :: s, s // 2 :: s])


def height_above_table(frame: Frame) -> np.ndarray:
    """h (H, W) [m] of each pixel's back-projected point above the table plane; 0 where depth is invalid."""
    height, width = frame.depth_m.shape
    K, X_WC = frame.K, frame.X_WC
    a = (np.arange(width, dtype=np.float32) - K[0, 2]) / K[0, 0]
    b = (np.arange(height, dtype=np.float32) - K[1, 2]) / K[1, 1]
    R = X_WC[2, :3].astype(np.float32)
    along = R[0] * a[None, :] + R[1] * b[:, None] + R[2]
    h = frame.depth_m * along + np.float32(X_WC[2, 3])
    return np.where(frame.depth_m > 0, h, 0.0).astype(np.float32)


def segmenter_input(frame: Frame) -> np.ndarray:
    """(SEGMENTER_CHANNELS, H, W) float32: rgb, depth - DEPTH_OFFSET_M, valid flag, scaled clipped height."""
    valid = frame.depth_m > 0
    rgb = frame.rgb.astype(np.float32).transpose(2, 0, 1) / 255.0 - RGB_MEAN
    depth = np.where(valid, frame.depth_m - DEPTH_OFFSET_M, 0.0)
    height = np.clip(height_above_table(frame), *HEIGHT_CLIP_M) * HEIGHT_SCALE_PER_M
    return np.concatenate([rgb, depth[None], valid[None], np.where(valid, height, 0.0)[None]]).astype(np.float32)


def mask_box(mask: np.ndarray, scale: float, shift: tuple[float, float] = (0.0, 0.0)) -> CropBox:
    """The square of side scale * max(box width, box height) centred on the mask's bounding box (+ shift * side)."""
    rows, cols = np.nonzero(mask)
    if len(rows) == 0:
        raise ValueError("empty mask")
    side = scale * max(cols.max() - cols.min() + 1, rows.max() - rows.min() + 1)
    u_mid = 0.5 * (cols.min() + cols.max() + 1) + shift[0] * side
    v_mid = 0.5 * (rows.min() + rows.max() + 1) + shift[1] * side
    return CropBox(u_mid - 0.5 * side, v_mid - 0.5 * side, float(side))


def masked_centroid_C(frame: Frame, mask: np.ndarray) -> np.ndarray:
    """c_C (3,) [m]: the mean camera-frame point of the mask's pixels with valid depth."""
    v, u = np.nonzero(mask & (frame.depth_m > 0))
    if len(v) == 0:
        raise ValueError("no pixel of the mask has valid depth")
    z = frame.depth_m[v, u].astype(float)
    K = frame.K
    return np.array([np.mean((u - K[0, 2]) * z / K[0, 0]), np.mean((v - K[1, 2]) * z / K[1, 1]), np.mean(z)])


def keypoint_input(frame: Frame, mask: np.ndarray, box: CropBox, centroid_C: np.ndarray, size: int) -> np.ndarray:
    """(KEYPOINT_CHANNELS, size, size) float32: rgb, mask, valid, (p_C - c_C) XYZ_SCALE_PER_M (0 where invalid)."""
    height, width = mask.shape
    u_src = box.u0 + box.source_pixels(size)
    v_src = box.v0 + box.source_pixels(size)
    cols, rows = np.rint(u_src).astype(int), np.rint(v_src).astype(int)
    inside = ((rows >= 0) & (rows < height))[:, None] & ((cols >= 0) & (cols < width))[None, :]
    r, c = np.clip(rows, 0, height - 1), np.clip(cols, 0, width - 1)
    z = np.where(inside, frame.depth_m[r[:, None], c[None, :]], 0.0).astype(np.float32)
    valid = z > 0
    K = frame.K
    x = (c[None, :] - K[0, 2]) / K[0, 0] * z
    y = (r[:, None] - K[1, 2]) / K[1, 1] * z
    xyz = (np.stack([x, y, z]) - centroid_C[:, None, None]) * XYZ_SCALE_PER_M
    rgb = frame.rgb[r[:, None], c[None, :]].astype(np.float32).transpose(2, 0, 1) / 255.0 - RGB_MEAN
    crop_mask = inside & mask[r[:, None], c[None, :]]
    return np.concatenate(
        [rgb * inside, crop_mask[None], valid[None], np.where(valid, xyz, 0.0)]
    ).astype(np.float32)


def segmenter_frame(frame: Frame) -> Frame:
    """The frame at SEGMENTER_STRIDE times lower resolution, reduced as at_network_resolution does
    (RGB block means, depth the block's centre-most pixel, K scaled with pixel centres at integers)."""
    s = SEGMENTER_STRIDE
    height, width = frame.depth_m.shape[0] // s, frame.depth_m.shape[1] // s
    rgb = cv2.resize(frame.rgb[: height * s, : width * s], (width, height), interpolation=cv2.INTER_AREA)  # block means
    K = frame.K.copy()
    K[:2, :2] /= s
    K[:2, 2] = (K[:2, 2] + 0.5) / s - 0.5
    depth = np.ascontiguousarray(frame.depth_m[s // 2 :: s, s // 2 :: s][:height, :width])
    return Frame(rgb, depth, K, frame.X_WC)


def mask_statistics(mask: np.ndarray) -> tuple[int, float]:
    """(pixel count, border fraction) of a mask at the network resolution: the border fraction is the count of
    its pixels in the frame's outermost BORDER_PIXELS ring over sqrt(count), about how much of its outline is cut."""
    count = int(np.count_nonzero(mask))
    ring = mask.copy()
    ring[BORDER_PIXELS:-BORDER_PIXELS, BORDER_PIXELS:-BORDER_PIXELS] = False
    return count, float(np.count_nonzero(ring) / max(np.sqrt(count), 1.0))
