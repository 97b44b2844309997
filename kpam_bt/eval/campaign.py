"""A campaign: many judged trials of one task, per tree and perception stage, in worker processes, summarised.

    summary = run_campaign("mug_on_rack", trials=20, trees=["mug_on_rack", "mug_on_rack_pose"],
                           perception=["learned", "oracle"], workers=2)
    summary = run_campaign("mug_on_shelf", trials=20, object_pose="lying")   # the task's mugs, started on their side
    summary = run_campaign("mug_on_rack", trials=20, resume=True)           # continue an interrupted campaign
    summary = run_campaign("shoe_on_rack", trials=[PlannedTrial(seed=5 * k + j, object_index=k)
                                                   for k in range(20) for j in range(5)])  # 5 starts per shoe

A trial is a `PlannedTrial`: its seed (which fixes the start pose, the depth noise and the
planner's and oracle's streams; kpam_bt/eval/trial.py) and the index of its object: the
category's test-split instance with that index (generated once into ``<out>/objects``), or the
asset directory of ``objects_dir`` with that index in name order (cycled). ``trials=N`` is
``PlannedTrial(i, i)`` for i < N: trial i uses seed i and object i. Every (tree, stage) sees the
same objects and seeds, so they are compared side by side. The paper's protocol
(kpam_bt/eval/protocol.py) plans several seeds per object.

Files, in ``<out>``; a start pose other than the task's own (`object_pose`) adds ``@<pose>`` to
every name below except ``objects/``, so campaigns of one task from different starts share a
folder (and its generated objects) without touching each other's files:

    config.json                           what ran (`CONFIG_FIELDS`; ``seeds`` and ``objects`` in trial order);
                                          written when the campaign starts
    summary.json                          `summarise` per (stage, tree), with the judges' statistics and Wilson
                                          intervals, and each object's tags; rewritten atomically after every trial
    <stage>/<tree>/trials.jsonl           one run JSON per line, appended (flushed, fsynced) as each trial ends
    <stage>/<tree>/recordings/seed_<n>.rrd   rerun recordings (`record`)
    objects/                              the generated test instances
    report.html                           written by ``kpam-bt eval`` at the end (kpam_bt/eval/report.py)

Nothing is created, opened for writing or truncated before every input is validated (task, trees
and `tree_options`, stages and their networks, start pose, objects, workers, limits, the out
folder). A folder that already holds this campaign's files is never overwritten: without
`resume` that is a UserInputError; with it, the campaign continues once its config.json matches
(a difference is named), skipping the trials its trials.jsonl files hold (a trial is known by
tree, stage, start pose and seed). A last line cut short by a kill is dropped, and that trial runs
again.

Every trial runs in a worker process (py_trees' blackboard is global to a process; a process can
be killed). A trial that raises (a bug: a task failure is a result, not an exception), whose
worker dies, or that runs past `trial_timeout_s` of wall clock (its worker is killed and
replaced) is a result with ``success`` false, ``failure_reason`` ``{"code": "CRASH" |
"TRIAL_TIMEOUT", "message", "skill": "runner"}`` and a ``traceback`` (for a timeout, the stack
the trial was stuck in), and the campaign goes on. Ctrl-C kills the workers and raises
`CampaignInterrupted` once the files hold every finished trial.

`backend` says where the workers are: ``local``, this machine's spawned processes (`TrialPool`),
or ``ray``, Ray actors on a local Ray instance or on the cluster at `address`
(kpam_bt/eval/ray_pool.py). Both keep the promises above, and the results stream back into the
same files through the same code, so the same seeds give the same results under either and a
campaign started under one is resumed under the other (the backend is not part of config.json).

`record`: ``failures`` (the default) runs each failed trial again with a recording, right after
it fails (the same seed gives the same run; a recording only observes); ``all`` records every
trial as it runs; ``none``. A trial the runner stopped (CRASH, TRIAL_TIMEOUT) is not recorded.
A resumed campaign records the trials that should have a recording and have none.
"""

from __future__ import annotations

import ctypes
import faulthandler
import gc
import json
import math
import os
import shutil
import signal
import statistics
import sys
import tempfile
import time
import traceback
from collections import Counter, deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field, replace
from multiprocessing import get_context
from multiprocessing.connection import wait as wait_for_ready
from pathlib import Path
from typing import TYPE_CHECKING, Any

from kpam_bt.errors import UserInputError, choices
from kpam_bt.eval.aggregate import judge_statistics, wilson_interval

if TYPE_CHECKING:
    from kpam_bt.world.objects.asset import ObjectAsset

RECORD_MODES = ("failures", "all", "none")
DEFAULT_RECORD = "failures"
BACKENDS = ("local", "ray")
DEFAULT_TRIAL_TIMEOUT_S = 300.0
CRASH, TRIAL_TIMEOUT = "CRASH", "TRIAL_TIMEOUT"
RUNNER = "runner"
"""The ``failure_reason.skill`` of a trial the campaign's runner stopped (CRASH, TRIAL_TIMEOUT)."""
CONFIG_FORMAT_VERSION = 1
CONFIG_FIELDS = (
    "format_version", "kpam_bt_version", "task", "start_pose", "trees", "perception", "seeds", "objects",
    "objects_dir", "tree_options", "trial_timeout_s", "fault",
)
"""config.json: every field must match for a campaign to be resumed."""
WORKERS_PER_CORE_LIMIT = 4
KILL_GRACE_S = 1.0  # a worker dumps its stack at the trial's limit and is killed this much later
WORKER_START_LIMIT_S = 120.0  # a worker that has not begun its trial by then is killed
RESULT_FIELDS = (
    "seed", "tree", "object", "start_pose", "success", "failure_reason", "metrics", "recoveries", "perception", "timings",
)
"""What a line of trials.jsonl must hold to be read back (resume, report)."""
SEED_LIMIT = 2**32  # seeds are 0 .. SEED_LIMIT - 1, as `kpam-bt run --seed` takes them


