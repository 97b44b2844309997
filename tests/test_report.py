"""`kpam-bt report`: the page renders from a small campaign of scripted trials (two trees, two perception stages) and
holds its plots, its tables, the paper's numbers, the links to recordings and the stacks of crashed trials."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from kpam_bt.cli import main
from kpam_bt.eval import campaign
from kpam_bt.eval.aggregate import wilson_interval
from kpam_bt.eval.campaign import run_campaign
from kpam_bt.eval.report import load_campaigns, write_report

TASK = "mug_on_shelf"
TREES = ["mug_on_shelf", "mug_on_shelf_no_recovery"]


def fails(seed: int, tree: str, stage: str) -> bool:
    """mug_on_shelf fails seeds 2 and 5, its no_recovery variant seeds 1, 3 and 5; learned perception also seed 0."""
    failed = {2, 5} if tree == TREES[0] else {1, 3, 5}
    return seed in failed or (stage == "learned" and seed == 0)


def scripted_trial(spec):
    """Stands in for run_trial. Seed 4 of the learned mug_on_shelf run crashes; odd seeds fire a viewpoint recovery;
    the judge measures every trial that gets to it (bottom_center error 1 cm x seed)."""
    if (spec.seed, spec.tree, spec.perception) == (4, TREES[0], "learned"):
        raise RuntimeError("a bug that seed 4 finds")
    failed = fails(spec.seed, spec.tree, spec.perception)
    if spec.rerun_path:
        Path(spec.rerun_path).parent.mkdir(parents=True, exist_ok=True)
        Path(spec.rerun_path).write_text("a recording")
    return {
        "task": TASK, "seed": spec.seed, "tree": spec.tree, "object": spec.object_name, "start_pose": spec.object_pose,
        "success": not failed,
        "failure_reason": {"code": "NO_GRASP", "message": "no grasp <reachable>", "skill": "PlanGrasp"} if failed else None,
        "metrics": {} if failed else {"bottom_center_error_m": 0.01 * spec.seed, "execution_error_max_m": 0.002 * spec.seed},
        "timings": {"total_s": 3.0 + spec.seed, "skills_s": {"Perceive": 0.1, "Grasp": 1.0 + spec.seed}},
        "recoveries": [{"name": "next viewpoint", "code": "LOW_CONFIDENCE", "skill": "Check", "message": ""}] if spec.seed % 2 else [],
        "ticks": 10, "perception": {"stage": spec.perception, "first": None, "reperceived": None},
    }


@pytest.fixture(scope="module")
def campaign_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("campaign")
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(campaign, "_run", scripted_trial)
        patch.setattr("kpam_bt.skills.perception_stage.load_networks", lambda category: None)  # no network runs here
        run_campaign(TASK, trials=6, trees=TREES, perception=["oracle", "learned"], out_dir=out)
    return out


def row(*cells) -> str:
    return "<tr>" + "".join(f"<td>{cell}</td>" for cell in cells) + "</tr>"


def test_the_report_holds_its_plots_and_tables(campaign_dir, tmp_path, capsys):
    page_path = tmp_path / "page.html"
    assert main(["report", str(campaign_dir), "--out", str(page_path)]) == 0
    assert capsys.readouterr().out == f"report: {page_path}\n"
    page = page_path.read_text()
    images = re.findall(r'<img alt="([^"]*)" src="data:image/png;base64,[A-Za-z0-9+/=]+">', page)
    assert images == [
        "success rates with Wilson 95 % intervals", "shelf: bottom_center to its target",
        "execution error, worst keypoint", "recoveries", "failures by code", "wall time per trial", "wall time per skill",
    ]
    assert page.count("<img") == len(images)  # every image inline: the page stands alone
    low, high = wilson_interval(4, 6)
    assert row(TASK, "upright", "oracle", TREES[0], "all", "4/6", "66.7 %", f"[{100 * low:.1f}, {100 * high:.1f}] %") in page
    assert row(TASK, "upright", "oracle", TREES[0], "small", "1/1", "100.0 %", "[20.7, 100.0] %") in page  # test mug 4
    # same seeds side by side: oracle mug_on_shelf fails {2, 5}, no_recovery {1, 3, 5}
    assert row(TASK, "upright", "oracle", TREES[0], TREES[1], 2, 2, 1, 1, 6) in page
    # learned fails {0, 2, 4 (crash), 5}, oracle {2, 5}
    assert row(TASK, "upright", TREES[0], "learned", "oracle", 2, 0, 2, 2, 6) in page
    assert "<td>success (upright and lying starts)</td><td>116/118</td>" in page  # the paper beside ours
    # under 3 cm: the successful seeds 0, 1, 3, 4 measure 0, 1, 3, 4 cm -> 2 of 6 trials
    assert "<td>bottom_center error &lt; 3 cm, upright starts</td><td>97 %</td><td>oracle</td><td>mug_on_shelf</td><td>2/6 = 33.3 %</td>" in page
    assert row(f"{TREES[0]} (oracle, upright)", "next viewpoint", 3, 3, 2, 1) in page  # seeds 1, 3 then succeeded, 5 not
    assert "no grasp &lt;reachable&gt;" in page  # escaped
    assert "RuntimeError: a bug that seed 4 finds" in page and "<details>" in page


def test_failed_trials_link_their_recordings_relative_to_the_page(campaign_dir, tmp_path):
    summary = json.loads((campaign_dir / "summary.json").read_text())
    listed = summary["perception"]["oracle"]["trees"][TREES[0]]["recordings"]
    assert listed == [f"oracle/{TREES[0]}/recordings/seed_2.rrd", f"oracle/{TREES[0]}/recordings/seed_5.rrd"]
    page = write_report(campaign_dir).read_text()
    assert f'<a href="{listed[0]}">seed_2.rrd</a>' in page
    elsewhere = write_report(campaign_dir, tmp_path / "page.html").read_text()
    assert f'<a href="../{campaign_dir.name}/{listed[0]}">' in elsewhere


def test_the_report_is_written_atomically_and_is_the_same_for_the_same_campaign(campaign_dir):
    first = write_report(campaign_dir).read_bytes()
    assert write_report(campaign_dir).read_bytes() == first
    assert not list(campaign_dir.glob(".report.html*"))
    assert len(load_campaigns(campaign_dir).runs) == 4


def test_a_folder_without_a_campaign_is_one_line_and_exit_2(tmp_path, capsys):
    for folder in (tmp_path / "missing", tmp_path):
        assert main(["report", str(folder)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith(f"kpam-bt report: error: {folder}: ")
    (tmp_path / "summary.json").write_text("{not json")
    assert main(["report", str(tmp_path)]) == 2
    assert "summary.json: not JSON" in capsys.readouterr().err
    assert not (tmp_path / "report.html").exists()
