"""A campaign's report: one self-contained HTML page (``kpam-bt report DIR``, and the end of every ``kpam-bt eval``).

    write_report("runs/eval")                      # runs/eval/report.html, atomically; plots as inline PNG (Agg)
    write_report("runs/paper", "paper.html")       # a protocol folder: its task folders' campaigns, on one page
    folder = load_campaigns("runs/eval")           # the campaigns in the folder and in the folders just under it

A campaign is found by its ``summary[@<pose>].json`` (kpam_bt/eval/campaign.py) in DIR or in a
folder directly under it (a ``--protocol`` folder holds one per task); its ``config[@<pose>].json``
is read where there is one, and the results come from the trials.jsonl of every (stage, tree)
the summary names. A *run* is one (task, start pose, perception stage, tree) and its results in
seed order. The page holds, per run:

- success with its Wilson 95 % interval, overall and per object tag (bar chart and table), and the
  paper's numbers beside ours where the task is one the paper measured (`protocol.PAPER_RESULTS`);
- the judges' errors (histograms in cm with the lines that matter: the paper's 3 cm for the shelf,
  the 1 cm goal of the execution error, the judges' tolerances) and their statistics;
- recoveries fired by name and how the trials they fired in ended; failures by code and by skill;
- wall time per trial (histogram) and per skill (mean of ``timings.skills_s`` over the trials
  that ran the skill);
- tree against tree (same task, start and stage) and stage against stage (same task, start and
  tree), paired by seed: both succeeded, only A, only B, neither;
- the failed trials, with links to their recordings (.rrd) where the summary lists one, and the
  tracebacks of trials the runner stopped (CRASH, TRIAL_TIMEOUT).
- with campaigns of injected faults (``config.json``'s ``fault``, kpam_bt/eval/faults.py): per fault, the trees
  side by side with the fault-free campaign of the same task, start and stage, the share of its success rate,
  the recoveries fired and the trials that let the object go from height (``safety``).

A log line that cannot be read is left out and named in the page's warnings. A folder holding no
campaign, or a summary that is not one, is a UserInputError.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import os
import re
import statistics
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from kpam_bt.errors import UserInputError
from kpam_bt.eval.aggregate import SHELF_ERROR_GOAL_M, judge_statistics, wilson_interval
from kpam_bt.eval.campaign import RESULT_FIELDS, stopped_by_runner, write_text_atomically
from kpam_bt.eval.judges import EXECUTION_ERROR_GOAL_M, JudgeConfig
from kpam_bt.eval.protocol import PAPER_RESULTS, PROTOCOL_FILE, PaperResult

REPORT_FILE = "report.html"
SUMMARY_NAME = re.compile(r"summary(@[A-Za-z0-9_]+)?\.json")
RECORDING_NAME = re.compile(r"seed_(\d+)\.rrd")

_JUDGE = JudgeConfig()
HISTOGRAMS: tuple[tuple[str, str, tuple[tuple[float, str], ...]], ...] = (
    ("toe_error_horizontal_m", "shoe: toe (p1) to its target, horizontally",
     ((_JUDGE.toe_horizontal_tolerance_m, "judge's tolerance"),)),
    ("heel_error_horizontal_m", "shoe: heel (p4) to its target, horizontally",
     ((_JUDGE.heel_horizontal_tolerance_m, "judge's tolerance"),)),
    ("bottom_center_error_m", "shelf: bottom_center to its target",
     ((SHELF_ERROR_GOAL_M, "paper's 3 cm (Fig. 5e)"), (_JUDGE.shelf_distance_tolerance_m, "judge's tolerance"))),
    ("handle_to_peg_axis_m", "rack: handle_center to the peg's axis", ((_JUDGE.hang_distance_m, "judge's tolerance"),)),
    ("execution_error_max_m", "execution error, worst keypoint", ((EXECUTION_ERROR_GOAL_M, "1 cm goal"),)),
)
"""(metric, title, ((line [m], its label), ...)): the error histograms, each drawn when some trial has the metric."""


class Markup(str):
    """Text that is already HTML (a table cell that holds a link or an image)."""


def _text(value: Any) -> str:
    return value if isinstance(value, Markup) else html.escape(str(value))


# ---- reading a campaign folder ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Run:
    """One (task, start pose, perception stage, tree) of a campaign and its results in seed order."""

    task: str
    start_pose: str
    stage: str
    tree: str
    reads_ground_truth: bool
    campaign: Path  # the campaign folder
    results: tuple[dict[str, Any], ...]
    recordings: Mapping[int, Path]  # seed -> recording
    object_tags: Mapping[str, tuple[str, ...]]
    where: str = ""  # the campaign folder, named where another folder holds the same run
    fault: str | None = None  # the campaign's injected fault (config.json), NAME:PARAM

    @property
    def key(self) -> tuple[str, str, str, str, str | None]:
        return self.task, self.start_pose, self.stage, self.tree, self.fault

    @property
    def shown_tree(self) -> str:
        return f"{self.tree} in {self.where}" if self.where else self.tree

    @property
    def label(self) -> str:
        fault = f", fault {self.fault}" if self.fault else ""
        return f"{self.shown_tree} ({self.stage}, {self.start_pose}{fault})"

    def tagged(self, tag: str) -> list[dict[str, Any]]:
        return [r for r in self.results if tag in self.object_tags.get(r["object"], ())]

    @property
    def tags(self) -> list[str]:
        return sorted({tag for r in self.results for tag in self.object_tags.get(r["object"], ())})


@dataclass(frozen=True)
class Campaign:
    folder: Path
    summary_path: Path
    task: str
    start_pose: str
    planned: int  # trials per (stage, tree)
    complete: bool
    version: str | None  # kpam_bt's, from config.json


@dataclass(frozen=True)
class CampaignFolder:
    root: Path
    campaigns: tuple[Campaign, ...]
    runs: tuple[Run, ...]
    protocol: Mapping[str, Any] | None
    warnings: tuple[str, ...]


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_bytes())
    except OSError as error:
        raise UserInputError(f"{path}: cannot be read ({error.strerror})") from None
    except ValueError as error:
        raise UserInputError(f"{path}: not JSON ({error})") from None


def _object_tags(summary: Mapping[str, Any], folder: Path) -> dict[str, tuple[str, ...]]:
    """Object name -> tags: the summary's ``object_tags``, or (a summary written before it had them) each generated
    object's object.yaml in ``objects/``."""
    if isinstance(summary.get("object_tags"), dict):
        return {name: tuple(tags) for name, tags in summary["object_tags"].items()}
    import yaml

    tags = {}
    for spec in sorted((folder / "objects").glob("*/object.yaml")):
        try:
            found = (yaml.safe_load(spec.read_text(encoding="utf-8")) or {}).get("tags") or []
        except (OSError, ValueError, yaml.YAMLError, AttributeError):
            continue
        tags[spec.parent.name] = tuple(str(tag) for tag in found)
    return tags


