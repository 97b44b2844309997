"""The executive: set a tree up with the run's resources, tick it within a budget, and report the result.

``run_tree(root, resources, tick_budget=..., timeout_s=...)`` always returns an
`ExecutionResult`: a task failure (a skill's typed failure, or the tick budget or wall-clock
timeout running out) is a result, not an exception. An exception raised inside a skill is a bug
and propagates, after the tree has been shut down. Each tick does bounded work (skills never
block), so the timeout is checked between ticks.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import py_trees
from py_trees.behaviour import Behaviour
from py_trees.blackboard import Blackboard, Client
from py_trees.common import Access, Status

from kpam_bt.skills.base import ERROR_KEY, Resources, Skill
from kpam_bt.skills.codes import RECOVERIES_KEY, ErrorCode, ErrorReport, RecoveryRecord
from kpam_bt.trees.idioms import PLUMBING

EXECUTIVE = "executive"
"""The `ErrorReport.skill` of failures the executive itself reports (TIMEOUT, UNREPORTED)."""


@dataclass(frozen=True)
class TickSnapshot:
    """The tree after one tick, for a per-tick callback (the recorder logs it as ``bt/status``).

    `nodes` lists (node name, status name) in tree order for every node that is not INVALID;
    `text` is the whole tree drawn with statuses (py_trees' unicode_tree).
    """

    tick: int
    status: Status
    tip: str | None
    nodes: tuple[tuple[str, str], ...]
    text: str


@dataclass(frozen=True)
class ExecutionResult:
    """One run of a tree. `failure_reason` is None on success; `skill_timings_s` sums each skill's ticks by name
    (the idioms' plumbing nodes left out)."""

    success: bool
    failure_reason: ErrorReport | None
    ticks: int
    setup_s: float
    wall_time_s: float
    recoveries: tuple[RecoveryRecord, ...]
    skill_timings_s: tuple[tuple[str, float], ...]

    def as_dict(self) -> dict[str, Any]:
        """The run JSON's executive part: success, failure_reason, ticks, timings (seconds), recoveries."""
        return {
            "success": self.success,
            "failure_reason": None if self.failure_reason is None else self.failure_reason.as_dict(),
            "ticks": self.ticks,
            "timings": {"setup_s": self.setup_s, "ticking_s": self.wall_time_s, "skills_s": dict(self.skill_timings_s)},
            "recoveries": [record.as_dict() for record in self.recoveries],
        }


def run_tree(
    root: Behaviour,
    resources: Resources,
    *,
    tick_budget: int,
    timeout_s: float,
    on_tick: Callable[[TickSnapshot], None] | None = None,
) -> ExecutionResult:
    """Set `root` up with `resources`, tick it until SUCCESS or FAILURE, at most `tick_budget` ticks and
    `timeout_s` seconds of ticking (either running out is a TIMEOUT failure), then shut it down.

    The blackboard values of every key the tree uses are cleared first, so runs do not leak
    into each other. `on_tick(snapshot)` is called after every tick.
    """
    if tick_budget < 1 or timeout_s <= 0:
        raise ValueError(f"tick_budget ({tick_budget}) must be >= 1 and timeout_s ({timeout_s}) > 0")
    for key in _keys_used(root):
        Blackboard.unset(key)
    start = time.perf_counter()
    ticks = 0
    timeout: ErrorReport | None = None
    try:
        py_trees.trees.setup(root, resources=resources)
        setup_s = time.perf_counter() - start
        start = time.perf_counter()
        while root.status not in (Status.SUCCESS, Status.FAILURE):
            elapsed_s = time.perf_counter() - start
            if ticks >= tick_budget or elapsed_s >= timeout_s:
                budget = f"tick budget of {tick_budget}" if ticks >= tick_budget else f"timeout of {timeout_s:g} s"
                timeout = ErrorReport(
                    ErrorCode.TIMEOUT, f"{budget} ran out after {ticks} ticks, in {_tip_name(root)}", EXECUTIVE
                )
                break
            root.tick_once()
            ticks += 1
            if on_tick is not None:
                on_tick(_snapshot(root, ticks))
        wall_time_s = time.perf_counter() - start
    finally:
        if any(node.status == Status.RUNNING for node in root.iterate()):
            root.stop(Status.INVALID)
        for node in root.iterate():
            node.shutdown()
    error, recoveries = _read_outcome()
    success = root.status == Status.SUCCESS
    if success:
        reason = None
    elif timeout is not None:
        reason = timeout
    else:
        reason = error or ErrorReport(ErrorCode.UNREPORTED, f"{_tip_name(root)} failed", EXECUTIVE)
    return ExecutionResult(
        success=success,
        failure_reason=reason,
        ticks=ticks,
        setup_s=setup_s,
        wall_time_s=wall_time_s,
        recoveries=recoveries,
        skill_timings_s=_skill_timings(root),
    )


def _keys_used(root: Behaviour) -> set[str]:
    return {key for node in root.iterate() for client in node.blackboards for key in client.remappings.values()}


def _read_outcome() -> tuple[ErrorReport | None, tuple[RecoveryRecord, ...]]:
    reader = Client(name=EXECUTIVE)
    try:
        reader.register_key(ERROR_KEY, access=Access.READ)
        reader.register_key(RECOVERIES_KEY, access=Access.READ)
        error = reader.get(ERROR_KEY) if reader.exists(ERROR_KEY) else None
        recoveries = reader.get(RECOVERIES_KEY) if reader.exists(RECOVERIES_KEY) else ()
    finally:
        reader.unregister(clear=False)
    return error, tuple(recoveries)


def _tip_name(root: Behaviour) -> str:
    tip = root.tip()
    return root.name if tip is None else tip.name


def _snapshot(root: Behaviour, tick: int) -> TickSnapshot:
    nodes = tuple((node.name, node.status.name) for node in preorder(root) if node.status != Status.INVALID)
    tip = root.tip()
    text = py_trees.display.unicode_tree(root, show_status=True)
    return TickSnapshot(tick, root.status, None if tip is None else tip.name, nodes, text)


def preorder(node: Behaviour) -> Iterator[Behaviour]:
    """`node` and its descendants, parents before children (the order a tree is drawn in)."""
    yield node
    for child in node.children:
        yield from preorder(child)


def _skill_timings(root: Behaviour) -> tuple[tuple[str, float], ...]:
    totals: dict[str, float] = {}
    for node in preorder(root):
        if isinstance(node, Skill) and not isinstance(node, PLUMBING) and node.timing.ticks:
            totals[node.name] = totals.get(node.name, 0.0) + node.timing.total_s
    return tuple(totals.items())
