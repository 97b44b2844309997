"""The Panda hand behind the robot interface: open to a width, close with a force limit, run tick by
tick; grasp detection from what the hand senses.

The hand is commanded through `RobotInterface.command_gripper(width, force)`: the fingers drive
towards the opening, each pushing with at most the force, and keep pushing until the next command,
so a closed hand keeps squeezing what it holds while the arm moves (the arm's execution never
commands the fingers). Time passes only through `robot.step()`.

A grasp is detected, as a real hand reports it, from two measurements and nothing that names the
body touched: the opening stopped between closed and the width the hand was opened to (something
stopped the fingers), and the fingers still push with at least `min_force_fraction` of the force
they close with (they press on something rather than resting at a target they reached). A 3 mm mug
wall squeezed with 40 N measures 2.7 mm; fingers closed on nothing measure 0 mm and almost no force.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kpam_bt.motion.execution import ExecutionState
from kpam_bt.motion.kinematics import FINGER_WIDTH_MAX_M
from kpam_bt.robot_interface import RobotInterface

@dataclass(frozen=True)
class GripperConfig:
    close_force_N: float = 40.0  # per finger; the Panda hand grips with up to 70 N continuous
    open_force_N: float = 20.0  # per finger, when opening
    still_speed_m_s: float = 0.001  # the opening changing slower than this on average ...
    still_steps: int = 12  # ... over this many steps (its range within them): the fingers have stopped
    min_motion_s: float = 0.1  # not before this: fingers just commanded have not picked up speed yet
    timeout_s: float = 2.0  # a motion still going after this fails
    closed_width_m: float = 0.002  # narrower than this: closed on nothing
    blocked_margin_m: float = 0.004  # this much short of the commanded opening: something is in the way
    min_force_fraction: float = 0.5  # of the closing force, still pushed by the fingers: they press on something


@dataclass(frozen=True)
class GripperStatus:
    state: ExecutionState  # RUNNING, DONE (fingers stopped) or FAILED (timeout)
    width_m: float
    sim_time_s: float
    reason: str | None = None


@dataclass(frozen=True)
class GraspCheck:
    """Whether the hand holds something: stopped between closed and open, and pressing on it."""

    held: bool
    width_m: float  # the opening now
    force_N: float  # each finger's push now
    reason: str | None = None  # why not held
    closed_apart: bool = False
    """Told to close, the fingers stopped short of closed: something may be between them even where the
    check does not read it as held (a pinch within `blocked_margin_m` of the opening reads as an open hand)."""


class Gripper:
    """The hand of one robot. `open` / `close` start a motion; `advance` runs it in bounded chunks."""

    def __init__(self, robot: RobotInterface, config: GripperConfig = GripperConfig()):
        self.robot = robot
        self.config = config
        self._opened_to_m = self.width_m()
        self._closing_force_N: float | None = None  # the force of the last close; None when not closing
        self._start_motion()

    @property
    def steps_taken(self) -> int:
        """Control steps stepped since the last open, close or hold."""
        return self._steps

    def width_m(self) -> float:
        """The distance between the finger pads [m]."""
        return self.robot.gripper_width()

    def open(self, width_m: float = FINGER_WIDTH_MAX_M, force_N: float | None = None) -> None:
        """Start opening (or closing) to width_m, 0 to 0.08 m, each finger pushing with at most force_N
        (default: the config's open force)."""
        self._opened_to_m = float(np.clip(width_m, 0.0, FINGER_WIDTH_MAX_M))
        self._command(self._opened_to_m, self.config.open_force_N if force_N is None else force_N, closing=False)

    def hold(self) -> None:
        """Keep the fingers where they are now (no squeezing, no pushing), e.g. after opening was blocked."""
        self._opened_to_m = self.width_m()
        self._command(self._opened_to_m, self.config.open_force_N, closing=False)

    def close(self, force_N: float | None = None) -> None:
        """Start closing, each finger pushing with at most force_N (default: the config's)."""
        self._command(0.0, self.config.close_force_N if force_N is None else force_N, closing=True)

    def advance(self, max_steps: int) -> GripperStatus:
        """Step the robot up to max_steps times; DONE once the opening has stopped changing (what a
        hand reports is its width; fingers squeezing a grip jitter by micrometres from step to step)."""
        if self._status.state is not ExecutionState.RUNNING:
            return self._status
        dt_s = self.robot.control_period_s
        for _ in range(max_steps):
            self.robot.step()
            self._steps += 1
            t = self._steps * dt_s
            width = self.width_m()
            self._widths = [*self._widths[-self.config.still_steps :], width]
            spread_m = max(self._widths) - min(self._widths)
            window_s = self.config.still_steps * dt_s
            still = len(self._widths) > self.config.still_steps and spread_m < self.config.still_speed_m_s * window_s
            if still and t >= self.config.min_motion_s:
                self._status = GripperStatus(ExecutionState.DONE, width, t)
                return self._status
            if t >= self.config.timeout_s:
                self._status = GripperStatus(ExecutionState.FAILED, width, t, "the opening still changing at timeout")
                return self._status
            self._status = GripperStatus(ExecutionState.RUNNING, width, t)
        return self._status

    def grasp_check(self) -> GraspCheck:
        """Does the hand hold something now? Measured: the finger opening and the fingers' force."""
        width, force = self.width_m(), self.robot.gripper_force()
        if self._closing_force_N is None:
            reason = "the hand is not closed on anything (last commanded to open or hold)"
        elif width <= self.config.closed_width_m:
            reason = f"fingers closed ({1000 * width:.1f} mm): nothing between them"
        elif width >= self._opened_to_m - self.config.blocked_margin_m:
            reason = f"fingers still open ({1000 * width:.1f} mm)"
        elif force < self.config.min_force_fraction * self._closing_force_N:
            fraction = self.config.min_force_fraction
            reason = f"the fingers push with {force:.1f} N, under {fraction:.0%} of {self._closing_force_N:.0f} N: nothing to press on"
        else:
            reason = None
        closed_apart = self._closing_force_N is not None and width > self.config.closed_width_m
        return GraspCheck(reason is None, width, force, reason, closed_apart)

    def _command(self, width_m: float, force_N: float, closing: bool) -> None:
        self.robot.command_gripper(width_m, force_N)
        self._closing_force_N = force_N if closing else None
        self._start_motion()

    def _start_motion(self) -> None:
        self._steps = 0
        self._widths: list[float] = []  # the opening at the last still_steps + 1 steps
        self._status = GripperStatus(ExecutionState.RUNNING, self.width_m(), 0.0)