def read_log(log: Path, warnings: list[str]) -> list[dict[str, Any]]:
    """The results in a trials.jsonl, in seed order; unreadable lines are named in `warnings` and left out."""
    if not log.is_file():
        warnings.append(f"{log}: missing (no trial of this run has finished)")
        return []
    lines = log.read_bytes().split(b"\n")
    by_seed: dict[int, dict[str, Any]] = {}
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            result = json.loads(line)
        except ValueError:
            last = number == len(lines)
            warnings.append(f"{log} line {number}: " + ("cut short (a killed campaign; --resume runs it again)" if last else "not JSON"))
            continue
        if not (isinstance(result, dict) and all(key in result for key in RESULT_FIELDS)):
            warnings.append(f"{log} line {number}: not a run JSON (needs {', '.join(RESULT_FIELDS)})")
            continue
        by_seed[result["seed"]] = result
    return [by_seed[seed] for seed in sorted(by_seed)]


def _campaign_runs(summary_path: Path, warnings: list[str]) -> tuple[Campaign, list[Run]]:
    folder = summary_path.parent
    suffix = SUMMARY_NAME.fullmatch(summary_path.name).group(1) or ""
    summary = _read_json(summary_path)
    try:
        task, start_pose = str(summary["task"]), str(summary["start_pose"])
        stages = {
            stage: (bool(entry["reads_ground_truth"]), dict(entry["trees"])) for stage, entry in summary["perception"].items()
        }
    except (KeyError, TypeError, AttributeError, ValueError):
        raise UserInputError(
            f"{summary_path}: not a summary kpam-bt eval wrote (task, start_pose and perception missing or malformed)"
        ) from None
    config_path = folder / f"config{suffix}.json"
    config = _read_json(config_path) if config_path.is_file() else {}
    fault = config.get("fault") if isinstance(config, dict) else None
    tags = _object_tags(summary, folder)
    runs = []
    for stage, (reads_ground_truth, trees) in stages.items():
        for tree, tree_summary in trees.items():
            recordings = {}
            for listed in (tree_summary or {}).get("recordings", []):
                found = RECORDING_NAME.fullmatch(Path(listed).name)
                if found:
                    recordings[int(found.group(1))] = folder / listed
            results = read_log(folder / stage / f"{tree}{suffix}" / "trials.jsonl", warnings)
            runs.append(Run(
                task, start_pose, stage, tree, reads_ground_truth, folder, tuple(results), recordings, tags,
                fault=str(fault) if fault else None,
            ))
    planned = int(summary.get("trials", 0) or 0)
    campaign = Campaign(
        folder, summary_path, task, start_pose, planned, all(len(run.results) >= planned for run in runs),
        config.get("kpam_bt_version") if isinstance(config, dict) else None,
    )
    return campaign, runs