@dataclass(frozen=True)
class PlannedTrial:
    """One trial of a campaign: `seed` fixes its start pose and every random stream; `object_index` picks its object
    (the category's test-split instance with that index, or the asset directory of ``objects_dir`` with that index in
    name order, cycled)."""

    seed: int
    object_index: int


def numbered_trials(count: int) -> tuple[PlannedTrial, ...]:
    """``trials=count``: trial i uses seed i and object i."""
    return tuple(PlannedTrial(i, i) for i in range(count))


@dataclass(frozen=True)
class TrialSpec:
    """One trial as a worker runs it (`_run`); `rerun_path` is the recording to write, if any."""

    task: str
    tree: str
    perception: str
    seed: int
    object_dir: str
    object_name: str
    object_pose: str
    tree_options: Mapping[str, Any] = field(default_factory=dict)
    rerun_path: str | None = None
    fault: str | None = None  # an injected fault, NAME:PARAM (kpam_bt/eval/faults.py)


class CampaignInterrupted(KeyboardInterrupt):
    """Ctrl-C stopped a campaign: its files hold the `finished` of `total` trials; ``resume=True`` runs the rest."""

    def __init__(self, finished: int, total: int):
        super().__init__(f"{finished} of {total} trials finished")
        self.finished, self.total = finished, total


_TRIALS_IN_THIS_PROCESS = 0


def resident_memory_mb() -> float:
    """This process's resident set size now [MiB] (Linux /proc; the peak from getrusage elsewhere)."""
    try:
        with open("/proc/self/statm", encoding="ascii") as statm:
            return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def release_trial_memory() -> None:
    """Free what a finished trial left: its cyclic garbage, then the C heap's free pages (glibc's ``malloc_trim``;
    nothing where there is none).

    A trial leaves ~2000 objects in reference cycles, old enough to wait in the oldest generation for a full
    collection, which comes only every few dozen trials; its temporaries (images, point clouds, network
    activations) leave ~120 MiB of the heap freed but resident. Released, a worker's resident memory is what it
    holds (issue 11 §4); the collection costs ~0.15 s a trial."""
    gc.collect()
    trim = getattr(ctypes.CDLL(None), "malloc_trim", None) if sys.platform == "linux" else None
    if trim is not None:
        trim(0)


def _run(spec: TrialSpec) -> dict[str, Any]:
    """Run one trial in this worker process; its JSON gains ``worker``: ``{"pid", "trial", "rss_mb"}`` (the how-manyth
    trial of this process, from 1, and its resident memory after the trial, once its garbage is collected and the heap's
    free pages handed back: `release_trial_memory`), which the soak reads for leaks."""
    from kpam_bt.eval.trial import run_trial

    global _TRIALS_IN_THIS_PROCESS
    result = run_trial(
        spec.task, spec.seed, tree=spec.tree, object_dir=spec.object_dir, perception=spec.perception,
        object_pose=spec.object_pose, tree_options=spec.tree_options, rerun_path=spec.rerun_path, fault=spec.fault,
    ).as_dict()
    _TRIALS_IN_THIS_PROCESS += 1
    release_trial_memory()
    result["worker"] = {"pid": os.getpid(), "trial": _TRIALS_IN_THIS_PROCESS, "rss_mb": round(resident_memory_mb(), 1)}
    return result


# ---- inputs -------------------------------------------------------------------------------------------------------


def check_workers(workers: int, on_this_machine: bool = True) -> str | None:
    """A UserInputError for fewer than 1 or (workers `on_this_machine`, not a cluster's) more than 4 x this machine's
    cores; a warning for more than its cores."""
    cores = os.cpu_count() or 1
    if workers < 1:
        raise UserInputError(f"--workers {workers}: must be at least 1")
    if not on_this_machine:
        return None
    if workers > WORKERS_PER_CORE_LIMIT * cores:
        raise UserInputError(
            f"--workers {workers}: more than {WORKERS_PER_CORE_LIMIT} x this machine's {cores} cores (use at most {cores})"
        )
    if workers > cores:
        return f"--workers {workers}: more than this machine's {cores} cores; the trials share them and finish no sooner"
    return None


@dataclass(frozen=True)
class Backend:
    """Where a campaign's workers run: ``local`` (this machine's spawned processes) or ``ray`` (Ray actors: on a local
    Ray instance, or on the cluster whose head is at `address`, ``HOST:PORT``)."""

    name: str = "local"
    address: str | None = None


def check_backend(name: str, address: str | None) -> Backend:
    """The backend `name` (one of BACKENDS) at `address`; a UserInputError for an unknown one, an address without
    ``ray``, and (kpam_bt/eval/ray_pool.py `check_ray`) Ray not installed or nothing answering at the address."""
    if name not in BACKENDS:
        raise UserInputError(f"--backend: '{name}' is not a backend {choices(BACKENDS)}")
    if address is not None and name != "ray":
        raise UserInputError(f"--address {address}: only with --backend ray (it is the address of a Ray cluster)")
    if name == "ray":
        from kpam_bt.eval.ray_pool import check_ray

        check_ray(address)
    return Backend(name, address)


def given_objects(task: Any, indices: Sequence[int], objects_dir: str | Path) -> dict[int, ObjectAsset]:
    """Object index -> asset: the asset directories in `objects_dir` in name order, cycled (read only)."""
    from kpam_bt.world.objects.asset import load_asset

    folder = Path(objects_dir)
    directories = sorted(d for d in folder.iterdir() if d.is_dir() and not d.name.startswith(".")) if folder.is_dir() else []
    if not directories:
        raise UserInputError(f"--objects {folder}: no asset directories (folders holding object.yaml) found there")
    assets = [load_asset(d) for d in directories]
    wrong = [a.name for a in assets if a.category != task.category]
    if wrong:
        raise UserInputError(f"--objects {folder}: {', '.join(wrong)} are not of category '{task.category}' (task {task.name})")
    return {index: assets[index % len(assets)] for index in indices}


