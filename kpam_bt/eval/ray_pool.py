"""A campaign's trials on Ray (``kpam-bt eval --backend ray [--address HOST:PORT]``): `RayTrialPool`.

    with RayTrialPool(2, run, timeout_s=300.0, address=None) as pool:  # campaign.open_pool makes it
        pool.start(job, spec)                                            # while pool.has_room()
        job, outcome = pool.next_outcome()                               # a campaign.TrialOutcome

It has `campaign.TrialPool`'s interface and keeps its promises; the campaign streams the outcomes
into its files through the same code whichever pool ran them. Each worker is a Ray actor holding
one CPU: one process, one cell, one trial at a time, like a spawned worker. Without `address` the
pool starts a local Ray instance of `size` CPUs (no dashboard) and shuts it down at the end; with
it, the pool joins that cluster (its head's ``HOST:PORT``; the driver runs on one of its nodes),
runs at most one worker per CPU the cluster has, and leaves it running. A cluster started with
token authentication (``ray start`` in Ray 2.60 turns it on) is joined with
``RAY_AUTH_MODE=token`` and its token (``~/.ray/auth_token`` or ``RAY_AUTH_TOKEN``) in the
driver's environment. An instance already started in this process (``ray.init``) is used as it is.

- **Time limit.** A trial has `timeout_s` from the moment its worker is ready (a fresh actor
  first starts its process). Past the limit and KILL_GRACE_S the pool asks the actor, from its
  second thread, for the stack the trial is in (waiting up to KILL_GRACE_S; a trial holding the
  GIL in C code gives none), kills it (``ray.kill``) and answers ``timeout``; the next trial
  gets a fresh actor. An actor not ready after WORKER_START_LIMIT_S is killed (``unstarted``).
- **Crash.** A trial that raises answers ``crash`` with its traceback (`campaign.trial_answer`);
  a task Ray could not run (the trial function cannot be imported on the node, say) is a
  ``crash`` with Ray's account.
- **Dead worker.** An actor that dies (``os._exit``, a signal, its node lost) is ``died`` with
  Ray's account of it as the value and the traceback; it is replaced.
- **Ctrl-C.** The terminal's SIGINT reaches the campaign's process group; Ray's own processes
  (the GCS and raylet of a local instance) are started with SIGINT ignored, so only the campaign
  stops, kills its actors and shuts down the instance.

The nodes of a cluster need this package installed (the same version: the trial code is imported
there, not shipped) and read the campaign's objects and write its recordings at the paths the
driver gives, so ``--out`` must be on a folder every node sees at the same path (trials.jsonl,
summary.json and report.html are written by the driver alone). The workers' output goes to Ray's
logs (``/tmp/ray/session_latest/logs`` on each node), not to the terminal.
"""

from __future__ import annotations

import importlib.util
import logging
import os
import socket
import sys
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from kpam_bt.errors import UserInputError
from kpam_bt.eval.campaign import (
    KILL_GRACE_S,
    TrialOutcome,
    TrialSpec,
    WorkerClock,
    ctrl_c_ignored,
    trial_answer,
)

RAY_REQUIREMENT = "ray==2.60.0"  # pyproject.toml's ray extra
ADDRESS_PROBE_S = 3.0  # how long a cluster's head may take to accept a connection when the campaign is planned


def check_ray(address: str | None) -> None:
    """A UserInputError when Ray is not installed, or when `address` is not ``HOST:PORT`` of a machine that accepts a
    connection there within ADDRESS_PROBE_S."""
    if importlib.util.find_spec("ray") is None:
        raise UserInputError(
            f"--backend ray: Ray is not installed; install it with: pip install '{RAY_REQUIREMENT}' "
            f"(or this package's extra: pip install -e '.[ray]')"
        )
    if address is None:
        return
    host, _, port = address.rpartition(":")
    if not (host and port.isdigit() and 0 < int(port) < 2**16):
        raise UserInputError(f"--address {address}: not HOST:PORT (the Ray head's address, e.g. 10.0.0.5:6379)")
    try:
        socket.create_connection((host, int(port)), timeout=ADDRESS_PROBE_S).close()
    except OSError as error:
        raise UserInputError(
            f"--address {address}: no Ray head answers there ({error.strerror or error}); start one with "
            f"`ray start --head` on that machine, or check the address"
        ) from None


class _TrialActor:
    """A Ray worker process: runs one trial at a time (`run`, in its first thread) and tells the stack that trial is in
    (`stack`, from its second)."""

    def __init__(self, run: Callable[[TrialSpec], dict[str, Any]]):
        self.trial, self.thread = run, None

    def ready(self) -> int:
        return os.getpid()

    def run(self, spec: TrialSpec) -> tuple[str, Any]:
        self.thread = threading.get_ident()
        return trial_answer(self.trial, spec)

    def stack(self) -> str:
        frame = sys._current_frames().get(self.thread) if self.thread is not None else None
        return "".join(traceback.format_stack(frame)).strip() if frame is not None else ""


@dataclass
class _Slot(WorkerClock):
    """An actor and the trial it runs: `call` is the ObjectRef of its answer, `ready` that of a fresh actor's first
    answer (None once it came)."""

    actor: Any
    ready: Any
    job: Any = None
    call: Any = None
    sent_s: float = 0.0
    started_s: float | None = None


