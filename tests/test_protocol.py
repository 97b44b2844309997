"""`kpam-bt eval --protocol paper`: the plan (the paper's trial counts, seeds that keep the object and change the start,
5 small mugs), its options, and a protocol run of scripted trials (one folder per task, resumed, reported)."""

from __future__ import annotations

import json
from collections import Counter

import pytest

from kpam_bt.cli import main
from kpam_bt.errors import UserInputError
from kpam_bt.eval import campaign, protocol
from kpam_bt.eval.protocol import PAPER, PROTOCOL_FILE, Protocol, ProtocolPart, trees_by_task
from kpam_bt.world.objects.mug import is_small


def trials_per_task(plan: Protocol) -> Counter:
    return Counter({task: sum(len(p.planned()) for p in plan.parts if p.task == task) for task in plan.tasks})


def test_the_paper_protocol_plans_the_papers_trials():
    assert trials_per_task(PAPER) == {"shoe_on_rack": 100, "mug_on_shelf": 160, "mug_on_rack": 150}
    by_part = {(p.task, p.start_pose): p for p in PAPER.parts}
    shoes, upright, lying, rack = (by_part[k] for k in (
        ("shoe_on_rack", "upright"), ("mug_on_shelf", "upright"), ("mug_on_shelf", "lying"), ("mug_on_rack", "upright")
    ))
    assert (len(shoes.objects), len(upright.objects), len(lying.objects), len(rack.objects)) == (20, 40, 40, 30)
    assert upright.objects == lying.objects and len(upright.planned()) == len(lying.planned()) == 80
    small = [k for k in rack.objects if is_small("test", k)]
    assert len(small) == 5 and rack.small_mugs() == tuple(small) and len(rack.planned()) == 150
    for part in PAPER.parts:  # every trial of an object has its own seed, so its own start pose
        seeds_of = {}
        for trial in part.planned():
            seeds_of.setdefault(trial.object_index, []).append(trial.seed)
        assert all(len(set(seeds)) == len(part.trial_indices) for seeds in seeds_of.values())
    for task in PAPER.tasks:  # and no two trials of a task share a seed
        seeds = [t.seed for p in PAPER.parts if p.task == task for t in p.planned()]
        assert len(seeds) == len(set(seeds))
    assert [t.seed for t in shoes.planned()[5:10]] == [5, 6, 7, 8, 9] and {t.object_index for t in shoes.planned()[5:10]} == {1}


def test_dry_run_prints_the_plan_and_runs_nothing(tmp_path, capsys):
    assert main(["eval", "--protocol", "paper", "--dry-run", "--out", str(tmp_path / "paper"), "--json"]) == 0
    out = capsys.readouterr().out.splitlines()
    plan = json.loads(out[-1])
    assert [(p["task"], p["start_pose"], len(p["trials"])) for p in plan["parts"]] == [
        ("shoe_on_rack", "upright", 100), ("mug_on_shelf", "upright", 80), ("mug_on_shelf", "lying", 80),
        ("mug_on_rack", "upright", 150),
    ]
    assert "| mug_on_rack | upright | 30 (25 regular, 5 small) | 5 | 150 |" in "\n".join(out)
    assert "mug_on_rack upright mug_test_0004 (small): seeds 20 21 22 23 24" in out
    assert sum(line.startswith("mug_on_rack upright mug_test_") for line in out) == 30
    assert not (tmp_path / "paper").exists()


