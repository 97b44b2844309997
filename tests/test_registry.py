"""The registry through fake distributions, and `kpam-bt trees | skills | show` through kpam_bt.cli.main."""

from __future__ import annotations

import subprocess
import sys
from importlib.metadata import EntryPoint, PathDistribution
from pathlib import Path

import pytest
from test_trees_mocks import BUILDERS, MOCK_SKILLS, TASKS, clean_blackboard  # noqa: F401

from kpam_bt import registry, registry_cmd
from kpam_bt.cli import main
from kpam_bt.errors import RegistryError
from kpam_bt.trees import compose


def distribution(root: Path, name: str, groups: dict[str, dict[str, str]]) -> PathDistribution:
    """A distribution on disk (a .dist-info folder) declaring `groups` of entry points."""
    info = root / f"{name.replace('-', '_')}-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 1.0\n")
    text = "".join(
        f"[{group}]\n" + "".join(f"{key} = {value}\n" for key, value in points.items()) for group, points in groups.items()
    )
    (info / "entry_points.txt").write_text(text)
    return PathDistribution(info)


def points(*distributions: PathDistribution, group: str) -> list[EntryPoint]:
    return [point for dist in distributions for point in dist.entry_points if point.group == group]


@pytest.fixture
def installed(tmp_path, monkeypatch):
    """The built-in trees from 'kpam-bt' and the mock skills from 'mock-skills', as the registry sees them."""
    trees = {name: f"kpam_bt.trees.{builder.default_task}:{attribute}" for name, builder, attribute in _builtin_trees()}
    skills = {name: f"test_trees_mocks:{name}" for name in MOCK_SKILLS}
    dists = [
        distribution(tmp_path, "kpam-bt", {registry.GROUPS["tree"]: trees}),
        distribution(tmp_path, "mock-skills", {registry.GROUPS["skill"]: skills}),
    ]
    return install(monkeypatch, dists)


def install(monkeypatch, dists: list[PathDistribution]) -> dict[str, dict]:
    """Make the registry see `dists` for the skill and tree groups (categories stay the installed ones)."""
    installed = registry.registrations
    found = {kind: registry.registrations_from(kind, points(*dists, group=registry.GROUPS[kind])) for kind in ("skill", "tree")}
    monkeypatch.setattr(registry, "registrations", lambda kind: found[kind] if kind in found else installed(kind))
    return found


def _builtin_trees():
    from kpam_bt.trees import mug_on_rack, mug_on_shelf, shoe_on_rack

    for module in (mug_on_shelf, mug_on_rack, shoe_on_rack):
        for attribute, value in vars(module).items():
            if isinstance(value, compose.TreeBuilder):
                yield value.name, value, attribute


def test_a_name_registered_by_two_distributions_is_an_error_naming_both(tmp_path):
    first = distribution(tmp_path, "kpam-bt", {"kpam_bt.skills": {"Grasp": "kpam_bt.skills.grasp:Grasp"}})
    second = distribution(tmp_path, "better-grasp", {"kpam_bt.skills": {"Grasp": "better_grasp:Grasp"}})
    with pytest.raises(RegistryError) as caught:
        registry.registrations_from("skill", points(first, second, group="kpam_bt.skills"))
    message = str(caught.value)
    assert "skill 'Grasp' is registered twice" in message
    assert "kpam-bt (kpam_bt.skills.grasp:Grasp)" in message and "better-grasp (better_grasp:Grasp)" in message


def test_a_missing_plugin_module_is_a_clear_error(tmp_path, monkeypatch):
    broken = distribution(tmp_path, "broken-plugin", {"kpam_bt.skills": {"Ghost": "no_such_plugin_module:Ghost"}})
    install(monkeypatch, [broken])
    with pytest.raises(RegistryError, match=r"Ghost from broken-plugin: entry point 'no_such_plugin_module:Ghost' cannot be loaded"):
        registry.load("skill", "Ghost")
    assert main(["skills"]) == 2


def test_builders_look_skills_up_in_the_registry(installed):
    root = BUILDERS["mug_on_rack"](TASKS["mug_on_rack"])
    perceive = next(node for node in root.iterate() if node.name == "Perceive")
    assert type(perceive) is MOCK_SKILLS["Perceive"]


def test_a_skills_mapping_overrides_the_registry_per_name(installed):
    class LoudPerceive(MOCK_SKILLS["Perceive"]):
        """Perceive, but another class."""

    root = BUILDERS["mug_on_rack"](TASKS["mug_on_rack"], skills={"Perceive": LoudPerceive})
    classes = {node.name: type(node) for node in root.iterate()}
    assert classes["Perceive"] is LoudPerceive and classes["Grasp"] is MOCK_SKILLS["Grasp"]


