"""`kpam-bt eval` and run_campaign: results that are never lost (validation before writing, resume, refusing to
overwrite, Ctrl-C), trials that crash, die or hang recorded as such, recordings, workers.

The trial function is replaced by scripted stand-ins (module level: the worker processes import them from here),
so every campaign takes a second or two; the files, the worker processes and their killing are the real ones.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from kpam_bt.cli import build_parser, main
from kpam_bt.errors import UserInputError
from kpam_bt.eval import campaign
from kpam_bt.eval.aggregate import judge_statistics, wilson_interval
from kpam_bt.eval.campaign import CampaignInterrupted, PlannedTrial, run_campaign

TASK = "mug_on_shelf"
TREES = ["mug_on_shelf", "mug_on_shelf_no_recovery"]
LOGS = [f"oracle/{tree}/trials.jsonl" for tree in TREES]


def scripted_trial(spec):
    """A stand-in for run_trial whose result is fixed by the seed: seeds 2, 5, ... fail; odd seeds fire a recovery.
    Given a rerun_path, it writes a stand-in recording there."""
    fails = spec.seed % 3 == 2
    if spec.rerun_path:
        Path(spec.rerun_path).parent.mkdir(parents=True, exist_ok=True)
        Path(spec.rerun_path).write_text(f"recording of seed {spec.seed}")
    return {
        "task": TASK, "seed": spec.seed, "tree": spec.tree, "object": spec.object_name, "start_pose": spec.object_pose,
        "success": not fails,
        "failure_reason": {"code": "GRASP_FAILED", "message": "the mug slipped", "skill": "Grasp"} if fails else None,
        "metrics": {}, "timings": {"total_s": 1.0 + spec.seed, "sim_time_s": 10.0 + spec.seed},
        "recoveries": [{"name": "regrasp", "code": "GRASP_FAILED", "skill": "Grasp", "message": ""}] if spec.seed % 2 else [],
        "ticks": 100 + spec.seed,
        "perception": {
            "stage": spec.perception,
            "first": {"skill": "SolveKpam", "keypoint_error_mm": {"top_center": float(spec.seed)}, "confidence": {}},
            "reperceived": None,
        },
    }


def measured_trial(spec):
    """scripted_trial, with the judge's bottom_center error (1 cm x seed) where the trial succeeded."""
    result = scripted_trial(spec)
    if result["success"]:
        result["metrics"] = {"bottom_center_error_m": 0.01 * spec.seed}
    return result


def crashing_trial(spec):
    if spec.seed == 1:
        raise RuntimeError("a bug that seed 1 finds")
    return scripted_trial(spec)


def dying_trial(spec):
    if spec.seed == 1:
        os._exit(3)
    return scripted_trial(spec)


def hanging_trial(spec):
    if spec.seed == 1:
        time.sleep(120)
    return scripted_trial(spec)


def interrupted_trial(spec):
    if spec.seed == 2:
        raise KeyboardInterrupt
    return scripted_trial(spec)


def slow_trial(spec):
    # Long enough that the 4 trials left after the Ctrl-C tests' signal (2 rounds of 2 workers) outlast a poller
    # the loaded CI cores do not schedule for seconds: at 1 s they once all finished first (exit 0, not 130).
    time.sleep(3.0)
    return scripted_trial(spec)


@pytest.fixture
def scripted(monkeypatch):
    monkeypatch.setattr(campaign, "_run", scripted_trial)


def campaign_args(out: Path, trials: int = 5, *extra: str) -> list[str]:
    trees = [word for tree in TREES for word in ("--tree", tree)]
    return ["eval", TASK, "--trials", str(trials), *trees, "--perception", "oracle", "--out", str(out), *extra]


