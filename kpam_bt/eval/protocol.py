"""The kPAM paper's evaluation (Sec. 5, Fig. 5 d/e/f) as campaigns: ``kpam-bt eval --protocol paper``.

    protocol = PROTOCOLS["paper"]
    [(part.task, part.start_pose, len(part.planned())) for part in protocol.parts]
    # [("shoe_on_rack", "upright", 100), ("mug_on_shelf", "upright", 80), ("mug_on_shelf", "lying", 80),
    #  ("mug_on_rack", "upright", 150)]
    plans = plan_protocol(PROTOCOLS["paper"], trees=None, perception=["learned"], out_dir="runs/paper")
    run_protocol(plans, out_dir="runs/paper")

What the paper ran, on objects held out from training, and what the preset runs on the
categories' test split (never used to train the shipped networks):

- shoe_on_rack: 20 shoes x 5 trials (test shoes 0..19);
- mug_on_shelf: 40 mugs x (2 upright + 2 lying) starts (test mugs 0..39, 8 of them small). The
  paper's gripper (7.5 cm stroke) could grasp only 19 of its 40 mugs lying, so it ran 2 upright
  trials of every mug and 2 lying ones of those 19 (118 trials). Here a lying mug is grasped by
  a pinch of its wall at the open end (kpam_bt/motion/grasp_candidates.py), a few millimetres
  that the Panda's 8 cm stroke allows on every mug, so every mug gets its 2 lying trials (160);
- mug_on_rack: 30 mugs x 5 trials, 5 of them small (handle opening under 2 cm): the first 25
  regular and the first 5 small test mugs (``kpam_bt.world.objects.mug.is_small``: test indices
  0..30 but 29). The report gives regular and small mugs separately.

**Seeds.** Object k (its test-split index) of a task with n trials per object runs trials j = 0 ..
n - 1 with seed ``n * k + j`` (`seed`): the object stays fixed and the seed draws its start pose
(and the depth noise and the planner's stream) anew for each trial. mug_on_shelf has n = 4: its
upright trials are j = 0, 1 and its lying trials j = 2, 3, so no two trials of a task share a seed.

**Files.** One campaign folder per task under the protocol's folder (each a `kpam-bt eval`
folder: config, summary, trials.jsonl files, generated objects; mug_on_shelf's lying campaign is
its ``@lying`` files), ``protocol.json`` (the plan) and ``report.html`` (all three tasks, the
paper's numbers beside ours). Resumed like any campaign (``--resume``).

**Trees.** A task runs its own tree unless trees are given: each given tree runs on the protocol
task it is made for (its builder's ``default_task``), and a task for which none is given runs its
own. The paper's numbers (`PAPER_RESULTS`) sit beside ours in the report for every task they
measure, whichever campaign ran it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from kpam_bt.errors import UserInputError, choices
from kpam_bt.eval.aggregate import SHELF_ERROR_GOAL_M
from kpam_bt.eval.campaign import (
    DEFAULT_RECORD,
    DEFAULT_TRIAL_TIMEOUT_S,
    CampaignInterrupted,
    CampaignPlan,
    PlannedTrial,
    open_pool,
    plan_campaign,
    run_plan,
    write_json_atomically,
)
from kpam_bt.world.objects.mug import is_small

PROTOCOL_FILE = "protocol.json"


@dataclass(frozen=True)
class ProtocolPart:
    """One campaign of a protocol: `task` from `start_pose` on the test-split objects `objects`, trials
    `trial_indices` of each; trial j of object k has seed ``seeds_per_object * k + j``."""

    task: str
    category: str
    start_pose: str
    objects: tuple[int, ...]
    trial_indices: tuple[int, ...]
    seeds_per_object: int

    def seed(self, object_index: int, trial_index: int) -> int:
        return self.seeds_per_object * object_index + trial_index

    def planned(self) -> tuple[PlannedTrial, ...]:
        """The part's trials in seed order."""
        return tuple(PlannedTrial(self.seed(k, j), k) for k in self.objects for j in self.trial_indices)

    def small_mugs(self) -> tuple[int, ...]:
        """The part's small mugs (none for another category)."""
        return tuple(k for k in self.objects if self.category == "mug" and is_small("test", k))


@dataclass(frozen=True)
class Protocol:
    name: str
    description: str
    parts: tuple[ProtocolPart, ...]

    @property
    def tasks(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(part.task for part in self.parts))


def _first(count: int, keep: Callable[[int], bool]) -> list[int]:
    found, index = [], 0
    while len(found) < count:
        if keep(index):
            found.append(index)
        index += 1
    return found


RACK_MUGS = tuple(sorted(_first(25, lambda k: not is_small("test", k)) + _first(5, lambda k: is_small("test", k))))
"""mug_on_rack's 30 test mugs: the first 25 regular and the first 5 small ones."""

