"""Learned perception: network shapes, vote and integral maths, calibration, training, checkpoints, CLI."""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from kpam_bt.cli import main as cli_main
from kpam_bt.perception.data.format import CATEGORY_IDS, FORMAT, FORMAT_VERSION, NETWORK_SIZE, depth_to_mm, write_manifest, write_shard
from kpam_bt.perception.learned import checkpoint, inputs as prep, train_cmd
from kpam_bt.perception.learned.calibration import apply_platt, confidence_features, fit_platt
from kpam_bt.perception.learned.detector import NetworkKeypointDetector
from kpam_bt.perception.learned.networks import EncoderDecoder
from kpam_bt.perception.learned.segmenter import LearnedSegmenter
from kpam_bt.perception.learned.train_keypoints import loss_of, make_batch, network_config
from kpam_bt.perception.learned.train_segmentation import NETWORK as SEGMENTER_NETWORK
from kpam_bt.perception.learned.training import Schedule
from kpam_bt.perception.learned.votes import soft_argmax, vote_mean_and_spread, vote_weights
from kpam_bt.perception.learned.dataset import load_keypoint_samples
from kpam_bt.transforms import make_X
from kpam_bt.world.camera import Observation

MUG = ("top_center", "bottom_center", "handle_center")
WIDTH, HEIGHT = NETWORK_SIZE
K = np.array([[260.0, 0, WIDTH / 2 - 0.5], [0, 260.0, HEIGHT / 2 - 0.5], [0, 0, 1]])
CAMERA_HEIGHT_M = 0.6
X_WC = make_X(R=np.diag([1.0, -1.0, -1.0]), p=[0.5, 0.0, CAMERA_HEIGHT_M])  # looking straight down at the table