class RayTrialPool:
    """Up to `size` Ray actors, one trial each at a time (see the module). An actor whose trial passes `timeout_s`
    is killed; one that is killed or dies is replaced by a fresh one for the next trial."""

    def __init__(self, size: int, run: Callable[[TrialSpec], dict[str, Any]], timeout_s: float, address: str | None):
        self.size, self.run, self.timeout_s, self.address = size, run, timeout_s, address
        self.slots: list[_Slot] = []
        self.started_ray = False
        self.actor_class: Any = None

    def __enter__(self) -> RayTrialPool:
        import ray

        if not ray.is_initialized():
            self._start_ray(ray)
        self.size = max(1, min(self.size, int(ray.cluster_resources().get("CPU", 1))))
        self.actor_class = ray.remote(num_cpus=1, max_concurrency=2, max_restarts=0)(_TrialActor)
        return self

    def _start_ray(self, ray: Any) -> None:
        """Join the cluster at `address`, or start a local instance of `size` CPUs, with SIGINT ignored by the
        processes it starts (a terminal's Ctrl-C is the campaign's to handle)."""
        # "local": a new instance even where `ray start` left one this machine's drivers would join
        where = {"address": "local", "num_cpus": self.size} if self.address is None else {"address": self.address}
        try:
            with ctrl_c_ignored():
                ray.init(
                    include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR,
                    runtime_env={"env_vars": {"OPENBLAS_NUM_THREADS": "1"}}, **where,
                )
        except ConnectionError as error:
            raise UserInputError(
                f"--address {self.address}: could not join the Ray cluster there ({error}); a cluster with token "
                f"authentication is joined with RAY_AUTH_MODE=token and its token (ray get-auth-token)"
            ) from None
        self.started_ray = True

    def __exit__(self, *exc: object) -> None:
        import ray

        for slot in self.slots:
            ray.kill(slot.actor)
        self.slots.clear()
        if self.started_ray:
            ray.shutdown()

    @property
    def running(self) -> int:
        return sum(slot.job is not None for slot in self.slots)

    def has_room(self) -> bool:
        return self.running < self.size

    def start(self, job: Any, spec: TrialSpec) -> None:
        slot = next((s for s in self.slots if s.job is None), None) or self._new_slot()
        slot.call = slot.actor.run.remote(spec)
        slot.job, slot.sent_s = job, time.monotonic()
        slot.started_s = None if slot.ready is not None else slot.sent_s

    def _new_slot(self) -> _Slot:
        actor = self.actor_class.remote(self.run)
        slot = _Slot(actor, actor.ready.remote())
        self.slots.append(slot)
        return slot

    def _end(self, slot: _Slot, outcome: TrialOutcome, kill: bool) -> tuple[Any, TrialOutcome]:
        import ray

        job, slot.job, slot.call = slot.job, None, None
        if kill:
            ray.kill(slot.actor)
            self.slots.remove(slot)
        return job, outcome

    def next_outcome(self) -> tuple[Any, TrialOutcome]:
        """Wait for a running trial to end: (its job, its outcome). KeyboardInterrupt when a trial was interrupted."""
        import ray

        while True:
            busy = [slot for slot in self.slots if slot.job is not None]
            waited = {slot.call: slot for slot in busy} | {slot.ready: slot for slot in busy if slot.ready is not None}
            deadline = min(slot.deadline(self.timeout_s) for slot in busy)
            done, _ = ray.wait(list(waited), num_returns=1, timeout=max(0.0, deadline - time.monotonic()))
            for ref in done:
                slot = waited[ref]
                if ref == slot.ready:
                    slot.ready, slot.started_s = None, time.monotonic()  # a failed start fails the call too
                    continue
                return self._answered(slot)
            for slot in busy:
                if time.monotonic() >= slot.deadline(self.timeout_s):
                    kind = "timeout" if slot.started_s is not None else "unstarted"
                    stack = self._stack(slot) if kind == "timeout" else ""
                    return self._end(slot, TrialOutcome(kind, None, slot.elapsed_s(), stack), kill=True)

    def _answered(self, slot: _Slot) -> tuple[Any, TrialOutcome]:
        import ray
        from ray.exceptions import RayActorError, RayError

        try:
            kind, value = ray.get(slot.call)
        except RayActorError as error:
            account = str(error).strip()
            died = TrialOutcome("died", f"Ray: {account.splitlines()[0]}", slot.elapsed_s(), account)
            return self._end(slot, died, kill=True)
        except RayError as error:
            return self._end(slot, TrialOutcome("crash", str(error), slot.elapsed_s()), kill=True)
        if kind == "interrupted":
            raise KeyboardInterrupt
        return self._end(slot, TrialOutcome(kind, value, slot.elapsed_s()), kill=False)

    def _stack(self, slot: _Slot) -> str:
        """The stack `slot`'s trial is in, asked of its actor's second thread ("" when it does not answer in time)."""
        import ray
        from ray.exceptions import RayError

        try:
            return ray.get(slot.actor.stack.remote(), timeout=KILL_GRACE_S)
        except RayError:  # GetTimeoutError among them
            return ""