def files(folder: Path) -> dict[str, bytes]:
    """Every file under `folder` and its bytes."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def results(out: Path, log: str = LOGS[0]) -> list[dict]:
    return [json.loads(line) for line in (out / log).read_text().splitlines()]


def test_the_command_lines_choices_are_the_campaigns():
    evaluate = build_parser().parse_args(["eval", TASK])
    assert evaluate.record == campaign.DEFAULT_RECORD and evaluate.trial_timeout_s == campaign.DEFAULT_TRIAL_TIMEOUT_S
    with pytest.raises(SystemExit):
        build_parser().parse_args(["eval", TASK, "--record", "some"])


def test_every_trial_is_in_its_log_and_the_summary_and_config_say_what_ran(tmp_path, scripted, capsys):
    assert main(campaign_args(tmp_path, 5, "--record", "none")) == 0
    for tree, log in zip(TREES, LOGS):
        logged = results(tmp_path, log)
        assert [r["seed"] for r in logged] == [0, 1, 2, 3, 4] and {r["tree"] for r in logged} == {tree}
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["complete"] is True and summary["trials"] == 5
    run = summary["perception"]["oracle"]["trees"]["mug_on_shelf"]
    assert (run["trials"], run["successes"], run["failures"], run["recoveries"]) == (5, 4, {"GRASP_FAILED": 1}, {"regrasp": 2})
    assert run["median_trial_s"] == 3.0 and run["median_keypoint_error_mm"]["first"]["all"] == 2.0 and run["recordings"] == []
    config = json.loads((tmp_path / "config.json").read_text())
    assert set(config) == set(campaign.CONFIG_FIELDS)
    assert config["task"] == TASK and config["trees"] == TREES and config["perception"] == ["oracle"]
    assert config["seeds"] == [0, 1, 2, 3, 4] and config["objects"][:2] == ["mug_test_0000", "mug_test_0001"]
    assert config["start_pose"] == "upright" and config["objects_dir"] is None and config["tree_options"] == {}
    out = capsys.readouterr().out
    assert out.count(" seed ") == 10 and "FAILED GRASP_FAILED: the mug slipped" in out  # one line per trial
    assert out.splitlines()[-1] == f"report: {tmp_path / 'report.html'}" and (tmp_path / "report.html").is_file()


def test_the_summary_has_the_judges_statistics_and_wilson_intervals_overall_and_per_tag(tmp_path, monkeypatch):
    monkeypatch.setattr(campaign, "_run", measured_trial)
    summary = run_campaign(TASK, trials=6, perception=["oracle"], out_dir=tmp_path, record="none")
    assert json.loads((tmp_path / "summary.json").read_text()) == summary
    run, logged = summary["perception"]["oracle"]["trees"][TASK], results(tmp_path)
    assert (run["successes"], run["success_interval_95"]) == (4, list(wilson_interval(4, 6)))
    assert run["judge"] == judge_statistics(logged)
    assert run["judge"]["below"]["bottom_center_error_m"]["count"] == 2  # seeds 0 and 1 (2 and 5 failed; 3 cm is not under)
    assert summary["object_tags"]["mug_test_0004"] == ["small"] and summary["object_tags"]["mug_test_0000"] == ["regular"]
    small = run["by_tag"]["small"]  # test mug 4
    assert small == {"trials": 1, "successes": 1, "success_interval_95": list(wilson_interval(1, 1)),
                     "judge": judge_statistics([logged[4]])}
    assert run["by_tag"]["regular"]["judge"] == judge_statistics(logged[:4] + logged[5:])


def test_planned_trials_keep_an_object_and_change_the_seed(tmp_path, scripted):
    planned = [PlannedTrial(seed, object_index=3) for seed in (7, 8)] + [PlannedTrial(2, object_index=0)]
    run_campaign(TASK, trials=planned, perception=["oracle"], out_dir=tmp_path, record="none")
    assert [(r["seed"], r["object"]) for r in results(tmp_path)] == [(7, "mug_test_0003"), (8, "mug_test_0003"), (2, "mug_test_0000")]
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["seeds"] == [7, 8, 2] and config["objects"] == ["mug_test_0003", "mug_test_0003", "mug_test_0000"]
    assert sorted(p.name for p in (tmp_path / "objects").iterdir()) == ["mug_test_0000", "mug_test_0003"]
    with pytest.raises(UserInputError, match="seed 7 is planned more than once"):
        run_campaign(TASK, trials=[PlannedTrial(7, 0), PlannedTrial(7, 1)], perception=["oracle"], out_dir=tmp_path / "b")


def killed_copy(finished: Path, folder: Path, lines: int) -> None:
    """`folder` as a campaign killed while writing its trial `lines` + 1 would leave it: the config, the first
    `lines` results of every log and half of the next line (no recordings, the summary of the time before)."""
    (folder / "oracle").mkdir(parents=True)
    shutil.copy(finished / "config.json", folder / "config.json")
    for log in LOGS:
        kept = (finished / log).read_text().splitlines(keepends=True)
        (folder / log).parent.mkdir(parents=True)
        (folder / log).write_text("".join(kept[:lines]) + kept[lines][: len(kept[lines]) // 2])
    (folder / "summary.json").write_text('{"trials": 5, "stale": true}')


def test_a_resumed_campaign_ends_as_an_uninterrupted_one_would(tmp_path, scripted):
    whole, resumed = tmp_path / "whole", tmp_path / "resumed"
    run_campaign(TASK, trials=5, trees=TREES, perception=["oracle"], out_dir=whole)
    killed_copy(whole, resumed, lines=3)  # seed 2 (a failure) finished, without its recording; seed 3 cut short
    ran = []
    run_campaign(TASK, trials=5, trees=TREES, perception=["oracle"], out_dir=resumed, resume=True, on_result=ran.append)
    assert sorted((r["tree"], r["seed"]) for r in ran) == sorted((tree, seed) for tree in TREES for seed in (3, 4))
    assert files(resumed) == files(whole)  # logs, summary, config, recordings of the failed trials, objects: byte for byte
    summary = json.loads((whole / "summary.json").read_text())
    assert summary["perception"]["oracle"]["trees"][TREES[1]]["recordings"] == [f"oracle/{TREES[1]}/recordings/seed_2.rrd"]


def test_an_existing_campaign_is_never_overwritten(tmp_path, scripted, capsys):
    assert main(campaign_args(tmp_path, 3)) == 0
    before = files(tmp_path)
    capsys.readouterr()
    assert main(campaign_args(tmp_path, 3)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "already holds results" in err and "--resume" in err
    assert main(campaign_args(tmp_path, 6, "--resume")) == 2  # another campaign: named, refused
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "seeds [0, 1, 2] (asked: 0..5)" in err and "objects" in err
    assert files(tmp_path) == before
    assert main(campaign_args(tmp_path, 3, "--resume")) == 0  # the same one: nothing left to run
    assert files(tmp_path) == before


def test_every_bad_input_is_reported_before_anything_is_written(tmp_path, scripted):
    run_campaign(TASK, trials=2, trees=TREES, perception=["oracle"], out_dir=tmp_path)
    before = files(tmp_path)
    for resume in (False, True):
        with pytest.raises(UserInputError, match="unknown tree 'mug_on_mars'"):
            run_campaign(TASK, trials=2, trees=[*TREES, "mug_on_mars"], perception=["oracle"], out_dir=tmp_path, resume=resume)
    assert files(tmp_path) == before
    fresh = tmp_path / "fresh"
    with pytest.raises(UserInputError) as info:
        run_campaign(
            TASK, trials=0, trees=["mug_on_mars", "shoe_on_rack"], perception=["oracle", "lerned"], workers=0,
            out_dir=fresh, trial_timeout_s=-1.0, record="some",
        )
    assert len(info.value.problems) == 7, info.value.problems  # trials, workers, timeout, record, stage, two trees
    with pytest.raises(UserInputError, match="not options of tree"):
        run_campaign(TASK, trials=1, perception=["oracle"], out_dir=fresh, tree_options={"max_wings": 2})
    (tmp_path / "a_file").write_text("mine")
    with pytest.raises(UserInputError, match="is a file, not a folder"):
        run_campaign(TASK, trials=1, perception=["oracle"], out_dir=tmp_path / "a_file" / "eval")
    assert not fresh.exists() and (tmp_path / "a_file").read_text() == "mine"


def test_a_damaged_log_is_named_and_left_as_it_is(tmp_path, scripted):
    run_campaign(TASK, trials=3, trees=TREES, perception=["oracle"], out_dir=tmp_path)
    log = tmp_path / LOGS[1]
    lines = log.read_text().splitlines(keepends=True)
    log.write_text(lines[0] + "{not json\n" + lines[2])
    before = files(tmp_path)
    with pytest.raises(UserInputError, match=r"mug_on_shelf_no_recovery/trials.jsonl line 2: not JSON"):
        run_campaign(TASK, trials=3, trees=TREES, perception=["oracle"], out_dir=tmp_path, resume=True)
    assert files(tmp_path) == before


def test_a_crashing_trial_is_recorded_with_its_traceback_and_the_campaign_goes_on(tmp_path, monkeypatch):
    monkeypatch.setattr(campaign, "_run", crashing_trial)
    summary = run_campaign(TASK, trials=3, perception=["oracle"], out_dir=tmp_path)
    crash = results(tmp_path)[1]
    assert crash["seed"] == 1 and crash["success"] is False and crash["object"] == "mug_test_0001"
    assert crash["failure_reason"] == {"code": "CRASH", "message": "RuntimeError: a bug that seed 1 finds", "skill": "runner"}
    assert "in crashing_trial" in crash["traceback"]
    assert [r["seed"] for r in results(tmp_path)] == [0, 1, 2]
    run = summary["perception"]["oracle"]["trees"][TASK]
    assert run["failures"] == {"CRASH": 1, "GRASP_FAILED": 1} and run["recordings"] == ["oracle/mug_on_shelf/recordings/seed_2.rrd"]


def test_a_worker_that_dies_is_replaced_and_its_trial_recorded(tmp_path, monkeypatch):
    monkeypatch.setattr(campaign, "_run", dying_trial)
    run_campaign(TASK, trials=3, perception=["oracle"], out_dir=tmp_path, record="none")
    died = results(tmp_path)[1]
    assert died["failure_reason"]["code"] == "CRASH" and "exit code 3" in died["failure_reason"]["message"]
    assert [r["success"] for r in results(tmp_path)] == [True, False, False]


def test_a_hanging_trial_is_killed_at_its_limit_and_recorded_as_a_timeout(tmp_path, monkeypatch):
    monkeypatch.setattr(campaign, "_run", hanging_trial)
    start_s = time.monotonic()
    run_campaign(TASK, trials=3, perception=["oracle"], workers=2, out_dir=tmp_path, trial_timeout_s=0.5, record="none")
    assert time.monotonic() - start_s < 30.0
    by_seed = {r["seed"]: r for r in results(tmp_path)}
    hung = by_seed[1]
    assert hung["failure_reason"]["code"] == "TRIAL_TIMEOUT" and hung["failure_reason"]["skill"] == "runner"
    assert "0.5 s" in hung["failure_reason"]["message"] and 0.5 <= hung["timings"]["total_s"] < 5.0
    assert "in hanging_trial" in hung["traceback"]  # the stack it was stuck in
    assert by_seed[0]["success"] and by_seed[2]["failure_reason"]["code"] == "GRASP_FAILED"


def test_ctrl_c_keeps_the_finished_trials_and_says_how_to_resume(tmp_path, scripted, monkeypatch, capsys):
    whole, stopped = tmp_path / "whole", tmp_path / "stopped"
    assert main(campaign_args(whole, 5)) == 0
    from kpam_bt.eval import campaign_cmd

    shown = []

    def progress_then_ctrl_c(result):
        shown.append(result)
        if len(shown) == 3:
            raise KeyboardInterrupt

    monkeypatch.setattr(campaign_cmd, "_progress", progress_then_ctrl_c)
    capsys.readouterr()
    assert main(campaign_args(stopped, 5)) == 130
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "interrupted after 3 of 10 trials" in err and "Traceback" not in err
    resume = err.split("Continue with: ")[1].split()
    assert resume[:2] == ["kpam-bt", "eval"] and resume[-1] == "--resume"
    summary = json.loads((stopped / "summary.json").read_text())
    assert summary["complete"] is False
    assert summary["perception"]["oracle"]["trees"][TREES[0]]["trials"] == len(results(stopped)) == 3
    assert main(resume[1:]) == 0
    report = "report.html"  # each names its own folder
    assert files(stopped).keys() == files(whole).keys() and report in files(whole)
    assert {k: v for k, v in files(stopped).items() if k != report} == {k: v for k, v in files(whole).items() if k != report}


def test_ctrl_c_in_a_worker_stops_the_campaign_the_same_way(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(campaign, "_run", interrupted_trial)
    with pytest.raises(CampaignInterrupted):
        run_campaign(TASK, trials=4, perception=["oracle"], out_dir=tmp_path)
    assert [r["seed"] for r in results(tmp_path)] == [0, 1]


def as_from_a_terminal() -> None:
    """In the command's process before it starts: SIGINT handled by default and not blocked, as a shell starts a
    command. The test process may have inherited another state from what ran in it before (in a full suite the
    command started with SIGINT ignored or blocked, ran to its end and exited 0)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGINT])


