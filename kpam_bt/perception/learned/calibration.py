"""Calibrated keypoint confidence: P(error <= ERROR_THRESHOLD_M) from the network's own uncertainty signals.

A Platt model per keypoint k on standardised features f (see `confidence_features`):

    c_k = sigma(b_k + w_k . (f - mu) / s),

fitted on held-out views by Newton's method (IRLS) on the ridge-penalised log loss
L(b, w) = -sum [y log c + (1 - y) log(1 - c)] + lambda / 2 |w|^2, with y = 1 where the error <= 2 cm.
kpam_bt.perception.metrics measures it (AUROC for "error > 2 cm", ECE); `reliability` gives the diagram.
"""

from __future__ import annotations

import numpy as np
import torch

ERROR_THRESHOLD_M = 0.02
FEATURES = (
    "log_spread_trace",
    "log_spread_max_eig",
    "weight_entropy",
    "log_max_weight",
    "log_mask_pixels",
    "border_fraction",
    "distance_from_centroid",
    "depth_behind_centroid",
)
RIDGE = 1.0
ECE_BINS = 10  # as kpam_bt.perception.metrics.expected_calibration_error


def confidence_features(
    spread: torch.Tensor, weights: torch.Tensor, mean: torch.Tensor, mask_pixels: torch.Tensor, border_fraction: torch.Tensor
) -> torch.Tensor:
    """(B, P, len(FEATURES)) from the vote spread (B, P, 3, 3), weights (B, P, h, w), means (B, P, 3) [network units],
    the masks' pixel counts (B,) and the fraction of mask pixels on the frame's border (B,)."""
    eig = torch.linalg.eigvalsh(spread).clamp_min(1e-8)
    w = weights.flatten(2)
    entropy = -(w * torch.log(w.clamp_min(1e-12))).sum(dim=2)
    batch, count = mean.shape[:2]
    per_object = torch.stack([torch.log(mask_pixels.float().clamp_min(1.0)), border_fraction.float()], dim=1)
    return torch.stack(
        [
            torch.log(eig.sum(dim=2)),
            torch.log(eig[..., -1]),
            entropy,
            torch.log(w.max(dim=2).values.clamp_min(1e-12)),
            per_object[:, None, 0].expand(batch, count),
            per_object[:, None, 1].expand(batch, count),
            torch.linalg.vector_norm(mean, dim=2),
            mean[..., 2],
        ],
        dim=2,
    )


def fit_platt(features: np.ndarray, correct: np.ndarray, ridge: float = RIDGE, iterations: int = 50) -> dict[str, torch.Tensor]:
    """The Platt model per keypoint from features (N, P, F) and outcomes (N, P) bool (error <= threshold).

    Returns {"mu": (P, F), "s": (P, F), "coef": (P, F + 1)} as float64 tensors (coef[:, 0] is the bias).
    """
    n, count, dims = features.shape
    mu = features.mean(axis=0)
    s = features.std(axis=0) + 1e-6
    coef = np.zeros((count, dims + 1))
    penalty = np.diag([0.0] + [ridge] * dims)
    for k in range(count):
        X = np.column_stack([np.ones(n), (features[:, k] - mu[k]) / s[k]])
        y = correct[:, k].astype(float)
        beta = np.zeros(dims + 1)
        for _ in range(iterations):
            p = 1.0 / (1.0 + np.exp(-X @ beta))
            gradient = X.T @ (p - y) + penalty @ beta
            hessian = (X * (p * (1 - p))[:, None]).T @ X + penalty + 1e-9 * np.eye(dims + 1)
            step = np.linalg.solve(hessian, gradient)
            beta -= step
            if np.max(np.abs(step)) < 1e-8:
                break
        coef[k] = beta
    return {"mu": torch.from_numpy(mu), "s": torch.from_numpy(s), "coef": torch.from_numpy(coef)}


def apply_platt(calibration: dict[str, torch.Tensor], features: torch.Tensor) -> torch.Tensor:
    """Confidence (B, P) in (0, 1) of features (B, P, F) under a fitted model."""
    z = (features.double() - calibration["mu"]) / calibration["s"]
    coef = calibration["coef"]
    return torch.sigmoid(coef[:, 0] + (z * coef[:, 1:]).sum(dim=2))


def reliability(confidence: np.ndarray, correct: np.ndarray, bins: int = ECE_BINS) -> list[dict[str, float]]:
    """Per non-empty bin: its range, count, mean confidence and accuracy (the reliability diagram's rows)."""
    confidence, correct = np.asarray(confidence, float).ravel(), np.asarray(correct, float).ravel()
    index = np.minimum((confidence * bins).astype(int), bins - 1)
    return [
        {
            "low": b / bins,
            "high": (b + 1) / bins,
            "count": int((index == b).sum()),
            "confidence": float(confidence[index == b].mean()),
            "accuracy": float(correct[index == b].mean()),
        }
        for b in range(bins)
        if (index == b).any()
    ]