def load_campaigns(root: str | Path) -> CampaignFolder:
    """Every campaign in `root` and in the folders directly under it (a UserInputError when there is none)."""
    root = Path(root)
    if not root.is_dir():
        raise UserInputError(f"{root}: {'not a folder' if root.exists() else 'no such folder'} (give a folder kpam-bt eval wrote)")
    folders = [root, *sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))]
    summaries = [p for folder in folders for p in sorted(folder.iterdir()) if SUMMARY_NAME.fullmatch(p.name) and p.is_file()]
    if not summaries:
        raise UserInputError(
            f"{root}: no campaign here (no summary.json in it or in a folder directly under it; give a folder kpam-bt eval wrote)"
        )
    warnings: list[str] = []
    campaigns, runs = [], []
    for path in summaries:
        campaign, found = _campaign_runs(path, warnings)
        campaigns.append(campaign)
        runs.extend(found)
    repeated = {key for key, n in Counter(run.key for run in runs).items() if n > 1}
    runs = [replace(run, where=str(run.campaign.relative_to(root))) if run.key in repeated else run for run in runs]
    protocol = _read_json(root / PROTOCOL_FILE) if (root / PROTOCOL_FILE).is_file() else None
    return CampaignFolder(root, tuple(campaigns), tuple(runs), protocol if isinstance(protocol, dict) else None, tuple(warnings))


# ---- numbers ------------------------------------------------------------------------------------------------------


def _percent(share: float | None) -> str:
    return "-" if share is None else f"{100 * share:.1f} %"


def _success(results: Sequence[Mapping[str, Any]]) -> tuple[int, int, tuple[float, float] | None]:
    n, s = len(results), sum(bool(r["success"]) for r in results)
    return s, n, (wilson_interval(s, n) if n else None)


def _success_cells(results: Sequence[Mapping[str, Any]]) -> list[str]:
    s, n, interval = _success(results)
    if not n:
        return ["0/0", "-", "-"]
    return [f"{s}/{n}", _percent(s / n), f"[{100 * interval[0]:.1f}, {100 * interval[1]:.1f}] %"]


def _cm(metres: float | None) -> str:
    return "-" if metres is None else f"{100 * metres:.2f}"


def _mean_std_cm(stats: Mapping[str, Any]) -> str:
    if not stats["count"]:
        return "-"
    std = "" if stats["std"] is None else f" ± {_cm(stats['std'])}"
    return f"{_cm(stats['mean'])}{std} cm (n = {stats['count']})"


# ---- plots --------------------------------------------------------------------------------------------------------


def _figure(width_in: float, height_in: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width_in, height_in), layout="constrained")
    FigureCanvasAgg(figure)
    return figure


