"""Bad input, one case per class of issue 11 §1: exit 2, one line per problem naming the file and the field, nothing written.

Commands run in-process through `kpam_bt.cli.main`. Each test names the class it covers.
"""

from __future__ import annotations

import json
import shutil
import textwrap
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml

from kpam_bt.cli import main
from kpam_bt.errors import AssetError, SpecError
from kpam_bt.kpam.solution import KpamSolution
from kpam_bt.task import load_task
from kpam_bt.world.objects import mug, shoe
from kpam_bt.world.objects.asset import load_asset, plausibility_problems
from kpam_bt.world.objects.pieces import combined_mass_properties

MUG_KEYPOINTS_W = {"top_center": [0.5, 0.0, 0.1], "bottom_center": [0.5, 0.0, 0.0], "handle_center": [0.56, 0.0, 0.05]}
HUGE = 10**400


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("KPAM_BT_CACHE", str(tmp_path / "cache"))


def files_in(folder: Path) -> set[Path]:
    return {path for path in folder.rglob("*") if path.is_file() and "cache" not in path.parts}


def run_cli(argv: list[str], capsys) -> tuple[int, list[str]]:
    """Exit code and stderr lines; every line must be one problem of the command, never a traceback."""
    code = main(argv)
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if not line.startswith("pybullet build time")]
    assert "Traceback" not in err
    if code == 2:
        assert lines and all(line.startswith(f"kpam-bt {argv[0]}: error: ") for line in lines), lines
        assert len(lines) == len(set(lines))
    return code, lines


def write(path: Path, content: str | bytes) -> str:
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(textwrap.dedent(content))
    return str(path)


def solve(tmp_path: Path, capsys, spec: str = "mug_on_rack", keypoints=None, fixtures: str | None = None,
          json_out: bool = True) -> tuple[int, list[str]]:
    kp = keypoints if isinstance(keypoints, str) else write(tmp_path / "kp.json", json.dumps(keypoints or MUG_KEYPOINTS_W))
    argv = ["solve", spec, "--keypoints", kp] + (["--fixtures", fixtures] if fixtures else []) + (["--json"] if json_out else [])
    before = files_in(tmp_path)
    code, lines = run_cli(argv, capsys)
    assert files_in(tmp_path) == before  # nothing written
    return code, lines


def one_problem(lines: list[str], *fragments: str) -> str:
    matching = [line for line in lines if all(fragment in line for fragment in fragments)]
    assert len(matching) == 1, (fragments, lines)
    return matching[0]


RACK_TASK = """\
    name: custom
    category: mug
    tree: mug_on_rack
    scene: {fixtures: [rack]}
    kpam:
      keypoints: [top_center, bottom_center, handle_center]
      costs:
        - {type: point_to_point, keypoint: bottom_center, target: [0.05, 0.04, -0.06], frame: rack/peg_base}
      constraints:
        - {type: point_to_point, keypoint: handle_center, target: [0.05, 0.0, 0.0], frame: rack/peg_base}
    """


# -- files that are not what they claim --------------------------------------------------------


def test_bytes_that_are_not_utf8_in_every_user_file(tmp_path, capsys):
    bad = b"name: \xff\xfe\n"
    code, lines = solve(tmp_path, capsys, spec=write(tmp_path / "task.yaml", bad))
    assert code == 2 and one_problem(lines, "task.yaml: not UTF-8 text", "line 1, column 7")
    code, lines = solve(tmp_path, capsys, keypoints=write(tmp_path / "kp.json", b'{"top_center": "\xc3"}'))
    assert code == 2 and one_problem(lines, "kp.json: not UTF-8 text")
    code, lines = solve(tmp_path, capsys, fixtures=write(tmp_path / "fx.yaml", bad))
    assert code == 2 and one_problem(lines, "fx.yaml: not UTF-8 text")


