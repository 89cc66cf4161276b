"""A refusal is final (PROTOCOL.md §7): a command answered NAK never runs later.

The PyBullet robot decides a command on its physics thread.  When that thread
stalls, the command server must keep serving (heartbeats, the watchdog) and
refuse the command with ``STALLED``; the refused request must then never
reach the physics, however soon after the refusal the physics thread comes
back.  These tests stall the physics thread on purpose, with a ``call`` that
sleeps on it.
"""

from __future__ import annotations

import asyncio
import socket
import time

import pytest
from telegrasp.executor.robot.config import RobotConfig
from telegrasp.executor.robot.pybullet_robot import PyBulletRobot
from telegrasp.protocol.aio import CommandClient, start_server
from telegrasp.protocol.client_core import Completed, Refused
from telegrasp.protocol.commands import Axis, Translate, parse_body
from telegrasp.protocol.config import NetworkConfig
from telegrasp.protocol.envelope import Kind, Request, encode, parse_reply
from telegrasp.shared.scenario import Scenario

#: The commander gives up late, so that the executor's verdict is what it hears; the
#: watchdog is slow, so that its hold cannot mask a refused command that runs anyway.
NET = NetworkConfig(command_deadline_s=10.0, lost_after_s=10.0, watchdog_s=10.0)
STALL_S = 3.5


@pytest.fixture
def pybullet_robot():
    robot = PyBulletRobot(RobotConfig(), Scenario())
    yield robot
    robot.close()


async def _stall(robot: PyBulletRobot, seconds: float) -> asyncio.Future[object]:
    """Occupy the physics thread for ``seconds`` (returns once the stall has begun)."""
    loop = asyncio.get_running_loop()
    begun = asyncio.Event()

    def sleep(_sim: object) -> None:
        loop.call_soon_threadsafe(begun.set)
        time.sleep(seconds)

    stalled = loop.run_in_executor(None, lambda: robot.call(sleep, timeout_s=seconds + 30))
    await asyncio.wait_for(begun.wait(), 10)
    return stalled


async def test_a_command_refused_stalled_never_moves_the_arm(pybullet_robot):
    robot = pybullet_robot
    server = await start_server(robot, "127.0.0.1", 0, NET)
    client = await CommandClient.connect(*server.address, NET)
    try:
        x0 = robot.state().x_mm
        stalled = await _stall(robot, STALL_S)
        ev = await asyncio.wait_for(client.request(Translate(Axis.X, 30)), 10)
        assert isinstance(ev, Refused) and ev.reason == "STALLED", ev
        await asyncio.wait_for(stalled, 30)  # the physics thread is back
        await asyncio.sleep(1.5)  # a 30 mm translate is done within 1 s
        assert abs(robot.state().x_mm - x0) < 2.0, robot.state()
        # Nothing of the refused request is left over: the next command runs.
        ev = await asyncio.wait_for(client.request(Translate(Axis.X, 30), until_done=True), 10)
        assert isinstance(ev, Completed) and ev.ok, ev
        assert robot.state().x_mm == pytest.approx(x0 + 30, abs=2)
    finally:
        await client.close()
        server.close()


def _probe(address: tuple[str, int]) -> float:
    """From another thread: send a command, then a heartbeat; seconds until its answer."""
    sid = "0123456789abcdef"
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.settimeout(10)
        sock.sendto(encode(Request(Kind.CMD, sid, 1, "0", "[O,T,y,30]"), None), address)
        time.sleep(0.1)  # the command is with the robot now
        t0 = time.monotonic()
        sock.sendto(encode(Request(Kind.HB, sid, 1, "0"), None), address)
        while parse_reply(sock.recv(600).decode("ascii")).kind is not Kind.HBA:
            pass
        return time.monotonic() - t0


async def test_heartbeats_are_answered_while_the_physics_stalls(pybullet_robot):
    """The event loop never waits for the robot: a heartbeat sent while a command's
    verdict is pending is answered at once (measured from another thread, since a
    blocked loop cannot see itself blocked)."""
    robot = pybullet_robot
    server = await start_server(robot, "127.0.0.1", 0, NET)
    try:
        stalled = await _stall(robot, STALL_S)
        waited = await asyncio.get_running_loop().run_in_executor(None, _probe, server.address)
        # an event loop blocked on the robot answers after its 2 s wait at the earliest
        assert waited < 1.0, waited
        await asyncio.wait_for(stalled, 30)
    finally:
        server.close()


async def test_an_accepted_command_is_not_refused_after_the_fact(pybullet_robot):
    """A stall shorter than the verdict timeout delays the ACK; it does not refuse."""
    robot = pybullet_robot
    # a stall of 0.5 s against a verdict timeout of 5 s: a loaded machine that
    # takes a few seconds longer still cannot turn the delayed ACK into STALLED
    server = await start_server(robot, "127.0.0.1", 0, NET, verdict_timeout_s=5.0)
    client = await CommandClient.connect(*server.address, NET)
    try:
        stalled = await _stall(robot, 0.5)
        ev = await asyncio.wait_for(client.request(Translate(Axis.Y, -30), until_done=True), 10)
        assert isinstance(ev, Completed) and ev.ok, ev
        await asyncio.wait_for(stalled, 30)
        ev = await asyncio.wait_for(client.request(Translate(Axis.Y, 30), until_done=True), 10)
        assert isinstance(ev, Completed) and ev.ok, ev
    finally:
        await client.close()
        server.close()


# -- the command server's side, against a robot double whose verdicts can be held --------


