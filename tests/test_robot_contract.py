"""The Robot port's promises (``protocol/robot_port.py``), run against every robot.

One suite, every implementation, in the manner of python-can's back-to-back
tests: every robot of the ``telegrasp.executor.robots.BACKENDS`` registry (PyBullet),
the protocol benchmark's instant robot, and the test doubles.  A robot that can keep a
verdict pending (its deciding thread can be stalled) also runs the checks
that need one; the others decide inside ``submit()``, so nothing of theirs is
ever pending.
"""

from __future__ import annotations

import contextlib
import threading
import time
from dataclasses import dataclass
from typing import Callable, ContextManager, Iterator

import pytest
from robot_double import RecordingRobot, ThreadedRobot
from telegrasp.lab.protocolbench import InstantRobot
from telegrasp.protocol.commands import AutoGrasp, Axis, Command, Stop, Translate
from telegrasp.protocol.robot_port import Outcome, Robot, TicketState

#: Generous for a loaded 2-core machine: a motion of the suite takes at most 1 s.
SETTLE_S = 1.5
WAIT_S = 10.0


class Listener:
    """Collects one ticket's callbacks, in the order they came."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, object]] = []
        self.verdict_given = threading.Event()
        self.done_given = threading.Event()

    def on_verdict(self, refusal: str | None) -> None:
        self.calls.append(("verdict", refusal))
        self.verdict_given.set()

    def on_done(self, outcome: Outcome) -> None:
        self.calls.append(("done", outcome))
        self.done_given.set()

    @property
    def verdicts(self) -> list[object]:
        return [arg for name, arg in self.calls if name == "verdict"]

    @property
    def outcomes(self) -> list[Outcome]:
        return [arg for name, arg in self.calls if name == "done"]  # type: ignore[misc]

    def verdict(self) -> str | None:
        assert self.verdict_given.wait(WAIT_S), "no verdict"
        return self.verdicts[0]  # type: ignore[return-value]

    def outcome(self) -> Outcome:
        assert self.done_given.wait(WAIT_S), "no completion"
        return self.outcomes[0]


@dataclass
class Backend:
    """How to drive one implementation through the suite."""

    make: Callable[[], Robot]
    move: Command  # accepted from the start state
    refused: Command | None  # refused from the start state (None: it refuses nothing)
    lasts: bool  # a motion takes time (a stop or a hold can end it)
    ran: Callable[[Robot, Command], bool] | None  # did the command run? None: cannot tell
    stall: Callable[[Robot], ContextManager[None]] | None = None  # keeps verdicts pending
    #: returns once the deciding thread has dealt with everything submitted before
    drain: Callable[[Robot], None] | None = None


def _ran_recorded(robot: Robot, command: Command) -> bool:
    return command in robot.executed  # type: ignore[attr-defined]


def _pybullet() -> Robot:
    from telegrasp.executor.robot.config import RobotConfig
    from telegrasp.executor.robot.pybullet_robot import PyBulletRobot
    from telegrasp.shared.scenario import Scenario

    return PyBulletRobot(RobotConfig(), Scenario())


def _ran_pybullet(robot: Robot, command: Command) -> bool:
    # the suite moves the arm only with Translate(X, 30) from x = 0
    return abs(robot.state().x_mm) > 2.0


@contextlib.contextmanager
def _stall_physics(robot: Robot) -> Iterator[None]:
    """Occupy the physics thread with a call that waits to be released."""
    begun, release = threading.Event(), threading.Event()

    def wait(_sim: object) -> None:
        begun.set()
        release.wait(WAIT_S)

    thread = threading.Thread(target=robot.call, args=(wait, WAIT_S + 5))  # type: ignore[attr-defined]
    thread.start()
    assert begun.wait(WAIT_S)
    try:
        yield
    finally:
        release.set()
        thread.join()


def _drain_physics(robot: Robot) -> None:
    # a call queues behind every ticket submitted before it, in order
    robot.call(lambda _sim: None, WAIT_S)  # type: ignore[attr-defined]


def _auto_robot() -> Robot:
    from test_select_operator import AutoRobot

    return AutoRobot(motion_s=0.3)


MOVE = Translate(Axis.X, 30)
FAR = Translate(Axis.Y, -100)

BACKENDS = {
    "pybullet": Backend(_pybullet, MOVE, AutoGrasp(99), True, _ran_pybullet, _stall_physics,
                        _drain_physics),
    "instant": Backend(InstantRobot, MOVE, None, False, None),
    "recording": Backend(
        lambda: RecordingRobot(0.3, refuse=lambda c: "WORKSPACE" if c == FAR else None),
        MOVE, FAR, True, _ran_recorded,
    ),
    "recording-instant": Backend(RecordingRobot, MOVE, None, False, _ran_recorded),
    "threaded": Backend(
        lambda: ThreadedRobot(0.3, refuse=lambda c: "WORKSPACE" if c == FAR else None),
        MOVE, FAR, True, _ran_recorded, lambda robot: robot.stall(),  # type: ignore[attr-defined]
        lambda robot: robot.settle(WAIT_S),  # type: ignore[attr-defined]
    ),
    "auto": Backend(_auto_robot, AutoGrasp(3), AutoGrasp(42), True, _ran_recorded),
}


def _robots(names: list[str]):  # noqa: ANN202 - a fixture factory
    @pytest.fixture(params=names)
    def fixture(request: pytest.FixtureRequest) -> Iterator[tuple[Backend, Robot]]:
        b = BACKENDS[request.param]
        robot = b.make()
        try:
            yield b, robot
        finally:
            robot.close()

    return fixture


#: every robot
backend = _robots(sorted(BACKENDS))
#: the robots that can keep a verdict pending (the others decide inside submit())
stallable = _robots(sorted(n for n, b in BACKENDS.items() if b.stall is not None))
#: the robots whose motions take time, so that a stop, a hold or a close can end one
lasting = _robots(sorted(n for n, b in BACKENDS.items() if b.lasts))
#: the robots that refuse something from their start state
refusing = _robots(sorted(n for n, b in BACKENDS.items() if b.refused is not None))


def _stall(b: Backend, robot: Robot) -> ContextManager[None]:
    assert b.stall is not None
    return b.stall(robot)


def _settle(b: Backend, robot: Robot, seconds: float = SETTLE_S) -> None:
    """Wait until a command that was going to run late has run, if it ever would.

    A sleep alone catches only a late start within the sleep: first the
    deciding thread deals with everything submitted so far (a ticket it was
    going to start is started by then), then the sleep lets that motion show.
    """
    if b.drain is not None:
        b.drain(robot)
    time.sleep(seconds)


def test_every_registered_backend_runs_the_suite():
    from telegrasp.executor.robots import BACKENDS as REGISTERED

    assert set(REGISTERED) <= set(BACKENDS), "add the new backend to this suite"


def _submit(robot: Robot, command: Command) -> tuple[object, Listener]:
    listener = Listener()
    return robot.submit(command, listener.on_verdict, listener.on_done), listener


def test_an_accepted_command_has_one_verdict_then_one_completion(backend):
    b, robot = backend
    ticket, got = _submit(robot, b.move)
    assert got.verdict() is None
    assert got.outcome().ok
    _settle(b, robot, 0.2)  # nothing more comes
    assert [name for name, _ in got.calls] == ["verdict", "done"]
    assert ticket.state is TicketState.ENDED
    if b.ran is not None:
        assert b.ran(robot, b.move)


def test_a_refused_command_never_runs(refusing):
    b, robot = refusing
    assert b.refused is not None
    _, got = _submit(robot, b.refused)
    assert isinstance(got.verdict(), str)
    _settle(b, robot)
    assert got.verdicts == [got.verdicts[0]] and got.outcomes == []
    if b.ran is not None:
        assert not b.ran(robot, b.refused)


def test_cancel_after_the_verdict_changes_nothing(backend):
    b, robot = backend
    ticket, got = _submit(robot, b.move)
    assert got.verdict() is None
    assert not ticket.cancel("STALLED")
    assert got.outcome().ok
    assert got.verdicts == [None]


def test_submit_returns_while_the_robot_cannot_decide(stallable):
    b, robot = stallable
    with _stall(b, robot):
        t0 = time.monotonic()
        ticket, got = _submit(robot, b.move)
        assert time.monotonic() - t0 < 1.0
        assert not ticket.decided and got.calls == []
        assert ticket.cancel("STALLED")


def test_a_cancelled_command_never_runs(stallable):
    """The STALLED case: the verdict is overdue, the server cancels, the robot comes back."""
    b, robot = stallable
    with _stall(b, robot):
        ticket, got = _submit(robot, b.move)
        assert ticket.cancel("STALLED")
        assert got.verdicts == ["STALLED"]
    _settle(b, robot)
    assert got.verdicts == ["STALLED"] and got.outcomes == []
    assert not ticket.cancel("STALLED")
    if b.ran is not None:
        assert not b.ran(robot, b.move)
    # the robot is not stuck: the same command runs when submitted again
    _, again = _submit(robot, b.move)
    assert again.verdict() is None and again.outcome().ok


def test_verdicts_come_in_submission_order(backend):
    b, robot = backend
    order: list[int] = []
    listeners = []
    stall = b.stall if b.stall is not None else (lambda _r: contextlib.nullcontext())
    with stall(robot):
        for i, command in enumerate([b.move, b.refused or b.move, b.move]):
            listener = Listener()
            robot.submit(command, lambda v, i=i, listener=listener: (order.append(i),
                                                                    listener.on_verdict(v)),
                         listener.on_done)
            listeners.append(listener)
    for listener in listeners:
        listener.verdict()
    assert order == [0, 1, 2]


@pytest.mark.parametrize("halt", ["stop", "hold"])
def test_a_stop_or_a_hold_cancels_what_is_pending(stallable, halt):
    b, robot = stallable
    stopper = Listener()
    with _stall(b, robot):
        ticket, got = _submit(robot, b.move)
        if halt == "stop":
            robot.submit(Stop(), stopper.on_verdict, stopper.on_done)
            assert stopper.verdict() is None  # at once, while the robot is stalled
        else:
            robot.hold()
        assert got.verdicts == ["STOPPED" if halt == "stop" else "WATCHDOG"]
    _settle(b, robot)
    assert got.outcomes == [] and ticket.state is TicketState.CANCELLED
    if b.ran is not None:
        assert not b.ran(robot, b.move)
    if halt == "stop":
        assert stopper.outcome().ok


@pytest.mark.parametrize("halt", ["stop", "hold", "close"])
def test_a_running_motion_ends_with_the_reason(lasting, halt):
    b, robot = lasting
    _, got = _submit(robot, b.move)
    assert got.verdict() is None
    stopper = Listener()
    if halt == "stop":
        robot.submit(Stop(), stopper.on_verdict, stopper.on_done)
    elif halt == "hold":
        robot.hold()
    else:
        robot.close()
    outcome = got.outcome()
    assert not outcome.ok and outcome.reason == {
        "stop": "STOPPED", "hold": "WATCHDOG", "close": "CLOSED"}[halt]
    if halt == "stop":
        assert stopper.verdict() is None and stopper.outcome().ok


def test_after_close_every_command_is_refused_closed(backend):
    b, robot = backend
    robot.close()
    for command in (b.move, Stop()):
        _, got = _submit(robot, command)
        assert got.verdict() == "CLOSED"
        assert got.outcomes == []


def test_a_command_pending_at_close_is_refused_closed(stallable):
    b, robot = stallable
    with _stall(b, robot):
        ticket, got = _submit(robot, b.move)
        closer = threading.Thread(target=robot.close)
        closer.start()
        time.sleep(0.2)  # the close is under way while the robot is still stalled
    closer.join(WAIT_S)
    assert got.verdict() == "CLOSED" and got.outcomes == []


def test_the_blocking_execute_refuses_stalled_and_the_command_never_runs(stallable):
    b, robot = stallable
    got = Listener()
    with _stall(b, robot):
        assert robot.execute(b.move, got.on_done, timeout_s=0.2) == "STALLED"
    _settle(b, robot)
    assert got.outcomes == []
    if b.ran is not None:
        assert not b.ran(robot, b.move)
