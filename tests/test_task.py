"""Task files and kPAM specs: loading the shipped tasks, and validation that reports every error at once."""

from __future__ import annotations

import textwrap
from pathlib import Path
from types import SimpleNamespace

import pytest

from kpam_bt import registry
from kpam_bt.errors import SpecError
from kpam_bt.kpam.spec import AxisAlignment, HalfSpace, PointToPlane, PointToPoint
from kpam_bt.task import load_kpam_spec, load_task, shipped_tasks

KEYPOINTS = {
    "mug": ("top_center", "bottom_center", "handle_center"),
    "shoe": ("toe_bottom", "ball_bottom", "arch_bottom", "heel_bottom", "heel_top", "toe_top"),
}


@pytest.fixture
def categories(monkeypatch):
    """Stand-in categories with the agreed keypoint names (no meshes imported)."""
    real_load = registry.load

    def load(kind: str, name: str):
        if kind == "category" and name in KEYPOINTS:
            return SimpleNamespace(name=name, keypoint_names=KEYPOINTS[name])
        return real_load(kind, name)

    monkeypatch.setattr(registry, "load", load)


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def test_shipped_tasks_load(categories):
    assert shipped_tasks() == ("mug_on_rack", "mug_on_shelf", "shoe_on_rack")
    rack = load_task("mug_on_rack")
    assert (rack.category, rack.tree, rack.scene.fixtures) == ("mug", "mug_on_rack", ("rack",))
    constraint = rack.kpam.constraints[0]
    assert isinstance(constraint, PointToPoint) and constraint.keypoint == "handle_center"
    assert constraint.frame == "rack/peg_base" and constraint.tolerance_m == 0.0
    assert [c.keypoint for c in rack.kpam.costs] == ["bottom_center", "top_center"]
    assert rack.kpam.approach.distance_m == pytest.approx(0.10)

    shelf = load_task("mug_on_shelf")
    assert isinstance(shelf.kpam.costs[0], AxisAlignment) and shelf.kpam.costs[0].target_axis == (0.0, 0.0, 1.0)

    shoe = load_task("shoe_on_rack")
    l2 = [c.keypoint for c in shoe.kpam.costs if isinstance(c, PointToPoint)]
    assert l2 == ["toe_bottom", "ball_bottom", "arch_bottom", "heel_bottom"]
    assert shoe.kpam.costs[4].keypoints == ("ball_bottom", "arch_bottom", "heel_bottom")
    assert isinstance(shoe.kpam.costs[4], PointToPlane)
    half_space = shoe.kpam.constraints[0]
    assert isinstance(half_space, HalfSpace) and half_space.keypoints == KEYPOINTS["shoe"]  # 'all'


def test_shipped_tasks_match_the_registered_categories():
    """The real category plugins name the keypoints the shipped tasks use."""
    for name in shipped_tasks():
        task = load_task(name)
        assert set(task.kpam.keypoints) <= set(registry.load("category", task.category).keypoint_names)


