"""`kpam-bt bench perception [--count N] [--seed S] [--json]`: the learned perception on never-seen instances.

Renders N labelled frames per category (default 240) from test-split instances (never trained on:
small mugs and every shoe style among them) at the trees' viewpoints, as a trial renders them
(kpam_bt/perception/data/scenes.py with domain randomisation off: the wrist camera at the
perception pose and at viewpoint-recovery poses, the fixed camera with the object in the hand),
and runs on each:

- segmentation: the learned segmenter and the geometric one (depth only, the fallback stage),
  each against the frame's true instance mask (mask IoU; a view where a segmenter finds nothing
  scores 0);
- keypoints: the vote network (calibrated confidence) and the mankey-style baseline head, both on
  the learned segmenter's mask, against the true keypoints: per keypoint median / p95 error [mm]
  and the fraction over 2 cm over all detections (a keypoint without a position counts as over),
  and over the detections the tree's confidence threshold (CheckKeypointConfidence) accepts, with
  the acceptance rate; AUROC of the confidence for "error > 2 cm" and the expected calibration
  error (kpam_bt/perception/metrics.py), pooled over keypoints;
- latency per object on one thread: learned segmentation + keypoints (the geometric segmenter's
  alone beside it).

The baseline reports no confidence (every detection is accepted; its AUROC is null). With --json
the last line is ``{"categories": {CATEGORY: {"keypoints": {NAME: {"median_mm", "p95_mm",
"frac_over_2cm", "accepted_median_mm", "accepted_p95_mm", "accept_rate"}}, "auroc", "ece",
"mask_iou", "latency_ms", "frames", "by_view": {VIEW: {"mask_iou", "accept_rate"}}, "by_tag": {TAG: ...},
"baseline": {same keys}, "geometric": {"mask_iou", "latency_ms"}}}, "threshold", "seed"}``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from kpam_bt.errors import UserInputError

DEFAULT_COUNT = 240  # frames per category
TOLERANCE_M = 0.02
CATEGORIES = ("mug", "shoe")


def _tag(category: str, tags: tuple[str, ...]) -> str:
    """The instance's tag the results are broken down by: small or regular mugs, the shoe's style."""
    if category == "mug":
        return "small" if "small" in tags else "regular"
    return tags[0] if tags else category


def _median(values: list[float]) -> float | None:
    return statistics.median(values) if values else None


def _expected_W(frame: Any) -> np.ndarray:
    """Where a tree looks for the object in this view: the holding point in the hand, else above the start area."""
    from kpam_bt.skills.perceive import Perceive

    if frame.view == "fixed_in_hand":
        return np.array(frame.layout.holding_point_W)
    return np.array([*frame.layout.object_start.center_xy, Perceive.Config().expected_height_m])


class _Rows:
    """Per-detection records of one detector: errors [m] (P,) and confidences (P,) per frame, and the frame's view."""

    def __init__(self, names: tuple[str, ...]):
        self.names = names
        self.errors: list[np.ndarray] = []
        self.confidence: list[np.ndarray] = []
        self.views: list[str] = []
        self.tags: list[str] = []

    def add(self, estimate: Any, truth_W: np.ndarray, view: str, tag: str) -> None:
        rows = [estimate.index(name) for name in self.names]
        self.errors.append(np.linalg.norm(estimate.p_W[rows] - truth_W, axis=1))
        self.confidence.append(estimate.confidence[rows])
        self.views.append(view)
        self.tags.append(tag)

    def add_missing(self, view: str, tag: str) -> None:
        self.errors.append(np.full(len(self.names), np.nan))
        self.confidence.append(np.zeros(len(self.names)))
        self.views.append(view)
        self.tags.append(tag)

    def summary(self, threshold: float, with_confidence: bool) -> dict[str, Any]:
        from kpam_bt.perception.metrics import auroc, error_summary, expected_calibration_error

        errors, confidence = np.array(self.errors).reshape(-1, len(self.names)), np.array(self.confidence).reshape(-1, len(self.names))
        accepted = confidence >= threshold
        keypoints = {}
        for k, name in enumerate(self.names):
            overall = error_summary(errors[:, k], TOLERANCE_M)
            kept = error_summary(errors[accepted[:, k], k], TOLERANCE_M)
            keypoints[name] = {
                **overall,
                "accepted_median_mm": kept["median_mm"],
                "accepted_p95_mm": kept["p95_mm"],
                "accept_rate": float(accepted[:, k].mean()) if len(errors) else None,
            }
        finite = np.where(np.isfinite(errors), errors, np.inf)
        bad = finite > TOLERANCE_M
        views, tags = np.array(self.views), np.array(self.tags)
        return {
            "keypoints": keypoints,
            "auroc": auroc(confidence.ravel(), bad.ravel()) if with_confidence else None,
            "ece": expected_calibration_error(confidence.ravel(), ~bad.ravel()) if with_confidence else None,
            "by_view": {
                view: {"accept_rate": float(accepted[views == view].mean())} for view in sorted(set(self.views))
            },
            "by_tag": {
                tag: {
                    "frames": int(np.sum(tags == tag)),
                    "accept_rate": float(accepted[tags == tag].mean()),
                    **{f"accepted_{k}": v for k, v in error_summary(errors[tags == tag][accepted[tags == tag]], TOLERANCE_M).items()},
                }
                for tag in sorted(set(self.tags))
            },
        }