def test_a_list_where_a_name_belongs(tmp_path, capsys):
    task = RACK_TASK.replace("type: point_to_point, keypoint: handle_center", "type: [point_to_point], keypoint: handle_center")
    code, lines = solve(tmp_path, capsys, spec=write(tmp_path / "task.yaml", task))
    assert code == 2
    one_problem(lines, "task.yaml: kpam.constraints[0].type: ['point_to_point'] is not a constraint type", "half_space")
    code, lines = solve(tmp_path, capsys, spec=write(tmp_path / "task.yaml", RACK_TASK.replace("category: mug", "category: [mug]")))
    assert code == 2 and one_problem(lines, "task.yaml: category: missing or not a name (mug, shoe)")
    code, lines = solve(tmp_path, capsys, spec=write(tmp_path / "task.yaml", RACK_TASK.replace(
        "keypoint: bottom_center", "keypoint: [bottom_center]")))
    assert code == 2 and one_problem(lines, "kpam.costs[0].keypoint: ['bottom_center'] is not a keypoint of mug")


def test_a_huge_integer_anywhere(tmp_path, capsys):
    code, lines = solve(tmp_path, capsys, spec=write(tmp_path / "task.yaml", RACK_TASK.replace("[0.05, 0.0, 0.0]", f"[{HUGE}, 0, 0]")))
    assert code == 2 and one_problem(lines, "kpam.constraints[0].target[0]: 1000", "is too large")
    code, lines = solve(tmp_path, capsys, keypoints={**MUG_KEYPOINTS_W, "top_center": [HUGE, 0, 0]})
    assert code == 2 and one_problem(lines, "kp.json: top_center[0]", "too large")
    fixtures = write(tmp_path / "fx.yaml", f"rack/peg_base: {{position: [{HUGE}, 0, 0]}}\n")
    code, lines = solve(tmp_path, capsys, fixtures=fixtures)
    assert code == 2 and one_problem(lines, "fx.yaml: rack/peg_base.position[0]", "too large")
    code, lines = solve(tmp_path, capsys, keypoints=write(tmp_path / "kp.json", '{"top_center": [1' + "0" * 5000 + ", 0, 0]}"))
    assert code == 2 and one_problem(lines, "kp.json: not valid JSON")


def test_syntax_errors_name_the_line_and_keys_given_twice_are_errors(tmp_path, capsys):
    code, lines = solve(tmp_path, capsys, spec=write(tmp_path / "task.yaml", "name: x\ncategory: [mug\n"))
    assert code == 2 and one_problem(lines, "task.yaml: not valid YAML (line 3, column 1")
    code, lines = solve(tmp_path, capsys, spec=write(tmp_path / "task.yaml", RACK_TASK + "name: again\n"))
    assert code == 2 and one_problem(lines, "task.yaml: not valid YAML (line 11, column 1: the key 'name' is given twice")
    code, lines = solve(tmp_path, capsys, keypoints=write(tmp_path / "kp.json", '{"top_center": [0, 0,\n 0.1}'))
    assert code == 2 and one_problem(lines, "kp.json: not valid JSON (line 2, column")
    code, lines = solve(tmp_path, capsys, fixtures=write(tmp_path / "fx.json", '{"rack/peg_base": 1, "rack/peg_base": 2}'))
    assert code == 2 and one_problem(lines, "fx.json: not valid YAML", "the key 'rack/peg_base' is given twice")


def test_every_file_problem_is_reported_together(tmp_path, capsys):
    fixtures = write(tmp_path / "fx.yaml", "rack/peg_bse: {position: [0.5, 0.4, 0.2]}\n")
    code, lines = solve(tmp_path, capsys, keypoints={**MUG_KEYPOINTS_W, "handel_center": [0, 0, 0]}, fixtures=fixtures)
    assert code == 2 and len(lines) == 2
    one_problem(lines, "fx.yaml: rack/peg_bse: not a frame of the cell (rack/peg_base")
    one_problem(lines, "kp.json: 'handel_center': not a keypoint of mug (bottom_center, handle_center, top_center)")
    # Checks that need the spec wait for it; the others still run.
    fixtures = write(tmp_path / "fx.yaml", "rack/peg_base: {position: [0.5, 0.4]}\n")
    code, lines = solve(tmp_path, capsys, spec=write(tmp_path / "task.yaml", RACK_TASK.replace("tree: mug_on_rack", "tree: mug_on_sofa")),
                        keypoints=write(tmp_path / "kp.json", b"\xff"), fixtures=fixtures)
    assert code == 2 and len(lines) == 3
    one_problem(lines, "task.yaml: tree: unknown tree 'mug_on_sofa' (mug_on_rack")
    one_problem(lines, "fx.yaml: rack/peg_base.position: [0.5, 0.4] is not a list of 3 numbers")
    one_problem(lines, "kp.json: not UTF-8 text")


