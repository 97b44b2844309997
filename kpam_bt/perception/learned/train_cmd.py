"""`kpam-bt train {segmentation,keypoints}`: train from generated data, write the checkpoint and its card."""

from __future__ import annotations

import argparse
import shlex
from dataclasses import replace
from pathlib import Path

from kpam_bt import registry
from kpam_bt.errors import UserInputError
from kpam_bt.perception.data.format import FORMAT_VERSION
from kpam_bt.perception.learned import checkpoint, inputs, train_keypoints, train_segmentation
from kpam_bt.perception.learned.dataset import CLASSES, check_datasets
from kpam_bt.perception.learned.training import Schedule


def main(args: argparse.Namespace) -> int:
    out = Path(args.out_path)
    if out.suffix != ".pt":
        raise UserInputError(f"--out {out}: a checkpoint file name ends in .pt")
    if args.minutes is not None and not args.minutes > 0:
        raise UserInputError(f"--minutes {args.minutes}: must be positive")
    if args.kind == "segmentation":
        if args.head != "votes":
            raise UserInputError(f"--head {args.head}: only keypoints have heads")
        summary = check_datasets(args.data_dirs, None)
        schedule = _capped(train_segmentation.SCHEDULE, args.minutes)
        model, result, _ = train_segmentation.train(args.data_dirs, args.seed, schedule)
        contents = {"kind": "segmentation", "head": None, "category": None, "categories": list(CLASSES[1:]), "keypoint_names": [],
                    "network": train_segmentation.NETWORK.as_dict(), "calibration": None}
    else:
        if not args.category:
            raise UserInputError("--category: keypoints train for one category (e.g. --category mug)")
        names = tuple(registry.load("category", args.category).keypoint_names)
        summary = check_datasets(args.data_dirs, args.category)
        schedule = _capped(train_keypoints.SCHEDULES[args.head], args.minutes)
        model, result, calibration = train_keypoints.train(names, args.data_dirs, args.head, args.seed, schedule)
        contents = {"kind": "keypoints", "head": args.head, "category": args.category, "categories": [args.category],
                    "keypoint_names": list(names), "network": train_keypoints.network_config(args.head, len(names)).as_dict(),
                    "calibration": calibration}
    contents |= {
        "state_dict": model.state_dict(),
        "input": {"crop_size": inputs.CROP_SIZE, "crop_scale": inputs.CROP_SCALE, "xyz_scale_per_m": inputs.XYZ_SCALE_PER_M,
                  "segmenter_stride": inputs.SEGMENTER_STRIDE, "data_format_version": FORMAT_VERSION},
        "data": [{k: v for k, v in entry.items() if v is not None} for entry in summary],
    }
    card = {
        "kind": contents["kind"], "head": contents["head"], "category": contents["category"], "categories": contents["categories"],
        "keypoint_names": contents["keypoint_names"], "data": summary, "seed": args.seed,
        "training_time_s": round(result.seconds, 1), "steps": result.steps_done, "steps_planned": result.steps_planned,
        "cut_short_by_minutes_cap": result.cut_short, "minutes_cap": schedule.minutes, "batch": schedule.batch,
        "final_train_loss": result.final_train_loss, "validation": result.validation,
        "parameters": sum(p.numel() for p in model.parameters()),
        "command": _command(args),
    }
    digest = checkpoint.save(out, contents, card)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB, sha256 {digest[:12]}) and {checkpoint.card_path(out)}")
    return 0


def _capped(schedule: Schedule, minutes: float | None) -> Schedule:
    return schedule if minutes is None else replace(schedule, minutes=minutes)


def _command(args: argparse.Namespace) -> str:
    words = ["kpam-bt", "train", args.kind]
    if args.category:
        words += ["--category", args.category]
    for directory in args.data_dirs:
        words += ["--data", str(directory)]
    words += ["--out", str(args.out_path), "--seed", str(args.seed)]
    if args.kind == "keypoints":
        words += ["--head", args.head]
    if args.minutes is not None:
        words += ["--minutes", f"{args.minutes:g}"]
    return shlex.join(words)
