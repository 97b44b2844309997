"""`kpam-bt scene`: the recording of a task's cell with a generated instance, checked with the rerun CLI."""

from __future__ import annotations

from kpam_bt.cli import main
from kpam_bt.registry import load
from kpam_bt.viz.rrd import contents, verify


def test_scene_writes_a_verified_recording_with_the_design_layout(tmp_path, capsys):
    path = tmp_path / "out" / "scene.rrd"
    assert main(["scene", "mug_on_rack", "--seed", "2", "--rerun", str(path)]) == 0
    assert sorted(path.parent.iterdir()) == [path]
    verify(path)
    found = contents(path)
    object_entity = "world/objects/mug_test_0002"
    expected = {
        "": {"AnnotationContext:context", "ViewCoordinates:xyz"},
        "world/fixtures/rack": {"Mesh3D:vertex_positions"},
        "world/fixtures/table": {"Mesh3D:vertex_positions"},
        "world/robot/panda_link0": {"Mesh3D:vertex_positions", "Transform3D:translation"},
        "world/robot/panda_hand": {"Mesh3D:vertex_positions", "Transform3D:translation"},
        "world/robot/panda_leftfinger": {"Mesh3D:vertex_positions", "Transform3D:translation"},
        object_entity: {"Transform3D:translation"},
        f"{object_entity}/mesh": {"Mesh3D:vertex_positions", "Mesh3D:vertex_colors"},
        f"{object_entity}/keypoints": {"Points3D:positions", "Points3D:keypoint_ids", "Points3D:class_ids"},
        "world/points/wrist": {"Points3D:positions", "Points3D:colors"},
    }
    for camera in ("wrist", "fixed"):
        expected[f"world/cameras/{camera}"] = {"Transform3D:translation", "Pinhole:image_from_camera"}
        expected[f"world/cameras/{camera}/rgb"] = {"Image:buffer"}
        expected[f"world/cameras/{camera}/depth"] = {"DepthImage:buffer", "DepthImage:meter"}
    for entity, components in expected.items():
        assert components <= found.get(entity, set()), entity
    assert "mug_test_0002" in capsys.readouterr().out


def test_an_object_of_another_category_is_a_user_error(tmp_path, capsys):
    shoe = load("category", "shoe").generate("test", 0, tmp_path)
    code = main(["scene", "mug_on_shelf", "--object", str(shoe), "--rerun", str(tmp_path / "x.rrd")])
    assert code == 2
    error = capsys.readouterr().err
    assert "object.yaml: category: 'shoe'" in error and "'mug'" in error
    assert not (tmp_path / "x.rrd").exists()


def test_scene_takes_an_asset_directory(tmp_path):
    mug = load("category", "mug").generate("train", 5, tmp_path)
    path = tmp_path / "shelf.rrd"
    assert main(["scene", "mug_on_shelf", "--object", str(mug), "--rerun", str(path)]) == 0
    verify(path)
    assert "Mesh3D:vertex_positions" in contents(path)["world/objects/mug_train_0005/mesh"]


def test_scene_runs_for_shoes(tmp_path):
    path = tmp_path / "shoe.rrd"
    assert main(["scene", "shoe_on_rack", "--seed", "0", "--rerun", str(path)]) == 0
    assert "Points3D:keypoint_ids" in contents(path)["world/objects/shoe_test_0000/keypoints"]
