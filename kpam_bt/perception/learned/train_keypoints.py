"""Training a category's keypoint network (vote head, or the mankey baseline) and calibrating its confidence.

Every labelled keypoint trains, occluded ones included (the vote head regresses them in 3D). Crops
jitter in scale and position, masks in their edges, colours and depth readings as in `augment`.
After training, the held-out views give the validation errors and fit the Platt calibration; the
reported AUROC and ECE are cross-fitted (two folds by instance), the stored model uses all of them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from kpam_bt.perception.learned import inputs as prep
from kpam_bt.perception.learned.augment import colour_jitter, depth_dropout, mask_edges
from kpam_bt.perception.learned.calibration import ERROR_THRESHOLD_M, apply_platt, fit_platt, reliability
from kpam_bt.perception.learned.dataset import KeypointSample, holdout_instances, load_keypoint_samples
from kpam_bt.perception.learned.networks import EncoderDecoder, EncoderDecoderConfig
from kpam_bt.perception.learned.training import Schedule, TrainingRun, run, seed_everything
from kpam_bt.perception.learned.keypoint_model import CropContext, crop_context, decode
from kpam_bt.perception.learned.votes import decode_mankey, decode_votes, expected_vote_error
from kpam_bt.perception.metrics import auroc, error_summary, expected_calibration_error

WIDTHS, BLOCKS = (16, 32, 64), (1, 1, 1)
SCHEDULES = {
    "votes": Schedule(steps=4000, batch=24, lr_max=3e-3, minutes=12.0),
    "mankey": Schedule(steps=2000, batch=24, lr_max=3e-3, minutes=6.0),
}
CROP_JITTER_SCALE = (1.15, 1.45)
CROP_JITTER_SHIFT = 0.06  # of the crop's side
VOTE_ERROR_WEIGHT = 0.5
MANKEY_UV_WEIGHT = 10.0  # crop-normalised (u, v) errors weigh like decimetres of depth
VALIDATION_SAMPLES = 256


def network_config(head: str, count: int) -> EncoderDecoderConfig:
    return EncoderDecoderConfig(prep.KEYPOINT_CHANNELS, (4 if head == "votes" else 2) * count, WIDTHS, BLOCKS)


@dataclass(frozen=True, eq=False)
class KeypointBatch:
    """Crops (keypoint_model.CropContext) and their targets: relative points (B, P, 3) and depths (B, P) in network
    units, crop coordinates (B, P, 2) (mankey)."""

    context: CropContext
    target_rel: torch.Tensor
    target_g: torch.Tensor
    target_depth: torch.Tensor


def make_batch(samples: Sequence[KeypointSample], rng: np.random.Generator | None) -> KeypointBatch:
    """The batch of these samples: jittered and augmented with rng, or cropped as at inference when rng is None."""
    frames, masks, boxes, centroids, rel, g = [], [], [], [], [], []
    for sample in samples:
        frame, mask, centroid = sample.frame, sample.mask, sample.centroid_C
        scale, shift = prep.CROP_SCALE, (0.0, 0.0)
        if rng is not None:
            mask = mask_edges(mask, rng)
            frame = replace(frame, rgb=colour_jitter(frame.rgb, rng), depth_m=depth_dropout(frame.depth_m, rng))
            if np.any(mask & (frame.depth_m > 0)):
                centroid = prep.masked_centroid_C(frame, mask)
            scale = rng.uniform(*CROP_JITTER_SCALE)
            shift = tuple(rng.uniform(-CROP_JITTER_SHIFT, CROP_JITTER_SHIFT, 2))
        box = prep.mask_box(mask, scale, shift)
        frames.append(frame)
        masks.append(mask)
        boxes.append(box)
        centroids.append(centroid)
        rel.append((sample.keypoints_rel + sample.centroid_C - centroid) * prep.XYZ_SCALE_PER_M)
        g.append((sample.keypoints_uv + 0.5 - [box.u0, box.v0]) / box.side)
    context = crop_context(frames, masks, boxes, centroids, [(s.mask_pixels, s.border_fraction) for s in samples])
    target_rel = torch.from_numpy(np.stack(rel)).float()
    return KeypointBatch(context, target_rel, torch.from_numpy(np.stack(g)).float(), target_rel[..., 2])


def loss_of(model: torch.nn.Module, head: str, batch: KeypointBatch) -> torch.Tensor:
    raw = model(batch.context.inputs)
    count = batch.target_rel.shape[1]
    if head == "votes":
        mean, _, weights, votes = decode_votes(raw, batch.context.inputs, count)
        return (mean - batch.target_rel).abs().sum(dim=2).mean() + VOTE_ERROR_WEIGHT * expected_vote_error(weights, votes, batch.target_rel).mean()
    g, depth, _ = decode_mankey(raw, count)
    return MANKEY_UV_WEIGHT * (g - batch.target_g).abs().sum(dim=2).mean() + F.l1_loss(depth, batch.target_depth)


@dataclass(frozen=True, eq=False)
class Predictions:
    """Camera-frame keypoints p_C (N, P, 3) [m], their errors (N, P) [m], and confidence features (N, P, F) or None."""

    p_C: np.ndarray
    errors_m: np.ndarray
    features: np.ndarray | None


def predict(model: torch.nn.Module, head: str, samples: Sequence[KeypointSample]) -> Predictions:
    """The model's keypoints on samples, cropped as at inference."""
    points, features = [], []
    for start in range(0, len(samples), 64):
        batch = make_batch(samples[start : start + 64], None)
        decoded = decode(model(batch.context.inputs), head, batch.target_rel.shape[1], batch.context)
        points.append(decoded.p_C.numpy())
        features.append(None if decoded.features is None else decoded.features.numpy())
    p_C = np.concatenate(points)
    truth = np.stack([s.keypoints_rel + s.centroid_C for s in samples])
    return Predictions(p_C, np.linalg.norm(p_C - truth, axis=2), None if head == "mankey" else np.concatenate(features))


