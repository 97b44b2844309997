"""`kpam-bt soak`: the figures of a protocol run (crashes, hangs, memory per worker, a rerun's agreement), from
scripted trials, and a short real soak of the three tasks in one pool, run twice (slow)."""

from __future__ import annotations

import json

import pytest

from kpam_bt.cli import main
from kpam_bt.eval import campaign
from kpam_bt.eval.protocol import SOAK, Protocol, ProtocolPart, plan_protocol, run_protocol
from kpam_bt.eval.soak import SOAK_FILE, soak_figures

SCRIPTED = Protocol(
    name="soak", description="a small soak", parts=(
        ProtocolPart("mug_on_shelf", "mug", "upright", (0, 1, 2), (0, 1), 2),
        ProtocolPart("shoe_on_rack", "shoe", "upright", (0, 1), (0,), 1),
    ),
)


def leaking_trial(spec):
    """Stands in for run_trial: seed 3 on the shelf crashes; memory grows 1 MiB a trial (5 MiB a trial from seed 100:
    no seed reaches it, so a test can raise the leak by shifting seeds)."""
    campaign._TRIALS_IN_THIS_PROCESS += 1
    crash = spec.task == "mug_on_shelf" and spec.seed == 3
    if crash:
        raise RuntimeError("a bug")
    n = campaign._TRIALS_IN_THIS_PROCESS
    return {
        "task": spec.task, "seed": spec.seed, "tree": spec.tree, "object": spec.object_name,
        "start_pose": spec.object_pose, "success": spec.seed % 2 == 0,
        "failure_reason": None if spec.seed % 2 == 0 else {"code": "NO_GRASP", "message": "m", "skill": "Grasp"},
        "metrics": {"m": 0.01 * spec.seed}, "timings": {"total_s": 1.0}, "recoveries": [], "ticks": 1,
        "perception": {"stage": spec.perception, "first": None, "reperceived": None},
        "worker": {"pid": 1234, "trial": n, "rss_mb": 100.0 + n},
    }


def run_scripted(out, monkeypatch):
    monkeypatch.setattr(campaign, "_run", leaking_trial)
    plans = plan_protocol(SCRIPTED, trees=None, perception=["oracle"], out_dir=out, record="none")
    run_protocol(SCRIPTED, plans, out)


def test_the_soak_protocol_is_500_trials_of_the_three_tasks():
    assert sum(len(part.planned()) for part in SOAK.parts) == 500
    assert set(SOAK.tasks) == {"mug_on_shelf", "mug_on_rack", "shoe_on_rack"}


def test_the_figures_name_crashes_memory_growth_and_a_rerun_that_differs(tmp_path, monkeypatch, capsys):
    run_scripted(tmp_path / "a", monkeypatch)
    figures, warnings = soak_figures(tmp_path / "a")
    assert not warnings
    assert (figures["trials"], figures["planned"], figures["crashes"], figures["hangs"]) == (8, 8, 1, 0)
    (worker,) = figures["workers"]  # the one pool ran both campaigns: 7 trials that reported their memory
    assert worker["trials"] == 7 and worker["rss_to_mb"] > worker["rss_from_mb"]
    assert figures["max_memory_growth"] == pytest.approx((worker["rss_to_mb"] - worker["rss_from_mb"]) / worker["rss_from_mb"])
    assert not figures["passed"]  # the crash
    (tmp_path / "b" / "mug_on_shelf").mkdir(parents=True)
    run_scripted(tmp_path / "b", monkeypatch)
    log = tmp_path / "b" / "mug_on_shelf" / "oracle" / "mug_on_shelf" / "trials.jsonl"
    lines = [json.loads(line) for line in log.read_text().splitlines()]
    lines[0]["metrics"]["m"] += 1e-3  # a rerun whose first trial came out otherwise
    log.write_text("".join(json.dumps(line) + "\n" for line in lines))
    assert main(["soak", str(tmp_path / "a"), "--against", str(tmp_path / "b"), "--json"]) == 1
    out = capsys.readouterr().out.splitlines()
    figures = json.loads(out[-1])
    assert figures["rerun"]["compared"] == 8 and figures["rerun"]["same"] == 7
    assert figures["rerun"]["different"][0]["trial"]["seed"] == lines[0]["seed"]
    assert "soak: FAILED" in out and json.loads((tmp_path / "a" / SOAK_FILE).read_text()) == figures


def test_a_folder_without_a_protocol_run_is_a_clear_error(tmp_path, capsys):
    assert main(["soak", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "holds no protocol run" in err


@pytest.mark.slow
def test_a_short_soak_of_the_three_tasks_passes_and_repeats_itself(tmp_path, capsys):
    short = Protocol(
        name="soak", description="the soak, one trial of each task", parts=tuple(
            ProtocolPart(part.task, part.category, part.start_pose, (1,), (0,), part.seeds_per_object) for part in SOAK.parts
        ),
    )
    for out in (tmp_path / "a", tmp_path / "b"):
        run_protocol(short, plan_protocol(short, trees=None, perception=["learned"], out_dir=out, record="none"), out)
    figures, warnings = soak_figures(tmp_path / "a", tmp_path / "b")
    assert not warnings
    assert (figures["trials"], figures["crashes"], figures["hangs"]) == (3, 0, 0)
    assert figures["rerun"] == {"compared": 3, "same": 3, "different": []}
    assert [w["trials"] for w in figures["workers"]] == [3]  # one worker process ran all three tasks
    assert figures["max_memory_growth"] < 0.10
    assert figures["passed"]