# -- silently wrong ------------------------------------------------------------------------------


def test_a_misspelled_fixture_frame_is_an_error_and_a_frame_the_spec_uses_is_not(tmp_path, capsys):
    code, lines = solve(tmp_path, capsys, fixtures=write(tmp_path / "fx.yaml", "rack/peg_bse: {position: [0.5, 0.4, 0.2]}\n"))
    assert code == 2 and one_problem(lines, "fx.yaml: rack/peg_bse: not a frame of the cell", "the spec does not use it")
    spec = write(tmp_path / "spec.yaml", """\
        category: mug
        keypoints: [handle_center, bottom_center]
        constraints:
          - {type: point_to_point, keypoint: handle_center, target: [0.0, 0.0, 0.0], frame: my/peg}
        """)
    fixtures = write(tmp_path / "fx.yaml", "my/peg: {position: [0.5, 0.1, 0.3]}\n")
    code, _ = solve(tmp_path, capsys, spec=spec, fixtures=fixtures)
    assert code == 0
    code, lines = solve(tmp_path, capsys, fixtures=write(tmp_path / "fx.yaml", "world: {position: [0.5, 0.4, 0.2]}\n"))
    assert code == 2 and one_problem(lines, "fx.yaml: world: the world frame is the reference")


@pytest.mark.parametrize("value, message", [
    ("{position: [.nan, 0.4, 0.2]}", "rack/peg_base.position[0]: nan is not a finite number"),
    ("{position: [0.5, 0.4, 0.2], rpy_rad: [0, 0, .inf]}", "rack/peg_base.rpy_rad[2]: inf is not a finite number"),
    ("{position: [0.5, 0.4, 0.2], rpy_rad: [0, 0, 90]}", "rack/peg_base.rpy_rad: 90 is larger than 2 pi: angles are in radians"),
    ("{position: [true, 0.4, 0.2]}", "rack/peg_base.position[0]: True is a boolean, not a number"),
    ("{position: ['0.5', 0.4, 0.2]}", "rack/peg_base.position[0]: '0.5' is a string, not a number"),
    ("{position: [500, 400, 220]}", "rack/peg_base.position: [500.0, 400.0, 220.0] is more than 10 m from the robot's base"),
    ("[[1, 0, 0, .nan], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]", "rack/peg_base[0][3]: nan is not a finite number"),
    ("{position: [0.5, 0.4, 0.2], scale: 2}", "rack/peg_base: unknown field scale (position, rpy_rad)"),
])
def test_a_malformed_fixture_pose(tmp_path, capsys, value, message):
    code, lines = solve(tmp_path, capsys, fixtures=write(tmp_path / "fx.yaml", f"rack/peg_base: {value}\n"))
    assert code == 2 and one_problem(lines, f"fx.yaml: {message}")


def test_a_non_finite_solve_result_is_an_error_never_nan_json(tmp_path, capsys, monkeypatch):
    from kpam_bt.kpam import solver

    def nan_solution(problem, keypoints, **kwargs):
        return KpamSolution(np.full((4, 4), np.nan), float("nan"), {t.where: float("nan") for t in problem.terms},
                            0.0, 2, "max_iterations", 0.01)

    monkeypatch.setattr(solver, "solve_problem", nan_solution)
    code, lines = solve(tmp_path, capsys)
    assert code == 2 and one_problem(lines, "mug_on_rack, kp.json: the solve gave non-finite numbers")
    assert "NaN" not in capsys.readouterr().out


def test_a_point_term_without_frame_beside_fixture_frames_is_an_error(tmp_path, capsys):
    task = RACK_TASK.replace("target: [0.05, 0.0, 0.0], frame: rack/peg_base", "target: [0.05, 0.0, 0.0]")
    with pytest.raises(SpecError) as caught:
        load_task(write(tmp_path / "task.yaml", task))
    (problem,) = caught.value.problems
    assert problem.startswith("task.yaml: kpam.constraints[0].frame: missing: this spec uses the fixture frames "
                              "rack/peg_base, so a point or plane term must name its frame (frame: world")
    # The same term in a spec written wholly in world, and a direction beside fixture frames, default to world.
    world_only = task.replace(", frame: rack/peg_base", "")
    assert load_task(write(tmp_path / "world.yaml", world_only)).kpam.constraints[0].frame == "world"
    shelf = load_task("mug_on_shelf").kpam
    assert shelf.costs[0].frame == "world" and shelf.constraints[0].frame == "shelf/surface"


