"""The asyncio endpoints over real loopback UDP sockets (port 0)."""

from __future__ import annotations

import asyncio
import random
import socket
import time

import pytest
from lossy import UdpLossyProxy
from robot_double import RecordingRobot
from telegrasp.protocol.aio import CommandClient, start_server
from telegrasp.protocol.client_core import Acked, Completed, ExecutorLost, Lost, Refused
from telegrasp.protocol.commands import Axis, Grasp, Posture, Release, Stop, Translate, parse_body
from telegrasp.protocol.config import NetworkConfig
from telegrasp.protocol.envelope import Kind, Request, encode

KEY = b"loopback-test-key-0123"
NET = NetworkConfig()


@pytest.fixture
async def served():
    robots, servers, clients = [], [], []

    async def make(key=None, client_key="same", motion_s=0.0, network=NET):
        robot = RecordingRobot(motion_s=motion_s)
        server = await start_server(robot, "127.0.0.1", 0, network, key)
        client = await CommandClient.connect(
            *server.address, network, key if client_key == "same" else client_key
        )
        robots.append(robot)
        servers.append(server)
        clients.append(client)
        return robot, server, client

    yield make
    for c in clients:
        await c.close()
    for s in servers:
        s.close()
    for r in robots:
        r.close()


@pytest.mark.parametrize("key", [None, KEY], ids=["no-key", "key"])
async def test_round_trip(served, key):
    robot, server, client = await served(key, motion_s=0.02)
    ev = await asyncio.wait_for(client.request(Translate(Axis.X, 50), until_done=True), 5)
    assert isinstance(ev, Completed) and ev.ok
    ev = await asyncio.wait_for(client.request(Grasp(Posture.PINCH, 1)), 5)
    assert isinstance(ev, Acked) and ev.state.grip == 1
    assert robot.executed == [Translate(Axis.X, 50), Grasp(Posture.PINCH, 1)]


async def test_refusal_names_reason(served):
    robot, server, client = await served()
    ev = await asyncio.wait_for(client.request(Translate(Axis.Z, -100)), 5)
    ev = await asyncio.wait_for(client.request(Translate(Axis.Z, -100)), 5)
    ev = await asyncio.wait_for(client.request(Translate(Axis.Z, -100)), 5)
    assert isinstance(ev, Refused) and ev.reason == "WORKSPACE"
    assert len(robot.executed) == 2


async def test_wrong_key_cannot_move_robot(served):
    robot, server, client = await served(KEY, client_key=b"another-key-entirely-0")
    ev = await asyncio.wait_for(client.request(Translate(Axis.X, 50)), 5)
    assert isinstance(ev, Lost)
    assert robot.executed == []
    assert server.core.counters["dropped_AUTH"] > 0


async def test_unkeyed_commander_cannot_move_keyed_robot(served):
    robot, server, client = await served(KEY, client_key=None)
    ev = await asyncio.wait_for(client.request(Stop()), 5)
    assert isinstance(ev, Lost) and robot.executed == []


async def test_watchdog_holds_when_commander_goes_silent(served):
    net = NetworkConfig(heartbeat_s=0.05, watchdog_s=0.3)
    robot, server, client = await served(network=net)
    await asyncio.wait_for(client.request(Translate(Axis.X, 10)), 5)
    await asyncio.sleep(0.5)
    assert robot.holds == 0  # heartbeats keep it alive
    await client.close()
    deadline = time.monotonic() + 5
    while robot.holds == 0 and time.monotonic() < deadline:
        await asyncio.sleep(0.02)
    assert robot.holds == 1


async def test_client_reports_lost_executor(served):
    net = NetworkConfig(lost_after_s=0.3, watchdog_s=1.0)
    robot, server, client = await served(network=net)
    await asyncio.wait_for(client.request(Stop()), 5)
    server.close()
    ev = await asyncio.wait_for(_next(client, ExecutorLost), 5)
    assert ev.silent_s >= 0.3


async def _next(client, kind):
    while True:
        ev = await client.events.get()
        if isinstance(ev, kind):
            return ev


def _mutations(seed: int, n: int, key, epoch: str) -> list[bytes]:
    rng = random.Random(seed)
    seeds = [
        encode(Request(Kind.CMD, f"{rng.getrandbits(64):016x}", rng.randint(1, 99), epoch, b), key)
        for b in ("[O,T,x,50]", "[O,G,g,2]", "[O,R,p,0]", "[S]")
    ] + [b"[O,T,y,-50]", b"TG1 HB sid=0123456789abcdef seq=1 ep=0"]
    out = []
    for _ in range(n):
        b = bytearray(rng.choice(seeds))
        for _ in range(rng.randint(1, 4)):
            op, pos = rng.randrange(5), rng.randrange(len(b) or 1)
            if op == 0 and b:
                b[pos] ^= 1 << rng.randrange(8)
            elif op == 1 and b:
                del b[pos]
            elif op == 2:
                b.insert(pos, rng.randrange(256))
            elif op == 3:
                b += bytes(rng.randrange(256) for _ in range(rng.randint(1, 600)))
            else:
                b = b[: rng.randrange(len(b) + 1)]
        out.append(bytes(b))
    return out


