"""A dataset of labelled frames on disk: scenes to shards, worker processes, resume, the manifest.

The frame sequence is fixed by (category, split, seed, count): frame f is frame f mod V of scene
f div V, V = len(SceneConfig().views) (8, which divides FRAMES_PER_SHARD, so no scene straddles two
shards); shard j holds frames 64 j .. 64 j + 63 (the last shard fewer, its last scene cut short).
A shard is rendered by one worker from its scenes' own seed streams
(kpam_bt/perception/data/scenes.py), so its arrays do not depend on --workers or on which shards
were rendered before (the .npz bytes, hence sha256, differ between runs: zip entries carry the
time of writing).

Instances (the category's, and the other categories' for distractors) are generated into
DIR/instances/ before any worker starts. The manifest is written before the first shard and
rewritten atomically after each one; a rerun of the same command skips the shards it lists
(and removes temporary files a killed worker left behind).
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import signal
import sys
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from queue import Empty
from typing import Any

import numpy as np

from kpam_bt.errors import KpamBtError, UserInputError, choices
from kpam_bt.perception.data.format import (
    CATEGORY_IDS,
    FORMAT,
    FORMAT_VERSION,
    FRAMES_PER_SHARD,
    MANIFEST,
    NETWORK_SIZE,
    POSE_KINDS,
    VIEW_KINDS,
    at_network_resolution,
    depth_to_mm,
    read_manifest,
    shard_name,
    sha256_of,
    write_manifest,
    write_shard,
)
from kpam_bt.perception.data.scenes import (
    GENERATOR_VERSION,
    LabelledFrame,
    SceneConfig,
    instance_directory,
    scene_frames,
    scene_instances,
)
from kpam_bt.perception.pointcloud import project
from kpam_bt.transforms import inv, transform_points
from kpam_bt.world.objects.instance import SPLIT_IDS, instance_name

IDENTITY_FIELDS = ("generator_version", "category", "split", "seed", "count", "frames_per_shard", "image_size", "randomisation")
"""Manifest fields that must match for a folder to be resumed."""


@dataclass(frozen=True)
class ShardJob:
    """Shard `index` of a dataset: frames first_frame .. first_frame + frames - 1 of the sequence."""

    category: str
    split: str
    seed: int
    index: int
    first_frame: int
    frames: int
    out_dir: Path
    config: SceneConfig


def stored_frame(frame: LabelledFrame) -> dict[str, np.ndarray]:
    """One frame's arrays as a shard stores them (format.py), at the network resolution.

    Masks take each s x s block's centre pixel, as depth does in `at_network_resolution`;
    keypoint pixels are projected with the reduced K; states are those of the full-size capture.
    """
    observation = frame.observation
    rgb, depth_m, K = at_network_resolution(observation.rgb, observation.depth, observation.K)
    s = observation.rgb.shape[1] // NETWORK_SIZE[0]
    uv, _ = project(frame.keypoints_W, K, observation.X_WC)
    return {
        "rgb": rgb,
        "depth_mm": depth_to_mm(depth_m),
        "K": K,
        "X_WC": observation.X_WC,
        "semantic": frame.semantic[s // 2 :: s, s // 2 :: s],
        "target": frame.target[s // 2 :: s, s // 2 :: s],
        "keypoints_C": transform_points(inv(observation.X_WC), frame.keypoints_W),
        "keypoints_uv": uv,
        "keypoint_state": frame.keypoint_state,
        "view": np.uint8(VIEW_KINDS.index(frame.view)),
        "pose": np.uint8(POSE_KINDS.index(frame.pose)),
        "instance": np.int32(frame.instance),
        "scene": np.int32(frame.scene),
    }


def render_shard(job: ShardJob, on_frame: Callable[[], None] = lambda: None) -> dict[str, Any]:
    """Render and write one shard; its manifest entry {file, frames, sha256, view_counts}."""
    per_scene = len(job.config.views)
    last_frame = job.first_frame + job.frames - 1
    stored: list[dict[str, np.ndarray]] = []
    for scene in range(job.first_frame // per_scene, last_frame // per_scene + 1):
        for offset, frame in enumerate(scene_frames(job.category, job.split, scene, job.seed, job.out_dir / "instances", job.config)):
            if job.first_frame <= scene * per_scene + offset <= last_frame:
                stored.append(stored_frame(frame))
                on_frame()
    arrays = {name: np.stack([frame[name] for frame in stored]) for name in stored[0]}
    path = job.out_dir / shard_name(job.index)
    digest = write_shard(path, arrays)
    views = Counter(VIEW_KINDS[int(v)] for v in arrays["view"])
    return {"file": path.name, "frames": len(stored), "sha256": digest, "view_counts": {k: views[k] for k in VIEW_KINDS}}


def _worker(jobs: Any, events: Any) -> None:
    """A worker process: render shards from `jobs` until None, reporting ("frame",), ("shard", entry) or ("error", text)."""
    import traceback

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C and terminates the workers
    for job in iter(jobs.get, None):
        try:
            events.put(("shard", render_shard(job, lambda: events.put(("frame",)))))
        except Exception:
            events.put(("error", traceback.format_exc()))
            return


def check_inputs(category: str, split: str, count: int, seed: int, workers: int) -> None:
    """Every problem with the arguments at once, as a UserInputError."""
    problems = []
    if category not in CATEGORY_IDS:
        problems.append(f"category: '{category}' is not a category with training data {choices(CATEGORY_IDS)}")
    if split not in SPLIT_IDS:
        problems.append(f"--split: '{split}' is not a split {choices(SPLIT_IDS)}")
    if count < 1:
        problems.append(f"--count: {count}, must be at least 1 frame")
    if seed < 0:
        problems.append(f"--seed: {seed}, must be >= 0")
    cores = os.cpu_count() or 1
    if not 1 <= workers <= cores:
        problems.append(f"--workers: {workers}, must be 1 to {cores} (this machine's cores)")
    if problems:
        raise UserInputError(problems)


def _new_manifest(category: str, split: str, count: int, seed: int, config: SceneConfig) -> dict[str, Any]:
    from kpam_bt import registry

    scenes = range(-(-count // len(config.views)))
    used = {name: sorted({scene_instances(category, split, s, seed, config)[name] for s in scenes}) for name in CATEGORY_IDS}
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "generator_version": GENERATOR_VERSION,
        "category": category,
        "split": split,
        "seed": seed,
        "count": count,
        "frames_per_shard": FRAMES_PER_SHARD,
        "image_size": list(NETWORK_SIZE),
        "keypoints": list(registry.load("category", category).keypoint_names),
        "randomisation": json_plain(dataclasses.asdict(config)),
        "instances": [instance_name(category, split, i) for i in used[category]],
        "distractor_instances": [instance_name(name, split, i) for name in CATEGORY_IDS if name != category for i in used[name]],
        "shards": [],
        "complete": False,
        "view_counts": {kind: 0 for kind in VIEW_KINDS},
    }


def json_plain(value: Any) -> Any:
    """Tuples as lists, recursively, so a config compares equal to its JSON round trip."""
    if isinstance(value, dict):
        return {key: json_plain(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_plain(item) for item in value]
    return value


def _open_folder(out_dir: Path, wanted: dict[str, Any]) -> dict[str, Any]:
    """The manifest to continue: the folder's own when it holds this run, else `wanted` (nothing written yet)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise UserInputError(f"--out: {out_dir} is a file, not a dataset folder")
    if (out_dir / MANIFEST).exists():
        found = read_manifest(out_dir)
        differs = [f"{key} {found.get(key)!r} (asked: {wanted[key]!r})" for key in IDENTITY_FIELDS if found.get(key) != wanted[key]]
        if differs:
            raise UserInputError(f"--out: {out_dir} holds another dataset: {'; '.join(differs)} (use a new folder)")
        return found
    if out_dir.is_dir() and any(out_dir.iterdir()):
        raise UserInputError(f"--out: {out_dir} is not empty and has no {MANIFEST} (use a new or empty folder)")
    return wanted