@pytest.mark.parametrize("value", ["true", "'0.05'", ".nan", "-.inf", "[0.05]", "null"])
def test_booleans_strings_and_non_finite_numbers_are_not_coordinates(tmp_path, capsys, value):
    task = RACK_TASK.replace("[0.05, 0.0, 0.0]", f"[{value}, 0.0, 0.0]")
    code, lines = solve(tmp_path, capsys, spec=write(tmp_path / "task.yaml", task))
    assert code == 2 and one_problem(lines, "task.yaml: kpam.constraints[0].target")
    code, lines = solve(tmp_path, capsys, keypoints=write(tmp_path / "kp.json", json.dumps(MUG_KEYPOINTS_W).replace("0.56", value)))
    if value in ("true", "null", "[0.05]"):  # also JSON
        assert code == 2 and one_problem(lines, "kp.json: handle_center")


def test_lengths_beyond_the_cell_and_huge_weights(tmp_path, capsys):
    task = RACK_TASK.replace("[0.05, 0.0, 0.0]", "[50, 0.0, 0.0]").replace("-0.06], frame: rack/peg_base}",
                                                                       "-0.06], frame: rack/peg_base, weight: 1.0e+300}")
    code, lines = solve(tmp_path, capsys, spec=write(tmp_path / "task.yaml", task))
    assert code == 2
    one_problem(lines, "kpam.constraints[0].target[0]: 50 is more than 10 m: lengths are in metres")
    one_problem(lines, "kpam.costs[0].weight: 1e+300 is more than 1e+06")
    code, lines = solve(tmp_path, capsys, spec=write(tmp_path / "task.yaml", task.replace("1.0e+300", "1e-3")))
    assert code == 2 and one_problem(lines, "kpam.costs[0].weight: '1e-3' is a string, not a number", "write 1.0e-3")


def test_unknown_keypoint_names_are_rejected_with_the_valid_ones(tmp_path, capsys):
    code, lines = solve(tmp_path, capsys, keypoints={**MUG_KEYPOINTS_W, "rim": [0.5, 0.0, 0.1]})
    assert code == 2 and one_problem(lines, "kp.json: 'rim': not a keypoint of mug (bottom_center, handle_center, top_center)")


def test_degenerate_keypoints_are_rejected_before_solving(tmp_path, capsys):
    one_point = {name: [0.5, 0.0, 0.05] for name in MUG_KEYPOINTS_W}
    code, lines = solve(tmp_path, capsys, keypoints=one_point)
    assert code == 2 and one_problem(lines, "kp.json: keypoints: top_center, bottom_center, handle_center lie within 0 mm",
                                     "degenerate")
    millimetres = {"top_center": [0, 0, 9.5], "bottom_center": [0, 0, 0], "handle_center": [5.8, 0, 5.0]}  # 95 mm tall
    code, lines = solve(tmp_path, capsys, keypoints=millimetres)
    assert code == 2 and one_problem(lines, "kp.json: keypoints:", "span 9.5 m", "not millimetres")


def test_a_fixture_listed_twice_and_an_unknown_tree_at_load(tmp_path):
    task = RACK_TASK.replace("fixtures: [rack]", "fixtures: [rack, rack]").replace("tree: mug_on_rack", "tree: mug_on_sofa")
    with pytest.raises(SpecError) as caught:
        load_task(write(tmp_path / "task.yaml", task))
    problems = caught.value.problems
    assert len(problems) == 2
    assert "task.yaml: scene.fixtures[1]: 'rack' is listed twice" in problems[1]
    assert problems[0].startswith("task.yaml: tree: unknown tree 'mug_on_sofa' (mug_on_rack, mug_on_rack_no_recovery")


# -- physically impossible assets ------------------------------------------------------------------


@pytest.fixture(scope="module")
def mug_asset(tmp_path_factory) -> Path:
    return mug.generate("test", 0, tmp_path_factory.mktemp("mugs"))


def asset_copy(mug_asset: Path, tmp_path: Path, **changes) -> Path:
    directory = tmp_path / "asset"
    shutil.copytree(mug_asset, directory)
    spec = yaml.safe_load((directory / "object.yaml").read_text())
    spec.update(changes)
    (directory / "object.yaml").write_text(yaml.safe_dump(spec))
    return directory


