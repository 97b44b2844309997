"""The optimisation loop both trainers share: a fixed number of AdamW steps, a wall-clock cap, a progress bar.

Training is deterministic for a seed: the step count is fixed, batches and augmentation come from
one generator seeded with it; the cap (minutes) only cuts the run short, and the result says so.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm


@dataclass(frozen=True)
class Schedule:
    """steps of AdamW at peak lr_max (one-cycle), weight decay; validation every validate_every steps."""

    steps: int
    batch: int
    lr_max: float
    minutes: float
    weight_decay: float = 1e-4
    validate_every: int = 250


@dataclass(frozen=True)
class TrainingRun:
    """What the loop did: steps done of planned, wall time [s], whether the cap cut it short, losses."""

    steps_done: int
    steps_planned: int
    seconds: float
    cut_short: bool
    final_train_loss: float
    validation: dict


def seed_everything(seed: int) -> np.random.Generator:
    torch.manual_seed(seed)
    return np.random.default_rng(seed)


def run(
    model: torch.nn.Module,
    schedule: Schedule,
    loss_of_step: Callable[[int], torch.Tensor],
    validate: Callable[[], dict],
    label: str,
) -> TrainingRun:
    """Run schedule.steps steps of loss_of_step(step) (a batch's loss) unless schedule.minutes pass first.

    validate() returns a dict of numbers (shown on the bar; the last one is the run's validation).
    """
    optimiser = torch.optim.AdamW(model.parameters(), lr=schedule.lr_max, weight_decay=schedule.weight_decay)
    scheduler = torch.optim.lr_scheduler.OneCycleLR(optimiser, schedule.lr_max, total_steps=schedule.steps, pct_start=0.15)
    start, deadline = time.monotonic(), time.monotonic() + 60.0 * schedule.minutes
    recent: list[float] = []
    validation: dict = {}
    bar = tqdm(range(schedule.steps), desc=label, unit="step", dynamic_ncols=True)
    step = 0
    for step in bar:
        if time.monotonic() > deadline:
            break
        model.train()
        loss = loss_of_step(step)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        scheduler.step()
        recent = (recent + [float(loss)])[-100:]
        if (step + 1) % schedule.validate_every == 0:
            validation = _validated(model, validate)
        bar.set_postfix(loss=f"{np.mean(recent):.4f}", **{k: f"{v:.4g}" for k, v in validation.items()})
    else:
        step = schedule.steps
    bar.close()
    cut_short = step < schedule.steps
    if cut_short:
        print(f"{label}: the {schedule.minutes:g} min cap stopped training after {step} of {schedule.steps} steps")
    validation = _validated(model, validate)
    return TrainingRun(step, schedule.steps, time.monotonic() - start, cut_short, float(np.mean(recent)) if recent else float("nan"), validation)


def _validated(model: torch.nn.Module, validate: Callable[[], dict]) -> dict:
    model.eval()
    with torch.inference_mode():
        return validate()