def generated_objects(category_name: str, indices: Sequence[int], folder: Path) -> dict[int, ObjectAsset]:
    """Object index -> the category's test instance with that index, generated into `folder` unless already there."""
    from kpam_bt import registry
    from kpam_bt.world.objects.asset import load_asset
    from kpam_bt.world.objects.instance import instance_name

    category = registry.load("category", category_name)
    assets = {}
    for index in dict.fromkeys(indices):
        existing = folder / instance_name(category.name, "test", index)
        directory = existing if (existing / "object.yaml").is_file() else category.generate("test", index, folder)
        assets[index] = load_asset(directory)
    return assets


@dataclass(frozen=True)
class _Run:
    """One (stage, tree) of a campaign and its folder."""

    stage: str
    tree: str
    folder: Path

    @property
    def log(self) -> Path:
        return self.folder / "trials.jsonl"

    def recording(self, seed: int) -> Path:
        return self.folder / "recordings" / f"seed_{seed}.rrd"


@dataclass(frozen=True)
class CampaignPlan:
    """Everything a campaign needs, validated (`plan_campaign`); nothing written yet. `run_plan` runs it."""

    task_arg: str
    task: Any
    runs: tuple[_Run, ...]
    stages: tuple[Any, ...]
    planned: tuple[PlannedTrial, ...]
    out: Path
    suffix: str
    config: dict[str, Any]
    given: dict[int, ObjectAsset] | None
    finished: dict[_Run, dict[int, dict[str, Any]]]
    cut_short: dict[Path, int]  # a log whose last line a kill cut short -> the length to keep
    tree_options: dict[str, Any]
    record: str
    trial_timeout_s: float
    workers: int
    backend: Backend

    @property
    def seeds(self) -> tuple[int, ...]:
        return tuple(trial.seed for trial in self.planned)

    @property
    def config_path(self) -> Path:
        return self.out / f"config{self.suffix}.json"

    @property
    def summary_path(self) -> Path:
        return self.out / f"summary{self.suffix}.json"


def _collect(problems: list[str], check: Callable[[], Any]) -> Any:
    try:
        return check()
    except UserInputError as error:
        problems.extend(error.problems)
        return None


def _check_planned(trials: int | Sequence[PlannedTrial], problems: list[str]) -> tuple[PlannedTrial, ...]:
    if isinstance(trials, int):
        if trials < 1:
            problems.append(f"--trials {trials}: must be at least 1")
        return numbered_trials(trials)
    planned = tuple(trials)
    if not planned:
        problems.append("trials: no trial planned")
    for trial in planned:
        if not (isinstance(trial.seed, int) and 0 <= trial.seed < SEED_LIMIT):
            problems.append(f"trials: seed {trial.seed!r} is not an integer in 0..{SEED_LIMIT - 1}")
        if not (isinstance(trial.object_index, int) and trial.object_index >= 0):
            problems.append(f"trials: object index {trial.object_index!r} (seed {trial.seed}) is not an integer >= 0")
    twice = sorted(seed for seed, n in Counter(trial.seed for trial in planned).items() if n > 1)
    if twice:
        problems.append(f"trials: seed {twice[0]} is planned more than once (a trial is known by its seed)")
    return planned


def plan_campaign(
    task_name: str, *, trials: int | Sequence[PlannedTrial], trees: Sequence[str] | None = None,
    perception: Sequence[str] | None = None, workers: int = 1, objects_dir: str | Path | None = None,
    out_dir: str | Path = "runs/eval", object_pose: str | None = None, resume: bool = False,
    trial_timeout_s: float = DEFAULT_TRIAL_TIMEOUT_S, record: str = DEFAULT_RECORD,
    tree_options: Mapping[str, Any] | None = None, backend: str = "local", address: str | None = None,
    fault: str | None = None,
) -> CampaignPlan:
    """Validate every input of `run_campaign` (every problem found, at once, as one UserInputError) and read what a
    resumed campaign finished; write nothing."""
    from kpam_bt import __version__, registry
    from kpam_bt.eval.faults import parse_fault
    from kpam_bt.eval.trial import with_start_pose
    from kpam_bt.skills.perception_stage import DEFAULT_STAGE, load_networks, perception_stage
    from kpam_bt.task import load_task

    problems: list[str] = []
    fault_spec = None if fault is None else _collect(problems, lambda: parse_fault(fault))
    planned = _check_planned(trials, problems)
    chosen = _collect(problems, lambda: check_backend(backend, address))
    _collect(problems, lambda: check_workers(workers, on_this_machine=address is None))
    if not (math.isfinite(trial_timeout_s) and trial_timeout_s > 0):
        problems.append(f"--trial-timeout-s {trial_timeout_s}: must be a positive number of seconds")
    if record not in RECORD_MODES:
        problems.append(f"--record: '{record}' is not a recording mode {choices(RECORD_MODES)}")
    names = dict.fromkeys(perception or [DEFAULT_STAGE])
    stages = tuple(s for s in (_collect(problems, lambda n=n: perception_stage(n)) for n in names) if s is not None)
    own = _collect(problems, lambda: load_task(task_name))
    if own is None:
        raise UserInputError(problems)
    task = _collect(problems, lambda: with_start_pose(own, object_pose)) or own
    options = dict(tree_options or {})
    trees = list(dict.fromkeys(trees or [task.tree]))
    for tree in trees:  # built offline: an unknown tree, one for another category or a bad option is a user error now
        try:
            _collect(problems, lambda tree=tree: registry.load("tree", tree)(task, **options))
        except TypeError as error:
            problems.append(f"tree options {options}: not options of tree '{tree}' ({error})")
    if problems:
        raise UserInputError(problems)
    if any(stage.uses_networks for stage in stages):
        load_networks(task.category)  # a missing or corrupt checkpoint too (ModelError)
    indices = [trial.object_index for trial in planned]
    given = None if objects_dir is None else given_objects(task, indices, objects_dir)
    start_pose = task.scene.object_pose
    suffix = "" if start_pose == own.scene.object_pose else f"@{start_pose}"
    out = Path(out_dir)
    runs = tuple(_Run(stage.name, tree, out / stage.name / f"{tree}{suffix}") for stage in stages for tree in trees)
    if given is None:
        from kpam_bt.world.objects.instance import instance_name

        names = [instance_name(task.category, "test", index) for index in indices]
    else:
        names = [given[index].name for index in indices]
    config = _plain({
        "format_version": CONFIG_FORMAT_VERSION,
        "kpam_bt_version": __version__,
        "task": task.name,
        "start_pose": start_pose,
        "trees": trees,
        "perception": [stage.name for stage in stages],
        "seeds": [trial.seed for trial in planned],
        "objects": names,
        "objects_dir": None if objects_dir is None else str(Path(objects_dir).resolve()),
        "tree_options": options,
        "trial_timeout_s": float(trial_timeout_s),
        "fault": None if fault_spec is None else str(fault_spec),
    })
    plan = CampaignPlan(
        task_name, task, runs, stages, planned, out, suffix, config, given, {run: {} for run in runs}, {}, options,
        record, float(trial_timeout_s), workers, chosen,
    )
    _check_out_folder(plan, resume)
    return plan