class _Wire:
    """A raw UDP socket on the test's event loop: send requests, read replies."""

    def __init__(self, address: tuple[str, int]) -> None:
        self.address = address
        self.loop = asyncio.get_running_loop()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.sock.bind(("127.0.0.1", 0))

    async def send(self, kind: Kind, sid: str, seq: int, body: str | None = None) -> None:
        await self.loop.sock_sendto(self.sock, encode(Request(kind, sid, seq, "0", body), None),
                                    self.address)

    async def recv(self, timeout: float = 5.0) -> bytes:
        return await asyncio.wait_for(self.loop.sock_recv(self.sock, 600), timeout)

    async def reply(self, timeout: float = 5.0):  # noqa: ANN201
        return parse_reply((await self.recv(timeout)).decode("ascii"))

    async def silent(self, seconds: float) -> bool:
        try:
            await self.recv(seconds)
        except TimeoutError:
            return True
        return False

    def close(self) -> None:
        self.sock.close()


A, B = "aaaaaaaaaaaaaaaa", "bbbbbbbbbbbbbbbb"


@pytest.fixture
async def threaded():
    from robot_double import ThreadedRobot

    made = []

    async def make(verdict_timeout_s: float = 5.0, network: NetworkConfig = NET):
        robot = ThreadedRobot()
        server = await start_server(robot, "127.0.0.1", 0, network,
                                    verdict_timeout_s=verdict_timeout_s)
        wire = _Wire(server.address)
        made.append((robot, server, wire))
        return robot, server, wire

    yield make
    for robot, server, wire in made:
        wire.close()
        server.close()
        robot.close()


async def test_an_overdue_verdict_is_refused_stalled_and_never_runs(threaded):
    robot, server, wire = await threaded(verdict_timeout_s=0.2)
    with robot.stall():
        await wire.send(Kind.CMD, A, 1, "[O,T,x,30]")
        nak = await wire.reply()
        assert (nak.kind, nak.seq, nak.result) == (Kind.NAK, 1, "STALLED")
        await wire.send(Kind.CMD, A, 1, "[O,T,x,30]")  # a retransmission: the same refusal
        assert (await wire.reply()).result == "STALLED"
    robot.settle()
    assert robot.executed == []
    await wire.send(Kind.CMD, A, 2, "[O,T,x,30]")
    assert (await wire.reply()).kind is Kind.ACK
    assert robot.executed == [Translate(Axis.X, 30)]


async def test_a_duplicate_of_a_pending_command_waits_for_its_verdict(threaded):
    """Not answered with the previous command's cached reply; then with its own."""
    robot, server, wire = await threaded()
    await wire.send(Kind.CMD, A, 1, "[O,T,y,10]")
    assert [(r.kind, r.seq) for r in (await wire.reply(), await wire.reply())] == [
        (Kind.ACK, 1), (Kind.DONE, 1)]
    with robot.stall():
        await wire.send(Kind.CMD, A, 2, "[O,T,x,30]")
        await wire.send(Kind.CMD, A, 2, "[O,T,x,30]")
        await wire.send(Kind.CMD, A, 2, "[O,T,x,30]")
        assert await wire.silent(0.3)
    first = await wire.recv()
    ack = parse_reply(first.decode("ascii"))
    assert (ack.kind, ack.seq) == (Kind.ACK, 2)
    assert (await wire.reply()).kind is Kind.DONE
    assert await wire.silent(0.2)  # one verdict, one answer
    await wire.send(Kind.CMD, A, 2, "[O,T,x,30]")
    assert await wire.recv() == first  # now the cached reply, byte for byte
    assert robot.executed == [Translate(Axis.Y, 10), Translate(Axis.X, 30)]


async def test_a_newer_command_of_the_session_supersedes_a_pending_one(threaded):
    robot, server, wire = await threaded()
    with robot.stall():
        await wire.send(Kind.CMD, A, 1, "[O,T,x,30]")
        await wire.send(Kind.CMD, A, 2, "[O,T,y,30]")
        nak = await wire.reply()  # at once, while the robot is still stalled
        assert (nak.kind, nak.seq, nak.result) == (Kind.NAK, 1, "STALE")
    ack = await wire.reply()
    assert (ack.kind, ack.seq) == (Kind.ACK, 2)
    assert robot.executed == [Translate(Axis.Y, 30)]


async def test_the_watchdog_cancels_a_pending_command(threaded):
    net = NetworkConfig(heartbeat_s=0.05, watchdog_s=0.3)
    robot, server, wire = await threaded(verdict_timeout_s=30.0, network=net)
    with robot.stall():
        await wire.send(Kind.CMD, A, 1, "[O,T,x,30]")  # and then silence: no heartbeats
        nak = await wire.reply()
        assert (nak.kind, nak.seq, nak.result) == (Kind.NAK, 1, "WATCHDOG")
        assert robot.holds == 1
    robot.settle()
    assert robot.executed == []


async def test_a_stop_cancels_pending_commands_of_every_session(threaded):
    robot, server, wire = await threaded()
    other = _Wire(server.address)
    try:
        with robot.stall():
            await wire.send(Kind.CMD, A, 1, "[O,T,x,30]")
            await asyncio.sleep(0.05)
            await other.send(Kind.CMD, B, 1, "[S]")
            ack = await other.reply()  # a stop needs no verdict from the stalled robot
            assert (ack.kind, ack.seq) == (Kind.ACK, 1)
            nak = await wire.reply()
            assert (nak.kind, nak.seq, nak.result) == (Kind.NAK, 1, "STOPPED")
        robot.settle()
        assert robot.executed == [parse_body("[S]")]
    finally:
        other.close()


async def test_closing_the_server_cancels_what_is_pending(threaded):
    robot, server, wire = await threaded()
    with robot.stall():
        await wire.send(Kind.CMD, A, 1, "[O,T,x,30]")
        await asyncio.sleep(0.1)
        server.close()
        await asyncio.sleep(0.05)
    robot.settle()
    assert robot.executed == []
