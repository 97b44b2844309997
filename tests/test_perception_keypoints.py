"""KeypointEstimate and confidence-weighted fusion (pure numpy)."""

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