def _plain(value: Any) -> Any:
    """`value` as its JSON round trip (tuples as lists), so it compares equal to what config.json holds."""
    return json.loads(json.dumps(value))


def _check_out_folder(plan: CampaignPlan, resume: bool) -> None:
    """The out folder can be written and holds no results of this campaign, or (resume) this campaign's own."""
    out = plan.out
    existing_parent = next((p for p in (out, *out.parents) if p.exists()), Path("."))
    if not existing_parent.is_dir():
        raise UserInputError(f"--out {out}: {existing_parent} is a file, not a folder")
    if not os.access(existing_parent, os.W_OK | os.X_OK):
        raise UserInputError(f"--out {out}: {existing_parent} cannot be written (permissions)")
    held = [p for p in (plan.config_path, plan.summary_path, *(run.log for run in plan.runs)) if p.exists()]
    if not held:
        return
    if not resume:
        raise UserInputError(
            f"--out {out}: already holds results ({held[0]}); add --resume to continue that campaign, or choose another --out"
        )
    if not plan.config_path.is_file():
        raise UserInputError(
            f"--resume: {out} holds results ({held[0]}) but no {plan.config_path.name} to check them against "
            f"(an older kpam-bt wrote them); choose another --out"
        )
    try:
        found = json.loads(plan.config_path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as error:
        found = error
    if not isinstance(found, dict):
        raise UserInputError(f"--resume: {plan.config_path}: not a campaign config ({found}); choose another --out")
    wanted = plan.config
    differs = [
        f"{key} {_shown(found.get(key))} (asked: {_shown(wanted.get(key))})"
        for key in CONFIG_FIELDS
        if found.get(key) != wanted.get(key)
    ]
    if differs:
        raise UserInputError(
            f"--resume: {plan.config_path} is another campaign: {'; '.join(differs)} (resume it with its own options, "
            f"or choose another --out)"
        )
    problems: list[str] = []
    for run in plan.runs:
        if run.log.is_file():
            finished, keep = _finished(run, plan, problems)
            plan.finished[run].update(finished)
            if keep is not None:
                plan.cut_short[run.log] = keep
    if problems:
        raise UserInputError(problems)


def _shown(value: Any) -> str:
    """A config value as a message shows it; a long run of seeds as ``0..49``."""
    seeds = isinstance(value, list) and len(value) > 3 and all(type(v) is int for v in value)
    if seeds and value == list(range(value[0], value[0] + len(value))):
        return f"{value[0]}..{value[-1]}"
    return json.dumps(value)


def _finished(run: _Run, plan: CampaignPlan, problems: list[str]) -> tuple[dict[int, dict[str, Any]], int | None]:
    """The results in `run`'s log by seed, and the length to cut it to when its last line is unfinished (else None).

    The last line is unfinished when it has no newline or is not JSON (a kill during the write); any other
    line that is not one of this run's results is a problem."""
    data = run.log.read_bytes()
    *lines, tail = data.split(b"\n")
    keep = len(data) - len(tail)
    results: dict[int, dict[str, Any]] = {}
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            result = json.loads(line)
        except ValueError as error:
            if number == len(lines) and not tail:
                keep -= len(line) + 1
                continue
            problems.append(f"--resume: {run.log} line {number}: not JSON ({error}); remove the line or choose another --out")
            continue
        where = f"--resume: {run.log} line {number}"
        if not _of_run(result, run, plan):
            problems.append(f"{where}: not a result of one of this run's trials; remove the line or choose another --out")
        elif result["seed"] in results:
            problems.append(f"{where}: a second result of seed {result['seed']}; remove one or choose another --out")
        else:
            results[result["seed"]] = result
    return results, (keep if keep < len(data) else None)


def _of_run(result: Any, run: _Run, plan: CampaignPlan) -> bool:
    """Whether `result` is a run JSON of one of `run`'s trials (tree, stage, start pose, one of the seeds)."""
    if not (isinstance(result, dict) and all(key in result for key in RESULT_FIELDS) and isinstance(result["perception"], dict)):
        return False
    ran = (result["tree"], result["perception"].get("stage"), result["start_pose"])
    return ran == (run.tree, run.stage, plan.config["start_pose"]) and result["seed"] in plan.seeds


# ---- files --------------------------------------------------------------------------------------------------------


def write_text_atomically(path: Path, text: str) -> None:
    """`text` in `path`, through a hidden temporary file beside it (fsynced, then renamed into place)."""
    staging = path.with_name(f".{path.name}.tmp")
    try:
        with staging.open("w", encoding="utf-8") as file:
            file.write(text)
            file.flush()
            os.fsync(file.fileno())
        os.replace(staging, path)
    finally:
        staging.unlink(missing_ok=True)


def write_json_atomically(path: Path, value: Any) -> None:
    """`value` as JSON in `path`, atomically (`write_text_atomically`)."""
    write_text_atomically(path, json.dumps(value, indent=2))


class _TrialLog:
    """A run's trials.jsonl, opened for appending: one line per result, on disk before `append` returns."""

    def __init__(self, path: Path):
        path.parent.mkdir(parents=True, exist_ok=True)
        self.file = path.open("a", encoding="utf-8")

    def append(self, result: dict[str, Any]) -> None:
        self.file.write(json.dumps(result) + "\n")
        self.file.flush()
        os.fsync(self.file.fileno())

    def close(self) -> None:
        self.file.close()


def _remove_partial_recordings(run: _Run) -> None:
    for partial in (run.folder / "recordings").glob(".*.partial"):
        partial.unlink(missing_ok=True)


@contextmanager
def _uninterruptible() -> Iterator[None]:
    """Ctrl-C waits until the block is done (then raises KeyboardInterrupt), so a result is in every file or none."""
    interrupted: list[bool] = []
    try:
        previous = signal.signal(signal.SIGINT, lambda *_: interrupted.append(True))
    except ValueError:  # not the main thread: no Ctrl-C arrives here
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler if previous is None else previous)
    if interrupted:
        raise KeyboardInterrupt