def _bench_category(category: str, count: int, seed: int, instances_dir: Path, threshold: float) -> dict[str, Any]:
    from kpam_bt.perception.data.scenes import SceneConfig, scene_frames
    from kpam_bt.perception.learned.detector import NetworkKeypointDetector
    from kpam_bt.perception.learned.segmenter import LearnedSegmenter
    from kpam_bt.perception.metrics import mask_iou
    from kpam_bt.perception.segmentation import ObjectNotFoundError, segment_object

    segmenter = LearnedSegmenter.load()
    network = NetworkKeypointDetector.load(category)
    baseline = NetworkKeypointDetector.load(category, head="mankey")
    config = SceneConfig(domain_randomisation=False)
    network_rows = baseline_rows = None
    iou: dict[str, list[float]] = {"learned": [], "geometric": []}
    iou_by_view: dict[str, list[float]] = defaultdict(list)
    latency: dict[str, list[float]] = {"network": [], "baseline": [], "geometric": []}  # per object [ms]
    frames = 0
    scene = 0
    from tqdm import tqdm

    with tqdm(total=count, desc=f"bench perception {category}", unit="frame") as bar:
        while frames < count:
            for frame in scene_frames(category, "test", scene, seed, instances_dir, config):
                if frames >= count:
                    break
                if network_rows is None:
                    network_rows, baseline_rows = _Rows(frame.keypoint_names), _Rows(frame.keypoint_names)
                observation, expected_W = frame.observation, _expected_W(frame)
                tag = _tag(category, frame.tags)
                start_s = time.perf_counter()
                try:
                    geometric = segment_object(
                        observation, expected_W, layout=frame.layout, fixtures=frame.fixtures, robot_parts=frame.robot_parts
                    ).mask
                except ObjectNotFoundError:
                    geometric = np.zeros_like(frame.target)
                latency["geometric"].append(1000.0 * (time.perf_counter() - start_s))
                start_s = time.perf_counter()
                try:
                    mask = segmenter.segment(
                        observation, category, expected_W, layout=frame.layout, fixtures=frame.fixtures,
                        robot_parts=frame.robot_parts,
                    ).mask
                except ObjectNotFoundError:
                    mask = None
                segmentation_ms = 1000.0 * (time.perf_counter() - start_s)
                iou["geometric"].append(mask_iou(geometric, frame.target))
                iou["learned"].append(0.0 if mask is None else mask_iou(mask, frame.target))
                iou_by_view[frame.view].append(iou["learned"][-1])
                if mask is None:
                    network_rows.add_missing(frame.view, tag)
                    baseline_rows.add_missing(frame.view, tag)
                else:
                    for key, rows, detector in (("network", network_rows, network), ("baseline", baseline_rows, baseline)):
                        start_s = time.perf_counter()
                        estimate = detector.detect(observation, mask)
                        latency[key].append(segmentation_ms + 1000.0 * (time.perf_counter() - start_s))
                        rows.add(estimate, frame.keypoints_W, frame.view, tag)
                frames += 1
                bar.update()
            scene += 1
    report = network_rows.summary(threshold, with_confidence=True)
    for view, values in iou_by_view.items():
        report["by_view"].setdefault(view, {})["mask_iou"] = float(np.mean(values))
    base = baseline_rows.summary(threshold, with_confidence=False)
    return {
        **report,
        "mask_iou": float(np.mean(iou["learned"])),
        "latency_ms": _median(latency["network"]),
        "frames": frames,
        "scenes": scene,
        "baseline": {
            **base,
            "mask_iou": float(np.mean(iou["learned"])),
            "latency_ms": _median(latency["baseline"]),
        },
        "geometric": {"mask_iou": float(np.mean(iou["geometric"])), "latency_ms": _median(latency["geometric"])},
    }


