"""KeypointEstimate and its fusion over views: by covariance and confidence, or by confidence alone (pure numpy)."""

import numpy as np
import pytest

from kpam_bt.errors import UserInputError
from kpam_bt.perception.fusion import fuse
from kpam_bt.perception.keypoints import KeypointEstimate, UnknownKeypointError

NAMES = ("top_center", "bottom_center", "handle_center")


def estimate(p_W, confidence, camera="wrist", names=NAMES):
    return KeypointEstimate(names, np.asarray(p_W, float), np.asarray(confidence, float), "oracle", camera, np.eye(4))


def test_estimate_is_read_only_and_blanks_unseen_positions():
    p_W = np.array([[0.5, 0.0, 0.1], [0.5, 0.0, 0.0], [0.55, 0.0, 0.05]])
    e = estimate(p_W, [1.0, 0.5, 0.0])
    p_W[0, 0] = 9.0  # the estimate holds its own copy
    assert e.p_W[0, 0] == 0.5
    assert np.all(np.isnan(e.p_W[2]))
    with pytest.raises(ValueError):
        e.p_W[0, 0] = 1.0
    assert np.allclose(e.as_dict()["bottom_center"], [0.5, 0.0, 0.0])
    assert e.confidence_of(["handle_center"]) == {"handle_center": 0.0}


def test_confident_and_low_confidence():
    e = estimate(np.zeros((3, 3)), [0.9, 0.6, 0.2])
    assert e.low_confidence(0.5) == ("handle_center",)
    assert not e.confident(0.5)
    assert e.confident(0.5, names=["top_center", "bottom_center"])
    assert e.confident(0.1)


def test_unknown_keypoint_is_a_user_error_listing_the_names():
    e = estimate(np.zeros((3, 3)), [1.0, 1.0, 1.0])
    with pytest.raises(UnknownKeypointError) as error:
        e.confident(0.5, names=["handle"])
    assert isinstance(error.value, UserInputError)
    assert "handle_center" in str(error.value) and "'handle'" in str(error.value)


@pytest.mark.parametrize(
    "p_W, confidence",
    [
        (np.zeros((2, 3)), [1.0, 1.0, 1.0]),  # rows do not match the names
        (np.zeros((3, 3)), [1.0, 1.2, 0.0]),  # confidence above 1
        (np.full((3, 3), np.nan), [1.0, 1.0, 1.0]),  # a seen keypoint without a position
    ],
)
def test_inconsistent_estimates_are_refused(p_W, confidence):
    with pytest.raises(ValueError):
        estimate(p_W, confidence)


def test_fusion_follows_the_confident_view():
    truth = np.array([[0.5, 0.0, 0.10], [0.5, 0.0, 0.0], [0.56, 0.0, 0.05]])
    poor = truth + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.04, 0.02, 0.0]).reshape(3, 3)
    fused = fuse([estimate(poor, [0.9, 0.9, 0.1], "wrist"), estimate(truth, [0.9, 0.9, 0.95], "wrist")])
    assert np.linalg.norm(fused.p_W[2] - truth[2]) < 0.1 * np.linalg.norm(poor[2] - truth[2])
    assert fused.confidence[2] == pytest.approx(1 - 0.9 * 0.05)
    assert fused.confidence_of(["top_center"])["top_center"] == pytest.approx(1 - 0.1 * 0.1)
    assert fused.source == "fused" and fused.camera == "wrist+wrist" and fused.X_WC is None


def test_fusion_ignores_unseen_entries_and_matches_names_by_name():
    truth = np.array([[0.5, 0.0, 0.10], [0.5, 0.0, 0.0], [0.56, 0.0, 0.05]])
    blind = estimate(truth + 1.0, [0.0, 0.0, 0.0])
    reordered = KeypointEstimate(NAMES[::-1], truth[::-1], [0.7, 0.7, 0.0], "oracle", "fixed")
    fused = fuse([blind, reordered])
    assert fused.names == NAMES
    assert np.allclose(fused.p_W[1:], truth[1:])
    assert np.all(np.isnan(fused.p_W[0])) and fused.confidence[0] == 0.0


def test_fusion_refuses_different_keypoint_sets():
    other = KeypointEstimate(("toe_bottom",), np.zeros((1, 3)), [1.0], "oracle", "wrist")
    with pytest.raises(ValueError):
        fuse([estimate(np.zeros((3, 3)), [1.0, 1.0, 1.0]), other])
    with pytest.raises(ValueError):
        fuse([])


def with_covariance(p_W, confidence, sigmas_m, camera="wrist") -> KeypointEstimate:
    """A network-style estimate: per keypoint a diagonal covariance with standard deviations sigmas_m (N, 3)."""
    covariance_W = np.stack([np.diag(np.square(s)) for s in np.asarray(sigmas_m, float)])
    return KeypointEstimate(NAMES, np.asarray(p_W, float), confidence, "network", camera, np.eye(4), covariance_W)


