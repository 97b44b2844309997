"""`kpam-bt eval --backend ray`: the same seeds give the same results on a local Ray instance as in the local pool,
the Ray pool keeps the local pool's promises (crash, dead worker, time limit, Ctrl-C, resume under the other
backend, progress bar), and bad backend input is one line, exit 2, nothing written.

The Ray tests share one local Ray instance of 2 CPUs (about 10 s to start); the scripted stand-ins of
tests/test_campaign.py reach its workers by value (this folder is not importable there).
"""

from __future__ import annotations

import os
import socket
import sys
import time

import pytest

import test_campaign
from kpam_bt.cli import main
from kpam_bt.errors import UserInputError
from kpam_bt.eval import campaign
from kpam_bt.eval.campaign import CampaignInterrupted, run_campaign
from test_campaign import LOGS, TASK, TREES, campaign_args, ctrl_c_from_the_terminal, files, results, scripted_trial

ray = pytest.importorskip("ray")

DETERMINISTIC_FIELDS = ("seed", "tree", "object", "start_pose", "success", "failure_reason", "metrics", "recoveries",
                        "ticks", "perception")
"""What the same seed must reproduce (not timings, nor the ``worker`` that ran it)."""


@pytest.fixture(scope="module")
def ray_instance():
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    for module in (test_campaign, sys.modules[__name__]):
        ray.cloudpickle.register_pickle_by_value(module)
    yield
    ray.shutdown()


def mixed_trial(spec):
    """scripted_trial, but seed 1 raises, seed 2 kills its worker and seed 3 hangs."""
    if spec.seed == 1:
        raise RuntimeError("a bug that seed 1 finds")
    if spec.seed == 2:
        os._exit(3)
    if spec.seed == 3:
        time.sleep(120)
    return scripted_trial(spec)


def test_a_crash_a_dead_worker_and_a_hang_are_recorded_and_the_campaign_goes_on(tmp_path, ray_instance, monkeypatch, capsys):
    monkeypatch.setattr(campaign, "_run", mixed_trial)
    start_s = time.monotonic()
    summary = run_campaign(TASK, trials=5, perception=["oracle"], workers=2, out_dir=tmp_path, trial_timeout_s=2.0,
                           record="none", backend="ray", progress=True)
    assert time.monotonic() - start_s < 60.0
    by_seed = {r["seed"]: r for r in results(tmp_path)}
    assert sorted(by_seed) == [0, 1, 2, 3, 4] and by_seed[0]["success"] and by_seed[4]["success"]
    crash, died, hung = by_seed[1], by_seed[2], by_seed[3]
    assert crash["failure_reason"] == {
        "code": "CRASH", "message": "RuntimeError: a bug that seed 1 finds", "skill": "runner"
    }
    assert "in mixed_trial" in crash["traceback"]
    assert died["failure_reason"]["code"] == "CRASH"
    assert died["failure_reason"]["message"].startswith("the worker process running the trial died (Ray: ")
    assert hung["failure_reason"]["code"] == "TRIAL_TIMEOUT" and "2 s" in hung["failure_reason"]["message"]
    assert "in mixed_trial" in hung["traceback"] and 2.0 <= hung["timings"]["total_s"] < 10.0  # the stack it was stuck in
    assert summary["perception"]["oracle"]["trees"][TASK]["failures"] == {"CRASH": 2, "TRIAL_TIMEOUT": 1}
    assert "5/5" in capsys.readouterr().err  # the progress bar


def interrupted_trial(spec):
    if spec.seed == 2:
        raise KeyboardInterrupt
    return scripted_trial(spec)


def test_a_campaign_stopped_under_ray_is_resumed_by_the_local_pool_as_if_never_stopped(tmp_path, ray_instance, monkeypatch):
    whole, stopped = tmp_path / "whole", tmp_path / "stopped"
    monkeypatch.setattr(campaign, "_run", scripted_trial)
    run_campaign(TASK, trials=5, trees=TREES, perception=["oracle"], out_dir=whole)
    monkeypatch.setattr(campaign, "_run", interrupted_trial)
    with pytest.raises(CampaignInterrupted):
        run_campaign(TASK, trials=5, trees=TREES, perception=["oracle"], out_dir=stopped, backend="ray")
    assert 0 < sum(len(results(stopped, log)) for log in LOGS) < 10
    monkeypatch.setattr(campaign, "_run", scripted_trial)
    run_campaign(TASK, trials=5, trees=TREES, perception=["oracle"], out_dir=stopped, resume=True)
    assert files(stopped) == files(whole)  # logs, summary, config, recordings, objects: byte for byte


