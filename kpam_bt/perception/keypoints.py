"""What a keypoint detector returns: named world-frame keypoints, each with a confidence in [0, 1]."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from kpam_bt.errors import UserInputError, choices


class UnknownKeypointError(UserInputError):
    """A keypoint name (from a task spec or a caller) that the estimate does not hold."""


@dataclass(frozen=True, eq=False)
class KeypointEstimate:
    """Keypoints of one object, in the world frame, from one view or fused from several.

    names: the keypoint names, in row order. p_W: (N, 3) positions [m]; a row is NaN where the
    keypoint was not seen at all (confidence 0), so nothing can use a position nobody observed.
    confidence: (N,) in [0, 1]; 0 means unseen, 1 fully visible and in range. source: what
    produced it (``oracle``, ``network``, ``fused``...). camera: the camera name, or the names of
    the fused cameras joined by ``+``. X_WC: the camera pose at capture (4x4), None when fused.
    covariance_W: (N, 3, 3) [m^2] the predicted covariance of each position in the world frame, from
    a detector that predicts one (None otherwise); NaN rows where the keypoint is unseen.
    The arrays are copied and made read-only.
    """

    names: tuple[str, ...]
    p_W: np.ndarray
    confidence: np.ndarray
    source: str
    camera: str
    X_WC: np.ndarray | None = None
    covariance_W: np.ndarray | None = None

    def __post_init__(self) -> None:
        names = tuple(self.names)
        p_W = np.array(self.p_W, dtype=float).reshape(-1, 3)
        confidence = np.array(self.confidence, dtype=float).reshape(-1)
        if len(set(names)) != len(names):
            raise ValueError(f"keypoint names repeat: {names}")
        if p_W.shape[0] != len(names) or confidence.shape[0] != len(names):
            raise ValueError(f"{len(names)} names but p_W {p_W.shape} and confidence {confidence.shape}")
        if np.any(~np.isfinite(confidence)) or np.any((confidence < 0) | (confidence > 1)):
            raise ValueError(f"confidence must lie in [0, 1], got {confidence}")
        if np.any(~np.isfinite(p_W).all(axis=1) & (confidence > 0)):
            raise ValueError("a keypoint with non-zero confidence has a non-finite position")
        p_W[confidence == 0] = np.nan
        p_W.flags.writeable = False
        confidence.flags.writeable = False
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "p_W", p_W)
        object.__setattr__(self, "confidence", confidence)
        if self.X_WC is not None:
            X_WC = np.array(self.X_WC, dtype=float)
            X_WC.flags.writeable = False
            object.__setattr__(self, "X_WC", X_WC)
        if self.covariance_W is not None:
            covariance_W = np.array(self.covariance_W, dtype=float)
            if covariance_W.shape != (len(names), 3, 3):
                raise ValueError(f"{len(names)} names but covariance_W {covariance_W.shape}")
            covariance_W[confidence == 0] = np.nan
            covariance_W.flags.writeable = False
            object.__setattr__(self, "covariance_W", covariance_W)

    def index(self, name: str) -> int:
        """The row of keypoint `name`; an unknown name lists the known ones."""
        if name not in self.names:
            raise UnknownKeypointError(f"keypoint '{name}' is not among the detected keypoints {choices(self.names)}")
        return self.names.index(name)

    def as_dict(self) -> dict[str, np.ndarray]:
        """Keypoint name -> p_W (3,) [m], NaN for unseen keypoints (the form the kPAM solver takes)."""
        return {name: self.p_W[i].copy() for i, name in enumerate(self.names)}

    def confidence_of(self, names: Sequence[str] | None = None) -> dict[str, float]:
        """Keypoint name -> confidence, for `names` (default: all)."""
        return {name: float(self.confidence[self.index(name)]) for name in (self.names if names is None else names)}

    def low_confidence(self, threshold: float, names: Sequence[str] | None = None) -> tuple[str, ...]:
        """The keypoints among `names` (default: all) whose confidence is below threshold."""
        return tuple(name for name, c in self.confidence_of(names).items() if c < threshold)

    def confident(self, threshold: float, names: Sequence[str] | None = None) -> bool:
        """Whether every keypoint among `names` (default: all) has confidence >= threshold."""
        return not self.low_confidence(threshold, names)
