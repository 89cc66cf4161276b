"""Connections still in the video hello are bounded per source: a flood from one address
(or a few) cannot push the commander's hello out before it is answered (PROTOCOL.md §10).

Every address of 127.0.0.0/8 is loopback on Linux, so binding a client to 127.0.0.2,
127.0.0.3, ... before connecting gives the server distinct sources on one machine.
"""

from __future__ import annotations

import os
import random
import socket
from dataclasses import dataclass
from typing import Iterator

import pytest
from telegrasp.executor.video.config import VideoConfig
from telegrasp.executor.video.fanout import PendingTable, source_of
from telegrasp.executor.video.server import TsServer
from telegrasp.protocol.video_auth import ClientHandshake, Role

KEY = b"Video-Link-Test-Key-0123456789abcdef"
HELLO_LEN = 50


@pytest.fixture
def make_server() -> Iterator:
    made: list[TsServer] = []

    def make(**cfg: object) -> TsServer:
        # No deadline that could end a hello while a test is still flooding.
        server = TsServer(VideoConfig(**{"hello_timeout_s": 30, **cfg}), "127.0.0.1", 0, key=KEY)
        server.start()
        made.append(server)
        return server

    yield make
    for server in made:
        server.close()


# -- the pure table ---------------------------------------------------------------------


def fill(table: PendingTable, arrivals: list[str], first_conn: int = 0) -> list[tuple]:
    """Play arrivals the way the server does; returns (conn, taken, evicted) per arrival."""
    log = []
    for i, source in enumerate(arrivals, first_conn):
        take, victim = table.make_room(source)
        if victim is not None:
            table.remove(victim)
        if take:
            table.add(i, source)
        log.append((i, take, victim))
    return log


def test_a_source_at_its_cap_is_refused_and_others_are_untouched() -> None:
    table = PendingTable(max_pending=64, max_per_source=4)
    table.add(0, "commander")
    log = fill(table, ["flood"] * 100, first_conn=1)
    assert [take for _, take, _ in log] == [True] * 4 + [False] * 96
    assert all(victim is None for _, _, victim in log)
    assert 0 in table and len(table) == 5 and table.count("flood") == 4


def test_a_full_table_gives_way_from_the_largest_source_newest_first() -> None:
    table = PendingTable(max_pending=6, max_per_source=4)
    fill(table, ["a"] * 4 + ["b"] * 2)  # conns 0-3 from a, 4-5 from b: full
    assert table.make_room("c") == (True, 3)  # a's newest
    table.remove(3)
    table.add(6, "c")
    # a and b now hold 3 and 2: c's second connection still takes from a (3 >= 2 + 1)...
    assert table.make_room("c") == (True, 2)
    table.remove(2)
    table.add(7, "c")
    # ...but with a, b, c at 2, 2, 2 a third from c would leave c the largest: refused.
    assert table.make_room("c") == (False, None)
    # A new source takes from a (2, and its first connection is the oldest of the 2s).
    assert table.make_room("d") == (True, 1)


def test_when_every_source_holds_one_the_oldest_gives_way() -> None:
    table = PendingTable(max_pending=4, max_per_source=4)
    fill(table, ["a", "b", "c", "d"])
    assert table.make_room("e") == (True, 0)  # a newcomer: the oldest of all goes
    assert table.make_room("b") == (False, None)  # b has its share already


def test_a_source_that_holds_every_place_is_refused_more() -> None:
    table = PendingTable(max_pending=3, max_per_source=8)
    fill(table, ["a"] * 3)
    assert table.make_room("a") == (False, None)
    assert table.make_room("b") == (True, 2)


def test_removed_connections_free_their_source() -> None:
    table = PendingTable(max_pending=4, max_per_source=2)
    fill(table, ["a", "a"])
    assert table.make_room("a") == (False, None)
    table.remove(0)
    table.remove(0)  # twice: harmless
    assert table.count("a") == 1 and table.make_room("a") == (True, None)
    table.remove(1)
    assert len(table) == 0 and table.count("a") == 0


@pytest.mark.parametrize("seed", range(20))
def test_the_commanders_hello_survives_any_flood_from_fewer_sources(seed: int) -> None:
    """Fewer other sources than places: the commander's one connection is never shed."""
    rng = random.Random(seed)
    max_pending = rng.choice([4, 8, 64])
    table = PendingTable(max_pending, max_per_source=rng.choice([1, 2, 4]))
    table.add(-1, "commander")
    others: list[int] = []
    sources = [f"10.0.0.{i}" for i in range(rng.randrange(1, max_pending))]
    for conn in range(3000):
        if others and rng.random() < 0.2:  # some answer or time out
            table.remove(others.pop(rng.randrange(len(others))))
        source = rng.choice(sources)
        take, victim = table.make_room(source)
        assert victim != -1
        if victim is not None:
            table.remove(victim)
            others.remove(victim)
        if take:
            table.add(conn, source)
            others.append(conn)
        assert len(table) <= max_pending and -1 in table
        assert table.count(source) <= table.max_per_source


@pytest.mark.parametrize(
    ("host", "source"),
    [
        ("192.0.2.7", "192.0.2.7"),
        ("::ffff:192.0.2.7", "192.0.2.7"),  # IPv4 through a dual-stack listener
        ("2001:db8:1:2:aaaa::1", "2001:db8:1:2::/64"),
        ("2001:db8:1:2:ffff:1:2:3", "2001:db8:1:2::/64"),  # the same /64: one source
        ("fe80::1%eth0", "fe80::/64"),
        ("not-an-address", "not-an-address"),
    ],
)
def test_sources_are_addresses_and_ipv6_counts_by_its_64(host: str, source: str) -> None:
    assert source_of(host) == source