def test_a_protocol_run_on_ray_writes_the_files_the_local_pool_writes(tmp_path, ray_instance, monkeypatch, capsys):
    import test_protocol
    from kpam_bt.eval import protocol

    ray.cloudpickle.register_pickle_by_value(test_protocol)
    monkeypatch.setitem(protocol.PROTOCOLS, "paper", test_protocol.SMALL)
    monkeypatch.setattr(campaign, "_run", test_protocol.scripted_trial)
    for backend in ("local", "ray"):
        args = ["eval", "--protocol", "paper", "--perception", "oracle", "--record", "none", "--workers", "2"]
        assert main([*args, "--out", str(tmp_path / backend), "--backend", backend]) == 0
    written = {  # each file's lines (a log's in the order its trials ended, which two workers do not fix)
        backend: {
            name: sorted(text.splitlines()) for name, text in files(tmp_path / backend).items() if name != "report.html"
        }
        for backend in ("local", "ray")
    }
    assert written["ray"] == written["local"] and "mug_on_shelf/oracle/mug_on_shelf@lying/trials.jsonl" in written["ray"]


@pytest.mark.slow
def test_ctrl_c_from_the_terminal_stops_a_ray_campaign_with_the_resume_line(tmp_path):
    # The terminal sends SIGINT to the whole process group: the command and the Ray instance it started.
    preamble = "import ray; ray.cloudpickle.register_pickle_by_value(test_campaign); "
    err = ctrl_c_from_the_terminal(tmp_path, "--backend", "ray", preamble=preamble, start_limit_s=120.0)
    assert err.rstrip().endswith("--backend ray --resume")


@pytest.mark.slow
def test_the_same_seeds_give_the_same_results_in_the_local_pool_and_on_ray(tmp_path, ray_instance):
    runs = {}
    for backend in ("local", "ray"):
        run_campaign(TASK, trials=4, perception=["oracle"], workers=2, out_dir=tmp_path / backend, record="none",
                     backend=backend)
        runs[backend] = sorted(results(tmp_path / backend), key=lambda r: r["seed"])
    assert [r["seed"] for r in runs["ray"]] == [0, 1, 2, 3]
    assert not any(campaign.stopped_by_runner(r) for r in runs["ray"])
    for local, on_ray in zip(runs["local"], runs["ray"]):
        assert {k: local[k] for k in DETERMINISTIC_FIELDS} == {k: on_ray[k] for k in DETERMINISTIC_FIELDS}
    assert {r["worker"]["pid"] for r in runs["ray"]}.isdisjoint(r["worker"]["pid"] for r in runs["local"])


# ---- bad input: one line, exit 2, nothing written -----------------------------------------------------------------


def refused(argv: list[str], capsys) -> str:
    """The one line `argv` is refused with (exit 2)."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    return err


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.mark.parametrize(
    ("extra", "said"),
    [
        (["--address", "10.0.0.5:6379"], "--address 10.0.0.5:6379: only with --backend ray"),
        (["--backend", "ray", "--address", "headnode"], "--address headnode: not HOST:PORT"),
        (["--backend", "ray", "--address", "127.0.0.1:{port}"], "--address 127.0.0.1:{port}: no Ray head answers there"),
    ],
)
def test_a_bad_backend_or_address_is_one_line(tmp_path, capsys, extra, said):
    port = free_port()
    err = refused(campaign_args(tmp_path / "out", 2, *(word.format(port=port) for word in extra)), capsys)
    assert said.format(port=port) in err
    assert not (tmp_path / "out").exists()


def test_an_unknown_backend_is_refused(tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        main(campaign_args(tmp_path / "out", 2, "--backend", "slurm"))
    assert stop.value.code == 2 and "invalid choice: 'slurm'" in capsys.readouterr().err
    with pytest.raises(UserInputError, match=r"--backend: 'slurm' is not a backend \(local, ray\)"):
        run_campaign(TASK, trials=2, perception=["oracle"], out_dir=tmp_path / "out", backend="slurm")
    assert not (tmp_path / "out").exists()


def test_without_ray_the_backend_says_how_to_install_it(tmp_path, capsys, monkeypatch):
    import importlib.util

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *rest: None if name == "ray" else find_spec(name, *rest))
    err = refused(campaign_args(tmp_path / "out", 2, "--backend", "ray"), capsys)
    assert "--backend ray: Ray is not installed; install it with: pip install 'ray==" in err
    err = refused(["eval", "--protocol", "paper", "--out", str(tmp_path / "paper"), "--backend", "ray"], capsys)
    assert "Ray is not installed" in err
    assert not (tmp_path / "out").exists() and not (tmp_path / "paper").exists()


def test_the_resume_line_keeps_the_backend(tmp_path, capsys):
    from kpam_bt.cli import build_parser
    from kpam_bt.eval.campaign_cmd import resume_command

    args = build_parser().parse_args(campaign_args(tmp_path, 2, "--backend", "ray", "--address", "10.0.0.5:6379"))
    assert resume_command(args).endswith("--backend ray --address 10.0.0.5:6379 --resume")