def asset_problems(directory: Path) -> tuple[str, ...]:
    before = files_in(directory)
    with pytest.raises(AssetError) as caught:
        load_asset(directory)
    assert files_in(directory) == before
    assert all("\n" not in problem and problem.startswith(f"{directory / 'object.yaml'}: ") for problem in caught.value.problems)
    return caught.value.problems


def test_impossible_mass_mesh_size_and_keypoints(mug_asset, tmp_path):
    heavy = asset_problems(asset_copy(mug_asset, tmp_path / "a", mass_kg=1e30))
    assert any("mass_kg: 1e+30 kg is outside 0.001 to 3 kg" in p for p in heavy)
    assert any("mass_kg: 1e+30 kg in" in p and "kg/m^3, outside 50 to 8000" in p for p in heavy)
    far = asset_copy(mug_asset, tmp_path / "b")
    spec = yaml.safe_load((far / "object.yaml").read_text())
    spec["keypoints"]["handle_center"] = [2.0, 0.0, 0.05]
    (far / "object.yaml").write_text(yaml.safe_dump(spec))
    (problem,) = asset_problems(far)
    assert "keypoints.handle_center: [2.0, 0.0, 0.05] is 1.9" in problem and "outside the mesh's bounding box" in problem
    millimetres = asset_copy(mug_asset, tmp_path / "c")
    mesh = trimesh.load(millimetres / "visual.obj", force="mesh", process=False)
    mesh.apply_scale(1000.0)
    mesh.export(millimetres / "visual.obj")
    assert any("visual: the mesh is" in p and "(meshes are in metres, not millimetres)" in p for p in asset_problems(millimetres))


@pytest.mark.parametrize("field, content, message", [
    ("visual.obj", b"v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nf 1 2 3\n", "visual: unreadable mesh", ),
    ("collision_00.obj", b"v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nf 1 2 3\n", "collision[0]: unreadable mesh"),
    ("visual.obj", b"\x00\xff\xfe\x01" * 64, "visual: unreadable mesh"),
    ("collision_00.obj", b"\x89PNG\r\n\x1a\n\xff" * 8, "collision[0]: unreadable mesh"),
    ("visual.obj", b"v nan 0 0\nv 0.1 0 0\nv 0 0.1 0\nv 0 0 0.1\nf 1 2 3\nf 1 3 4\n", "visual: unreadable mesh"),
])
def test_flat_and_corrupt_meshes_are_not_a_mesh(mug_asset, tmp_path, field, content, message):
    directory = asset_copy(mug_asset, tmp_path)
    (directory / field).write_bytes(content)
    (problem,) = asset_problems(directory)
    assert message in problem
    assert any(reason in problem for reason in ("flat", "not a mesh", "not a finite number")), problem


def test_a_flat_visual_mesh_without_collision_is_rejected_before_decomposing(mug_asset, tmp_path):
    directory = asset_copy(mug_asset, tmp_path)
    spec = yaml.safe_load((directory / "object.yaml").read_text())
    del spec["collision"]
    (directory / "object.yaml").write_text(yaml.safe_dump(spec))
    (directory / "visual.obj").write_bytes(b"v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nf 1 2 3\n")
    (problem,) = asset_problems(directory)
    assert "visual: unreadable mesh" in problem and "flat: its extent along z is 0 m" in problem


def test_object_yaml_that_is_not_what_it_claims(mug_asset, tmp_path):
    directory = asset_copy(mug_asset, tmp_path)
    (directory / "object.yaml").write_bytes(b"category: mug\nname: \xff\n")
    (problem,) = asset_problems(directory)
    assert problem.endswith("object.yaml: not UTF-8 text (byte 0xff at line 2, column 7)")
    (directory / "object.yaml").write_text("category: mug\nkeypoints: {top_center: [0, 0\nvisual: visual.obj\n")
    (problem,) = asset_problems(directory)
    assert "object.yaml: not valid YAML (line 3, column" in problem
    typed = asset_copy(mug_asset, tmp_path / "typed", category=["mug"], name=["x"], mass_kg=HUGE, color=[True, 0, 0])
    problems = asset_problems(typed)
    assert len(problems) == 4
    for fragment in ("category: unknown category ['mug'] (mug, shoe)", "name: ['x'] is not a name",
                     "mass_kg: expected a positive number of kilograms, got 1000", "color: expected [r, g, b]"):
        assert any(fragment in p for p in problems), fragment
    coordinates = asset_copy(mug_asset, tmp_path / "coords")
    spec = yaml.safe_load((coordinates / "object.yaml").read_text())
    spec["keypoints"]["top_center"] = [True, "0", 0.1]
    (coordinates / "object.yaml").write_text(yaml.safe_dump(spec))
    (problem,) = asset_problems(coordinates)
    assert "keypoints.top_center[0]: True is a boolean, not a number" in problem