# -- the server over loopback ---------------------------------------------------------


def connect_from(source: str, port: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.settimeout(5)
    sock.bind((source, 0))
    sock.connect(("127.0.0.1", port))
    return sock


def hello_or_close(sock: socket.socket) -> bytes:
    """The server's hello, or b"" when it closed the connection without one."""
    data = b""
    while len(data) < HELLO_LEN:
        try:
            chunk = sock.recv(HELLO_LEN - len(data))
        except ConnectionResetError:
            return b""
        if not chunk:
            return b""
        data += chunk
    return data


def answer(sock: socket.socket, hello: bytes, role: Role = Role.COMMANDER) -> bytes:
    """Send the answer to ``hello``; returns the server's reply line (b"": closed)."""
    out = ClientHandshake(KEY, os.urandom(16), role).receive(hello)
    assert out is not None
    try:
        sock.sendall(out[0])
        line = b""
        while not line.endswith(b"\n"):
            chunk = sock.recv(1)
            if not chunk:
                return b""
            line += chunk
    except (ConnectionResetError, BrokenPipeError):
        return b""
    return line


@dataclass
class Silent:
    """A connection that never answers, and what the server sent it (b"": closed)."""

    sock: socket.socket
    hello: bytes


def flood(sources: list[str], per_source: int, port: int) -> dict[str, list[Silent]]:
    """Open ``per_source`` silent connections from each source, waiting each time until
    the server has either sent its hello or closed, so the server's order is ours."""
    opened: dict[str, list[Silent]] = {s: [] for s in sources}
    for _ in range(per_source):
        for source in sources:
            sock = connect_from(source, port)
            opened[source].append(Silent(sock, hello_or_close(sock)))
    return opened


def still_pending(conn: Silent) -> bool:
    """True while the server keeps the connection open (it sends nothing more in the hello)."""
    sock = conn.sock
    sock.setblocking(False)
    try:
        return sock.recv(1) != b""
    except BlockingIOError:
        return True
    except OSError:
        return False
    finally:
        sock.settimeout(5)


def close_all(opened: dict[str, list[Silent]]) -> None:
    for conns in opened.values():
        for conn in conns:
            conn.sock.close()


def test_a_flood_from_one_source_cannot_evict_the_commanders_hello(make_server) -> None:
    server = make_server()  # default limits: 64 pending, 4 per source
    port = server.address[1]
    commander = connect_from("127.0.0.1", port)
    hello = hello_or_close(commander)
    assert hello.startswith(b"TGV1 HELLO ")
    # Far more than the whole pending table, all before the commander answers.
    opened = flood(["127.0.0.2"], 200, port)
    try:
        assert answer(commander, hello).startswith(b"TGV1 OK ")
        flooders = opened["127.0.0.2"]
        # The first four got a hello and are still waiting; the rest were closed at once,
        # without a byte: a source at its cap costs the server no hello.
        assert [bool(s.hello) for s in flooders] == [True] * 4 + [False] * 196
        assert all(still_pending(s) for s in flooders[:4])
        st = server.stats()
        assert st.viewers == 1 and st.pending == 4
        assert st.pending_refused == 196 and st.pending_evicted == 0
    finally:
        commander.close()
        close_all(opened)


def test_a_full_table_sheds_the_largest_source_not_the_commander(make_server) -> None:
    server = make_server(max_pending=8)
    port = server.address[1]
    commander = connect_from("127.0.0.1", port)
    hello = hello_or_close(commander)
    assert hello.startswith(b"TGV1 HELLO ")
    # Two sources fill the table (4 + 3), then four more arrive, twice each.
    opened = flood(["127.0.0.2"], 4, port)
    opened |= flood(["127.0.0.3"], 4, port)
    late = [f"127.0.0.{i}" for i in range(4, 8)]
    opened |= flood(late, 2, port)
    try:
        assert still_pending(Silent(commander, hello))
        st = server.stats()
        assert st.pending == 8 and st.pending_evicted == 4
        counts = {src: sum(still_pending(s) for s in socks) for src, socks in opened.items()}
        # Each newcomer took its place from whoever held the most; a second connection
        # of a source that already has its share does not.
        assert counts == {"127.0.0.2": 1, "127.0.0.3": 2, **dict.fromkeys(late, 1)}, counts
        first = opened["127.0.0.2"]
        assert still_pending(first[0]) and first[0].hello  # the newest went first
        assert answer(commander, hello).startswith(b"TGV1 OK ")
        assert server.stats().viewers == 1
    finally:
        commander.close()
        close_all(opened)


def test_a_late_source_still_gets_its_hello_answered(make_server) -> None:
    """A newcomer from a source with nothing pending takes a place from the largest."""
    server = make_server(max_pending=8)
    port = server.address[1]
    opened = flood(["127.0.0.2", "127.0.0.3"], 6, port)  # 4 + 4: the table is full
    try:
        assert server.stats().pending == 8
        commander = connect_from("127.0.0.1", port)
        try:
            hello = hello_or_close(commander)
            assert hello.startswith(b"TGV1 HELLO ")
            assert server.stats().pending_evicted == 1
            assert answer(commander, hello).startswith(b"TGV1 OK ")
        finally:
            commander.close()
    finally:
        close_all(opened)
