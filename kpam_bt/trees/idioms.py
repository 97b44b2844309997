"""Recovery idioms in the Nav2 style: functions that return ready subtrees, and the few nodes they use.

The pattern (Nav2's ``RecoveryNode`` + ``WouldA...RecoveryHelp error_code=...``)::

    with_recoveries("Perceive", main, [recovery("next viewpoint", {LOW_CONFIDENCE}, [MoveToViewpoint()])], 3)

    Perceive (recoveries <= 3)      RecoveryNode: tick main; on FAILURE tick the recoveries;
        main                          after a recovery succeeds, tick main again (at most 3 times);
        Perceive: recoveries {o}      no recovery applies or one fails -> FAILURE (escalate).
            next viewpoint {-}
                LOW_CONFIDENCE?       ErrorCodeIn: succeeds only if the last error's code is listed
                Note next viewpoint   RecordRecovery: appends to 'recoveries', consumes 'error'
                MoveToViewpoint       the recovery's actions

Everything is bounded: each RecoveryNode recovers at most ``max_recoveries`` times per entry,
so a tree of them terminates. The error that made the tree fail stays on ``error``; a recovery
that fired consumes it, so a later gate never reacts to a failure that was already handled.
When a recovery's actions fail EXHAUSTED (its alternatives ran out: no other kPAM solution along
a fixed degree of freedom), `RestoreCause` puts the error that triggered it back, with the
exhaustion appended: the run fails for what went wrong (UNREACHABLE from Approach), not for the
recovery that could not help, and an outer recovery can still react to it.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass

import py_trees
from py_trees.behaviour import Behaviour
from py_trees.common import Status
from py_trees.composites import Composite
from py_trees.ports import NoDataAvailable, PortInformation

from kpam_bt.skills.base import ERROR_KEY, ERROR_PORT, Skill
from kpam_bt.skills.codes import RECOVERIES_KEY, ErrorCode, ErrorReport, RecoveryRecord

class ErrorCodeIn(Skill):
    """Condition: succeeds only when the last error's code is one of the configured codes."""

    @dataclass(frozen=True)
    class Config:
        codes: frozenset[ErrorCode] = frozenset()  # the codes this gate lets through

    INPUT_PORTS = {ERROR_KEY: PortInformation(ErrorReport, required=False, description=ERROR_PORT.description)}

    def update(self) -> Status:
        try:
            error = self.get_input(ERROR_KEY)
        except NoDataAvailable:
            self.feedback_message = "no error"
            return Status.FAILURE
        if error.code in self.config.codes:
            self.feedback_message = f"{error.code.name} from {error.skill}"
            return Status.SUCCESS
        self.feedback_message = f"not for {error.code.name}"
        return Status.FAILURE


class RecordRecovery(Skill):
    """Note that a recovery fires: append it with its triggering error to 'recoveries'; consume 'error'."""

    @dataclass(frozen=True)
    class Config:
        recovery: str = ""  # the recovery's name, as the run result reports it

    OUTPUT_PORTS = {
        ERROR_KEY: ERROR_PORT,
        RECOVERIES_KEY: PortInformation(tuple, description="the RecoveryRecords fired so far, this one appended"),
    }

    def update(self) -> Status:
        error = self.get_last_output(ERROR_KEY)
        record = RecoveryRecord(self.config.recovery, error.code, error.skill, error.message)
        try:
            fired = self.get_last_output(RECOVERIES_KEY)
        except NoDataAvailable:
            fired = ()
        self._set_output(RECOVERIES_KEY, (*fired, record))
        self.reset_port(ERROR_KEY)
        self.feedback_message = f"{error.code.name} from {error.skill}"
        return Status.SUCCESS


class RestoreCause(Skill):
    """After a recovery's actions failed EXHAUSTED: put back the error that triggered the recovery, the
    exhaustion appended to its message, and fail; any other failure of the actions stands as it is."""

    INPUT_PORTS = {
        RECOVERIES_KEY: PortInformation(tuple, required=False, description="the RecoveryRecords fired so far"),
    }
    OUTPUT_PORTS = {ERROR_KEY: ERROR_PORT}

    def update(self) -> Status:
        try:
            error, cause = self.get_last_output(ERROR_KEY), self.get_input(RECOVERIES_KEY)[-1]
        except (NoDataAvailable, IndexError):
            return Status.FAILURE
        if error.code is ErrorCode.EXHAUSTED:
            message = f"{cause.message} ({cause.name}: {error.skill}: {error.message})"
            self._set_output(ERROR_KEY, ErrorReport(cause.code, message, cause.skill))
            self.feedback_message = f"{cause.code.name} from {cause.skill} stands"
        return Status.FAILURE


class Increment(Skill):
    """Move on to the next alternative: add one to an integer index (absent counts as 0)."""

    OUTPUT_PORTS = {"index": PortInformation(int, description="which alternative to use (0 = the best)")}

    def update(self) -> Status:
        try:
            index = self.get_last_output("index") + 1
        except NoDataAvailable:
            index = 1
        self._set_output("index", index)
        self.feedback_message = f"now {index}"
        return Status.SUCCESS