def _image(figure: Any, alt: str) -> Markup:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=90)
    data = base64.b64encode(buffer.getvalue()).decode("ascii")
    return Markup(f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">')


def _success_plot(rows: Sequence[tuple[str, Sequence[Mapping[str, Any]], bool]]) -> Markup:
    """Horizontal bars: each row's success rate with its Wilson 95 % interval as the error bar; a row of one object
    tag (the third item true) is lighter."""
    shown = [(label, _success(results)) for label, results, _ in rows if results]
    colours = ["#a6bddb" if tag else "#4c72b0" for _, results, tag in rows if results]
    figure = _figure(8.0, 0.8 + 0.32 * len(shown))
    axes = figure.add_subplot()
    rates = [100 * s / n for _, (s, n, _) in shown]
    low = [rate - 100 * interval[0] for rate, (_, (_, _, interval)) in zip(rates, shown)]
    high = [100 * interval[1] - rate for rate, (_, (_, _, interval)) in zip(rates, shown)]
    positions = range(len(shown))
    axes.barh(positions, rates, xerr=[low, high], color=colours, ecolor="black", capsize=3)
    axes.set_yticks(list(positions), [f"{label}  {s}/{n}" for label, (s, n, _) in shown], fontsize=8)
    axes.invert_yaxis()
    axes.set_xlim(0, 100)
    axes.set_xlabel("success [%], Wilson 95 % interval")
    return _image(figure, "success rates with Wilson 95 % intervals")


def _histogram(series: Mapping[str, Sequence[float]], xlabel: str, title: str, lines: Sequence[tuple[float, str]]) -> Markup:
    """Step histograms of each series on shared bins, with vertical `lines` (x, label)."""
    import numpy as np

    figure = _figure(7.0, 3.2)
    axes = figure.add_subplot()
    values = [v for vs in series.values() for v in vs]
    top = max([*values, *(x for x, _ in lines)]) * 1.05 or 1.0
    bins = np.linspace(0.0, top, 31)
    for label, vs in series.items():
        axes.hist(vs, bins=bins, histtype="step", linewidth=1.5, label=f"{label} (n = {len(vs)})")
    for (x, label), style in zip(lines, ("--", ":", "-.")):
        axes.axvline(x, color="black", linestyle=style, linewidth=1.0, label=label)
    axes.set_xlabel(xlabel)
    axes.set_ylabel("trials")
    axes.set_title(title, fontsize=10)
    axes.legend(fontsize=7)
    return _image(figure, title)


def _stacked_bars(categories: Sequence[str], series: Mapping[str, Sequence[float]], xlabel: str, alt: str) -> Markup:
    """Horizontal bars, one per category, each made of the series' values end to end (legend beside)."""
    import numpy as np
    from matplotlib import colormaps

    figure = _figure(9.0, max(1.0 + 0.3 * len(categories), 0.6 + 0.18 * len(series)))  # [in]: the bars, or the legend
    axes = figure.add_subplot()
    colours = colormaps["tab20"].colors
    rows, left = np.arange(len(categories)), np.zeros(len(categories))
    for number, (label, values) in enumerate(series.items()):
        axes.barh(rows, values, height=0.8, left=left, label=label, color=colours[number % len(colours)])
        left = left + np.asarray(values, float)
    axes.set_yticks(rows, categories, fontsize=8)
    axes.invert_yaxis()
    axes.set_xlabel(xlabel)
    axes.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return _image(figure, alt)


# ---- the page's sections ------------------------------------------------------------------------------------------


def _table(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    head = "".join(f"<th>{_text(cell)}</th>" for cell in header)
    body = "".join("<tr>" + "".join(f"<td>{_text(cell)}</td>" for cell in row) + "</tr>" for row in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _section(title: str, *parts: str) -> str:
    return f"<h2>{html.escape(title)}</h2>\n" + "\n".join(parts)


def _success_section(runs: Sequence[Run]) -> str:
    rows, plotted = [], []
    for run in runs:
        rows.append([run.task, run.start_pose, run.stage, run.shown_tree, "all", *_success_cells(run.results)])
        plotted.append((run.label, run.results, False))
        for tag in run.tags:
            tagged = run.tagged(tag)
            rows.append([run.task, run.start_pose, run.stage, run.shown_tree, tag, *_success_cells(tagged)])
            plotted.append((f"{run.label} [{tag}]", tagged, True))
    parts = [_success_plot(plotted)] if any(results for _, results, _ in plotted) else []
    header = ["task", "start", "perception", "tree", "objects", "success", "rate", "Wilson 95 %"]
    return _section("Success by task, tree, stage and object tag", *parts, _table(header, rows))


def _paper_rows(runs: Sequence[Run]) -> list[list[str]]:
    """One row per paper number and (stage, tree) of its task, our trials pooled over the start poses that ran."""
    groups: dict[tuple[str, str, str], list[Run]] = defaultdict(list)
    for run in runs:
        groups[(run.task, run.stage, run.shown_tree)].append(run)
    rows = []
    for paper in PAPER_RESULTS:
        for (task, stage, tree), group in groups.items():
            if task == paper.task:
                rows.append([task, paper.label, paper.paper, stage, tree, *_ours(paper, group)])
    return rows


def _ours(paper: PaperResult, runs: Sequence[Run]) -> list[str]:
    """[ours, our trials, our start poses]: the number `paper` compares with, over the trials of `runs` it selects."""
    selected = [
        r
        for run in runs
        if paper.start_pose in (None, run.start_pose)
        for r in (run.results if paper.tag is None else run.tagged(paper.tag))
    ]
    starts = ", ".join(sorted({run.start_pose for run in runs if paper.start_pose in (None, run.start_pose)})) or "-"
    if not selected:
        return ["no trials", "0", starts]
    if paper.kind == "success":
        s, n, interval = _success(selected)
        return [f"{s}/{n} = {_percent(s / n)}, Wilson 95 % [{100 * interval[0]:.1f}, {100 * interval[1]:.1f}] %", str(n), starts]
    stats = judge_statistics(selected)
    if paper.kind == "below":
        below = stats["below"].get(paper.metric)
        if below is None:
            return ["no trial reached the judge", str(len(selected)), starts]
        return [f"{below['count']}/{len(selected)} = {_percent(below['of_trials'])}", str(len(selected)), starts]
    metric = stats["metrics"].get(paper.metric)
    return [_mean_std_cm(metric["successful"]) if metric else "no successful trial", str(len(selected)), starts]


def _paper_section(runs: Sequence[Run]) -> str:
    rows = _paper_rows(runs)
    if not rows:
        return ""
    note = (
        "<p>The paper's hardware trials (Sec. 5; <code>kpam_bt/eval/protocol.py</code>) beside ours. Ours: successes "
        "with the Wilson 95 % interval; the shares under 3 cm are of all trials (a trial that never reached the judge "
        "is not under, as in Fig. 5e); errors are over the successful trials.</p>"
    )
    header = ["task", "measure", "paper", "perception", "tree", "ours", "our trials", "our starts"]
    return _section("The paper beside ours", note, _table(header, rows))


def _fault_section(runs: Sequence[Run]) -> str:
    """Per (task, start, stage): each fault's trees side by side with the fault-free campaign of the same seeds, the
    recoveries that fired and the releases from height; empty when no campaign had a fault."""
    if not any(run.fault for run in runs):
        return ""
    groups: dict[tuple[str, str, str], list[Run]] = defaultdict(list)
    for run in runs:
        groups[(run.task, run.start_pose, run.stage)].append(run)
    rows = []
    for (task, start_pose, stage), group in groups.items():
        if not any(run.fault for run in group):
            continue
        fault_free = {run.shown_tree: run for run in group if not run.fault}
        for run in sorted(group, key=lambda r: (r.fault is not None, r.fault or "", r.shown_tree)):
            s, n, _ = _success(run.results)
            baseline = fault_free.get(run.shown_tree)
            share = "-"
            if run.fault and baseline is not None:
                seeds = {r["seed"] for r in run.results}
                base_s, base_n, _ = _success([r for r in baseline.results if r["seed"] in seeds])
                share = "-" if not base_s or not n else _percent((s / n) / (base_s / base_n))
            injected = sum(bool((r.get("fault") or {}).get("injected")) for r in run.results)
            fired = Counter(record["name"] for r in run.results for record in r["recoveries"])
            unsafe = sum(not (r.get("safety") or {}).get("safe", True) for r in run.results)
            rows.append([
                task, start_pose, stage, run.fault or "none (fault-free)", run.shown_tree, f"{s}/{n}", share,
                f"{injected}/{n}" if run.fault else "-",
                ", ".join(f"{name} x{count}" for name, count in sorted(fired.items())) or "none", unsafe,
            ])
    note = (
        "<p>Each fault's campaign on the same seeds as the fault-free one; <i>of fault-free</i> is the success rate as a "
        "share of the same tree's fault-free rate on those seeds (the goal for the full tree: at least 90 %). "
        "<i>Injected</i>: trials in which the fault's trigger came (a trial can end before it). <i>Unsafe</i>: trials "
        "whose object was let go from higher than 3 cm or ended off the table (kpam_bt/eval/safety.py).</p>"
    )
    header = ["task", "start", "perception", "fault", "tree", "success", "of fault-free", "injected", "recoveries fired",
              "unsafe"]
    return _section("Injected faults: trees side by side", note, _table(header, rows))


def _errors_section(runs: Sequence[Run]) -> str:
    parts = []
    for metric, title, lines in HISTOGRAMS:
        series = {
            run.label: [100 * r["metrics"][metric] for r in run.results if _finite(r["metrics"].get(metric))]
            for run in runs
        }
        series = {label: values for label, values in series.items() if values}
        if series:
            xlabel = f"{metric.removesuffix('_m')} [cm]"
            parts.append(_histogram(series, xlabel, title, [(100 * x, label) for x, label in lines]))
    rows = []
    for run in runs:
        stats = judge_statistics(run.results)
        for metric, described in stats["metrics"].items():
            done = described["finished"]
            below = stats["below"].get(metric)
            rows.append([
                run.label, metric, _mean_std_cm(done), _cm(done["median"]), _cm(done["p95"]),
                _mean_std_cm(described["successful"]),
                "-" if below is None else f"{below['count']} ({_percent(below['of_trials'])} of trials)",
            ])
    if not rows:
        return _section("Judge errors", "<p>No trial reached the judge.</p>")
    header = ["run", "metric", "finished: mean ± std", "median [cm]", "p95 [cm]", "successful: mean ± std", "under its line"]
    note = "<p>Finished trials: the tree succeeded and the judge measured, whether or not it passed them.</p>"
    return _section("Judge errors", *parts, note, _table(header, rows))


def _finite(value: Any) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value)


def _recoveries_section(runs: Sequence[Run]) -> str:
    rows, labels, succeeded, failed = [], [], [], []
    for run in runs:
        fired: Counter = Counter(record["name"] for r in run.results for record in r["recoveries"])
        for name, count in sorted(fired.items()):
            trials = [r for r in run.results if any(record["name"] == name for record in r["recoveries"])]
            ended = Counter(bool(r["success"]) for r in trials)
            rows.append([run.label, name, count, len(trials), ended[True], ended[False]])
            labels.append(f"{run.label}: {name}")
            succeeded.append(ended[True])
            failed.append(ended[False])
    if not rows:
        return _section("Recoveries", "<p>No recovery fired.</p>")
    plot = _stacked_bars(labels, {"trial then succeeded": succeeded, "trial failed": failed}, "trials it fired in", "recoveries")
    header = ["run", "recovery", "fired", "trials it fired in", "then succeeded", "then failed"]
    return _section("Recoveries fired, and how their trials ended", plot, _table(header, rows))


def _failures_section(runs: Sequence[Run]) -> str:
    by_code = {run.label: Counter(r["failure_reason"]["code"] for r in run.results if r["failure_reason"]) for run in runs}
    by_skill = {run.label: Counter(r["failure_reason"].get("skill") for r in run.results if r["failure_reason"]) for run in runs}
    codes = sorted({code for counts in by_code.values() for code in counts})
    if not codes:
        return _section("Failures", "<p>No trial failed.</p>")
    plot = _stacked_bars(codes, {label: [counts[c] for c in codes] for label, counts in by_code.items() if counts},
                         "failed trials", "failures by code")
    code_rows = [[label, code, count] for label, counts in by_code.items() for code, count in sorted(counts.items())]
    skill_rows = [[label, skill, count] for label, counts in by_skill.items() for skill, count in sorted(counts.items())]
    return _section(
        "Failures by code and by skill", plot, _table(["run", "code", "trials"], code_rows),
        _table(["run", "skill", "trials"], skill_rows),
    )


def _timing_section(runs: Sequence[Run]) -> str:
    series = {run.label: [r["timings"]["total_s"] for r in run.results if _finite(r["timings"].get("total_s"))] for run in runs}
    series = {label: values for label, values in series.items() if values}
    if not series:
        return _section("Wall time", "<p>No trial finished.</p>")
    parts = [_histogram(series, "wall time per trial [s]", "wall time per trial", [])]
    rows = [[label, f"{statistics.mean(v):.2f}", f"{statistics.median(v):.2f}", f"{max(v):.2f}"] for label, v in series.items()]
    parts.append(_table(["run", "mean trial [s]", "median [s]", "max [s]"], rows))
    per_skill = {run.label: _skill_seconds(run.results) for run in runs if run.results}
    skills = list(dict.fromkeys(skill for seconds in per_skill.values() for skill in seconds))
    if skills:
        trials = {run.label: len(run.results) for run in runs}
        per_trial = {skill: [sum(per_skill[label].get(skill, [])) / trials[label] for label in per_skill] for skill in skills}
        parts.append(_stacked_bars(list(per_skill), per_trial, "wall time per trial in each skill [s] (mean over all trials)",
                                   "wall time per skill"))
        cells = [
            [skill, *(_mean_cell(per_skill[label].get(skill, [])) for label in per_skill)] for skill in skills
        ]
        parts.append("<p>Mean of <code>timings.skills_s</code> over the trials that ran the skill (how many).</p>")
        parts.append(_table(["skill", *per_skill], cells))
    return _section("Wall time per trial and per skill", *parts)


def _skill_seconds(results: Sequence[Mapping[str, Any]]) -> dict[str, list[float]]:
    """Skill -> its ``timings.skills_s`` in each trial that ran it."""
    seconds: dict[str, list[float]] = defaultdict(list)
    for r in results:
        for skill, value in (r["timings"].get("skills_s") or {}).items():
            if _finite(value):
                seconds[skill].append(value)
    return seconds


def _mean_cell(values: Sequence[float]) -> str:
    return "-" if not values else f"{statistics.mean(values):.2f} s ({len(values)})"


def _paired(a: Run, b: Run) -> list[Any]:
    """[A, B, paired seeds, both succeeded, only A, only B, neither]."""
    success_a = {r["seed"]: bool(r["success"]) for r in a.results}
    success_b = {r["seed"]: bool(r["success"]) for r in b.results}
    seeds = sorted(success_a.keys() & success_b.keys())
    counts = Counter((success_a[s], success_b[s]) for s in seeds)
    return [counts[(True, True)], counts[(True, False)], counts[(False, True)], counts[(False, False)], len(seeds)]


def _comparisons(runs: Sequence[Run], key: Callable[[Run], tuple], side: Callable[[Run], str]) -> list[list[Any]]:
    """Each pair of runs of one campaign folder with the same `key`: [*key, side A, side B, *`_paired`]."""
    groups: dict[tuple, list[Run]] = defaultdict(list)
    for run in runs:
        groups[(run.campaign, *key(run))].append(run)
    rows = []
    for (_, *group_key), group in groups.items():
        for i, a in enumerate(group):
            for b in group[i + 1:]:
                rows.append([*group_key, side(a), side(b), *_paired(a, b)])
    return rows


def _comparison_section(runs: Sequence[Run]) -> str:
    counts = ["both succeeded", "only A", "only B", "neither", "paired seeds"]
    parts = []
    trees = _comparisons(runs, lambda r: (r.task, r.start_pose, r.stage), lambda r: r.shown_tree)
    if trees:
        parts += ["<h3>Tree against tree (same task, start and perception stage)</h3>",
                  _table(["task", "start", "perception", "tree A", "tree B", *counts], trees)]
    stages = _comparisons(runs, lambda r: (r.task, r.start_pose, r.shown_tree), lambda r: r.stage)
    if stages:
        parts += ["<h3>Stage against stage (same task, start and tree)</h3>",
                  _table(["task", "start", "tree", "stage A", "stage B", *counts], stages)]
    if not parts:
        return ""
    note = "<p>Trials paired by seed (the same object and start): how often each side succeeded where the other did not.</p>"
    return _section("Side by side", note, *parts)


def _failed_section(runs: Sequence[Run], page_folder: Path) -> str:
    rows, stacks = [], []
    for run in runs:
        for r in run.results:
            if r["success"]:
                continue
            reason = r["failure_reason"] or {}
            recording = run.recordings.get(r["seed"])
            link = (
                Markup(f'<a href="{html.escape(Path(os.path.relpath(recording, page_folder)).as_posix())}">{html.escape(recording.name)}</a>')
                if recording is not None
                else "-"
            )
            rows.append([run.label, r["seed"], r["object"], reason.get("code", "-"), reason.get("skill", "-"),
                         str(reason.get("message", ""))[:200], link])
            if stopped_by_runner(r) and r.get("traceback"):
                stacks.append(
                    f"<details><summary>{html.escape(run.label)} seed {r['seed']}: {html.escape(reason['code'])}</summary>"
                    f"<pre>{html.escape(r['traceback'])}</pre></details>"
                )
    if not rows:
        return ""
    return _section("Failed trials", _table(["run", "seed", "object", "code", "skill", "message", "recording"], rows), *stacks)


def _overview(folder: CampaignFolder) -> str:
    rows = []
    for c in folder.campaigns:
        runs = [run for run in folder.runs if run.campaign == c.folder and run.start_pose == c.start_pose and run.task == c.task]
        done = sum(len(run.results) for run in runs)
        rows.append([
            str(c.summary_path.relative_to(folder.root)), c.task, c.start_pose, len(runs), c.planned,
            f"{done}/{c.planned * len(runs)}" + ("" if c.complete else " (incomplete)"), c.version or "-",
        ])
    header = ["summary", "task", "start", "runs (stage x tree)", "trials per run", "finished", "kpam_bt"]
    parts = [_table(header, rows)]
    if folder.protocol:
        parts.insert(0, f"<p>Protocol <b>{html.escape(str(folder.protocol.get('protocol')))}</b>: "
                        f"{html.escape(str(folder.protocol.get('description', '')))}.</p>")
    if folder.warnings:
        parts.append("<p class=warn>Warnings:</p><ul>" + "".join(f"<li>{html.escape(w)}</li>" for w in folder.warnings) + "</ul>")
    return _section("Campaigns", *parts)


STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em; max-width: 80em; color: #222; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.85em; }
th, td { border: 1px solid #ccc; padding: 0.2em 0.5em; text-align: left; }
th { background: #f0f0f0; }
img { max-width: 100%; display: block; margin: 0.5em 0; }
.warn { color: #a40; }
pre { font-size: 0.8em; background: #f7f7f7; padding: 0.5em; overflow-x: auto; }
"""


def render_report(folder: CampaignFolder, page_folder: Path) -> str:
    """The page as HTML text; links to recordings are relative to `page_folder`, where the page will be. The same
    campaigns give the same bytes."""
    runs = sorted(folder.runs, key=lambda r: (r.task, r.start_pose, r.stage, r.tree, r.fault or ""))
    sections = [
        _overview(folder), _paper_section(runs), _fault_section(runs), _success_section(runs), _errors_section(runs),
        _recoveries_section(runs), _failures_section(runs), _timing_section(runs), _comparison_section(runs),
        _failed_section(runs, page_folder),
    ]
    title = f"kpam-bt report: {folder.root}"
    return (
        f"<!DOCTYPE html>\n<html lang=en><head><meta charset=utf-8><title>{html.escape(title)}</title>"
        f"<style>{STYLE}</style></head><body>\n<h1>{html.escape(title)}</h1>\n<p>From "
        f"{len(folder.campaigns)} campaign(s), {sum(len(r.results) for r in runs)} trials.</p>\n"
        + "\n".join(section for section in sections if section)
        + "\n</body></html>\n"
    )


def write_report(root: str | Path, out: str | Path | None = None) -> Path:
    """Read the campaigns in `root` and write their page to `out` (default ``<root>/report.html``) atomically."""
    folder = load_campaigns(root)
    path = Path(out) if out is not None else folder.root / REPORT_FILE
    if not path.parent.is_dir():
        raise UserInputError(f"--out {path}: {path.parent} is not a folder")
    write_text_atomically(path, render_report(folder, path.parent.resolve()))
    return path