PAPER = Protocol(
    name="paper",
    description="the kPAM paper's hardware evaluation (Sec. 5, Fig. 5 d/e/f) on test-split objects",
    parts=(
        ProtocolPart("shoe_on_rack", "shoe", "upright", tuple(range(20)), tuple(range(5)), 5),
        ProtocolPart("mug_on_shelf", "mug", "upright", tuple(range(40)), (0, 1), 4),
        ProtocolPart("mug_on_shelf", "mug", "lying", tuple(range(40)), (2, 3), 4),
        ProtocolPart("mug_on_rack", "mug", "upright", RACK_MUGS, tuple(range(5)), 5),
    ),
)
SOAK = Protocol(
    name="soak",
    description="500 trials over the three tasks in one pool of workers (kpam_bt/eval/soak.py checks them)",
    parts=(
        ProtocolPart("mug_on_shelf", "mug", "upright", tuple(range(100)), (0, 1), 2),
        ProtocolPart("shoe_on_rack", "shoe", "upright", tuple(range(100)), (0, 1), 2),
        ProtocolPart("mug_on_rack", "mug", "upright", tuple(range(50)), (0, 1), 2),
    ),
)
"""Reliability, not the paper: 200 upright mugs on the shelf, 200 shoes and 100 mugs on the rack (test objects 0 .. 99,
resp. 0 .. 49, 2 seeds each), one campaign after the other in the same worker processes, so a worker's memory can be
followed over hundreds of trials."""
PROTOCOLS = {PAPER.name: PAPER, SOAK.name: SOAK}


# ---- the paper's numbers ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PaperResult:
    """One number the paper reports, and which of our trials it compares with.

    `kind` is ``success`` (the success rate), ``below`` (the share of trials whose judge `metric` is under its
    threshold) or ``error`` (the judge `metric`'s mean and standard deviation over the successful trials). Our
    trials are the task's, only those from `start_pose` and on objects tagged `tag` where given. `value` is the
    paper's share (None where the tex gives no number); `paper` is the number as the paper gives it."""

    task: str
    label: str
    kind: str
    paper: str
    value: float | None
    source: str
    metric: str | None = None
    start_pose: str | None = None
    tag: str | None = None


_FIG5D_NOTE = "mean and std in Fig. 5d; the figure is not in the tex, which gives no number"
PAPER_RESULTS = (
    PaperResult("shoe_on_rack", "success", "success", "98/100", 0.98, "Sec. 5.1: 'only twice did the pipeline fail'"),
    PaperResult(
        "shoe_on_rack", "toe error, horizontal (successful trials)", "error", _FIG5D_NOTE, None, "Fig. 5d",
        metric="toe_error_horizontal_m",
    ),
    PaperResult(
        "shoe_on_rack", "heel error, horizontal (successful trials)", "error", _FIG5D_NOTE, None, "Fig. 5d",
        metric="heel_error_horizontal_m",
    ),
    PaperResult(
        "mug_on_shelf", "success (upright and lying starts)", "success", "116/118", 116 / 118,
        "Appendix, Mugs Upright on Shelf: 'Out of 118 trials we experienced 2 failures'",
    ),
    PaperResult(
        "mug_on_shelf", f"bottom_center error < {SHELF_ERROR_GOAL_M * 100:g} cm, upright starts", "below", "97 %", 0.97,
        "Sec. 5.2, Fig. 5e", metric="bottom_center_error_m", start_pose="upright",
    ),
    PaperResult(
        "mug_on_shelf", f"bottom_center error < {SHELF_ERROR_GOAL_M * 100:g} cm, lying starts", "below", "88 %", 0.88,
        "Sec. 5.2, Fig. 5e ('horizontal trials')", metric="bottom_center_error_m", start_pose="lying",
    ),
    PaperResult(
        "mug_on_rack", "success, regular mugs", "success", "100 %", 1.0, "Sec. 5.3, Fig. 5f", tag="regular",
    ),
    PaperResult("mug_on_rack", "success, small mugs", "success", "50 %", 0.5, "Sec. 5.3, Fig. 5f", tag="small"),
)
"""The paper's numbers per task. Its mug_on_rack text has 30 mugs x 5 trials (150) where the appendix's figure says
120 trials; it gives rates only, which the report compares."""


# ---- planning and running -----------------------------------------------------------------------------------------


def trees_by_task(protocol: Protocol, trees: Sequence[str] | None) -> dict[str, list[str] | None]:
    """Task -> the trees it runs (None: its own): each of `trees` on the protocol task its builder is made for."""
    from kpam_bt import registry

    assigned: dict[str, list[str]] = {task: [] for task in protocol.tasks}
    problems = []
    for tree in dict.fromkeys(trees or ()):
        try:
            task = getattr(registry.load("tree", tree), "default_task", None)
        except UserInputError as error:
            problems.extend(error.problems)
            continue
        if task not in assigned:
            problems.append(
                f"--tree {tree}: made for {task or 'no shipped task'}, not for a task of --protocol {protocol.name} "
                f"{choices(protocol.tasks)}"
            )
        else:
            assigned[task].append(tree)
    if problems:
        raise UserInputError(problems)
    return {task: given or None for task, given in assigned.items()}


