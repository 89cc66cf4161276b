"""The command link across a slow, lossy path: the timeout follows the round trip, and
copies of a command make one lost datagram cost nothing (PROTOCOL.md §5)."""

from __future__ import annotations

import pytest
from lossy import LossyLink
from robot_double import RecordingRobot
from telegrasp.protocol.client_core import Acked, ClientCore, RoundTrip
from telegrasp.protocol.commands import Axis, Translate
from telegrasp.protocol.config import NetworkConfig
from telegrasp.protocol.server_core import ServerCore
from test_protocol_core import _pump


class _Executor(ServerCore):
    """The executor core hearing every datagram from the commander's one address (as
    the asyncio shell passes it), so a retransmission's answer is never rationed."""

    def receive(self, data, now, state, source="commander", wall_us=None):  # type: ignore[override]
        return super().receive(data, now, state, source, wall_us)


def test_round_trip_estimate_follows_rfc6298() -> None:
    rt = RoundTrip()
    assert rt.rto(0.05) == 0.05  # the floor until the first sample
    rt.add(0.1)
    assert rt.srtt == pytest.approx(0.1) and rt.rttvar == pytest.approx(0.05)
    assert rt.rto(0.05) == pytest.approx(0.3)  # srtt + 4 rttvar
    for _ in range(200):
        rt.add(0.1)
    assert rt.srtt == pytest.approx(0.1, abs=1e-6)
    assert rt.rto(0.05) == pytest.approx(0.1, abs=1e-3)  # no variance left
    assert rt.rto(0.25) == 0.25  # never below the floor
    assert rt.rto(0.05, ceiling=0.08) == pytest.approx(0.08)  # nor above the ceiling


def test_a_round_trip_spike_still_leaves_a_retransmission_before_the_deadline() -> None:
    """One exchange that took 3 s (a stalled host, a route flap) put the timeout at
    ``srtt + 4 rttvar`` = 5 s and more: the next command was sent once and, if that one
    datagram was lost, lost at its 1 s deadline without a second try."""
    link = LossyLink(2, loss=0.0, dup=0.0, latency_s=0.01, jitter_s=0.0)
    client, server, robot = ClientCore(now=0.0), ServerCore(), RecordingRobot()
    t = _warm(client, server, robot, link, 1.0)
    client.rtt.add(3.0)
    assert client.rtt.srtt + 4 * client.rtt.rttvar > client.command_deadline_s
    client.submit(Translate(Axis.X, 50), t)
    start, sends = t, []
    while t < start + client.command_deadline_s:  # the executor never hears it
        out, _ = client.poll(t)
        sends += [t for d in out if b" CMD " in d]
        t = max(t + 1e-4, client.next_timer())
    assert len(sends) >= 2, f"one transmission in {client.command_deadline_s} s"
    assert sends[1] - sends[0] <= client.command_deadline_s / 2 + 1e-3


def _warm(client: ClientCore, server: ServerCore, robot: RecordingRobot, link: LossyLink,
          until: float) -> float:
    """Heartbeats only, until ``until``; returns the time reached."""
    t = 0.0
    while t < until:
        _pump(client, server, robot, t, link)
        t = max(t + 1e-4, min(client.next_timer(), link.next_due() or float("inf")))
    return t


def test_the_first_timeout_is_the_paths_not_50_ms() -> None:
    """At a 200 ms round trip the old fixed 50 ms timer sent three spurious copies
    before any answer could come; now the first retransmission waits for the path."""
    link = LossyLink(0, loss=0.0, dup=0.0, latency_s=0.1, jitter_s=0.0)
    client, server, robot = ClientCore(now=0.0), ServerCore(), RecordingRobot()
    t = _warm(client, server, robot, link, 2.0)
    assert client.rtt.samples >= 5 and client.rtt.srtt == pytest.approx(0.2, abs=2e-3)
    client.submit(Translate(Axis.X, 50), t)
    sends = []
    while t < 2.6:  # the executor never hears it: only the client's own timing counts
        out, _ = client.poll(t)
        sends += [t for d in out if b" CMD " in d]
        t = max(t + 1e-4, client.next_timer())
    assert sends[1] - sends[0] >= 0.2 - 1e-3
    assert sends[1] - sends[0] == pytest.approx(client.rtt.rto(0.05), abs=2e-3)


