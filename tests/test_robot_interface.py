"""The tree acts only on what a robot can sense (docs/architecture.md, "The robot interface").

Full trials of every task run with the skills' Resources holding the robot interface and no
simulator object, while every pybullet call is audited: a call on the live cell's client from
outside the simulator (kpam_bt.world), the runner and judges (kpam_bt.eval) and the recorder
(kpam_bt.viz) fails the test. The path checker's own mirror client is its own model and is
not the live simulation.
"""

from __future__ import annotations

import functools
import sys

import numpy as np
import pybullet
import pytest

from kpam_bt.manipulation.toolbox import Toolbox
from kpam_bt.robot_interface import RobotInterface
from kpam_bt.world.cell import Cell
from kpam_bt.world.robot import Robot
from kpam_bt.world.sim_robot import SimRobot

TRUTH_READERS = ("kpam_bt.world", "kpam_bt.eval", "kpam_bt.viz")
"""Packages that may call the live simulation: the simulator (and its side of the interface), the runner and judges, the recorder."""


class LiveClientAudit:
    """Wraps every pybullet function; records calls on the live cells' clients from any module but the truth readers."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch):
        self.live_clients: set[int] = set()
        self.violations: list[str] = []
        self.calls = 0
        build = Cell.build.__func__

        def audited_build(cls, *args, **kwargs):
            cell = build(cls, *args, **kwargs)
            self.live_clients.add(cell.client)
            return cell

        monkeypatch.setattr(Cell, "build", classmethod(audited_build))
        for name in dir(pybullet):
            function = getattr(pybullet, name)
            if callable(function) and not isinstance(function, type) and not name.startswith("_") and name != "connect":
                monkeypatch.setattr(pybullet, name, self._wrap(name, function))

    def _wrap(self, name, function):
        @functools.wraps(function)
        def audited(*args, **kwargs):
            client = kwargs.get("physicsClientId", 0)
            if client in self.live_clients:
                self.calls += 1
                caller = sys._getframe(1).f_globals.get("__name__", "?")
                if not caller.startswith(TRUTH_READERS):
                    self.violations.append(f"{caller} called pybullet.{name} on the live cell")
            return function(*args, **kwargs)

        return audited


def _public_values(thing) -> list:
    return [value for key, value in vars(thing).items() if not key.startswith("_")] if hasattr(thing, "__dict__") else []


def test_the_audit_catches_a_live_query_from_outside_the_simulator(monkeypatch):
    """The audit can fail: a query of the object's body from this test module (not a truth reader) is caught."""
    audit = LiveClientAudit(monkeypatch)
    with Cell.build() as cell:
        pybullet.getBasePositionAndOrientation(cell.bodies["table"], physicsClientId=cell.client)
    assert audit.violations == [f"{__name__} called pybullet.getBasePositionAndOrientation on the live cell"]


@pytest.mark.slow
@pytest.mark.parametrize("task", ["mug_on_shelf", "mug_on_rack", "shoe_on_rack"])
def test_a_full_trial_reaches_the_world_only_through_the_robot_interface(task, monkeypatch):
    from kpam_bt import executive
    from kpam_bt.eval.trial import run_trial

    audit = LiveClientAudit(monkeypatch)
    seen: list = []
    run_tree = executive.run_tree

    def inspected_run_tree(root, resources, **kwargs):
        seen.append(resources)
        return run_tree(root, resources, **kwargs)

    monkeypatch.setattr(executive, "run_tree", inspected_run_tree)
    result = run_trial(task, 0)
    assert len(seen) == 1
    resources = seen[0]
    assert isinstance(resources.robot, SimRobot) and isinstance(resources.robot, RobotInterface)
    reachable = [resources.task, resources.models, resources.recorder, *resources.extras.values()]
    reachable += [value for thing in reachable for value in _public_values(thing)]
    reachable += [value for value in _public_values(resources.extras["toolbox"])]
    assert isinstance(resources.extras["toolbox"], Toolbox)
    assert not [type(v).__name__ for v in reachable if isinstance(v, (Cell, Robot))]
    assert not any(callable(v) and "truth" in getattr(v, "__qualname__", "") for v in resources.extras.values())
    assert "oracle_ground_truth_keypoints_W" not in resources.extras  # learned perception: no truth at all
    assert audit.calls > 1000  # the audit saw the trial's simulation
    assert audit.violations == [], sorted(set(audit.violations))[:5]
    assert result.failure_reason is None or result.failure_reason["skill"] != "runner", result.failure_reason
    assert np.isfinite(result.timings["sim_time_s"])
