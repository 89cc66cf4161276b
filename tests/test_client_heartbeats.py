"""The command client's heartbeat gaps (``ClientCore.heartbeats``), in simulated time.

The core is polled at chosen instants, as the asyncio shell would at
``next_timer``; a poll that comes late stands for a starved event loop.  No
sockets, no loop.
"""

from __future__ import annotations

import pytest
from telegrasp.protocol.client_core import ClientCore, HeartbeatGaps
from telegrasp.protocol.commands import Axis, Translate
from telegrasp.protocol.envelope import Kind, parse_request, split_mac

HB = 0.2


def _kinds(datagrams: list[bytes]) -> list[Kind]:
    return [parse_request(split_mac(d)[0].decode()).kind for d in datagrams]


def _poll_on_time(core: ClientCore, until: float) -> None:
    """Poll at every timer up to ``until`` (the executor stays silent: no replies)."""
    now = core.now
    while now <= until:
        core.poll(now)
        now = core.next_timer()


def test_heartbeats_on_time_give_gaps_of_the_period():
    core = ClientCore(now=0.0, heartbeat_s=HB, lost_after_s=100.0)
    _poll_on_time(core, 2.0)
    hb = core.heartbeats
    # heartbeats at 0.0, 0.2, ..., 2.0: 11 sent, 10 gaps
    assert hb.count == 10
    assert hb.gaps() == pytest.approx([HB] * 10)
    assert hb.max_s == pytest.approx(HB)
    assert hb.last_sent == pytest.approx(2.0)


def test_a_late_poll_shows_as_one_long_gap():
    core = ClientCore(now=0.0, heartbeat_s=HB, lost_after_s=100.0)
    for now in (0.0, 0.2, 0.4, 1.15, 1.35):  # the loop was busy from 0.4 to 1.15
        out, _ = core.poll(now)
        assert _kinds(out) == [Kind.HB]
    assert core.heartbeats.gaps() == pytest.approx([0.2, 0.2, 0.75, 0.2])
    assert core.heartbeats.max_s == pytest.approx(0.75)
    assert core.heartbeats.max_at == pytest.approx(1.15)  # when the loop came back
    assert core.heartbeats.count == 4


def test_only_heartbeats_count_not_polls_or_commands():
    core = ClientCore(now=0.0, heartbeat_s=HB, lost_after_s=100.0)
    core.poll(0.0)  # heartbeat 1
    core.submit(Translate(Axis.X, 50), 0.05)
    out, _ = core.poll(0.05)
    assert _kinds(out) == [Kind.CMD]  # a command, no heartbeat: no gap
    core.poll(0.1)  # a retransmission at most
    assert core.heartbeats.count == 0 and core.heartbeats.last_sent == 0.0
    out, _ = core.poll(0.2)
    assert Kind.HB in _kinds(out)
    assert core.heartbeats.gaps() == pytest.approx([0.2])


def test_the_ring_keeps_the_newest_gaps_and_the_session_keeps_max_and_count():
    gaps = HeartbeatGaps(kept=3)
    t = 0.0
    gaps.sent(t)
    for step in (0.9, 0.2, 0.2, 0.3, 0.2, 0.25):  # the long gap first, then out of the ring
        t += step
        gaps.sent(t)
    assert gaps.gaps() == pytest.approx([0.3, 0.2, 0.25])
    assert gaps.kept == 3
    assert gaps.count == 6
    assert gaps.max_s == pytest.approx(0.9)
    assert gaps.max_at == pytest.approx(0.9)


def test_no_gap_before_the_second_heartbeat():
    gaps = HeartbeatGaps()
    assert gaps.gaps() == [] and gaps.count == 0 and gaps.max_s == 0.0
    assert gaps.max_at is None and gaps.last_sent is None
    gaps.sent(5.0)
    assert gaps.gaps() == [] and gaps.count == 0 and gaps.last_sent == 5.0
    assert gaps.max_at is None


def test_each_core_has_its_own_record():
    a, b = ClientCore(now=0.0), ClientCore(now=0.0)
    a.poll(0.0)
    a.poll(0.2)
    assert a.heartbeats.count == 1 and b.heartbeats.count == 0


def test_kept_must_be_positive():
    with pytest.raises(ValueError, match="kept"):
        HeartbeatGaps(kept=0)
