"""Labelled training frames: labels agree with the rendered scene, datasets are deterministic and resumable."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from kpam_bt.errors import UserInputError
from kpam_bt.perception.data import generate_cmd
from kpam_bt.perception.data.format import KEYPOINT_STATES, NETWORK_SIZE, VIEW_KINDS, iter_shards, read_manifest
from kpam_bt.perception.data.generate import generate_dataset, stored_frame
from kpam_bt.perception.data.scenes import scene_frames
from kpam_bt.perception.pointcloud import backproject, project
from kpam_bt.transforms import transform_points
from kpam_bt.world.objects.asset import load_asset
from kpam_bt.world.objects.instance import instance_name

VISIBLE = KEYPOINT_STATES.index("visible")
ON_SURFACE = ("bottom_center",)


@pytest.fixture(scope="module")
def mug_scene(tmp_path_factory):
    instances = tmp_path_factory.mktemp("instances")
    return list(scene_frames("mug", "train", 0, 0, instances)), instances


def test_a_scene_renders_every_view_kind_at_the_trial_resolution(mug_scene):
    frames, _ = mug_scene
    assert {frame.view for frame in frames} == set(VIEW_KINDS)
    for frame in frames:
        height, width = (480, 640) if frame.view == "fixed_in_hand" else (240, 320)
        assert frame.observation.rgb.shape == (height, width, 3)
        assert frame.semantic.shape == frame.target.shape == (height, width)
        assert frame.target.any() and np.all(frame.semantic[frame.target] == 1)


def test_target_pixels_lie_on_the_object_surface(mug_scene):
    frames, instances = mug_scene
    asset = load_asset(instances / instance_name("mug", "train", frames[0].instance))
    mesh = trimesh.load(asset.visual_path, force="mesh", process=False)
    surface_O = cKDTree(trimesh.sample.sample_surface_even(mesh, 20000, seed=0)[0])
    names = list(asset.keypoints_O)
    for frame in frames:
        obs = frame.observation
        points_W = backproject(frame.clean_depth, obs.K, obs.X_WC, frame.target)
        # X_WO from the labelled keypoints: they are the object's keypoints moved rigidly
        p_O = np.array([asset.keypoints_O[name] for name in names])
        R, t = _rigid_fit(p_O, frame.keypoints_W)
        points_O = (points_W - t) @ R
        distance, _ = surface_O.query(points_O)
        assert np.quantile(distance, 0.95) < 0.01, frame.view


def test_visible_keypoints_project_onto_their_stored_pixel_next_to_the_target(mug_scene):
    frames, _ = mug_scene
    seen = 0
    for frame in frames:
        stored = stored_frame(frame)
        assert stored["semantic"].shape == stored["target"].shape == (NETWORK_SIZE[1], NETWORK_SIZE[0])
        uv, z = project(stored["keypoints_C"], stored["K"], np.eye(4))
        np.testing.assert_allclose(uv, stored["keypoints_uv"], atol=1e-4)
        np.testing.assert_allclose(transform_points(stored["X_WC"], stored["keypoints_C"]), frame.keypoints_W, atol=1e-9)
        for name, (u, v), state in zip(frame.keypoint_names, np.round(uv).astype(int), frame.keypoint_state):
            if state == VISIBLE and name in ON_SURFACE:  # top_center and handle_center lie in free space
                seen += 1
                window = stored["target"][max(v - 2, 0) : v + 3, max(u - 2, 0) : u + 3]
                assert window.any(), frame.view
    assert seen > 0


def test_same_seed_same_arrays_whatever_the_workers(tmp_path):
    one = generate_dataset("mug", "train", 10, tmp_path / "one", seed=3, workers=1, progress=False)
    two = generate_dataset("mug", "train", 10, tmp_path / "two", seed=3, workers=2, progress=False)
    assert one["complete"] and two["complete"] and one["view_counts"] == two["view_counts"]
    for a, b in zip(iter_shards(tmp_path / "one"), iter_shards(tmp_path / "two"), strict=True):
        for name in a.arrays:
            np.testing.assert_array_equal(a.arrays[name], b.arrays[name], err_msg=name)
    assert len(next(iter_shards(tmp_path / "one"))) == 10


def _args(out_dir: Path, **changes) -> argparse.Namespace:
    values = dict(category="shoe", split="train", count=65, out_dir=str(out_dir), seed=0, workers=1)
    values.update(changes)
    return argparse.Namespace(**values)


@pytest.mark.slow
def test_resume_skips_finished_shards_and_refuses_another_dataset(tmp_path, capsys):
    out = tmp_path / "data"
    assert generate_cmd.main(_args(out)) == 0
    manifest = read_manifest(out)
    assert manifest["complete"] and [e["frames"] for e in manifest["shards"]] == [64, 1]
    first = out / "shard_00000.npz"
    before = first.stat().st_mtime_ns
    (out / "shard_00001.npz").unlink()
    assert generate_cmd.main(_args(out)) == 0
    assert first.stat().st_mtime_ns == before and (out / "shard_00001.npz").is_file()
    with pytest.raises(UserInputError) as refused:
        generate_cmd.main(_args(out, seed=1))
    assert "seed" in str(refused.value)


def test_a_mismatched_manifest_is_refused_with_what_differs(tmp_path):
    from kpam_bt.cli import main

    out = tmp_path / "data"
    out.mkdir()
    manifest = {"format": "kpam_bt-frames", "format_version": 1, "generator_version": "1", "category": "mug",
                "split": "train", "seed": 0, "count": 64, "shards": []}
    (out / "manifest.json").write_text(json.dumps(manifest))
    assert main(["data", "generate", "shoe", "--count", "64", "--out", str(out)]) == 2
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json"]


@pytest.mark.parametrize(
    "argv",
    [
        ["data", "generate", "teapot", "--count", "8"],
        ["data", "generate", "mug", "--count", "0"],
        ["data", "generate", "mug", "--count", "8", "--seed", "-1"],
        ["data", "generate", "mug", "--count", "8", "--workers", "0"],
        ["data", "generate", "mug", "--count", "8", "--workers", "100000"],
    ],
)
def test_bad_inputs_exit_2_and_create_nothing(tmp_path, capsys, argv):
    from kpam_bt.cli import main

    out = tmp_path / "data"
    assert main([*argv, "--out", str(out)]) == 2
    assert not out.exists()
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_a_non_empty_folder_without_manifest_is_refused(tmp_path):
    from kpam_bt.cli import main

    (tmp_path / "notes.txt").write_text("mine")
    assert main(["data", "generate", "mug", "--count", "8", "--out", str(tmp_path)]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def _rigid_fit(p_O: np.ndarray, p_W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, t with p_W = R p_O + t (Kabsch); three non-collinear keypoints fix it."""
    c_O, c_W = p_O.mean(axis=0), p_W.mean(axis=0)
    U, _, Vt = np.linalg.svd((p_O - c_O).T @ (p_W - c_W))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, c_W - R @ c_O