@pytest.mark.parametrize("key", [None, KEY], ids=["no-key", "key"])
async def test_flood_of_mutated_datagrams(served, key):
    """Thousands of mutated datagrams: no crash, no stall, nothing moves but valid commands."""
    robot, server, client = await served(key)
    await asyncio.wait_for(client.request(Stop()), 5)  # learn the epoch
    robot.executed.clear()
    flood = _mutations(1234, 4000, key, server.core.epoch)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setblocking(False)
    try:
        for i, data in enumerate(flood):
            try:
                sock.sendto(data, server.address)
            except BlockingIOError:
                await asyncio.sleep(0.001)
            # asyncio reads one datagram per wake-up: yield after each send so
            # the flood measures the server, not the kernel's receive buffer
            await asyncio.sleep(0)
            if i % 500 == 0:
                await asyncio.sleep(0.005)
    finally:
        sock.close()
    await asyncio.sleep(0.3)
    flooded = list(robot.executed)
    if key is not None:
        assert flooded == []  # nothing unsigned or tampered moves a keyed robot
    else:
        for cmd in flooded:  # whatever moved was a valid command that the flood happened to contain
            assert any(str(cmd).encode() in d for d in flood)
    assert server.core.counters["received"] > 3000
    ev = await asyncio.wait_for(client.request(Translate(Axis.Y, 50), until_done=True), 5)
    assert isinstance(ev, Completed) and ev.ok
    assert robot.executed[-1] == Translate(Axis.Y, 50)


@pytest.mark.parametrize("key", [None, KEY], ids=["no-key", "key"])
async def test_exactly_once_through_lossy_udp_proxy(served, key):
    loop = asyncio.get_running_loop()
    robot = RecordingRobot()
    server = await start_server(robot, "127.0.0.1", 0, NET, key)
    net = NetworkConfig(command_deadline_s=20.0, lost_after_s=20.0)
    transport, proxy = await loop.create_datagram_endpoint(
        lambda: UdpLossyProxy(server.address, seed=7, loss=0.3, dup=0.3),
        local_addr=("127.0.0.1", 0),
    )
    client = await CommandClient.connect(*transport.get_extra_info("sockname")[:2], net, key)
    try:
        cmds = [
            Translate(Axis.X, 20),
            Translate(Axis.X, -20),
            Release(Posture.ENVELOPE),
            Grasp(Posture.ENVELOPE, 3),
        ] * 8
        for cmd in cmds:
            ev = await asyncio.wait_for(client.request(cmd), 20)
            assert isinstance(ev, Acked), ev
        assert robot.executed == cmds
        assert proxy.stats["lost"] > 0 and proxy.stats["duplicated"] > 0
    finally:
        await client.close()
        proxy.close()
        server.close()
        robot.close()


async def test_network_part_of_latency_budget(served):
    """Kim et al. allow 1 s after each gaze for decoding, network and motion.

    The network's share must be a small part of it: with a generous margin for
    a loaded 2-core machine, every acknowledgement within 250 ms and the median
    within 50 ms (the benchmark measures the real figures: well under 1 ms).
    """
    robot, server, client = await served(KEY)
    await client.request(Stop())
    rtts = []
    for i in range(100):
        t0 = time.perf_counter()
        ev = await asyncio.wait_for(client.request(Translate(Axis.X, 10 if i % 2 else -10)), 5)
        rtts.append(time.perf_counter() - t0)
        assert isinstance(ev, Acked)
    rtts.sort()
    assert rtts[len(rtts) // 2] < 0.05
    assert rtts[-1] < 0.25


async def test_bare_body_by_hand(served):
    """printf '[O,T,x,50]' | nc -u host port drives an executor that has no key."""
    robot, server, client = await served()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.settimeout(2)
    try:
        sock.sendto(b"[O,T,x,50]\n", server.address)
        reply = await asyncio.get_running_loop().run_in_executor(None, sock.recv, 600)
    finally:
        sock.close()
    assert reply.startswith(b"TG1 ACK sid=- seq=-")
    assert parse_body("[O,T,x,50]") in robot.executed