def test_every_error_is_reported_at_once_with_path_and_choices(categories, tmp_path):
    path = write(tmp_path, "mug_on_rack.yaml", """\
        name: mug_on_rack
        category: mug
        tree: mug_on_rack
        scene: {fixtures: [rack, sofa], object_pose: sideways}
        kpam:
          keypoints: [top_center, bottom_center, handle_center]
          costs:
            - {type: point_to_point, keypoint: bottom_center, target: [0, 0, 0]}
            - {type: point_to_point, keypoint: top_center, target: [0, 0], weight: -1}
            - {type: point_to_point, keypoint: handel_center, target: [0, 0, 0]}
            - {type: half_space, keypoints: all, normal: [0, 0, 1]}
          constraints:
            - {type: point_to_point, keypoint: handle_center, target: [0, 0, 0], frame: rack/peg_tipp, weight: 2}
            - {type: axis_alignment, axis: [top_center, top_center], target_axis: [0, 0, 0], tolerance: 0}
          approach: {direction: [1, 0, 0]}
        """)
    with pytest.raises(SpecError) as caught:
        load_task(path)
    problems = caught.value.problems
    expected = [
        "mug_on_rack.yaml: scene.fixtures[1]: 'sofa' is not a fixture (rack, shelf, shoe_rack)",
        "mug_on_rack.yaml: scene.object_pose: 'sideways' is not an object pose (any, lying, upright)",
        "mug_on_rack.yaml: kpam.costs[1].target: [0, 0] is not a list of 3 numbers [x, y, z]",
        "mug_on_rack.yaml: kpam.costs[1].weight: -1 must be > 0.0",
        "mug_on_rack.yaml: kpam.costs[2].keypoint: 'handel_center' is not a keypoint of mug "
        "(bottom_center, handle_center, top_center)",
        "mug_on_rack.yaml: kpam.costs[3].type: 'half_space' is not a cost type (axis_alignment, point_to_plane, "
        "point_to_point)",
        "mug_on_rack.yaml: kpam.constraints[0].weight: unknown field (frame, keypoint, target, tolerance_m)",
        "mug_on_rack.yaml: kpam.constraints[1].axis: ['top_center', 'top_center'] uses one keypoint twice; "
        "an axis needs two different keypoints",
        "mug_on_rack.yaml: kpam.constraints[1].target_axis: [0, 0, 0] is a zero vector; "
        "a direction must have non-zero length",
        "mug_on_rack.yaml: kpam.constraints[1].tolerance: 0 must be > 0.0",
        "mug_on_rack.yaml: kpam.approach.distance_m: missing (required)",
    ]
    for line in expected:
        assert line in problems
    frame_problem = [p for p in problems if "constraints[0].frame" in p]
    assert len(frame_problem) == 1 and "'rack/peg_tipp' is not a frame of the cell" in frame_problem[0]
    assert "rack/peg_tip" in frame_problem[0] and "shelf/surface" in frame_problem[0]
    assert len(problems) == len(expected) + 1


def test_unknown_category_and_missing_parts(categories, tmp_path):
    path = write(tmp_path, "cup.yaml", """\
        name: cup
        category: cup
        scene: {fixtures: []}
        kpam: {keypoints: [rim]}
        extra: 1
        """)
    with pytest.raises(SpecError) as caught:
        load_task(path)
    problems = caught.value.problems
    assert "cup.yaml: extra: unknown field (category, kpam, name, scene, tree)" in problems
    assert "cup.yaml: tree: missing or not a name" in problems
    assert any(p.startswith("cup.yaml: category: unknown category 'cup'") for p in problems)


def test_keypoints_outside_the_spec_list_and_empty_spec(categories, tmp_path):
    path = write(tmp_path, "bare.yaml", """\
        category: mug
        keypoints: [bottom_center]
        constraints:
          - {type: half_space, keypoints: [top_center], normal: [0, 0, -1]}
        """)
    with pytest.raises(SpecError) as caught:
        load_kpam_spec(path)
    assert caught.value.problems == (
        "bare.yaml: constraints[0].keypoints[0]: 'top_center' is not listed in keypoints (bottom_center)",
    )
    empty = write(tmp_path, "empty.yaml", "category: mug\nkeypoints: all\n")
    with pytest.raises(SpecError, match="empty.yaml: costs: the spec has no costs and no constraints"):
        load_kpam_spec(empty)


def test_bare_spec_and_task_file_give_the_same_spec(categories, tmp_path):
    path = write(tmp_path, "shelf.yaml", """\
        category: mug
        keypoints: [bottom_center, top_center]
        costs:
          - {type: axis_alignment, axis: [bottom_center, top_center], target_axis: [0, 0, 2]}
        constraints:
          - {type: point_to_point, keypoint: bottom_center, target: [0.0, 0.0, 0.003], frame: shelf/surface}
        approach: {direction: [0, 0, 1], distance_m: 0.1}
        """)
    bare = load_kpam_spec(path)
    assert bare.costs[0].target_axis == (0.0, 0.0, 1.0)  # normalised
    shipped = load_kpam_spec("mug_on_shelf")
    assert bare.constraints == shipped.constraints and bare.costs[0].axis == shipped.costs[0].axis


def test_unknown_task_name_lists_the_shipped_tasks():
    with pytest.raises(SpecError, match=r"task 'mug_on_sofa' is neither a shipped task \(mug_on_rack, mug_on_shelf"):
        load_task("mug_on_sofa")


def test_bad_yaml_is_a_spec_error(tmp_path):
    path = write(tmp_path, "broken.yaml", "name: [unclosed\n")
    with pytest.raises(SpecError, match="broken.yaml: not valid YAML"):
        load_task(path)