@pytest.mark.parametrize("module", [mug, shoe])
@pytest.mark.parametrize("split", ["train", "test"])
def test_every_generated_instance_is_plausible(module, split):
    """The plausibility bounds are generous around the generators: 25 instances of each split pass."""
    for index in range(0, 250, 10):
        instance = module.make(split, index)
        volume_m3 = combined_mass_properties([instance.visual])[0]
        keypoints = {name: np.asarray(p, float) for name, p in instance.keypoints_O.items()}
        found = plausibility_problems(instance.visual.extents, volume_m3, instance.mass_kg, keypoints,
                                      np.asarray(instance.visual.bounds))
        assert found == [], (instance.name, found)


# -- flags -----------------------------------------------------------------------------------------


@pytest.fixture
def no_trial(monkeypatch):
    """`run` must reject its flags before a trial starts."""
    from kpam_bt.eval import trial_cmd

    def fail(*args, **kwargs):
        raise AssertionError("the trial started")

    monkeypatch.setattr(trial_cmd, "run_trial", fail)


def test_run_rejects_a_negative_seed_before_any_work(no_trial, capsys):
    code, lines = run_cli(["run", "mug_on_rack", "--seed", "-1"], capsys)
    assert code == 2 and lines == ["kpam-bt run: error: --seed: -1 is not a seed (an integer from 0 to 4294967295)"]


@pytest.mark.parametrize("command", ["run", "scene"])
def test_rerun_paths_that_cannot_be_written_are_rejected_before_any_work(no_trial, tmp_path, capsys, command, monkeypatch):
    from kpam_bt.world import scene_cmd

    monkeypatch.setattr(scene_cmd, "load_task", lambda *a: (_ for _ in ()).throw(AssertionError("the scene started")))
    folder = tmp_path / "folder"
    folder.mkdir()
    a_file = tmp_path / "a_file"
    a_file.write_text("kept")
    for path, message in ((folder, "is a folder (name a file to write)"),
                          (a_file / "x.rrd", f"cannot be created, {a_file} is a file, not a folder"),
                          (Path("/proc/kpam_bt_test/x.rrd"), "cannot be created, the folder /proc is not writable")):
        code, lines = run_cli([command, "mug_on_rack", "--rerun", str(path)], capsys)
        assert code == 2 and one_problem(lines, f"--rerun: {path}", message)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file", "folder"]  # no hidden .partial
    assert list(folder.iterdir()) == [] and a_file.read_text() == "kept"


def test_objects_generate_never_overwrites_an_edited_folder(tmp_path, capsys):
    argv = ["objects", "generate", "mug", "--split", "test", "--count", "2", "--out", str(tmp_path / "out")]
    assert run_cli(argv, capsys)[0] == 0
    visual = tmp_path / "out" / "mug_test_0001" / "visual.obj"
    assert run_cli(argv, capsys)[0] == 0  # the same content again: left as it is
    visual.write_text(visual.read_text() + "# my edit\n")
    before = {path: path.read_bytes() for path in files_in(tmp_path / "out")}
    code, lines = run_cli(argv, capsys)
    assert code == 2 and one_problem(lines, "mug_test_0001: exists and differs from the generated instance", "--force")
    assert {path: path.read_bytes() for path in files_in(tmp_path / "out")} == before  # nothing written, no scratch left
    assert run_cli([*argv, "--force"], capsys)[0] == 0
    assert "# my edit" not in visual.read_text()
    a_file = tmp_path / "a_file"
    a_file.write_text("kept")
    code, lines = run_cli([*argv[:-1], str(a_file)], capsys)
    assert code == 2 and one_problem(lines, "--out:", "exists and is not a folder") and a_file.read_text() == "kept"