def train(
    category_names: tuple[str, ...], data_dirs: Sequence[str | Path], head: str, seed: int, schedule: Schedule
) -> tuple[EncoderDecoder, TrainingRun, dict | None]:
    """The trained model, its run (validation metrics included) and its calibration (None for mankey)."""
    samples = load_keypoint_samples(data_dirs)
    out = holdout_instances(np.array([s.instance for s in samples]))
    held = [s for s in samples if s.instance in out]
    training = [s for s in samples if s.instance not in out] or samples
    rng = seed_everything(seed)
    model = EncoderDecoder(network_config(head, len(category_names)))

    def loss_of_step(step: int) -> torch.Tensor:
        return loss_of(model, head, make_batch([training[i] for i in rng.choice(len(training), schedule.batch)], rng))

    def validate() -> dict:
        errors = predict(model, head, held[:VALIDATION_SAMPLES]).errors_m
        return {"val_median_mm": 1000 * float(np.median(errors))} if len(errors) else {}

    result = run(model, schedule, loss_of_step, validate, f"keypoints {head}")
    model.eval()
    with torch.inference_mode():
        predictions = predict(model, head, held) if held else None
        val_loss = float(np.mean([float(loss_of(model, head, make_batch(held[i : i + 64], None))) for i in range(0, len(held), 64)])) if held else float("nan")
    calibration, metrics = None, {"validation_loss": val_loss, "held_out_views": len(held), "training_views": len(training)}
    if predictions is not None:
        metrics["keypoints"] = {name: error_summary(predictions.errors_m[:, k], ERROR_THRESHOLD_M) for k, name in enumerate(category_names)}
        if predictions.features is not None:
            calibration, metrics["confidence"] = calibrate(predictions, [s.instance for s in held], category_names)
    return model, replace(result, validation=metrics), calibration


def calibrate(predictions: Predictions, instances: Sequence[int], names: tuple[str, ...]) -> tuple[dict, dict]:
    """The Platt model fitted on every held-out view, and cross-fitted AUROC / ECE / reliability per keypoint."""
    correct = predictions.errors_m <= ERROR_THRESHOLD_M
    instances = np.asarray(instances)
    distinct = np.unique(instances)
    fold = np.isin(instances, distinct[::2])
    confidence = np.zeros_like(predictions.errors_m)
    if len(distinct) >= 2:
        for part in (fold, ~fold):
            fitted = fit_platt(predictions.features[~part], correct[~part])
            confidence[part] = apply_platt(fitted, torch.from_numpy(predictions.features[part])).numpy()
    calibration = fit_platt(predictions.features, correct)
    if len(distinct) < 2:
        confidence = apply_platt(calibration, torch.from_numpy(predictions.features)).numpy()
    report = {
        name: {
            "auroc": auroc(confidence[:, k], ~correct[:, k]),
            "ece": expected_calibration_error(confidence[:, k], correct[:, k]),
            "accepted_fraction_at_0.5": float(np.mean(confidence[:, k] >= 0.5)),
        }
        for k, name in enumerate(names)
    }
    report["all"] = {
        "auroc": auroc(confidence.ravel(), ~correct.ravel()),
        "ece": expected_calibration_error(confidence.ravel(), correct.ravel()),
        "reliability": reliability(confidence, correct),
    }
    return calibration, report
