"""Perception metrics: AUROC, ECE, error summaries and IoU on cases with known answers."""

import numpy as np
import pytest

from kpam_bt.perception.metrics import auroc, error_summary, expected_calibration_error, mask_iou


def test_auroc_perfect_chance_and_inverted():
    confidence = np.array([0.9, 0.8, 0.2, 0.1])
    bad = np.array([False, False, True, True])
    assert auroc(confidence, bad) == 1.0
    assert auroc(confidence, ~bad) == 0.0
    assert auroc(np.full(4, 0.5), bad) == 0.5
    assert auroc(confidence, np.zeros(4, bool)) is None


def test_auroc_matches_pairwise_count():
    rng = np.random.default_rng(0)
    confidence = rng.random(60)
    bad = rng.random(60) < 0.4
    pairs = [(g, b) for g in confidence[~bad] for b in confidence[bad]]
    expected = np.mean([1.0 if g > b else 0.5 if g == b else 0.0 for g, b in pairs])
    assert auroc(confidence, bad) == pytest.approx(expected)


def test_ece_zero_for_calibrated_and_large_for_overconfident():
    rng = np.random.default_rng(1)
    confidence = rng.random(200_000)
    good = rng.random(200_000) < confidence
    assert expected_calibration_error(confidence, good) < 0.01
    assert expected_calibration_error(np.full(1000, 0.95), np.zeros(1000, bool)) == pytest.approx(0.95)


def test_error_summary_counts_missing_as_over():
    summary = error_summary([0.001, 0.002, 0.003, np.nan], tolerance_m=0.02)
    assert summary["median_mm"] == pytest.approx(2.5)
    assert summary["frac_over_2cm"] == 0.25
    assert summary["p95_mm"] is None


def test_mask_iou():
    a = np.zeros((4, 4), bool)
    b = np.zeros((4, 4), bool)
    a[:2] = True
    b[1:3] = True
    assert mask_iou(a, b) == pytest.approx(4 / 12)
    assert mask_iou(np.zeros((2, 2), bool), np.zeros((2, 2), bool)) == 1.0