def test_covariance_fusion_is_the_information_weighted_mean():
    a = np.array([[0.50, 0.00, 0.10], [0.50, 0.00, 0.00], [0.56, 0.00, 0.05]])
    b = a + np.array([0.03, -0.02, 0.01])
    sigma_a, sigma_b = np.array([0.01, 0.03, 0.02]), np.array([0.03, 0.01, 0.02])
    c_a, c_b = 0.9, 0.6
    fused = fuse([with_covariance(a, [c_a] * 3, [sigma_a] * 3), with_covariance(b, [c_b] * 3, [sigma_b] * 3, "fixed")])
    # Diagonal covariances: per axis, w_i = c_i / (sigma_i^2 + floor^2), p = sum w_i p_i / sum w_i, S = 1 / sum w_i.
    w_a, w_b = c_a / (sigma_a**2 + 0.002**2), c_b / (sigma_b**2 + 0.002**2)
    assert np.allclose(fused.p_W, (w_a * a + w_b * b) / (w_a + w_b), atol=1e-12)
    assert np.allclose(fused.covariance_W, np.stack([np.diag(1.0 / (w_a + w_b))] * 3), atol=1e-15)
    # Along x view a is the precise one, along y view b: the result follows each where it is precise.
    assert abs(fused.p_W[0, 0] - a[0, 0]) < 0.25 * abs(b[0, 0] - a[0, 0])
    assert abs(fused.p_W[0, 1] - b[0, 1]) < 0.25 * abs(b[0, 1] - a[0, 1])
    # Calibrated confidences are not noisy-ORed: the best view's stands.
    assert np.allclose(fused.confidence, max(c_a, c_b))
    assert fused.source == "fused" and fused.camera == "wrist+fixed" and fused.X_WC is None


def test_a_view_with_a_huge_covariance_barely_moves_the_fused_keypoint():
    truth = np.array([[0.50, 0.00, 0.10], [0.50, 0.00, 0.00], [0.56, 0.00, 0.05]])
    wild = truth + 0.10
    sharp = with_covariance(truth, [0.8] * 3, [[0.005] * 3] * 3)
    vague = with_covariance(wild, [0.95] * 3, [[1.0] * 3] * 3)  # confident overall, but says it knows nothing about where
    fused = fuse([sharp, vague])
    assert np.max(np.linalg.norm(fused.p_W - truth, axis=1)) < 1e-3
    assert fused.confidence[0] == pytest.approx(0.95)


def test_views_below_the_confidence_floor_do_not_move_a_keypoint_unless_no_view_reaches_it():
    truth = np.array([[0.50, 0.00, 0.10], [0.50, 0.00, 0.00], [0.56, 0.00, 0.05]])
    off = truth + 0.05
    seen = with_covariance(truth, [0.9, 0.9, 0.05], [[0.01] * 3] * 3)
    glimpse = with_covariance(off, [0.02, 0.02, 0.08], [[0.001] * 3] * 3)  # tight covariance, tiny confidence
    fused = fuse([seen, glimpse], confidence_floor=0.1)
    assert np.allclose(fused.p_W[:2], truth[:2])
    # handle_center: no view reaches the floor, so the most confident one (the glimpse, 0.08) is taken alone.
    assert np.allclose(fused.p_W[2], off[2]) and fused.confidence[2] == pytest.approx(0.08)
    unseen = with_covariance(truth, [0.0, 0.9, 0.9], [[0.01] * 3] * 3)
    alone = fuse([unseen])
    assert alone.confidence[0] == 0.0 and np.all(np.isnan(alone.p_W[0])) and np.all(np.isnan(alone.covariance_W[0]))


def test_estimates_without_covariance_keep_the_confidence_weighted_rule_and_mixing_is_refused():
    truth = np.array([[0.50, 0.00, 0.10], [0.50, 0.00, 0.00], [0.56, 0.00, 0.05]])
    a, b = estimate(truth, [0.6, 0.6, 0.6]), estimate(truth + 0.01, [0.2, 0.6, 0.6], "fixed")
    fused = fuse([a, b])
    assert fused.covariance_W is None
    assert np.allclose(fused.p_W[0], (0.6 * truth[0] + 0.2 * (truth[0] + 0.01)) / 0.8)
    assert np.allclose(fused.confidence, [1 - 0.4 * 0.8, 1 - 0.4 * 0.4, 1 - 0.4 * 0.4])
    with pytest.raises(ValueError, match="with and without covariance_W"):
        fuse([a, with_covariance(truth, [0.9] * 3, [[0.01] * 3] * 3)])