def ctrl_c_from_the_terminal(folder: Path, *extra: str, preamble: str = "", start_limit_s: float = 60.0) -> str:
    """Run `kpam-bt eval` (slow_trial, 2 workers, `extra` options; `preamble` Python first) in a process of its own,
    send its process group SIGINT after 2 trials, as a terminal's Ctrl-C does, and check the clean stop: exit 130,
    one line on stderr (returned), the summary agreeing with the logs."""
    script = (
        f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import test_campaign; {preamble}"
        "from kpam_bt.eval import campaign; campaign._run = test_campaign.slow_trial; "
        f"from kpam_bt.cli import main; sys.exit(main({campaign_args(folder, 6, '--workers', '2', *extra)!r}))"
    )
    command = subprocess.Popen(
        [sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
        preexec_fn=as_from_a_terminal,
    )
    log = folder / LOGS[0]
    deadline = time.monotonic() + start_limit_s
    while not (log.is_file() and log.read_text().count("\n") >= 2) and time.monotonic() < deadline:
        time.sleep(0.1)
    os.killpg(command.pid, signal.SIGINT)
    out, err = command.communicate(timeout=60.0)
    assert command.returncode == 130, err
    assert err.count("\n") == 1 and "Traceback" not in err and "--resume" in err, err
    summary = json.loads((folder / "summary.json").read_text())
    finished = sum(run["trials"] for run in summary["perception"]["oracle"]["trees"].values())
    assert finished == sum(len(results(folder, log)) for log in LOGS) >= 2
    return err


def test_ctrl_c_from_the_terminal_exits_130_with_one_line_and_no_traceback(tmp_path):
    # The terminal sends SIGINT to the whole process group: the command and its worker processes.
    ctrl_c_from_the_terminal(tmp_path)


@pytest.mark.parametrize(("record", "recorded"), [("failures", [2, 5]), ("all", [0, 1, 2, 3, 4, 5]), ("none", [])])
def test_recordings_of_failed_or_all_trials_are_listed_in_the_summary(tmp_path, scripted, record, recorded):
    summary = run_campaign(TASK, trials=6, perception=["oracle"], out_dir=tmp_path, record=record)
    folder = tmp_path / "oracle" / TASK / "recordings"
    assert sorted(int(p.stem.removeprefix("seed_")) for p in folder.glob("*.rrd")) == recorded
    assert summary["perception"]["oracle"]["trees"][TASK]["recordings"] == [
        f"oracle/{TASK}/recordings/seed_{seed}.rrd" for seed in recorded
    ]
    assert not list(folder.glob(".*"))


def test_workers_beyond_the_cores_warn_and_far_beyond_are_refused(tmp_path, scripted, monkeypatch, capsys):
    monkeypatch.setattr(os, "cpu_count", lambda: 1)
    assert main(campaign_args(tmp_path / "a", 1, "--workers", "2")) == 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "warning: --workers 2: more than this machine's 1 cores" in err
    for workers in ("0", "-1", "5"):
        assert main(campaign_args(tmp_path / "b", 1, "--workers", workers)) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"--workers {workers}:" in err
    assert not (tmp_path / "b").exists()


def test_a_progress_bar_instead_of_lines_on_a_terminal(tmp_path, scripted, capsys):
    ran = []
    run_campaign(TASK, trials=2, perception=["oracle"], out_dir=tmp_path, progress=True, on_result=ran.append)
    assert "2/2" in capsys.readouterr().err and len(ran) == 2


@pytest.mark.skipif(sys.platform != "linux", reason="glibc's malloc_trim")
def test_a_worker_frees_a_trials_cyclic_garbage_and_hands_the_heaps_free_pages_back():
    import gc

    gc.collect()
    cycle = [b"y" * (32 << 20)]  # 32 MiB held by a reference cycle: only a collection frees it
    cycle.append(cycle)
    blocks = [b"x" * 65536 for _ in range(1024)]  # 64 MiB of heap chunks (below the mmap threshold), touched
    kept = blocks[::16]  # what a trial leaves behind: scattered, so the freed chunks cannot shrink the heap's top
    del blocks, cycle
    left_mb = campaign.resident_memory_mb()
    campaign.release_trial_memory()
    assert campaign.resident_memory_mb() < left_mb - 64.0
    assert len(kept) == 64