def test_trees_lists_every_tree_with_its_distribution(installed, capsys):
    assert main(["trees"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == len(BUILDERS) == 12
    rack = next(line for line in lines if line.startswith("mug_on_rack "))
    assert rack.split()[1] == "kpam-bt"
    assert "Hang a mug by its handle on the rack's peg" in rack


def test_skills_lists_every_skill_with_its_distribution_and_contract(installed, capsys):
    assert main(["skills"]) == 0
    out = capsys.readouterr().out
    grasp = out[out.index("\nGrasp ") + 1 :]
    assert grasp.startswith("Grasp") and "mock-skills" in grasp.splitlines()[0]
    assert "in      grasp_index: int = 0 -- which candidate" in grasp
    assert "fails   COLLISION, EXHAUSTED, GRASP_FAILED, TIMEOUT, UNREACHABLE" in grasp


def test_an_unknown_tree_name_exits_2_listing_the_valid_names(installed, capsys):
    assert main(["show", "mug_on_moon"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "unknown tree 'mug_on_moon'" in err
    assert "mug_on_rack, mug_on_rack_no_recovery" in err


def test_an_unknown_skill_name_exits_2_listing_the_installed_skills(installed, tmp_path, monkeypatch, capsys):
    skills = {name: f"test_trees_mocks:{name}" for name in MOCK_SKILLS if name != "RePerceive"}
    trees = {"mug_on_rack": "kpam_bt.trees.mug_on_rack:build"}
    install(
        monkeypatch,
        [distribution(tmp_path, "partial", {registry.GROUPS["skill"]: skills, registry.GROUPS["tree"]: trees})],
    )
    assert main(["show", "mug_on_rack"]) == 2
    err = capsys.readouterr().err
    assert "unknown skill 'RePerceive'" in err and "(Approach, CheckKeypointConfidence, FuseKeypoints" in err


@pytest.mark.parametrize("tree", sorted(BUILDERS))
def test_show_draws_each_tree_for_its_shipped_task(installed, capsys, tree):
    assert main(["show", tree]) == 0
    out = capsys.readouterr().out
    task = BUILDERS[tree].default_task
    assert out.startswith(f"{tree} (for task {task}): ")
    assert f"{{-}} {tree}\n" in out
    assert "Skills in this tree:" in out
    assert "  Perceive: Capture a view, segment the object and detect its keypoints with confidence." in out
    if tree.endswith("_no_reperceive"):
        assert "    as 'Approach': action->kpam_solution" in out
        assert "--> RePerceive" not in out


def test_show_builds_for_the_task_given(installed, capsys, monkeypatch):
    asked = []
    monkeypatch.setattr(registry_cmd, "_load_task", lambda name: asked.append(name) or TASKS["mug_on_rack"])
    assert main(["show", "mug_on_shelf", "--task", "my_mugs.yaml"]) == 0
    assert asked == ["my_mugs.yaml"]
    assert "mug_on_shelf (for task my_mugs.yaml)" in capsys.readouterr().out


def test_show_of_a_plugin_tree_function_builds_for_the_task_named_like_the_tree(tmp_path, monkeypatch, capsys):
    skills = {name: f"test_trees_mocks:{name}" for name in MOCK_SKILLS}
    trees = {"shoe_on_rack": "test_registry:plugin_tree"}
    install(monkeypatch, [distribution(tmp_path, "shoe-plugin", {registry.GROUPS["skill"]: skills, registry.GROUPS["tree"]: trees})])
    assert main(["show", "shoe_on_rack"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("shoe_on_rack (for task shoe_on_rack): Release and back off.")
    assert "--> Open" in out


def test_show_imports_no_simulator_nor_learning_library():
    script = f"""
import sys
sys.path.insert(0, {str(Path(__file__).parent)!r})
from importlib.metadata import EntryPoint
from kpam_bt import registry
import test_trees_mocks
skills = [EntryPoint(n, "test_trees_mocks:" + n, "kpam_bt.skills") for n in test_trees_mocks.MOCK_SKILLS]
trees = [EntryPoint("mug_on_rack", "kpam_bt.trees.mug_on_rack:build", "kpam_bt.trees")]
found = {{"skill": registry.registrations_from("skill", skills), "tree": registry.registrations_from("tree", trees)}}
installed = registry.registrations
registry.registrations = lambda kind: found[kind] if kind in found else installed(kind)
from kpam_bt.cli import main
code = main(["show", "mug_on_rack"])
print("HEAVY", sorted(m for m in ("pybullet", "torch", "pinocchio", "rerun") if m in sys.modules))
sys.exit(code)
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert "{-} mug_on_rack" in done.stdout
    assert done.stdout.splitlines()[-1] == "HEAVY []"


def plugin_tree(task, **kwargs):
    """Release and back off."""
    import py_trees

    skills = compose.SkillSource()
    return py_trees.composites.Sequence(
        task.name, memory=True, children=[skills.make("Release", "Open"), skills.make("Retreat", "Leave")]
    )


def test_pyproject_registers_every_builtin_tree_under_its_own_name():
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+

    pyproject = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())
    declared = pyproject["project"]["entry-points"]["kpam_bt.trees"]
    wanted = {name: f"kpam_bt.trees.{builder.default_task}:{attribute}" for name, builder, attribute in _builtin_trees()}
    missing = "\n".join(f'{name} = "{value}"' for name, value in sorted(wanted.items()) if declared.get(name) != value)
    assert not missing, f'add under [project.entry-points."kpam_bt.trees"] in pyproject.toml:\n{missing}'