def synthetic_frame(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """A disc 'mug' (radius r, height h) on the table seen from above: keypoints top, bottom, a handle beside it."""
    r, h = rng.uniform(0.04, 0.06), rng.uniform(0.06, 0.10)
    centre_C = np.array([rng.uniform(-0.08, 0.08), rng.uniform(-0.05, 0.05), 0.0])
    v, u = np.mgrid[0:HEIGHT, 0:WIDTH]
    depth = np.full((HEIGHT, WIDTH), CAMERA_HEIGHT_M, np.float32)
    z_top = CAMERA_HEIGHT_M - h
    x, y = (u - K[0, 2]) * z_top / K[0, 0], (v - K[1, 2]) * z_top / K[1, 1]
    disc = (x - centre_C[0]) ** 2 + (y - centre_C[1]) ** 2 <= r**2
    depth[disc] = z_top
    depth += rng.normal(0, 0.001, depth.shape).astype(np.float32)
    rgb = np.full((HEIGHT, WIDTH, 3), 90, np.uint8)
    rgb[disc] = [200, 60, 40]
    angle = rng.uniform(0, 2 * np.pi)
    keypoints_C = np.array([
        [centre_C[0], centre_C[1], z_top],
        [centre_C[0], centre_C[1], CAMERA_HEIGHT_M],
        [centre_C[0] + 1.5 * r * np.cos(angle), centre_C[1] + 1.5 * r * np.sin(angle), CAMERA_HEIGHT_M - h / 2],
    ])
    uv = keypoints_C[:, :2] / keypoints_C[:, 2:] * K[0, 0] + K[:2, 2]
    return {
        "rgb": rgb, "depth_mm": depth_to_mm(depth), "K": K, "X_WC": X_WC,
        "semantic": np.where(disc, CATEGORY_IDS["mug"], 0), "target": disc,
        "keypoints_C": keypoints_C, "keypoints_uv": uv, "keypoint_state": np.zeros(3),
        "view": 0, "pose": 0, "instance": 0, "scene": 0,
    }


def write_dataset(directory: Path, frames: int, seed: int = 0, category: str = "mug") -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    rows = [synthetic_frame(rng) for _ in range(frames)]
    arrays = {name: np.stack([row[name] for row in rows]) for name in rows[0]}
    arrays["instance"] = np.arange(frames) % 4
    arrays["scene"] = np.arange(frames)
    digest = write_shard(directory / "shard_00000.npz", arrays)
    write_manifest(directory, {
        "format": FORMAT, "format_version": FORMAT_VERSION, "category": category, "split": "train", "seed": seed,
        "count": frames, "generator_version": "synthetic", "keypoints": list(MUG),
        "shards": [{"file": "shard_00000.npz", "sha256": digest, "frames": frames}],
    })
    return directory


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One torch thread, as in the trials: small convolutions on a shared machine only contend with more."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("data") / "mug", 24)


def observation_of(arrays: dict[str, np.ndarray], i: int = 0) -> Observation:
    return Observation(arrays["rgb"][i], arrays["depth_mm"][i] / 1000.0, arrays["K"][i], arrays["X_WC"][i], "wrist", np.zeros((HEIGHT, WIDTH), np.int32))


def test_network_output_shapes():
    segmenter = EncoderDecoder(SEGMENTER_NETWORK).eval()
    keypoints = EncoderDecoder(network_config("votes", 6)).eval()
    with torch.inference_mode():
        assert segmenter(torch.zeros(1, prep.SEGMENTER_CHANNELS, HEIGHT // 2, WIDTH // 2)).shape == (1, 3, HEIGHT // 4, WIDTH // 4)
        assert keypoints(torch.zeros(2, prep.KEYPOINT_CHANNELS, prep.CROP_SIZE, prep.CROP_SIZE)).shape == (2, 24, 32, 32)


def test_vote_mean_and_spread_of_a_known_heatmap():
    votes = torch.zeros(1, 1, 3, 2, 2)
    votes[0, 0, :, 0, 0] = torch.tensor([1.0, 0.0, 0.0])
    votes[0, 0, :, 0, 1] = torch.tensor([-1.0, 0.0, 0.0])
    votes[0, 0, :, 1, 0] = torch.tensor([0.0, 5.0, 0.0])  # outside the support: no weight
    logits = torch.zeros(1, 1, 2, 2)
    support = torch.tensor([[[True, True], [False, False]]])
    weights = vote_weights(logits, support)
    assert torch.allclose(weights[0, 0], torch.tensor([[0.5, 0.5], [0.0, 0.0]]))
    mean, spread = vote_mean_and_spread(weights, votes)
    assert torch.allclose(mean[0, 0], torch.zeros(3), atol=1e-6)
    assert torch.allclose(spread[0, 0], torch.diag(torch.tensor([1.0, 0.0, 0.0])), atol=1e-6)


def test_soft_argmax_recovers_a_peak_to_sub_pixel():
    h = w = 32
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    peak_u, peak_v = 11.3, 20.7
    logits = -((u - peak_u) ** 2 + (v - peak_v) ** 2) / (2 * 0.8**2)
    g, weights = soft_argmax(logits[None, None])
    assert abs(float(g[0, 0, 0]) * w - 0.5 - peak_u) < 0.05
    assert abs(float(g[0, 0, 1]) * h - 0.5 - peak_v) < 0.05
    assert float(weights.sum()) == pytest.approx(1.0)


def test_confidence_falls_as_the_vote_spread_grows():
    rng = np.random.default_rng(0)
    n = 400
    sigma = rng.uniform(0.02, 0.6, n)  # vote spread [network units]
    correct = rng.random(n) < 1 / (1 + np.exp(8 * (sigma - 0.3)))
    features = np.zeros((n, 1, 8))
    features[:, 0, 0] = np.log(3 * sigma**2)
    features[:, 0, 1] = np.log(sigma**2)
    features[:, 0, 2:] = rng.normal(0, 1, (n, 6))
    calibration = fit_platt(features, correct[:, None])
    sweep = np.zeros((50, 1, 8))
    grown = np.linspace(0.02, 0.6, 50)
    sweep[:, 0, 0], sweep[:, 0, 1] = np.log(3 * grown**2), np.log(grown**2)
    confidence = apply_platt(calibration, torch.from_numpy(sweep))[:, 0].numpy()
    assert np.all(np.diff(confidence) <= 1e-12)
    assert confidence[0] > 0.8 and confidence[-1] < 0.2


def test_confidence_features_of_a_batch():
    spread = torch.eye(3).expand(2, 3, 3, 3) * 0.01
    weights = torch.full((2, 3, 4, 4), 1 / 16)
    features = confidence_features(spread, weights, torch.zeros(2, 3, 3), torch.tensor([100, 200]), torch.tensor([0.0, 0.5]))
    assert features.shape == (2, 3, 8)
    assert torch.allclose(features[0, :, 2], torch.full((3,), float(np.log(16))))


@pytest.mark.parametrize("head", ["votes", "mankey"])
def test_a_tiny_model_learns(dataset, head):
    torch.manual_seed(0)
    samples = load_keypoint_samples([dataset])
    rng = np.random.default_rng(0)
    model = EncoderDecoder(replace(network_config(head, 3), widths=(8, 16, 16)))
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(60):
        loss = loss_of(model, head, make_batch([samples[i] for i in rng.choice(len(samples), 8)], rng))
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    assert np.mean(losses[-5:]) < 0.8 * np.mean(losses[:5])


def _train(kind: str, dataset: Path, out: Path, head: str = "votes", steps: int = 3) -> Path:
    args = argparse.Namespace(kind=kind, category=None if kind == "segmentation" else "mug", data_dirs=[str(dataset)],
                              out_path=str(out), head=head, minutes=None, seed=0)
    schedule = Schedule(steps=steps, batch=4, lr_max=1e-3, minutes=1.0, validate_every=1000)
    import kpam_bt.perception.learned.train_keypoints as tk
    import kpam_bt.perception.learned.train_segmentation as ts

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(ts, "SCHEDULE", schedule)
        patch.setattr(tk, "SCHEDULES", {"votes": schedule, "mankey": schedule})
        assert train_cmd.main(args) == 0
    return out


@pytest.fixture(scope="module")
def trained(dataset, tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("models")
    return {
        "segmentation": _train("segmentation", dataset, folder / "segmentation.pt"),
        "votes": _train("keypoints", dataset, folder / "keypoints_mug.pt"),
        "mankey": _train("keypoints", dataset, folder / "mankey_mug.pt", head="mankey"),
    }


def test_trained_checkpoints_run_inference(trained, dataset):
    with np.load(dataset / "shard_00000.npz") as data:
        arrays = {name: data[name] for name in data.files}
    observation = observation_of(arrays)
    segmenter = LearnedSegmenter.load(trained["segmentation"])
    assert LearnedSegmenter.load(trained["segmentation"]) is segmenter  # loaded once
    assert segmenter.probabilities(observation).shape == (3, HEIGHT, WIDTH)
    for head in ("votes", "mankey"):
        detector = NetworkKeypointDetector.load("mug", trained[head], head=head)
        estimate = detector.detect(observation, arrays["target"][0])
        assert estimate.names == MUG and estimate.p_W.shape == (3, 3) and np.all(np.isfinite(estimate.p_W))
        assert (estimate.covariance_W is None) == (head == "mankey")
        assert detector.last_diagnostics.heatmaps.shape == (3, prep.CROP_SIZE, prep.CROP_SIZE)
    card = json.loads(checkpoint.card_path(trained["votes"]).read_text())
    assert card["steps"] == 3 and "kpam-bt train keypoints --category mug" in card["command"]


def _copy(source: Path, target: Path) -> Path:
    target.write_bytes(source.read_bytes())
    checkpoint.card_path(target).write_text(checkpoint.card_path(source).read_text())
    return target


def test_checkpoint_errors_name_the_file(trained, tmp_path):
    missing = tmp_path / "missing.pt"
    with pytest.raises(checkpoint.ModelError, match="missing.pt"):
        NetworkKeypointDetector.load("mug", missing)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    checkpoint.card_path(garbage).write_text(json.dumps({"sha256": checkpoint.sha256_of(garbage)}))
    with pytest.raises(checkpoint.ModelError, match="garbage.pt.*not a readable"):
        LearnedSegmenter.load(garbage)
    with pytest.raises(checkpoint.ModelError, match="segmentation.pt.*kind 'segmentation'"):
        NetworkKeypointDetector.load("mug", trained["segmentation"])
    with pytest.raises(checkpoint.ModelError, match="keypoints_mug.pt.*category 'mug'"):
        NetworkKeypointDetector.load("shoe", trained["votes"])
    with pytest.raises(checkpoint.ModelError, match="mankey_mug.pt.*head 'mankey'"):
        NetworkKeypointDetector.load("mug", trained["mankey"], head="votes")
    renamed = tmp_path / "renamed.pt"
    contents = torch.load(trained["votes"], weights_only=True)
    contents["keypoint_names"] = ["a", "b", "c"]
    checkpoint.save(renamed, {k: v for k, v in contents.items() if k not in ("format", "format_version")}, {})
    with pytest.raises(checkpoint.ModelError, match="renamed.pt.*keypoint_names"):
        NetworkKeypointDetector.load("mug", renamed)
    changed = _copy(trained["votes"], tmp_path / "changed.pt")
    changed.write_bytes(changed.read_bytes() + b"\0")
    with pytest.raises(checkpoint.ModelError, match="changed.pt.*sha256"):
        NetworkKeypointDetector.load("mug", changed)


def test_train_bad_input_exits_2_with_one_line(tmp_path, capsys):
    assert cli_main(["train", "keypoints", "--category", "mug", "--data", str(tmp_path / "nothing"), "--out", str(tmp_path / "m.pt")]) == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and "nothing" in error[0] and "manifest.json" in error[0]
    assert cli_main(["train", "keypoints", "--data", str(tmp_path), "--out", str(tmp_path / "m.pt")]) == 2
    assert "--category" in capsys.readouterr().err
