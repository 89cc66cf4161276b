"""A recording robot for protocol tests: it moves nothing, it remembers everything."""

from __future__ import annotations

import threading
from dataclasses import replace
from typing import Callable

from executor.interface import DoneCallback, Outcome, Robot, RobotState
from protocol.commands import Axis, Command, Grasp, Release, Stop, Translate

WORKSPACE_MM = {"x": (-250.0, 250.0), "y": (-250.0, 250.0), "z": (0.0, 400.0)}


class RecordingRobot(Robot):
    """Executes commands instantly (or after ``motion_s`` on a timer thread) and logs them.

    ``executed`` lists every command the robot accepted, in order; tests
    assert exactly-once, in-order execution against it.
    """

    def __init__(
        self, motion_s: float = 0.0, refuse: Callable[[Command], str | None] | None = None
    ):
        self.executed: list[Command] = []
        self.holds = 0
        self._state = RobotState()
        self._motion_s = motion_s
        self._refuse = refuse
        self._lock = threading.Lock()
        self._timers: list[threading.Timer] = []

    def state(self) -> RobotState:
        with self._lock:
            return self._state

    def execute(self, command: Command, on_done: DoneCallback) -> str | None:
        if self._refuse is not None and (reason := self._refuse(command)):
            return reason
        with self._lock:
            s = self._state
            if isinstance(command, Translate):
                field = {Axis.X: "x_mm", Axis.Y: "y_mm", Axis.Z: "z_mm"}[command.axis]
                target = getattr(s, field) + command.mm
                lo, hi = WORKSPACE_MM[command.axis.value]
                if not lo <= target <= hi:
                    return "WORKSPACE"
                s = replace(s, **{field: target})
            elif isinstance(command, Grasp):
                s = replace(s, posture=command.posture, grip=command.level)
            elif isinstance(command, Release):
                s = replace(s, posture=command.posture, grip=0, holding=False)
            self._state = s
            self.executed.append(command)
        if self._motion_s > 0 and not isinstance(command, Stop):
            timer = threading.Timer(self._motion_s, on_done, (Outcome(True),))
            timer.daemon = True
            self._timers.append(timer)
            timer.start()
        else:
            on_done(Outcome(True))
        return None

    def hold(self) -> None:
        self.holds += 1

    def close(self) -> None:
        for timer in self._timers:
            timer.cancel()