def _record(manifest: dict[str, Any], entry: dict[str, Any], shards: int) -> None:
    manifest["shards"] = sorted([*manifest["shards"], entry], key=lambda e: e["file"])
    manifest["complete"] = len(manifest["shards"]) == shards
    manifest["view_counts"] = {kind: sum(e["view_counts"][kind] for e in manifest["shards"]) for kind in VIEW_KINDS}


def generate_dataset(
    category: str,
    split: str,
    count: int,
    out_dir: str | Path,
    seed: int = 0,
    workers: int = 1,
    progress: bool = True,
) -> dict[str, Any]:
    """Render `count` labelled frames into out_dir (or finish a folder this same call started); the manifest.

    Raises UserInputError before touching the disk when an argument is invalid, out_dir holds another
    dataset (naming the fields that differ), or out_dir is a non-empty folder without a manifest.
    """
    from tqdm import tqdm

    check_inputs(category, split, count, seed, workers)
    out_dir = Path(out_dir)
    config = SceneConfig()
    manifest = _open_folder(out_dir, _new_manifest(category, split, count, seed, config))
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in out_dir.glob(".shard_*.npz"):
        stale.unlink()
    done = {e["file"] for e in manifest["shards"] if (out_dir / e["file"]).is_file() and sha256_of(out_dir / e["file"]) == e["sha256"]}
    manifest["shards"] = [e for e in manifest["shards"] if e["file"] in done]
    shard_count = -(-count // FRAMES_PER_SHARD)
    manifest["complete"] = len(done) == shard_count
    write_manifest(out_dir, manifest)
    for name in manifest["instances"] + manifest["distractor_instances"]:
        other, _, index = name.rsplit("_", 2)
        instance_directory(other, split, int(index), out_dir / "instances")
    jobs = [
        ShardJob(category, split, seed, j, j * FRAMES_PER_SHARD, min(FRAMES_PER_SHARD, count - j * FRAMES_PER_SHARD), out_dir, config)
        for j in range(shard_count)
        if shard_name(j) not in done
    ]
    initial = sum(e["frames"] for e in manifest["shards"])
    with tqdm(total=count, initial=initial, unit="frame", file=sys.stderr, disable=not progress, smoothing=0.1) as bar:
        if workers == 1:
            for job in jobs:
                _record(manifest, render_shard(job, lambda: bar.update(1)), shard_count)
                write_manifest(out_dir, manifest)
        else:
            _render_in_pool(jobs, workers, bar, lambda entry: (_record(manifest, entry, shard_count), write_manifest(out_dir, manifest)))
    return manifest


def _render_in_pool(jobs: list[ShardJob], workers: int, bar: Any, on_shard: Callable[[dict[str, Any]], Any]) -> None:
    """Render the jobs in `workers` forked processes; any exit (Ctrl-C, a worker's error) terminates them."""
    context = multiprocessing.get_context("fork")
    job_queue, events = context.Queue(), context.Queue()
    for job in [*jobs, *[None] * workers]:
        job_queue.put(job)
    processes = [context.Process(target=_worker, args=(job_queue, events), daemon=True) for _ in range(workers)]
    for process in processes:
        process.start()
    try:
        remaining = len(jobs)
        while remaining:
            try:
                event = events.get(timeout=1.0)
            except Empty:
                dead = [process.exitcode for process in processes if process.exitcode not in (None, 0)]
                if dead:
                    raise KpamBtError(f"a data worker died (exit code {dead[0]})") from None
                continue
            if event[0] == "frame":
                bar.update(1)
            elif event[0] == "shard":
                on_shard(event[1])
                remaining -= 1
            else:
                raise KpamBtError(f"a data worker failed:\n{event[1]}")
    finally:
        for process in processes:
            if process.is_alive():
                process.terminate()
            process.join(timeout=5.0)