@pytest.mark.parametrize(
    ("extra", "wrong"),
    [(["--trials", "3"], "--trials"), (["mug_on_rack"], "TASK mug_on_rack"), (["--start-pose", "lying"], "--start-pose")],
)
def test_what_the_protocol_fixes_cannot_be_given(tmp_path, capsys, extra, wrong):
    assert main(["eval", "--protocol", "paper", *extra, "--out", str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"kpam-bt eval: error: {wrong}: --protocol paper fixes")
    assert not (tmp_path / "p").exists()


def test_each_tree_runs_on_the_task_it_is_made_for():
    assert trees_by_task(PAPER, ["mug_on_rack_pose", "mug_on_rack"]) == {
        "shoe_on_rack": None, "mug_on_shelf": None, "mug_on_rack": ["mug_on_rack_pose", "mug_on_rack"],
    }
    with pytest.raises(UserInputError, match="unknown tree 'mug_on_mars'"):
        trees_by_task(PAPER, ["mug_on_mars"])


SMALL = Protocol(
    name="paper", description="a small protocol of the paper's shape", parts=(
        ProtocolPart("shoe_on_rack", "shoe", "upright", (0, 1), (0, 1), 2),
        ProtocolPart("mug_on_shelf", "mug", "upright", (0, 1), (0,), 2),
        ProtocolPart("mug_on_shelf", "mug", "lying", (0, 1), (1,), 2),
        ProtocolPart("mug_on_rack", "mug", "upright", (3, 4), (0, 1), 2),
    ),
)
METRICS = {
    "shoe_on_rack": {"toe_error_horizontal_m": 0.02, "heel_error_horizontal_m": 0.01},
    "mug_on_shelf": {"bottom_center_error_m": 0.02},
    "mug_on_rack": {"handle_to_peg_axis_m": 0.01},
}


def scripted_trial(spec):
    """Stands in for run_trial: the small mug (test mug 4) falls off the peg, everything else succeeds."""
    fails = spec.object_name == "mug_test_0004"
    return {
        "task": spec.task, "seed": spec.seed, "tree": spec.tree, "object": spec.object_name,
        "start_pose": spec.object_pose, "success": not fails,
        "failure_reason": {"code": "JUDGE", "message": "not hanging", "skill": "judge"} if fails else None,
        "metrics": METRICS[spec.task], "timings": {"total_s": 2.0, "skills_s": {"Grasp": 1.0}}, "recoveries": [],
        "ticks": 10, "perception": {"stage": spec.perception, "first": None, "reperceived": None},
    }


def test_a_protocol_run_is_one_folder_per_task_resumed_and_reported(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(protocol.PROTOCOLS, "paper", SMALL)
    monkeypatch.setattr(campaign, "_run", scripted_trial)
    out = tmp_path / "paper"
    args = ["eval", "--protocol", "paper", "--perception", "oracle", "--out", str(out), "--record", "none"]
    assert main([*args, "--json"]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert f"report: {out / 'report.html'}" in printed and json.loads(printed[-1])["protocol"] == "paper"
    config = json.loads((out / "mug_on_rack" / "config.json").read_text())
    assert config["seeds"] == [6, 7, 8, 9] and config["objects"] == ["mug_test_0003"] * 2 + ["mug_test_0004"] * 2
    lying = json.loads((out / "mug_on_shelf" / "config@lying.json").read_text())
    assert lying["seeds"] == [1, 3] and lying["start_pose"] == "lying"
    described = json.loads((out / PROTOCOL_FILE).read_text())
    assert [(p["folder"], p["start_pose"], len(p["trials"])) for p in described["parts"]] == [
        ("shoe_on_rack", "upright", 4), ("mug_on_shelf", "upright", 2), ("mug_on_shelf", "lying", 2),
        ("mug_on_rack", "upright", 4),
    ]
    rack = json.loads((out / "mug_on_rack" / "summary.json").read_text())["perception"]["oracle"]["trees"]["mug_on_rack"]
    assert {tag: (v["successes"], v["trials"]) for tag, v in rack["by_tag"].items()} == {"regular": (2, 2), "small": (0, 2)}
    page = (out / "report.html").read_text()
    assert "<td>mug_on_rack</td><td>success, small mugs</td><td>50 %</td><td>oracle</td><td>mug_on_rack</td><td>0/2 = 0.0 %" in page
    assert "<td>mug_on_shelf</td><td>success (upright and lying starts)</td><td>116/118</td>" in page
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert main(args) == 2  # never overwritten
    assert capsys.readouterr().err.count("\n") == 1
    assert main([*args, "--resume"]) == 0  # nothing left to run; the same files
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before


def test_a_reader_that_stops_early_gets_no_traceback(tmp_path):
    """`kpam-bt eval --protocol paper --dry-run | head -0`: the reader is gone before the plan is written; exit 0, and
    nothing on stderr."""
    import subprocess
    import sys

    command = [sys.executable, "-m", "kpam_bt.cli", "eval", "--protocol", "paper", "--dry-run", "--out", str(tmp_path / "p")]
    writer = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    writer.stdout.close()  # long before the interpreter has started and written a line
    err = writer.stderr.read().decode()
    assert writer.wait(timeout=60) == 0, err
    assert err == ""
