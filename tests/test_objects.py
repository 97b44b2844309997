"""Object categories and asset directories: generation, determinism, splits, the loader and its errors."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml

from kpam_bt import registry
from kpam_bt.cli import main as cli_main
from kpam_bt.errors import AssetError
from kpam_bt.world.objects import instance, mug, shoe
from kpam_bt.world.objects.asset import load_asset
from kpam_bt.transforms import make_X
from kpam_bt.world.objects.pieces import read_obj_pieces
from kpam_bt.world.objects.spawn import spawn_object


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("KPAM_BT_CACHE", str(tmp_path / "cache"))


@pytest.fixture(scope="module")
def mug_dir(tmp_path_factory) -> Path:
    return mug.generate("test", 0, tmp_path_factory.mktemp("mugs"))


def test_categories_are_registered_with_their_keypoints():
    assert registry.load("category", "mug").keypoint_names == ("top_center", "bottom_center", "handle_center")
    assert registry.load("category", "shoe").keypoint_names == (
        "toe_bottom", "ball_bottom", "arch_bottom", "heel_bottom", "heel_top", "toe_top")


@pytest.mark.parametrize("module", [mug, shoe])
def test_generation_is_deterministic(module, tmp_path):
    first = module.generate("test", 3, tmp_path / "a")
    second = module.generate("test", 3, tmp_path / "b")
    for name in ("object.yaml", "visual.obj", "collision_07.obj"):
        assert (first / name).read_bytes() == (second / name).read_bytes()
    assert module.sample_params("train", 3) != module.sample_params("test", 3)


@pytest.mark.parametrize("module", [mug, shoe])
def test_splits_are_disjoint(module):
    def key(params) -> tuple:
        return tuple(round(v, 6) if isinstance(v, float) else v for v in dataclasses.astuple(params))

    train = {key(module.sample_params("train", i)) for i in range(300)}
    test = {key(module.sample_params("test", i)) for i in range(300)}
    assert len(train) == 300 and len(test) == 300
    assert not train & test


def test_small_mugs_are_in_the_test_split_only_and_match_the_paper_definition():
    test = [mug.sample_params("test", i) for i in range(100)]
    train = [mug.sample_params("train", i) for i in range(100)]
    assert np.mean([p.small for p in test]) == pytest.approx(0.2)
    assert not any(p.small for p in train)
    for p in test + train:
        assert (p.hole_min_m < 0.02) == p.small
        assert p.hole_min_m > 0.012 + (0.010 if not p.small else 0.001)  # a 1.2 cm peg fits, regular ones with room


def test_generated_variation_is_wide():
    mugs = [mug.sample_params(s, i) for s in ("train", "test") for i in range(60)]
    shoes = [shoe.sample_params(s, i) for s in ("train", "test") for i in range(60)]
    assert {p.handle_shape for p in mugs} == set(mug.HANDLE_SHAPES)
    assert {p.style for p in shoes} == set(shoe.STYLES)
    heights = [p.height_m for p in mugs]
    lengths = [p.length_m for p in shoes]
    assert max(heights) - min(heights) > 0.04
    assert min(lengths) < 0.18 and max(lengths) > 0.29
    assert any(p.radius_top_m > 1.1 * p.radius_bottom_m for p in mugs) and any(p.radius_top_m < 0.9 * p.radius_bottom_m for p in mugs)


@pytest.mark.parametrize("module", [mug, shoe])
def test_every_generated_instance_loads_and_spawns_with_every_piece(module, tmp_path):
    import pybullet as p

    low, high = (0.15, 0.55) if module is mug else (0.10, 0.85)
    client = p.connect(p.DIRECT)
    try:
        for split in ("train", "test"):
            for index in range(10):
                directory = module.generate(split, index, tmp_path)
                asset = load_asset(directory)
                spec = yaml.safe_load((directory / "object.yaml").read_text())
                pieces = sum(len(read_obj_pieces(directory / name)) for name in spec["collision"])
                assert asset.collision_piece_count == pieces == len(spec["collision"]) > 16
                body = spawn_object(client, asset, make_X(p=[index, 0.0, 0.0]))
                assert len(p.getCollisionShapeData(body, -1, physicsClientId=client)) == pieces
                assert set(asset.keypoints_O) == set(module.KEYPOINT_NAMES)
                assert low < asset.mass_kg < high
                # inertia of a hand-sized object, from its geometry: far below pybullet_data mug.urdf's diag(1, 1, 1)
                assert np.all(asset.inertia_diag_kgm2 > 1e-5) and np.all(asset.inertia_diag_kgm2 < 1e-2)
                assert np.allclose(asset.R_OI @ asset.R_OI.T, np.eye(3)) and np.linalg.det(asset.R_OI) > 0
                assert asset.tags and asset.color[3] == 1.0
    finally:
        p.disconnect(client)


def test_mug_keypoints_match_the_geometry(mug_dir):
    asset = load_asset(mug_dir)
    params = mug.sample_params("test", 0)
    lo, hi = asset.bounds_O
    assert lo[2] == pytest.approx(0.0, abs=1e-6) and hi[2] == pytest.approx(params.height_m, abs=1e-6)
    assert np.allclose(asset.keypoints_O["top_center"], [0, 0, params.height_m])
    handle = asset.keypoints_O["handle_center"]
    assert handle[0] > params.outer_radius(handle[2]) and abs(handle[1]) < 1e-9 and hi[0] > handle[0]


def test_shoe_keypoints_match_the_geometry(tmp_path):
    directory = shoe.generate("test", 1, tmp_path)
    asset = load_asset(directory)
    lo, hi = asset.bounds_O
    k = asset.keypoints_O
    assert lo[2] == pytest.approx(0.0, abs=1e-6)
    assert k["heel_bottom"][0] == pytest.approx(lo[0], abs=1e-6) and k["toe_bottom"][0] == pytest.approx(hi[0], abs=1e-6)
    assert k["heel_bottom"][0] < k["arch_bottom"][0] < k["ball_bottom"][0] < k["toe_top"][0] < k["toe_bottom"][0]
    assert k["heel_top"][2] > k["toe_top"][2] > k["ball_bottom"][2] + 0.02


def test_a_failed_write_leaves_nothing_behind(tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(instance, "obj_text", broken)
    with pytest.raises(OSError):
        mug.generate("train", 0, tmp_path)
    assert list(tmp_path.iterdir()) == []


def test_cli_generates_instances(tmp_path, capsys):
    assert cli_main(["objects", "generate", "shoe", "--split", "train", "--count", "2", "--start", "5", "--out", str(tmp_path)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shoe_train_0005", "shoe_train_0006"]
    load_asset(tmp_path / "shoe_train_0006")


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["cup"], "unknown category 'cup' (mug, shoe)"),
        (["mug", "--count", "0"], "--count"),
    ],
)
def test_cli_rejects_bad_input_with_exit_2(argv, message, tmp_path, capsys):
    count = [] if "--count" in argv else ["--count", "1"]
    assert cli_main(["objects", "generate", *argv, *count, "--split", "test", "--out", str(tmp_path)]) == 2
    assert message in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def _copy(mug_dir: Path, tmp_path: Path) -> Path:
    target = tmp_path / "asset"
    shutil.copytree(mug_dir, target)
    return target


def _edit(directory: Path, **changes) -> None:
    spec = yaml.safe_load((directory / "object.yaml").read_text())
    spec.update(changes)
    (directory / "object.yaml").write_text(yaml.safe_dump(spec))


def _problems(directory: Path) -> str:
    with pytest.raises(AssetError) as caught:
        load_asset(directory)
    return "\n".join(caught.value.problems)


def test_loader_missing_object_yaml(tmp_path):
    assert "object.yaml: missing file" in _problems(tmp_path)


def test_loader_unknown_category_lists_the_installed_ones(mug_dir, tmp_path):
    directory = _copy(mug_dir, tmp_path)
    _edit(directory, category="cup")
    text = _problems(directory)
    assert "object.yaml: category: unknown category 'cup' (mug, shoe)" in text


def test_loader_wrong_keypoint_names_lists_the_categorys(mug_dir, tmp_path):
    directory = _copy(mug_dir, tmp_path)
    spec = yaml.safe_load((directory / "object.yaml").read_text())
    keypoints = spec["keypoints"]
    keypoints["handle"] = keypoints.pop("handle_center")
    _edit(directory, keypoints=keypoints)
    text = _problems(directory)
    assert "keypoints: missing handle_center; not of category mug: handle" in text
    assert "(the mug keypoints are top_center, bottom_center, handle_center)" in text


def test_loader_missing_mesh_files(mug_dir, tmp_path):
    directory = _copy(mug_dir, tmp_path)
    (directory / "visual.obj").unlink()
    (directory / "collision_03.obj").unlink()
    lines = _problems(directory).splitlines()
    assert len(lines) == 2
    assert "object.yaml: visual: missing file" in lines[0] and "visual.obj" in lines[0]
    assert "object.yaml: collision[3]: missing file" in lines[1] and "collision_03.obj" in lines[1]


def test_loader_unreadable_meshes(mug_dir, tmp_path):
    directory = _copy(mug_dir, tmp_path)
    (directory / "visual.obj").write_text("this is not a mesh\n")
    (directory / "collision_00.obj").write_text("v 0 0 0\nf 1 2 3\n")
    text = _problems(directory)
    assert "object.yaml: visual: unreadable mesh" in text
    assert "object.yaml: collision[0]: unreadable mesh" in text


def test_loader_bad_values(mug_dir, tmp_path):
    directory = _copy(mug_dir, tmp_path)
    _edit(directory, mass_kg=-1, color=[2, 0, 0], colour=[1, 0, 0])
    text = _problems(directory)
    assert "mass_kg: expected a positive number" in text
    assert "color: expected [r, g, b]" in text
    assert "colour: unknown field" in text


def test_loader_decomposes_a_user_mesh_without_collision_and_caches_it(tmp_path):
    directory = tmp_path / "user_box"
    directory.mkdir()
    trimesh.creation.box(extents=[0.06, 0.06, 0.09]).export(directory / "visual.obj")
    keypoints = {"top_center": [0, 0, 0.045], "bottom_center": [0, 0, -0.045], "handle_center": [0.04, 0, 0]}
    (directory / "object.yaml").write_text(
        yaml.safe_dump({"category": "mug", "keypoints": keypoints, "visual": "visual.obj", "mass_kg": 0.3})
    )
    first = load_asset(directory)
    assert first.name == "user_box" and first.collision_piece_count >= 1
    assert all(tmp_path / "cache" in path.parents for path in first.collision_paths)
    stamp = first.collision_paths[0].stat().st_mtime_ns
    second = load_asset(directory)
    assert second.collision_paths == first.collision_paths and second.collision_paths[0].stat().st_mtime_ns == stamp
    # a solid box of 0.3 kg: I_xx = m (b^2 + c^2) / 12
    assert np.sort(first.inertia_diag_kgm2)[0] == pytest.approx(0.3 * (0.06**2 + 0.06**2) / 12, rel=1e-3)


def test_pybullets_file_cache_is_emptied_before_an_object_beyond_the_limit_and_meshes_still_load(tmp_path, monkeypatch):
    import pybullet as p

    from kpam_bt.world.objects import spawn

    parsed = spawn.ParsedMeshes(limit=2)
    monkeypatch.setattr(spawn, "PARSED_MESHES", parsed)
    assets = [load_asset(mug.generate("test", index, tmp_path)) for index in range(3)]
    client = p.connect(p.DIRECT)
    try:
        seen = []
        for index, asset in enumerate(assets + assets[2:]):
            body = spawn_object(client, asset, make_X(p=[index, 0.0, 0.0]))
            assert p.getVisualShapeData(body, physicsClientId=client)[0][4].decode() == str(asset.visual_path)
            seen.append(set(parsed.paths))
    finally:
        p.disconnect(client)
    first, second, third = (str(asset.visual_path) for asset in assets)
    assert seen == [{first}, {first, second}, {third}, {third}]  # emptied before the third object, not for a known one
