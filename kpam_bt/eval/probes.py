"""CPU-time timers by kind of work, wrapped around the functions that do it, for `kpam-bt bench trial`.

    with TimeByKind() as timers:
        run_trial("mug_on_rack", 0)
    timers.seconds  # {"physics": 2.1, "estimator": 0.9, "render": 0.1, ...}

Each probe wraps one function or method (`PROBES`: kind, module, attribute path) for the duration
of the `with` block: the method on its class, a module-level function in every kpam_bt module that
imported it by name. The clock is the process's CPU time (`time.process_time`; the trial runs
on one thread), so a share does not grow when other processes take the cores; on an idle machine
it is the wall time. Time is exclusive: a probed call inside another (a path check inside the
planner) counts for its own kind only. A probe whose target does not exist in this version of the
code is skipped (the bench also times older checkouts).
"""

from __future__ import annotations

import functools
import importlib
import sys
import time
from collections.abc import Callable
from typing import Any

# (kind, module, attribute path): what is timed as which kind of work.
PROBES: tuple[tuple[str, str, str], ...] = (
    ("physics", "kpam_bt.world.cell", "Cell.step"),
    ("estimator", "kpam_bt.world.external_torque", "ExternalTorqueEstimator.before_step"),
    ("estimator", "kpam_bt.world.external_torque", "ExternalTorqueEstimator.after_step"),
    ("render", "kpam_bt.world.camera", "Camera.capture"),
    ("perception", "kpam_bt.perception.learned.segmenter", "LearnedSegmenter.segment"),
    ("perception", "kpam_bt.perception.learned.detector", "NetworkKeypointDetector.detect"),
    ("perception", "kpam_bt.perception.segmentation", "segment_object"),
    ("perception", "kpam_bt.perception.oracle", "OracleKeypointDetector.detect"),
    ("path_check", "kpam_bt.motion.path_check", "PathChecker.check"),
    ("path_check", "kpam_bt.motion.path_check", "PathChecker.lowest_held_point_m"),
    ("planning", "kpam_bt.motion.planner", "plan_motion"),
    ("planning", "kpam_bt.motion.cartesian", "plan_cartesian_line"),
    ("planning", "kpam_bt.motion.ik", "solve_ik"),
    ("planning", "kpam_bt.motion.grasp", "plan_grasps"),
    ("planning", "kpam_bt.motion.time_optimal", "TimeOptimalScaling.fit"),
    ("collision_detector", "kpam_bt.motion.collision_detector", "CollisionDetector.update"),
    ("judge", "kpam_bt.eval.trial", "judge_trial"),
)
KINDS: tuple[str, ...] = tuple(dict.fromkeys(kind for kind, _, _ in PROBES))


class TimeByKind:
    """Exclusive CPU seconds per kind of work while the block runs (`seconds`); `reset()` zeroes them."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {kind: 0.0 for kind in KINDS}
        self._stack: list[list[float]] = []  # per running probed call: [its start, time spent in probed calls inside]
        self._undo: list[tuple[Any, str, Any]] = []

    def reset(self) -> None:
        self.seconds = {kind: 0.0 for kind in KINDS}

    def __enter__(self) -> TimeByKind:
        for kind, module_name, path in PROBES:
            self._install(kind, module_name, path)
        return self

    def __exit__(self, *exc: object) -> None:
        for owner, name, original in reversed(self._undo):
            setattr(owner, name, original)
        self._undo = []

    def _install(self, kind: str, module_name: str, path: str) -> None:
        try:
            owner = importlib.import_module(module_name)
        except ImportError:
            return
        *owners, name = path.split(".")
        for part in owners:
            owner = getattr(owner, part, None)
        if owner is None:
            return
        if owners:  # a method (or classmethod) on its class
            raw = owner.__dict__.get(name)
            if raw is None:
                return
            timed = self._timed(kind, raw.__func__ if isinstance(raw, classmethod) else raw)
            self._undo.append((owner, name, raw))
            setattr(owner, name, classmethod(timed) if isinstance(raw, classmethod) else timed)
            return
        original = getattr(owner, name, None)
        if original is None:
            return
        timed = self._timed(kind, original)
        for module in [m for n, m in sys.modules.items() if n.startswith("kpam_bt") and m is not None]:
            for attr, value in list(vars(module).items()):
                if value is original:
                    self._undo.append((module, attr, value))
                    setattr(module, attr, timed)

    def _timed(self, kind: str, function: Callable) -> Callable:
        @functools.wraps(function)
        def timed(*args: Any, **kwargs: Any) -> Any:
            frame = [time.process_time(), 0.0]
            self._stack.append(frame)
            try:
                return function(*args, **kwargs)
            finally:
                elapsed = time.process_time() - frame[0]
                self._stack.pop()
                self.seconds[kind] += elapsed - frame[1]
                if self._stack:
                    self._stack[-1][1] += elapsed

        return timed
