"""Training the segmenter: per-pixel classes (dataset.CLASSES) from the segmenter's input channels.

Loss: cross-entropy + soft Dice over the object classes, at the segmenter's input resolution
(logits upsampled bilinearly). Augmentation: horizontal flips (a class map has no handedness),
colour gains, depth dropout.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from kpam_bt.perception.learned import inputs as prep
from kpam_bt.perception.learned.augment import colour_jitter, depth_dropout
from kpam_bt.perception.learned.dataset import CLASSES, SegmentationFrames, load_segmentation_frames
from kpam_bt.perception.learned.networks import EncoderDecoder, EncoderDecoderConfig
from kpam_bt.perception.learned.training import Schedule, TrainingRun, run, seed_everything
from kpam_bt.perception.metrics import mask_iou

NETWORK = EncoderDecoderConfig(prep.SEGMENTER_CHANNELS, len(CLASSES), widths=(16, 24, 32, 48), blocks=(0, 1, 1, 1))
SCHEDULE = Schedule(steps=2200, batch=12, lr_max=4e-3, minutes=8.0)
VALIDATION_FRAMES = 96  # held-out frames scored at each progress update (all of them at the end)


def class_logits(model: torch.nn.Module, batch: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """The segmenter's class logits (B, C, *size), upsampled bilinearly from its output."""
    return F.interpolate(model(batch), size=size, mode="bilinear", align_corners=False)


def train(data_dirs: Sequence[str | Path], seed: int, schedule: Schedule = SCHEDULE) -> tuple[EncoderDecoder, TrainingRun, SegmentationFrames]:
    data = load_segmentation_frames(data_dirs)
    rng = seed_everything(seed)
    model = EncoderDecoder(NETWORK)
    train_rows = np.flatnonzero(~data.held_out)
    if len(train_rows) == 0:
        train_rows = np.arange(len(data.frames))
    held_rows = np.flatnonzero(data.held_out)

    def loss_of_step(step: int) -> torch.Tensor:
        rows = rng.choice(train_rows, schedule.batch)
        batch, labels = [], []
        for row in rows:
            frame = data.frames[row]
            frame = replace(frame, rgb=colour_jitter(frame.rgb, rng), depth_m=depth_dropout(frame.depth_m, rng))
            x, y = prep.segmenter_input(frame), data.labels[row]
            if rng.random() < 0.5:
                x, y = x[:, :, ::-1], y[:, ::-1]
            batch.append(np.ascontiguousarray(x))
            labels.append(np.ascontiguousarray(y))
        target = torch.from_numpy(np.stack(labels)).long()
        logits = class_logits(model, torch.from_numpy(np.stack(batch)), target.shape[1:])
        return F.cross_entropy(logits, target) + dice_loss(logits, target)

    def validate(rows: np.ndarray | None = None) -> dict:
        rows = held_rows[:VALIDATION_FRAMES] if rows is None else rows
        return segmentation_metrics(model, data, rows)

    result = run(model, schedule, loss_of_step, lambda: validate(), "segmentation")
    model.eval()
    with torch.inference_mode():
        final = validate(held_rows)
    return model, replace(result, validation=final), data


def dice_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """1 - mean over object classes of 2 |P n T| / (|P| + |T|) with soft P = softmax(logits)."""
    probabilities = torch.softmax(logits, dim=1)[:, 1:]
    truth = F.one_hot(target, logits.shape[1]).permute(0, 3, 1, 2)[:, 1:].float()
    overlap = (probabilities * truth).sum(dim=(0, 2, 3))
    total = probabilities.sum(dim=(0, 2, 3)) + truth.sum(dim=(0, 2, 3))
    return 1.0 - torch.mean((2 * overlap + 1.0) / (total + 1.0))


def segmentation_metrics(model: torch.nn.Module, data: SegmentationFrames, rows: np.ndarray) -> dict:
    """Mean per-frame IoU of each class present, at the network resolution, over frames `rows`."""
    ious: dict[str, list[float]] = {name: [] for name in CLASSES[1:]}
    for start in range(0, len(rows), 32):
        chunk = rows[start : start + 32]
        batch = torch.from_numpy(np.stack([prep.segmenter_input(data.frames[r]) for r in chunk]))
        predicted = class_logits(model, batch, data.full_labels[chunk[0]].shape).argmax(dim=1).numpy()
        for r, p in zip(chunk, predicted):
            for index, name in enumerate(CLASSES[1:], start=1):
                if np.any(data.full_labels[r] == index):
                    ious[name].append(mask_iou(p == index, data.full_labels[r] == index))
    return {f"iou_{name}": float(np.mean(v)) for name, v in ious.items() if v}
