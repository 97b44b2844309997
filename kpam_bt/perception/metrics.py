"""Perception metrics: keypoint error statistics, confidence ranking (AUROC) and calibration (ECE), mask IoU.

A detector's confidence claims to be P(error <= tolerance). Two numbers judge the claim:

- AUROC of the confidence for "error > tolerance": the probability that a randomly chosen bad
  detection gets a lower confidence than a randomly chosen good one (ties count half); 1 ranks
  perfectly, 0.5 is chance. Computed from ranks (Mann-Whitney U).
- ECE, the expected calibration error over B equal-width confidence bins:
  ECE = sum_b (n_b / n) |mean(confidence in b) - fraction of good detections in b|.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.stats import rankdata


def auroc(confidence: Sequence[float], bad: Sequence[bool]) -> float | None:
    """AUROC of `confidence` for the `bad` detections (lower confidence should mean bad); None if one class is empty."""
    confidence, bad = np.asarray(confidence, float), np.asarray(bad, bool)
    n_bad, n_good = int(bad.sum()), int((~bad).sum())
    if n_bad == 0 or n_good == 0:
        return None
    ranks = rankdata(confidence)  # ascending; a good detection should rank high
    u_good = ranks[~bad].sum() - n_good * (n_good + 1) / 2
    return float(u_good / (n_good * n_bad))


def expected_calibration_error(confidence: Sequence[float], good: Sequence[bool], bins: int = 10) -> float:
    """ECE of `confidence` against the `good` outcomes over `bins` equal-width bins of [0, 1]."""
    confidence, good = np.asarray(confidence, float), np.asarray(good, float)
    if len(confidence) == 0:
        return float("nan")
    which = np.minimum((confidence * bins).astype(int), bins - 1)
    total = 0.0
    for b in range(bins):
        members = which == b
        if members.any():
            total += members.sum() * abs(confidence[members].mean() - good[members].mean())
    return float(total / len(confidence))


def error_summary(errors_m: Sequence[float], tolerance_m: float) -> dict[str, float | None]:
    """Median and p95 [mm] and the fraction over tolerance of keypoint errors [m] (NaN = no position: counted as over)."""
    errors_m = np.asarray(errors_m, float)
    if len(errors_m) == 0:
        return {"median_mm": None, "p95_mm": None, "frac_over_2cm": None}
    finite = np.where(np.isfinite(errors_m), errors_m, np.inf)
    return {
        "median_mm": _mm(np.median(finite)),
        "p95_mm": _mm(np.percentile(finite, 95, method="higher")),
        "frac_over_2cm": float(np.mean(finite > tolerance_m)),
    }


def _mm(value_m: float) -> float | None:
    return float(1000.0 * value_m) if np.isfinite(value_m) else None


def mask_iou(predicted: np.ndarray, truth: np.ndarray) -> float:
    """Intersection over union of two boolean masks (1.0 when both are empty)."""
    predicted, truth = np.asarray(predicted, bool), np.asarray(truth, bool)
    union = np.count_nonzero(predicted | truth)
    return 1.0 if union == 0 else float(np.count_nonzero(predicted & truth) / union)