def test_a_lan_keeps_the_50_ms_timer() -> None:
    link = LossyLink(1, loss=0.0, dup=0.0, latency_s=0.0005, jitter_s=0.0)
    client, server, robot = ClientCore(now=0.0), ServerCore(), RecordingRobot()
    t = _warm(client, server, robot, link, 1.0)
    client.submit(Translate(Axis.X, 50), t)
    out, _ = client.poll(t)
    assert sum(b" CMD " in d for d in out) == 1
    assert client.next_timer() == pytest.approx(t + 0.05, abs=1e-6)


def test_copies_go_out_apart_and_stop_once_answered() -> None:
    client = ClientCore(now=0.0, command_copies=3, copy_gap_s=0.01)
    client.submit(Translate(Axis.Y, 50), 0.0)
    sends, t = [], 0.0
    while t < 0.045:
        out, _ = client.poll(t)
        sends += [round(t, 4) for d in out if b" CMD " in d]
        t = max(t + 1e-4, client.next_timer())
    assert sends[:3] == [0.0, 0.01, 0.02]  # one transmission: three copies
    assert client.counters.values.get("retransmits", 0) == 0
    # answered after the first copy: the others never go out
    link = LossyLink(2, loss=0.0, dup=0.0, latency_s=0.001, jitter_s=0.0)
    client, server, robot = ClientCore(now=0.0, command_copies=3), ServerCore(), RecordingRobot()
    client.submit(Translate(Axis.Y, 50), 0.0)
    t = 0.0
    while t < 0.3:
        _pump(client, server, robot, t, link)
        t = max(t + 1e-4, min(client.next_timer(), link.next_due() or float("inf")))
    assert robot.executed == [Translate(Axis.Y, 50)]
    assert client.counters.values.get("command_copies", 0) == 0


def _ack_times(copies: int, seed: int, n: int = 300) -> list[float]:
    """Submit ``n`` commands one after another over a 50 ms, 5 %-loss path."""
    link = LossyLink(seed, loss=0.05, dup=0.0, latency_s=0.025, jitter_s=0.0)
    client = ClientCore(now=0.0, command_copies=copies, command_deadline_s=5.0,
                        lost_after_s=5.0)
    server, robot = _Executor(), RecordingRobot()
    t = _warm(client, server, robot, link, 1.0)
    acks = []
    for i in range(n):
        seq, _ = client.submit(Translate(Axis.X, 10 if i % 2 else -10), t)
        start = t
        while True:
            events = _pump(client, server, robot, t, link)
            done = [e for e in events if isinstance(e, Acked) and e.seq == seq]
            if done:
                acks.append(t - start)
                break
            t = max(t + 1e-4, min(client.next_timer(), link.next_due() or float("inf")))
    assert len(robot.executed) == n  # once each, whatever the copies
    return acks


def test_two_copies_keep_the_answer_near_one_round_trip_under_loss() -> None:
    """One copy: a lost command or answer waits for the timeout (about 10 % of commands
    at 5 % loss each way); two copies 10 ms apart: both copies, or both answers, must
    be lost for that (about 1 %)."""
    within = 0.05 + 0.01 + 0.002  # a round trip, the copy's gap, the step
    one = _ack_times(1, seed=3)
    two = _ack_times(2, seed=3)
    late_one = sum(a > within for a in one) / len(one)
    late_two = sum(a > within for a in two) / len(two)
    assert late_one > 0.05, late_one
    assert late_two <= 0.02, late_two


def test_network_config_carries_the_copies() -> None:
    cfg = NetworkConfig(command_copies=2, copy_gap_s=0.02)
    assert (cfg.command_copies, cfg.copy_gap_s) == (2, 0.02)
    with pytest.raises(ValueError):
        NetworkConfig(command_copies=0)
