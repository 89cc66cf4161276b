"""A stop or a hold never misses a command the physics thread is about to decide.

The PyBullet robot keeps the tickets still waiting for the physics thread in a
list, so that ``[S]`` and ``hold()`` can cancel them.  When the physics thread
takes a ticket off that list it must claim it in the same locked step: a
ticket neither on the list nor claimed escapes both, starts after the stop,
and is halted (``ACK`` then ``DONE STOPPED``) instead of refused (``NAK
STOPPED``) with nothing moved.
"""

from __future__ import annotations

import threading

import pytest
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.robot.pybullet_robot import PyBulletRobot
from telegrasp.protocol.commands import Axis, Stop, Translate
from telegrasp.protocol.robot_port import Outcome, Ticket, TicketState
from telegrasp.shared.scenario import Scenario


class _HookedLock:
    """The robot's lock, with ``after_release`` run on the physics thread each time
    the thread lets go of it: the moment a stop from another thread could come in."""

    def __init__(self, inner: threading.Lock, after_release) -> None:  # noqa: ANN001
        self.inner, self.after_release = inner, after_release

    def __enter__(self) -> _HookedLock:
        self.inner.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.inner.release()
        if threading.current_thread().name == "pybullet-physics":
            self.after_release()


@pytest.mark.parametrize("halt", ["stop", "hold"])
def test_a_halt_between_dequeue_and_claim_still_cancels(halt):
    robot = PyBulletRobot(RobotConfig(), Scenario())
    try:
        verdicts: list[str | None] = []
        outcomes: list[Outcome] = []
        halted: list[TicketState] = []
        box: list[Ticket] = []
        begun, release = threading.Event(), threading.Event()

        def halt_if_unclaimed() -> None:
            # A stop (or a hold) arriving while the ticket has left the list
            # but is not claimed yet: whatever then decides it, not the robot.
            if halted or not box:
                return
            ticket = box[0]
            with robot._lock.inner:
                waiting = ticket in robot._pending
            if not waiting and ticket.state is TicketState.PENDING:
                halted.append(ticket.state)
                if halt == "stop":
                    robot.submit(Stop(), lambda _v: None, lambda _o: None)
                else:
                    robot.hold()

        def wait(_sim: object) -> None:
            begun.set()
            release.wait(10)

        staller = threading.Thread(target=robot.call, args=(wait, 15))
        staller.start()
        assert begun.wait(10)
        robot._lock = _HookedLock(robot._lock, halt_if_unclaimed)  # type: ignore[assignment]
        box.append(robot.submit(Translate(Axis.X, 30), verdicts.append, outcomes.append))
        release.set()
        staller.join(15)
        robot.call(lambda _sim: None)  # the physics thread has decided the ticket
        ticket = box[0]
        if halted:  # the window exists: the halt must have cancelled the command
            assert verdicts == ["STOPPED" if halt == "stop" else "WATCHDOG"], (verdicts, outcomes)
            assert ticket.state is TicketState.CANCELLED
        else:  # claimed as it left the list: it ran, undisturbed
            assert verdicts == [None]
        assert halted == [], "a ticket was off the list yet unclaimed"
    finally:
        robot.close()
