"""Robots for protocol tests: they move nothing, they remember everything.

- :class:`RecordingRobot` decides every command at once, on the caller's thread.
- :class:`ThreadedRobot` decides them later, on its own worker thread, as the
  PyBullet robot does on its physics thread; :meth:`ThreadedRobot.stall` holds
  that thread, so a test can keep a verdict pending as long as it likes, and
  :meth:`ThreadedRobot.stall_start` holds it inside the start of a command it
  has already taken up (claimed), as a physics thread slow in ``sim.start`` does.
"""

from __future__ import annotations

import contextlib
import queue
import threading
from dataclasses import replace
from typing import Callable, Iterator

from telegrasp.protocol.commands import Axis, Command, Grasp, Release, Stop, Translate
from telegrasp.protocol.robot_port import (
    DoneCallback,
    ImmediateRobot,
    Outcome,
    Robot,
    RobotState,
    Ticket,
    VerdictCallback,
)

WORKSPACE_MM = {"x": (-250.0, 250.0), "y": (-250.0, 250.0), "z": (0.0, 400.0)}


class RecordingRobot(ImmediateRobot):
    """Executes commands instantly (or after ``motion_s`` on a timer thread) and logs them.

    ``executed`` lists every command the robot accepted, in order; tests
    assert exactly-once, in-order execution against it.  A stop or a hold
    ends the motions still running (``STOPPED``, ``WATCHDOG``), a close too
    (``CLOSED``).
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
        self._closed = False
        # motion id -> (its timer, its on_done): whoever pops it ends the motion
        self._running: dict[int, tuple[threading.Timer, DoneCallback]] = {}
        self._next_id = 0

    def state(self) -> RobotState:
        with self._lock:
            return self._state

    def start(self, command: Command, on_done: DoneCallback) -> str | None:
        if self._closed:
            return "CLOSED"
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
        if isinstance(command, Stop):
            self._end_all(Outcome(False, "STOPPED", "stop command"))
            on_done(Outcome(True))
        elif self._motion_s > 0:
            with self._lock:
                motion, self._next_id = self._next_id, self._next_id + 1
                timer = threading.Timer(self._motion_s, self._end, (motion, Outcome(True)))
                timer.daemon = True
                self._running[motion] = (timer, on_done)
            timer.start()
        else:
            on_done(Outcome(True))
        return None

    def hold(self) -> None:
        self.holds += 1
        self._end_all(Outcome(False, "WATCHDOG", "command link silent"))

    def close(self) -> None:
        self._closed = True
        self._end_all(Outcome(False, "CLOSED", "robot shut down"))

    def _end(self, motion: int, outcome: Outcome) -> None:
        with self._lock:
            entry = self._running.pop(motion, None)
        if entry is not None:
            entry[0].cancel()
            entry[1](outcome)

    def _end_all(self, outcome: Outcome) -> None:
        with self._lock:
            motions = list(self._running)
        for motion in motions:
            self._end(motion, outcome)


class ThreadedRobot(Robot):
    """A :class:`RecordingRobot` whose verdicts come from a worker thread, in order.

    ``stall()`` occupies the worker, so that verdicts stay pending; stop,
    hold and close cancel what is pending, as the port's promises say.
    """

    def __init__(self, motion_s: float = 0.0,
                 refuse: Callable[[Command], str | None] | None = None) -> None:
        self.inner = RecordingRobot(motion_s, refuse)
        self._queue: queue.SimpleQueue[Ticket | _Stall | None] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._pending: list[Ticket] = []
        self._closed = False
        self._start_gate: tuple[threading.Event, threading.Event] | None = None
        self._thread = threading.Thread(target=self._work, name="robot-double-worker")
        self._thread.start()

    @property
    def executed(self) -> list[Command]:
        return self.inner.executed

    @property
    def holds(self) -> int:
        return self.inner.holds

    def state(self) -> RobotState:
        return self.inner.state()

    def submit(self, command: Command, on_verdict: VerdictCallback,
               on_done: DoneCallback) -> Ticket:
        ticket = Ticket(command, on_verdict, on_done)
        with self._lock:
            if self._closed:
                ticket.refuse("CLOSED")
                return ticket
            if isinstance(command, Stop):
                self._cancel_pending("STOPPED")
                ticket.run(self.inner.start)
                return ticket
            self._pending.append(ticket)
            self._queue.put(ticket)
        return ticket

    def hold(self) -> None:
        with self._lock:
            self._cancel_pending("WATCHDOG")
        self.inner.hold()

    @contextlib.contextmanager
    def stall(self) -> Iterator[None]:
        """Keep the worker busy (every verdict pending) inside the ``with`` block."""
        release = threading.Event()
        busy = threading.Event()
        self._queue.put(_Stall(busy, release))
        busy.wait(5.0)
        try:
            yield
        finally:
            release.set()

    @contextlib.contextmanager
    def stall_start(self, timeout_s: float = 30.0) -> Iterator[threading.Event]:
        """Inside the ``with`` block, the worker claims the next command and then waits
        inside its start; the event it yields is set once the worker is in there."""
        inside, release = threading.Event(), threading.Event()
        self._start_gate = (inside, release)
        try:
            yield inside
        finally:
            release.set()

    def _start(self, command: Command, on_done: DoneCallback) -> str | None:
        gate, self._start_gate = self._start_gate, None
        if gate is not None:
            gate[0].set()
            gate[1].wait(30.0)
        return self.inner.start(command, on_done)

    def settle(self, timeout_s: float = 5.0) -> None:
        """Wait until the worker has decided everything queued so far."""
        done = threading.Event()
        self._queue.put(_Stall(done, _SET))
        done.wait(timeout_s)

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._cancel_pending("CLOSED")
            self._queue.put(None)
        if threading.current_thread() is not self._thread:
            self._thread.join()
        self.inner.close()

    def _cancel_pending(self, reason: str) -> None:
        for ticket in self._pending:
            ticket.cancel(reason)
        self._pending.clear()

    def _work(self) -> None:
        while (item := self._queue.get()) is not None:
            if isinstance(item, _Stall):
                item.busy.set()
                item.release.wait()
                continue
            with self._lock:
                if item in self._pending:
                    self._pending.remove(item)
                # claimed as it leaves the list, as the PyBullet robot does: a
                # stop or a hold finds every ticket either waiting or claimed
                claimed = item.claim()
            if claimed:
                item.decide(self._start)


class _Stall:
    def __init__(self, busy: threading.Event, release: threading.Event) -> None:
        self.busy, self.release = busy, release


_SET = threading.Event()
_SET.set()