def plan_protocol(
    protocol: Protocol, *, trees: Sequence[str] | None, perception: Sequence[str] | None, out_dir: str | Path,
    workers: int = 1, resume: bool = False, trial_timeout_s: float = DEFAULT_TRIAL_TIMEOUT_S,
    record: str = DEFAULT_RECORD, backend: str = "local", address: str | None = None,
) -> list[CampaignPlan]:
    """Every part's campaign, validated (every problem of every part at once, one UserInputError); nothing written.
    The parts' folders are ``<out_dir>/<task>``; a folder that holds a protocol run is continued only with `resume`."""
    described = Path(out_dir) / PROTOCOL_FILE
    if described.exists() and not resume:
        raise UserInputError(
            f"--out {out_dir}: already holds a protocol run ({described}); add --resume to continue it, or choose another --out"
        )
    by_task = trees_by_task(protocol, trees)
    plans, problems = [], []
    for part in protocol.parts:
        try:
            plans.append(plan_campaign(
                part.task, trials=part.planned(), trees=by_task[part.task], perception=perception, workers=workers,
                out_dir=Path(out_dir) / part.task, object_pose=part.start_pose, resume=resume,
                trial_timeout_s=trial_timeout_s, record=record, backend=backend, address=address,
            ))
        except UserInputError as error:
            problems.extend(p for p in error.problems if p not in problems)
            continue
        if plans[-1].task.category != part.category:
            raise ValueError(f"protocol {protocol.name}: {part.task} is a {plans[-1].task.category} task, not {part.category}")
    if problems:
        raise UserInputError(problems)
    return plans


def plan_description(protocol: Protocol, plans: Sequence[CampaignPlan], out_dir: str | Path) -> dict[str, Any]:
    """protocol.json: the protocol, the seed rule and each part's campaign (folder relative to `out_dir`, trees,
    stages, trials as seed and object)."""
    out = Path(out_dir)
    return {
        "protocol": protocol.name,
        "description": protocol.description,
        "seed_rule": "trial j of test object k: seed = seeds_per_object * k + j",
        "parts": [
            {
                "task": part.task,
                "start_pose": part.start_pose,
                "folder": str(plan.out.relative_to(out)),
                "seeds_per_object": part.seeds_per_object,
                "trial_indices": list(part.trial_indices),
                "trees": plan.config["trees"],
                "perception": plan.config["perception"],
                "small_mugs": len(part.small_mugs()),
                "trials": [
                    {"seed": seed, "object": name} for seed, name in zip(plan.config["seeds"], plan.config["objects"])
                ],
            }
            for part, plan in zip(protocol.parts, plans)
        ],
    }


def run_protocol(
    protocol: Protocol, plans: Sequence[CampaignPlan], out_dir: str | Path, *,
    on_result: Callable[[dict[str, Any]], Any] | None = None, progress: bool = False,
) -> list[dict[str, Any]]:
    """Write protocol.json, then run each part's campaign in turn, all in one pool of worker processes; returns their
    summaries. CampaignInterrupted counts the trials of the whole protocol."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomically(out / PROTOCOL_FILE, plan_description(protocol, plans, out))
    size = [len(plan.runs) * len(plan.planned) for plan in plans]
    summaries = []
    with open_pool(max(1, plans[0].workers), plans[0].trial_timeout_s, plans[0].backend) as pool:
        for number, plan in enumerate(plans):
            try:
                summaries.append(run_plan(plan, on_result=on_result, progress=progress, pool=pool))
            except CampaignInterrupted as stop:
                later = sum(len(done) for plan_after in plans[number + 1:] for done in plan_after.finished.values())
                raise CampaignInterrupted(sum(size[:number]) + stop.finished + later, sum(size)) from None
    return summaries


def format_plan(protocol: Protocol, trees: Mapping[str, list[str] | None], out_dir: str | Path) -> list[str]:
    """The trial plan as lines: one table row per part (`trees`: `trees_by_task`), then each object's seeds
    (``--dry-run``)."""
    out = Path(out_dir)
    from kpam_bt.world.objects.instance import instance_name

    lines = [
        f"--protocol {protocol.name}: {protocol.description}; "
        f"{sum(len(p.planned()) for p in protocol.parts)} trials per tree and perception stage, into {out}",
        "| task | start | objects (test split) | trials per object | trials | seeds (object k) | trees | folder |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for part in protocol.parts:
        small = part.small_mugs()
        objects = f"{len(part.objects)}" + (f" ({len(part.objects) - len(small)} regular, {len(small)} small)" if small else "")
        first, last = part.trial_indices[0], part.trial_indices[-1]
        seeds = f"{part.seeds_per_object}k+{first}" + (f"..{part.seeds_per_object}k+{last}" if last != first else "")
        names = ", ".join(trees[part.task] or [part.task])
        lines.append(
            f"| {part.task} | {part.start_pose} | {objects} | {len(part.trial_indices)} | {len(part.planned())} "
            f"| {seeds} | {names} | {out / part.task} |"
        )
    lines.append("")
    for part in protocol.parts:
        small = set(part.small_mugs())
        for k in part.objects:
            seeds = " ".join(str(part.seed(k, j)) for j in part.trial_indices)
            tag = " (small)" if k in small else ""
            lines.append(f"{part.task} {part.start_pose} {instance_name(part.category, 'test', k)}{tag}: seeds {seeds}")
    return lines