# ---- worker processes ---------------------------------------------------------------------------------------------


def _worker(connection: Any, run: Callable[[TrialSpec], dict[str, Any]], timeout_s: float, dump_path: str) -> None:
    """A worker process: run each TrialSpec received until None, answering ("started", None) as a trial begins, then
    ("result", run JSON), ("crash", traceback) or ("interrupted", None). The stack of a trial still running at
    `timeout_s` (or one that kills the process) is dumped to `dump_path` for the parent to read."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it kills the workers
    with open(dump_path, "w", encoding="utf-8") as dump:
        faulthandler.enable(dump)
        try:
            _serve(connection, run, timeout_s, dump)
        except (EOFError, OSError):  # the parent is gone
            pass
        finally:
            faulthandler.disable()


def _serve(connection: Any, run: Callable[[TrialSpec], dict[str, Any]], timeout_s: float, dump: Any) -> None:
    for spec in iter(connection.recv, None):
        dump.seek(0)
        dump.truncate()
        connection.send(("started", None))
        faulthandler.dump_traceback_later(timeout_s, file=dump)
        answer = trial_answer(run, spec)
        faulthandler.cancel_dump_traceback_later()
        connection.send(answer)
        if answer[0] == "interrupted":
            return


def trial_answer(run: Callable[[TrialSpec], dict[str, Any]], spec: TrialSpec) -> tuple[str, Any]:
    """What a worker answers for `spec` (any backend): ("result", run JSON), ("crash", traceback) or ("interrupted",
    None)."""
    try:
        return "result", run(spec)
    except KeyboardInterrupt:
        return "interrupted", None
    except Exception:
        return "crash", traceback.format_exc()


class WorkerClock:
    """When a worker was sent its trial (`sent_s`) and began it (`started_s`, None until then), monotonic [s]."""

    sent_s: float
    started_s: float | None

    def deadline(self, timeout_s: float) -> float:
        """When the worker is stopped: WORKER_START_LIMIT_S after sending, or KILL_GRACE_S past the trial's limit."""
        if self.started_s is None:
            return self.sent_s + WORKER_START_LIMIT_S
        return self.started_s + timeout_s + KILL_GRACE_S

    def elapsed_s(self) -> float:
        return time.monotonic() - (self.sent_s if self.started_s is None else self.started_s)


@dataclass
class _Worker(WorkerClock):
    process: Any
    connection: Any
    dump: Path
    job: Any = None
    sent_s: float = 0.0
    started_s: float | None = None

    def dumped(self) -> str:
        try:
            return self.dump.read_text(encoding="utf-8", errors="replace").strip()
        except OSError:
            return ""

    def kill(self) -> None:
        if self.process.is_alive():
            self.process.kill()
        self.process.join(timeout=5.0)
        self.connection.close()


@dataclass(frozen=True)
class TrialOutcome:
    """How a trial ended in its worker: ``result`` (`value` is the run JSON), ``crash`` (`value` is the traceback),
    ``died`` (`value` is the worker's exit code, or a Ray worker's account of its death; `traceback` what it dumped),
    ``timeout`` (`traceback` the stack it was in) or ``unstarted`` (its worker had not begun it after
    WORKER_START_LIMIT_S)."""

    kind: str
    value: Any
    elapsed_s: float
    traceback: str = ""


@contextmanager
def ctrl_c_ignored() -> Iterator[None]:
    """SIGINT ignored within the block: a process started in it inherits that from its first instruction, so Ctrl-C
    (the campaign's to handle) prints no traceback from its imports. Outside the main thread no Ctrl-C arrives."""
    try:
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler if previous is None else previous)