def _print(report: dict[str, Any]) -> None:
    def fmt(value: Any, spec: str = ".1f") -> str:
        return "-" if value is None else format(value, spec)

    print(f"confidence threshold {report['threshold']:g} (CheckKeypointConfidence); test-split instances, seed {report['seed']}")
    for category, r in report["categories"].items():
        print(f"\n{category}: {r['frames']} frames from {r['scenes']} scenes")
        print("| detector | keypoint | median [mm] | p95 [mm] | > 2 cm | accepted median [mm] | accepted p95 [mm] | accept rate |")
        print("|---|---|---|---|---|---|---|---|")
        for label, rows in (("network", r), ("mankey baseline", r["baseline"])):
            for name, k in rows["keypoints"].items():
                print(
                    f"| {label} | {name} | {fmt(k['median_mm'])} | {fmt(k['p95_mm'])} | {fmt(k['frac_over_2cm'], '.3f')} | "
                    f"{fmt(k['accepted_median_mm'])} | {fmt(k['accepted_p95_mm'])} | {fmt(k['accept_rate'], '.3f')} |"
                )
        print(
            f"confidence: AUROC {fmt(r['auroc'], '.3f')}, ECE {fmt(r['ece'], '.3f')}; mask IoU learned {r['mask_iou']:.3f}, "
            f"geometric {r['geometric']['mask_iou']:.3f}; latency per object (1 thread): learned segmentation + keypoints "
            f"{fmt(r['latency_ms'])} ms, baseline segmentation + keypoints {fmt(r['baseline']['latency_ms'])} ms, "
            f"geometric segmentation {fmt(r['geometric']['latency_ms'])} ms"
        )
        for view, v in r["by_view"].items():
            print(f"  {view}: mask IoU {fmt(v.get('mask_iou'), '.3f')}, accept rate {fmt(v.get('accept_rate'), '.3f')}")
        for tag, v in r["by_tag"].items():
            print(
                f"  {tag} ({v['frames']} frames): accept rate {fmt(v['accept_rate'], '.3f')}, accepted median "
                f"{fmt(v['accepted_median_mm'])} mm, p95 {fmt(v['accepted_p95_mm'])} mm"
            )


def main(args: argparse.Namespace) -> int:
    import torch

    from kpam_bt.skills.check_confidence import CheckKeypointConfidence

    count = DEFAULT_COUNT if args.count is None else args.count
    if count < 1:
        raise UserInputError(f"--count {count}: must be at least 1")
    if args.seed < 0:
        raise UserInputError(f"--seed {args.seed}: must be >= 0")
    torch.set_num_threads(1)
    threshold = CheckKeypointConfidence.Config().threshold
    report: dict[str, Any] = {"categories": {}, "threshold": threshold, "seed": args.seed}
    with tempfile.TemporaryDirectory(prefix="kpam_bt_bench_perception_") as scratch:
        for category in CATEGORIES:
            report["categories"][category] = _bench_category(category, count, args.seed, Path(scratch), threshold)
    _print(report)
    if args.json:
        print(json.dumps(report))
    return 0