class Forget(Skill):
    """Remove a blackboard value, so that the skills reading it start afresh.

    The value is an optional input: Forget writes nothing (py_trees' ``reset_port`` clears an
    input as well), so it is neither a writer nor a type constraint for the wiring check.
    """

    INPUT_PORTS = {"value": PortInformation(object, required=False, description="the value to remove")}

    def update(self) -> Status:
        self.reset_port("value")
        return Status.SUCCESS


class RecoveryNode(Composite):
    """Nav2's RecoveryNode: tick `main`; when it fails tick `recovery`; when that succeeds, `main` again.

    At most `max_recoveries` recoveries per entry (the count restarts when the node is entered
    anew). FAILURE when main fails with the budget used up, or when the recovery fails (none
    applies, or it could not be carried out). Main is retried on the tick after a recovery
    succeeds, so one tick does a bounded amount of work.
    """

    def __init__(self, name: str, main: Behaviour, recovery: Behaviour, max_recoveries: int):
        if max_recoveries < 1:
            raise ValueError(f"{name}: max_recoveries must be at least 1, not {max_recoveries}")
        super().__init__(name, children=[main, recovery])
        self.max_recoveries = max_recoveries
        self.recoveries_used = 0

    def tick(self) -> Iterator[Behaviour]:
        main, recovery = self.children
        if self.status != Status.RUNNING:
            self.recoveries_used = 0
            self.current_child = main
            for child in self.children:
                if child.status != Status.INVALID:
                    child.stop(Status.INVALID)
            self.initialise()
        if self.current_child is main:
            yield from main.tick()
            if main.status != Status.FAILURE:
                yield from self._settle(main.status, f"main {main.status.value}")
                return
            if self.recoveries_used >= self.max_recoveries:
                yield from self._settle(Status.FAILURE, f"main failed after {self.recoveries_used} recoveries")
                return
            self.current_child = recovery
        yield from recovery.tick()
        if recovery.status == Status.SUCCESS:
            self.recoveries_used += 1
            self.current_child = main
            yield from self._settle(Status.RUNNING, f"recovered {self.recoveries_used}/{self.max_recoveries}")
        elif recovery.status == Status.FAILURE:
            yield from self._settle(Status.FAILURE, "no recovery applies (or it failed): escalating")
        else:
            yield from self._settle(Status.RUNNING, "recovering")

    def _settle(self, status: Status, message: str) -> Iterator[Behaviour]:
        self.feedback_message = message
        if status == Status.RUNNING:
            self.status = status
        else:
            self.stop(status)
        yield self


def recovery(name: str, codes: Iterable[ErrorCode], actions: Sequence[Behaviour] = ()) -> Behaviour:
    """One recovery: runs only when the last error's code is in `codes`, is recorded, then does `actions`.

    With no actions it is a plain retry of the main branch for those codes. When an action may fail
    EXHAUSTED (it declares the code) and does, the triggering error is put back (`RestoreCause`).
    """
    codes = frozenset(codes)
    gate = ErrorCodeIn(
        " | ".join(sorted(code.name for code in codes)) + "?", config=ErrorCodeIn.Config(codes=codes)
    )
    note = RecordRecovery(f"Note {name}", config=RecordRecovery.Config(recovery=name))
    if not any(ErrorCode.EXHAUSTED in getattr(type(action), "errors", ()) for action in actions):
        return py_trees.composites.Sequence(name, memory=True, children=[gate, note, *actions])
    act = actions[0] if len(actions) == 1 else py_trees.composites.Sequence(f"{name}: actions", memory=True, children=list(actions))
    restore = RestoreCause(f"{name}: exhausted, the cause stands")
    body = py_trees.composites.Selector(f"{name}: or the cause", memory=True, children=[act, restore])
    return py_trees.composites.Sequence(name, memory=True, children=[gate, note, body])


def with_recoveries(name: str, main: Behaviour, recoveries: Sequence[Behaviour], max_recoveries: int) -> Behaviour:
    """`main` guarded by `recoveries` (from `recovery`, tried in order), at most `max_recoveries` times.

    ``max_recoveries == 0`` (an ablation without recovery) returns `main` itself.
    """
    if max_recoveries == 0:
        return main
    choice = py_trees.composites.Selector(f"{name}: recoveries", memory=True, children=list(recoveries))
    return RecoveryNode(f"{name} (recoveries <= {max_recoveries})", main, choice, max_recoveries)


def next_alternative(name: str, index_key: str) -> Behaviour:
    """An `Increment` of the blackboard counter `index_key` (e.g. the grasp candidate to use)."""
    return Increment(name, remap={"index": index_key})


def forget(name: str, key: str) -> Behaviour:
    """A `Forget` of the blackboard value at `key`."""
    return Forget(name, remap={"value": key})


PLUMBING: tuple[type[Skill], ...] = (ErrorCodeIn, RecordRecovery, RestoreCause, Increment, Forget)
"""The idioms' own nodes: part of every tree's structure, not skills a run reports timings for."""