class TrialPool:
    """Up to `size` spawned worker processes, one trial each at a time. A trial past `timeout_s` has its worker
    killed; a worker that is killed or dies is replaced by a fresh one for the next trial."""

    def __init__(self, size: int, run: Callable[[TrialSpec], dict[str, Any]], timeout_s: float):
        self.size, self.run, self.timeout_s = size, run, timeout_s
        self.context = get_context("spawn")
        self.workers: list[_Worker] = []
        self.scratch = Path(tempfile.mkdtemp(prefix="kpam_bt_campaign_"))
        self.spawned = 0

    def __enter__(self) -> TrialPool:
        return self

    def __exit__(self, exc_type: type | None, *rest: object) -> None:
        for worker in self.workers:
            if exc_type is None and worker.job is None and worker.process.is_alive():
                try:
                    worker.connection.send(None)
                    worker.process.join(timeout=5.0)
                except OSError:
                    pass
            worker.kill()
        self.workers.clear()
        shutil.rmtree(self.scratch, ignore_errors=True)

    @property
    def running(self) -> int:
        return sum(worker.job is not None for worker in self.workers)

    def has_room(self) -> bool:
        return self.running < self.size

    def start(self, job: Any, spec: TrialSpec) -> None:
        for dead in [w for w in self.workers if w.job is None and not w.process.is_alive()]:
            dead.kill()
            self.workers.remove(dead)
        worker = next((w for w in self.workers if w.job is None), None) or self._spawn()
        worker.connection.send(spec)
        worker.job, worker.sent_s, worker.started_s = job, time.monotonic(), None

    def _spawn(self) -> _Worker:
        parent_end, child_end = self.context.Pipe()
        self.spawned += 1
        dump = self.scratch / f"worker_{self.spawned}.txt"
        process = self.context.Process(target=_worker, args=(child_end, self.run, self.timeout_s, str(dump)))
        with ctrl_c_ignored():
            process.start()
        child_end.close()
        worker = _Worker(process, parent_end, dump)
        self.workers.append(worker)
        return worker

    def _end(self, worker: _Worker, outcome: TrialOutcome, kill: bool) -> tuple[Any, TrialOutcome]:
        job, worker.job = worker.job, None
        if kill:
            worker.kill()
            self.workers.remove(worker)
        return job, outcome

    def next_outcome(self) -> tuple[Any, TrialOutcome]:
        """Wait for a running trial to end: (its job, its outcome). KeyboardInterrupt when a worker was interrupted."""
        while True:
            running = [w for w in self.workers if w.job is not None]
            deadline = min(w.deadline(self.timeout_s) for w in running)
            ready = wait_for_ready(
                [w.connection for w in running] + [w.process.sentinel for w in running],
                timeout=max(0.0, deadline - time.monotonic()),
            )
            for worker in running:
                if worker.connection in ready:
                    try:
                        kind, value = worker.connection.recv()
                    except (EOFError, OSError):
                        kind, value = "died", None
                    if kind == "started":
                        worker.started_s = time.monotonic()
                        continue
                    if kind == "interrupted":
                        raise KeyboardInterrupt
                    if kind != "died":
                        return self._end(worker, TrialOutcome(kind, value, worker.elapsed_s()), kill=False)
                elif worker.process.sentinel not in ready:
                    continue
                worker.process.join(timeout=5.0)
                outcome = TrialOutcome("died", worker.process.exitcode, worker.elapsed_s(), worker.dumped())
                return self._end(worker, outcome, kill=True)
            for worker in running:
                if time.monotonic() >= worker.deadline(self.timeout_s):
                    outcome = TrialOutcome("timeout" if worker.started_s is not None else "unstarted", None, worker.elapsed_s())
                    worker.kill()
                    return self._end(worker, replace(outcome, traceback=worker.dumped()), kill=True)


def open_pool(size: int, timeout_s: float, backend: Backend = Backend()) -> Any:
    """A pool of `size` workers of `backend` running `_run`, each trial limited to `timeout_s` (a context manager):
    `TrialPool`, or kpam_bt/eval/ray_pool.py's `RayTrialPool` with the same interface."""
    if backend.name == "ray":
        from kpam_bt.eval.ray_pool import RayTrialPool

        return RayTrialPool(size, _run, timeout_s, backend.address)
    return TrialPool(size, _run, timeout_s)


def runner_failure(task_name: str, spec: TrialSpec, outcome: TrialOutcome, timeout_s: float) -> dict[str, Any]:
    """The run JSON of a trial the runner stopped: CRASH (it raised, or its worker died) or TRIAL_TIMEOUT."""
    if outcome.kind == "timeout":
        code, message = TRIAL_TIMEOUT, f"the trial ran past its wall-clock limit of {timeout_s:g} s; its worker was killed"
        stack = outcome.traceback
    elif outcome.kind == "crash":
        lines = outcome.value.strip().splitlines()
        code, message, stack = CRASH, lines[-1] if lines else "the trial raised", outcome.value
    elif outcome.kind == "unstarted":
        code, message = CRASH, f"the worker process had not begun the trial after {WORKER_START_LIMIT_S:g} s; it was killed"
        stack = outcome.traceback
    else:
        exit_code = outcome.value
        if isinstance(exit_code, str):
            how = f"died ({exit_code})"
        elif isinstance(exit_code, int) and exit_code < 0:
            how = f"was killed by {signal.Signals(-exit_code).name}"
        else:
            how = f"ended with exit code {exit_code}"
        code, message = CRASH, f"the worker process running the trial {how}"
        stack = outcome.traceback
    return {
        "task": task_name,
        "seed": spec.seed,
        "tree": spec.tree,
        "object": spec.object_name,
        "start_pose": spec.object_pose,
        "success": False,
        "failure_reason": {"code": code, "message": message, "skill": RUNNER},
        "metrics": {},
        "timings": {"total_s": outcome.elapsed_s, "sim_time_s": None},
        "recoveries": [],
        "ticks": 0,
        "perception": {"stage": spec.perception, "first": None, "reperceived": None},
        "traceback": stack or f"(no Python stack: {message})",
    }


