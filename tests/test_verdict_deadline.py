"""No verdict stays missing for long, even once the robot has taken its command up.

The command server cancels a command whose verdict is overdue (``STALLED``,
PROTOCOL.md §7.3), but a cancel loses to a robot that has already claimed the
command and is starting it.  Then a second deadline holds the robot, so that
nothing moves for long without an answered verdict, and a motion that starts
after that hold is halted too.  A start that dies of a ``BaseException`` still
refuses its ticket, and the blocking ``Robot.execute`` does not wait forever.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time

import pytest
from robot_double import ThreadedRobot
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.robot.pybullet_robot import PyBulletRobot
from telegrasp.protocol.aio import start_server
from telegrasp.protocol.commands import Axis, Command, Translate
from telegrasp.protocol.envelope import Kind
from telegrasp.protocol.robot_port import Outcome, Ticket, TicketState
from telegrasp.shared.scenario import Scenario
from test_refusal_final import NET, _Wire

SID = "cccccccccccccccc"


class _Dying(BaseException):
    """Stands for what ``except Exception`` does not catch (a thread's SystemExit, say)."""


def test_a_start_that_raises_a_base_exception_refuses_its_ticket():
    verdicts: list[str | None] = []
    ticket = Ticket(Translate(Axis.X, 30), verdicts.append, lambda _o: None)

    def start(_command: Command, _on_done: object) -> str | None:
        raise _Dying()

    with pytest.raises(_Dying):  # re-raised: the robot's thread still dies of it
        ticket.run(start)
    assert ticket.state is TicketState.REFUSED
    assert verdicts == ["ROBOT_ERROR"]


def test_the_blocking_execute_gives_up_on_a_claimed_command_and_holds():
    robot = ThreadedRobot(motion_s=5.0)
    result: list[object] = []
    try:
        with robot.stall_start() as inside:

            def execute() -> None:
                try:
                    result.append(robot.execute(Translate(Axis.X, 30), lambda _o: None,
                                                timeout_s=0.2))
                except TimeoutError as exc:
                    result.append(exc)

            caller = threading.Thread(target=execute, daemon=True)
            caller.start()
            assert inside.wait(10)
            caller.join(10)  # without a bound on its second wait it waits forever
            assert not caller.is_alive(), "execute() still waits for a claimed command"
            assert isinstance(result[0], TimeoutError), result
            assert robot.holds == 1
    finally:
        robot.close()


@pytest.fixture
async def served():
    made = []

    async def make(robot):  # noqa: ANN001, ANN202
        server = await start_server(robot, "127.0.0.1", 0, NET, verdict_timeout_s=0.2)
        server.protocol.hold_after_s = 0.3
        wire = _Wire(server.address)
        made.append((robot, server, wire))
        return server, wire

    yield make
    for robot, server, wire in made:
        wire.close()
        server.close()
        robot.close()


async def _until(predicate, timeout_s: float = 10.0) -> None:  # noqa: ANN001
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        await asyncio.sleep(0.02)


async def test_a_claimed_command_without_a_verdict_holds_the_robot(served, caplog):
    robot = ThreadedRobot(motion_s=5.0)
    server, wire = await served(robot)
    log_errors = caplog.at_level(logging.ERROR, logger="telegrasp.protocol.aio")
    with log_errors, robot.stall_start() as inside:
        await wire.send(Kind.CMD, SID, 1, "[O,T,x,30]")
        assert await asyncio.get_running_loop().run_in_executor(None, inside.wait, 10)
        await _until(lambda: robot.holds >= 1)  # 0.5 s after it came; before: never
        assert any("no verdict" in r.getMessage() for r in caplog.records), caplog.text
        assert server.protocol._pending, "the verdict is still awaited"
    # The robot comes back and starts the command after the hold: the server,
    # which held it for want of a verdict, halts that motion at once.
    ack = await wire.reply()
    assert (ack.kind, ack.seq) == (Kind.ACK, 1)
    done = await wire.reply(timeout=3.0)  # the motion would take 5 s
    assert (done.kind, done.seq, done.result) == (Kind.DONE, 1, "WATCHDOG")
    assert robot.holds == 2
    assert not server.protocol._pending


async def test_a_pybullet_start_that_outlasts_the_deadlines_is_halted(served):
    """The physics thread is slow inside ``sim.start``: the late ACK is answered
    and the motion it began is halted within a physics step or two."""
    robot = PyBulletRobot(RobotConfig(), Scenario())
    server, wire = await served(robot)
    x0 = robot.state().x_mm
    inside = threading.Event()

    def slow_start(sim) -> None:  # noqa: ANN001
        start = sim.start

        def slow(command: Command, on_done) -> str | None:  # noqa: ANN001
            sim.start = start  # once
            inside.set()
            time.sleep(1.5)
            return start(command, on_done)

        sim.start = slow

    robot.call(slow_start)
    await wire.send(Kind.CMD, SID, 1, "[O,T,x,30]")
    ack = await wire.reply()
    assert inside.is_set()
    assert (ack.kind, ack.seq) == (Kind.ACK, 1)
    done = await wire.reply()
    assert (done.kind, done.result) == (Kind.DONE, "WATCHDOG")
    # a 30 mm translate takes most of a second; halted at its start it barely moves
    assert abs(robot.state().x_mm - x0) < 15.0, robot.state()


def test_execute_of_an_accepted_command_returns_its_verdict():
    robot = ThreadedRobot()
    try:
        done: list[Outcome] = []
        assert robot.execute(Translate(Axis.X, 30), done.append) is None
    finally:
        robot.close()
