"""The learned keypoint detector: a category's 3D keypoints with covariance and calibrated confidence.

detect() crops the object's mask at the network resolution (inputs.mask_box at CROP_SCALE), runs
the network, decodes (keypoint_model.decode) and maps to the world: p_W = X_WC p_C and
Sigma_W = R_WC Sigma_C R_WC^T. Confidence is the checkpoint's Platt model, P(error <= 2 cm); the
mankey baseline has neither covariance nor confidence (reported as 1.0).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from kpam_bt import registry
from kpam_bt.perception.keypoints import KeypointEstimate
from kpam_bt.perception.learned import checkpoint
from kpam_bt.perception.learned import inputs as prep
from kpam_bt.perception.learned.calibration import apply_platt
from kpam_bt.perception.learned.keypoint_model import crop_context, decode
from kpam_bt.perception.learned.networks import inference_network
from kpam_bt.perception.segmentation import ObjectNotFoundError
from kpam_bt.transforms import transform_points
from kpam_bt.world.camera import Observation

SOURCES = {"votes": "network", "mankey": "mankey"}
_LOADED: dict[tuple[str, str], "NetworkKeypointDetector"] = {}


@dataclass(frozen=True, eq=False)
class DetectionDiagnostics:
    """What one detection looked at: the crop (h, w, 3 uint8; its mask h x w), the heatmaps' softmax weights
    (P, h, w), the crop box (u0, v0, u1, v1) in observation pixels, keypoint names, confidence (P,)."""

    crop_rgb: np.ndarray
    crop_mask: np.ndarray
    heatmaps: np.ndarray
    box: tuple[float, float, float, float]
    names: tuple[str, ...]
    confidence: np.ndarray


class NetworkKeypointDetector:
    """Keypoints of one category from one RGB-D view and the object's mask."""

    def __init__(self, network: torch.jit.ScriptModule, names: tuple[str, ...], head: str, calibration: dict | None, path: Path):
        self.network = network
        self.names = names
        self.head = head
        self.calibration = calibration
        self.path = path
        self.source = SOURCES[head]
        self.last_diagnostics: DetectionDiagnostics | None = None

    @classmethod
    def load(cls, category: str, path: str | Path | None = None, head: str = "votes") -> "NetworkKeypointDetector":
        """The detector of a checkpoint (None: the shipped one for category and head); loaded once per process and sha256."""
        names = tuple(registry.load("category", category).keypoint_names)
        path = Path(path) if path is not None else checkpoint.shipped_model_path("keypoints", category, head)
        loaded = checkpoint.load(path, "keypoints", category, names)
        c = loaded.contents
        if c.get("head") != head:
            raise checkpoint.ModelError(f"{path}: head '{c.get('head')}', expected '{head}'")
        if head == "votes" and not c.get("calibration"):
            raise checkpoint.ModelError(f"{path}: a vote-head checkpoint without its calibration")
        key = (str(path.resolve()), loaded.sha256)
        if key not in _LOADED:
            size = prep.CROP_SIZE
            network = inference_network(c["network"], c["state_dict"], (1, prep.KEYPOINT_CHANNELS, size, size))
            _LOADED[key] = cls(network, names, head, c["calibration"], path)
        return _LOADED[key]

    def detect(self, observation: Observation, object_mask: np.ndarray) -> KeypointEstimate:
        """The keypoints in the world frame; ObjectNotFoundError when the mask has no pixel with valid depth."""
        frame = prep.network_frame(observation)
        mask = prep.mask_at_network_resolution(object_mask, frame)
        if not np.any(mask & (frame.depth_m > 0)):
            raise ObjectNotFoundError(f"camera '{observation.camera}': the object mask has no pixel with valid depth")
        centroid_C = prep.masked_centroid_C(frame, mask)
        box = prep.mask_box(mask, prep.CROP_SCALE)
        context = crop_context([frame], [mask], [box], [centroid_C], [prep.mask_statistics(mask)])
        with torch.inference_mode():
            decoded = decode(self.network(context.inputs), self.head, len(self.names), context)
            confidence = (
                np.ones(len(self.names)) if self.calibration is None else apply_platt(self.calibration, decoded.features)[0].numpy()
            )
        R_WC = frame.X_WC[:3, :3]
        p_W = transform_points(frame.X_WC, decoded.p_C[0].numpy())
        covariance_W = None if decoded.spread_C is None else R_WC @ decoded.spread_C[0].numpy() @ R_WC.T
        self.last_diagnostics = self._diagnostics(context.inputs[0].numpy(), decoded.weights[0].numpy(), box, observation, confidence)
        return KeypointEstimate(self.names, p_W, confidence, self.source, observation.camera, observation.X_WC, covariance_W)

    def _diagnostics(self, x: np.ndarray, weights: np.ndarray, box: prep.CropBox, observation: Observation, confidence: np.ndarray) -> DetectionDiagnostics:
        rgb = np.clip((x[:3].transpose(1, 2, 0) + prep.RGB_MEAN) * 255.0, 0, 255).astype(np.uint8)
        stride = x.shape[1] // weights.shape[1]
        heatmaps = np.repeat(np.repeat(weights, stride, axis=1), stride, axis=2).astype(np.float32) / stride**2
        s = observation.depth.shape[1] // prep.NETWORK_WIDTH
        corners = [(value + 0.5) * s - 0.5 for value in (box.u0, box.v0, box.u0 + box.side, box.v0 + box.side)]
        return DetectionDiagnostics(rgb, x[3] > 0.5, heatmaps, tuple(corners), self.names, confidence)
