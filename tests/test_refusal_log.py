"""Refusal and drop log lines are rate-limited; the counters keep counting.

An unkeyed executor answers every datagram; a flood of one-byte datagrams
used to write one INFO line each (2.9 MB of log in 5 s).
"""

from __future__ import annotations

import asyncio
import logging
import re

import pytest
from robot_double import RecordingRobot
from telegrasp.protocol.aio import LOG_BURST, CommandServer
from telegrasp.protocol.ratelimit import MAX_KEYS, OTHER, RateLimiter
from telegrasp.protocol.server_core import ServerCore

# -- the pure limiter --------------------------------------------------------------


def test_burst_per_key_and_window_then_a_count_of_the_rest():
    lim = RateLimiter(burst=3, window_s=1.0)
    allowed = [lim.allow("MALFORMED", 0.01 * i) for i in range(50)]  # 0 .. 0.49 s
    assert allowed == [True] * 3 + [False] * 47
    assert lim.allow("BAD_BODY", 0.5)  # another key has its own budget
    assert lim.expired(0.9) == []  # the window has not ended yet
    assert lim.next_expiry() == pytest.approx(1.0)
    assert sorted(lim.expired(1.0)) == [("MALFORMED", 47)]
    assert lim.expired(5.0) == []  # reported once
    assert lim.allow("MALFORMED", 5.0)  # a new window


def test_a_window_that_ends_inside_allow_is_still_reported():
    lim = RateLimiter(burst=1, window_s=1.0)
    assert lim.allow("X", 0.0)
    assert not lim.allow("X", 0.5)
    assert lim.allow("X", 2.0)  # starts the next window without expired() in between
    assert lim.next_expiry() == float("-inf")
    assert lim.expired(2.0) == [("X", 1)]


def test_keys_are_bounded():
    lim = RateLimiter(burst=1, window_s=1.0)
    for i in range(MAX_KEYS + 100):
        lim.allow(f"K{i}", 0.0)
    assert len(lim._windows) == MAX_KEYS + 1  # and OTHER
    assert (OTHER, 100 - 1) in lim.expired(1.0)


@pytest.mark.parametrize("bad", [{"burst": 0}, {"window_s": 0.0}])
def test_bad_settings_name_the_argument(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        RateLimiter(**bad)


# -- the command server ------------------------------------------------------------


class _Transport:
    """Counts what the server sends."""

    def __init__(self) -> None:
        self.sent = 0

    def sendto(self, data: bytes, addr: object) -> None:
        self.sent += 1

    def is_closing(self) -> bool:
        return False

    def close(self) -> None:
        pass


async def test_five_seconds_of_one_byte_datagrams_write_a_bounded_log(caplog):
    """20 000 datagrams over 5 s (simulated): a few lines a second, every one counted."""
    n, seconds = 20_000, 5.0
    core = ServerCore()
    server = CommandServer(core, RecordingRobot(), asyncio.get_running_loop())
    now = [0.0]
    server.clock = lambda: now[0]
    transport = _Transport()
    server.connection_made(transport)  # type: ignore[arg-type]
    caplog.set_level(logging.DEBUG, logger="telegrasp.protocol.aio")
    try:
        for i in range(n):
            now[0] = seconds * i / n
            server.datagram_received(b"\x00" if i % 2 else b"x", ("192.0.2.7", 4000 + i % 50))
    finally:
        server.connection_lost(None)  # writes the last summary
    lines = [r for r in caplog.records if r.name == "telegrasp.protocol.aio"]
    # the burst and one summary a second for each kind of line: here at most
    # four (refused or, past the reply budget, dropped; MALFORMED or NON_ASCII)
    assert len(lines) <= 4 * (LOG_BURST + 1) * (seconds + 1), len(lines)
    assert core.counters["received"] == n
    assert core.counters["refused"] == n  # the counters count every one
    summarised = sum(int(m.group(1)) for r in lines
                     if (m := re.match(r"(\d+) more ", r.getMessage())))
    written = [r for r in lines if r.getMessage().startswith(("refused ", "dropped "))]
    assert summarised + len(written) == n  # none lost between lines and summaries
    assert summarised > 0.9 * n