def stopped_by_runner(result: Mapping[str, Any]) -> bool:
    return bool(result["failure_reason"]) and result["failure_reason"].get("skill") == RUNNER


# ---- summaries ----------------------------------------------------------------------------------------------------


def median_keypoint_errors(results: Sequence[dict[str, Any]]) -> dict[str, dict[str, float] | None]:
    """Per moment (``first``, ``reperceived``): the median keypoint error [mm] over every keypoint of every trial
    (``all``) and per keypoint; None when no trial got there. A keypoint without a position is left out."""
    medians: dict[str, dict[str, float] | None] = {}
    for moment in ("first", "reperceived"):
        by_keypoint: dict[str, list[float]] = {}
        for result in results:
            detection = result["perception"][moment]
            for name, mm in (detection or {}).get("keypoint_error_mm", {}).items():
                if mm is not None:
                    by_keypoint.setdefault(name, []).append(mm)
        pooled = [mm for errors in by_keypoint.values() for mm in errors]
        medians[moment] = (
            {"all": statistics.median(pooled), **{k: statistics.median(v) for k, v in sorted(by_keypoint.items())}}
            if pooled
            else None
        )
    return medians


def _median(values: Iterator[float | None]) -> float | None:
    known = [value for value in values if value is not None]
    return statistics.median(known) if known else None


def success_counts(results: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """``{"trials", "successes", "success_interval_95", "judge"}``: the Wilson 95 % interval of the success rate
    ([low, high], None without trials) and `judge_statistics` of `results`."""
    successes = sum(bool(r["success"]) for r in results)
    return {
        "trials": len(results),
        "successes": successes,
        "success_interval_95": list(wilson_interval(successes, len(results))) if results else None,
        "judge": judge_statistics(results),
    }


def summarise(results: Sequence[dict[str, Any]], tags: Mapping[str, Sequence[str]]) -> dict[str, Any]:
    """Success counts with their Wilson interval and the judges' statistics (`success_counts`; overall and per object
    tag), failure codes (the runner's CRASH and TRIAL_TIMEOUT among them), recoveries fired, median keypoint errors
    at perception time (`median_keypoint_errors`) and median trial time (a trial the runner stopped has no
    simulated time)."""
    by_tag: dict[str, list[dict[str, Any]]] = {}
    for result in results:
        for tag in tags.get(result["object"], ()):
            by_tag.setdefault(tag, []).append(result)
    counts = success_counts(results)
    return {
        "trials": counts["trials"],
        "successes": counts["successes"],
        "success_rate": counts["successes"] / len(results) if results else 0.0,
        "success_interval_95": counts["success_interval_95"],
        "judge": counts["judge"],
        "by_tag": {tag: success_counts(tagged) for tag, tagged in sorted(by_tag.items())},
        "failures": dict(Counter(r["failure_reason"]["code"] for r in results if r["failure_reason"])),
        "recoveries": dict(Counter(record["name"] for r in results for record in r["recoveries"])),
        "trials_with_recovery": sum(bool(r["recoveries"]) for r in results),
        "median_keypoint_error_mm": median_keypoint_errors(results),
        "median_trial_s": _median(r["timings"]["total_s"] for r in results),
        "median_sim_time_s": _median(r["timings"].get("sim_time_s") for r in results),
    }


def _summary(plan: CampaignPlan, results: dict[_Run, dict[int, dict[str, Any]]], tags: dict[str, tuple[str, ...]]) -> dict[str, Any]:
    """summary.json: per stage and tree, `summarise` over the finished trials in seed order, and their recordings
    (paths relative to the out folder); each object's tags."""
    trees: dict[str, dict[str, Any]] = {stage.name: {} for stage in plan.stages}
    for run in plan.runs:
        finished = [results[run][seed] for seed in sorted(results[run])]
        recordings = [run.recording(seed) for seed in sorted(results[run]) if run.recording(seed).is_file()]
        trees[run.stage][run.tree] = {
            **summarise(finished, tags),
            "recordings": [str(path.relative_to(plan.out)) for path in recordings],
        }
    return {
        "task": plan.task.name,
        "start_pose": plan.config["start_pose"],
        "trials": len(plan.seeds),
        "complete": all(len(results[run]) == len(plan.seeds) for run in plan.runs),
        "perception": {
            stage.name: {"reads_ground_truth": stage.reads_ground_truth, "trees": trees[stage.name]} for stage in plan.stages
        },
        "object_tags": {name: list(object_tags) for name, object_tags in sorted(tags.items())},
    }


# ---- the campaign -------------------------------------------------------------------------------------------------


def run_campaign(
    task_name: str,
    *,
    trials: int | Sequence[PlannedTrial],
    trees: Sequence[str] | None = None,
    perception: Sequence[str] | None = None,
    workers: int = 1,
    objects_dir: str | Path | None = None,
    out_dir: str | Path = "runs/eval",
    on_result: Callable[[dict[str, Any]], Any] | None = None,
    object_pose: str | None = None,
    resume: bool = False,
    trial_timeout_s: float = DEFAULT_TRIAL_TIMEOUT_S,
    record: str = DEFAULT_RECORD,
    tree_options: Mapping[str, Any] | None = None,
    progress: bool = False,
    backend: str = "local",
    address: str | None = None,
    fault: str | None = None,
) -> dict[str, Any]:
    """Run `trials` (a count, or `PlannedTrial` seeds and objects) per (tree, perception stage; default
    ``learned``), from `object_pose` (default: the task's own), in `workers` processes of `backend` (``local`` or
    ``ray``, on the Ray cluster at `address` or a local Ray instance); returns summary.json:
    ``{"task", "start_pose", "trials", "complete", "perception": {stage: {"reads_ground_truth", "trees": {tree:
    summary}}}, "object_tags"}`` (files and rules: see the module). `fault` is injected in every trial
    (``NAME[:PARAM]``, kpam_bt/eval/faults.py; config.json records it).

    `on_result` gets each new trial's run JSON; `progress` shows a progress bar on stderr. Raises UserInputError
    before writing anything, and CampaignInterrupted on Ctrl-C (the finished trials kept)."""
    plan = plan_campaign(
        task_name, trials=trials, trees=trees, perception=perception, workers=workers, objects_dir=objects_dir,
        out_dir=out_dir, object_pose=object_pose, resume=resume, trial_timeout_s=trial_timeout_s, record=record,
        tree_options=tree_options, backend=backend, address=address, fault=fault,
    )
    return run_plan(plan, on_result=on_result, progress=progress)


def run_plan(
    plan: CampaignPlan, *, on_result: Callable[[dict[str, Any]], Any] | None = None, progress: bool = False,
    pool: TrialPool | None = None,
) -> dict[str, Any]:
    """Run a campaign `plan_campaign` validated (`run_campaign`, from its first write on), in its own worker
    processes, or in `pool`'s (open, kept open: a protocol runs all its campaigns in one pool)."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # inherited by the workers
    plan.out.mkdir(parents=True, exist_ok=True)
    indices = [trial.object_index for trial in plan.planned]
    by_index = plan.given if plan.given is not None else generated_objects(plan.task.category, indices, plan.out / "objects")
    assets = {trial.seed: by_index[trial.object_index] for trial in plan.planned}
    write_json_atomically(plan.config_path, plan.config)  # the folder holds this campaign from here on
    for log, keep in plan.cut_short.items():
        os.truncate(log, keep)
    tags = {asset.name: tuple(asset.tags) for asset in assets.values()}
    results = {run: dict(finished) for run, finished in plan.finished.items()}
    write_json_atomically(plan.summary_path, _summary(plan, results, tags))
    return _execute(plan, assets, results, tags, on_result, progress, pool)


def _wants_recording(plan: CampaignPlan, result: Mapping[str, Any]) -> bool:
    if stopped_by_runner(result):
        return False
    return plan.record == "all" or (plan.record == "failures" and not result["success"])


def _execute(
    plan: CampaignPlan, assets: dict[int, ObjectAsset], results: dict[_Run, dict[int, dict[str, Any]]],
    tags: dict[str, tuple[str, ...]], on_result: Callable[[dict[str, Any]], Any] | None, progress: bool,
    given_pool: TrialPool | None,
) -> dict[str, Any]:
    from tqdm import tqdm

    # Paths a worker reads are absolute: a Ray worker's folder is not this process's.
    task_arg = str(Path(plan.task_arg).resolve()) if Path(plan.task_arg).is_file() else plan.task_arg

    def spec(run: _Run, seed: int, recorded: bool) -> TrialSpec:
        asset = assets[seed]
        return TrialSpec(
            task_arg, run.tree, run.stage, seed, str(asset.directory.resolve()), asset.name, plan.config["start_pose"],
            plan.tree_options, str(run.recording(seed).resolve()) if recorded else None, plan.config["fault"],
        )

    # A job is (run, seed, records_only); a recording-only job re-runs a finished trial to record it.
    jobs: deque[tuple[_Run, int, bool]] = deque(
        (run, seed, True)
        for run in plan.runs
        for seed, result in sorted(results[run].items())
        if _wants_recording(plan, result) and not run.recording(seed).is_file()
    )
    jobs.extend((run, seed, False) for run in plan.runs for seed in plan.seeds if seed not in results[run])
    total = len(plan.runs) * len(plan.seeds)
    finished = sum(len(done) for done in results.values())
    with ExitStack() as stack:
        for run in plan.runs:
            _remove_partial_recordings(run)
            stack.callback(_remove_partial_recordings, run)
        logs = {run: _TrialLog(run.log) for run in plan.runs}
        for log in logs.values():
            stack.callback(log.close)
        stack.callback(lambda: write_json_atomically(plan.summary_path, _summary(plan, results, tags)))
        bar = stack.enter_context(
            tqdm(total=total, initial=finished, unit="trial", file=sys.stderr, disable=not progress, dynamic_ncols=True)
        )
        try:
            size = max(1, min(plan.workers, len(jobs)))
            pool = given_pool or stack.enter_context(open_pool(size, plan.trial_timeout_s, plan.backend))
            while jobs or pool.running:
                while jobs and pool.has_room():
                    run, seed, records_only = jobs.popleft()
                    pool.start((run, seed, records_only), spec(run, seed, records_only or plan.record == "all"))
                (run, seed, records_only), outcome = pool.next_outcome()
                if records_only:
                    continue  # the recording is in its place, or (the run stopped) not
                result = outcome.value if outcome.kind == "result" else runner_failure(
                    plan.task.name, spec(run, seed, False), outcome, plan.trial_timeout_s
                )
                with _uninterruptible():
                    logs[run].append(result)
                    results[run][seed] = result
                    write_json_atomically(plan.summary_path, _summary(plan, results, tags))
                finished += 1
                if plan.record == "failures" and _wants_recording(plan, result):
                    jobs.appendleft((run, seed, True))
                bar.update(1)
                bar.set_postfix_str(f"{sum(r['success'] for done in results.values() for r in done.values())} succeeded")
                if on_result is not None:
                    on_result(result)
        except KeyboardInterrupt:
            raise CampaignInterrupted(finished, total) from None
    return _summary(plan, results, tags)
