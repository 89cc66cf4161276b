"""The pure protocol cores, wired in memory in virtual time (no sockets, no loop)."""

from __future__ import annotations

import pytest
from lossy import LossyLink
from robot_double import RecordingRobot
from telegrasp.protocol.client_core import (
    Acked,
    ClientCore,
    Completed,
    ExecutorBack,
    ExecutorLost,
    Lost,
    Refused,
    StateUpdate,
)
from telegrasp.protocol.commands import Axis, Grasp, Posture, Release, Stop, Translate
from telegrasp.protocol.envelope import Kind, Request, encode, parse_reply, split_mac
from telegrasp.protocol.server_core import Drop, Execute, Send, ServerCore
from telegrasp.protocol.state import RobotState

KEY = b"k" * 32
SID = "0123456789abcdef"


def _cmd(seq: int, body: str = "[O,T,x,50]", ep: str = "0", key=None) -> bytes:
    return encode(Request(Kind.CMD, SID, seq, ep, body), key)


def _hb(seq: int, ep: str = "0", key=None) -> bytes:
    return encode(Request(Kind.HB, SID, seq, ep), key)


def _reply(data: bytes):
    return parse_reply(split_mac(data)[0].decode())


class TestServerSequence:
    def test_new_duplicate_stale(self):
        core = ServerCore()
        st = RobotState()
        d = core.receive(_cmd(5), 0.0, st)
        assert isinstance(d, Execute) and d.seq == 5
        ack = core.executed(SID, 5, None, st)
        assert _reply(ack).kind is Kind.ACK
        dup = core.receive(_cmd(5), 0.1, RobotState(x_mm=50))
        assert isinstance(dup, Send) and dup.data == ack  # byte for byte, old state
        stale = core.receive(_cmd(4), 0.2, st)
        assert isinstance(stale, Send) and stale.reason == "STALE"
        assert isinstance(core.receive(_cmd(7), 0.3, st), Execute)  # gaps are allowed
        assert core.counters["duplicates"] == 1

    def test_bad_body_consumes_sequence_and_is_cached(self):
        core = ServerCore()
        d = core.receive(_cmd(1, "[O,T,x,500]"), 0.0, RobotState())
        assert isinstance(d, Send) and d.reason == "OUT_OF_RANGE"
        again = core.receive(_cmd(1, "[O,T,x,500]"), 0.1, RobotState())
        assert isinstance(again, Send) and again.data == d.data
        assert isinstance(core.receive(_cmd(2), 0.2, RobotState()), Execute)

    def test_sessions_are_independent(self):
        core = ServerCore()
        assert isinstance(core.receive(_cmd(3), 0.0, RobotState()), Execute)
        core.executed(SID, 3, None, RobotState())
        other = encode(Request(Kind.CMD, "f" * 16, 1, "0", "[S]"))
        assert isinstance(core.receive(other, 0.1, RobotState()), Execute)

    def test_lru_forgets_oldest(self):
        core = ServerCore(max_sessions=2)
        for i in range(3):
            sid = f"{i:016x}"
            core.receive(encode(Request(Kind.CMD, sid, 1, "0", "[S]")), 0.0, RobotState())
        assert core.counters["sessions_forgotten"] == 1

    def test_completion_is_reported_in_later_replies(self):
        core = ServerCore()
        core.receive(_cmd(1), 0.0, RobotState())
        core.executed(SID, 1, None, RobotState())
        done = _reply(core.completed(SID, 1, False, "GRASP_EMPTY", RobotState()))
        assert (done.kind, done.result) == (Kind.DONE, "GRASP_EMPTY")
        hba = core.receive(_hb(1), 0.1, RobotState())
        assert isinstance(hba, Send)
        assert (_reply(hba.data).done_seq, _reply(hba.data).done_result) == (1, "GRASP_EMPTY")


class TestServerAuth:
    def test_epoch_required_with_key(self):
        core = ServerCore(key=KEY, epoch="3fa9c01d")
        d = core.receive(_cmd(1, ep="0", key=KEY), 0.0, RobotState())
        assert isinstance(d, Send) and d.reason == "EPOCH"
        assert _reply(d.data).epoch == "3fa9c01d"
        assert isinstance(core.receive(_cmd(1, ep="3fa9c01d", key=KEY), 0.1, RobotState()), Execute)

    def test_replay_from_earlier_run_is_refused(self):
        old = ServerCore(key=KEY, epoch="11111111")
        recorded = _cmd(1, ep="11111111", key=KEY)
        assert isinstance(old.receive(recorded, 0.0, RobotState()), Execute)
        new = ServerCore(key=KEY, epoch="22222222")
        d = new.receive(recorded, 0.0, RobotState())
        assert isinstance(d, Send) and d.reason == "EPOCH"

    @pytest.mark.parametrize("wrong", [b"x" * 32, b"k" * 31 + b"K"])
    def test_wrong_key_dropped_and_counted(self, wrong):
        core = ServerCore(key=KEY, epoch="3fa9c01d")
        d = core.receive(_cmd(1, ep="3fa9c01d", key=wrong), 0.0, RobotState())
        assert isinstance(d, Drop) and d.reason == "AUTH"
        assert core.counters["dropped_AUTH"] == 1

    def test_tampered_body_dropped(self):
        core = ServerCore(key=KEY, epoch="3fa9c01d")
        good = _cmd(1, "[O,T,x,50]", ep="3fa9c01d", key=KEY)
        assert isinstance(core.receive(good.replace(b"x,50", b"x,90"), 0.0, RobotState()), Drop)

    def test_replies_are_signed(self):
        core = ServerCore(key=KEY, epoch="3fa9c01d")
        d = core.receive(_hb(1, "3fa9c01d", KEY), 0.0, RobotState())
        assert isinstance(d, Send)
        from telegrasp.protocol.envelope import verify

        assert verify(d.data, KEY) is not None


class TestWatchdog:
    def test_fires_once_after_silence_and_rearms(self):
        core = ServerCore(watchdog_s=1.0)
        assert not core.watchdog_due(100.0)  # nothing heard yet: nothing to hold
        core.receive(_hb(1), 0.0, RobotState())
        assert not core.watchdog_due(0.9)
        assert core.watchdog_due(1.0)
        assert not core.watchdog_due(2.0)
        core.receive(_hb(2), 2.5, RobotState())
        assert core.next_watchdog() == pytest.approx(3.5)
        assert core.watchdog_due(3.6)

    def test_stale_heartbeat_does_not_feed_it(self):
        core = ServerCore(watchdog_s=1.0)
        core.receive(_hb(5), 0.0, RobotState())
        assert isinstance(core.receive(_hb(5), 0.8, RobotState()), Drop)
        assert core.watchdog_due(1.0)

    def test_heartbeat_of_another_epoch_does_not_feed_it(self):
        core = ServerCore(key=KEY, epoch="3fa9c01d", watchdog_s=1.0)
        core.receive(_hb(1, "3fa9c01d", KEY), 0.0, RobotState())
        assert isinstance(core.receive(_hb(2, "99999999", KEY), 0.8, RobotState()), Send)
        assert core.watchdog_due(1.0)


def _pump(client: ClientCore, server: ServerCore, robot: RecordingRobot, t: float, link=None):
    """One step of a perfect (or lossy) in-memory wire; returns client events."""
    events = []
    out, ev = client.poll(t)
    events += ev
    to_server = list(out)
    for data in to_server:
        if link:
            link.send(data, "b", t)
            continue
        events += _serve(client, server, robot, data, t, None)
    if link:
        for dest, data in link.deliver(t):
            if dest == "b":
                _serve(client, server, robot, data, t, link)
            else:
                events += client.receive(data, t)
    return events


def _serve(client, server, robot, data, t, link):
    events = []
    d = server.receive(data, t, robot.state())
    replies = []
    if isinstance(d, Send):
        replies.append(d.data)
    elif isinstance(d, Execute):
        done = []
        refusal = robot.execute(d.command, done.append)
        replies.append(server.executed(d.sid, d.seq, refusal, robot.state()))
        for outcome in done:
            replies.append(
                server.completed(d.sid, d.seq, outcome.ok, outcome.reason, robot.state())
            )
    for r in replies:
        if link:
            link.send(r, "a", t)
        else:
            events += client.receive(r, t)
    return events


class TestClient:
    def test_round_trip_and_completion(self):
        client, server, robot = ClientCore(now=0.0), ServerCore(), RecordingRobot()
        seq, _ = client.submit(Translate(Axis.X, 50), 0.0)
        events = _pump(client, server, robot, 0.0)
        assert [type(e) for e in events if not isinstance(e, StateUpdate)] == [Acked, Completed]
        assert robot.executed == [Translate(Axis.X, 50)]
        assert client.idle and not client.awaiting_completion

    def test_retransmits_with_backoff_then_deadline(self):
        client = ClientCore(now=0.0)
        client.submit(Translate(Axis.Y, -50), 0.0)
        sends = []
        t = 0.0
        events = []
        while t < 1.5:
            out, ev = client.poll(t)
            sends += [t for d in out if b" CMD " in d]
            events += ev
            t = max(t + 1e-3, client.next_timer())
        gaps = [b - a for a, b in zip(sends, sends[1:], strict=False)]
        assert gaps[0] == pytest.approx(0.05, abs=2e-3)
        assert gaps[1] == pytest.approx(0.075, abs=2e-3)
        assert max(gaps) <= 0.2 + 2e-3
        assert any(isinstance(e, Lost) and e.reason == "DEADLINE" for e in events)
        assert any(isinstance(e, ExecutorLost) for e in events)

    def test_stop_supersedes(self):
        client = ClientCore(now=0.0)
        client.submit(Translate(Axis.X, 50), 0.0)
        client.poll(0.0)  # in flight now
        client.submit(Translate(Axis.X, 50), 0.0)
        _, events = client.submit(Stop(), 0.01)
        assert [e.reason for e in events] == ["SUPERSEDED", "SUPERSEDED"]
        out, _ = client.poll(0.01)
        assert any(b"body=[S]" in d for d in out)

    def test_refusal_is_reported(self):
        client, server = ClientCore(now=0.0), ServerCore()
        robot = RecordingRobot(refuse=lambda c: "WORKSPACE")
        client.submit(Translate(Axis.Z, -100), 0.0)
        events = _pump(client, server, robot, 0.0)
        assert any(isinstance(e, Refused) and e.reason == "WORKSPACE" for e in events)
        assert robot.executed == []

    def test_learns_epoch_and_resends_with_key(self):
        client, server, robot = ClientCore(now=0.0, key=KEY), ServerCore(key=KEY), RecordingRobot()
        client.submit(Grasp(Posture.PINCH, 1), 0.0)
        events = []
        for i in range(5):
            events += _pump(client, server, robot, i * 0.01)
        assert robot.executed == [Grasp(Posture.PINCH, 1)]
        assert client.epoch == server.epoch
        assert any(isinstance(e, Acked) for e in events)

    def test_lost_and_back_with_restart(self):
        client, robot = ClientCore(now=0.0), RecordingRobot()
        server = ServerCore(epoch="aaaaaaaa")
        _pump(client, server, robot, 0.0)
        assert client.epoch == "aaaaaaaa"
        _, events = client.poll(1.5)  # the executor went quiet
        assert any(isinstance(e, ExecutorLost) for e in events)
        server = ServerCore(epoch="bbbbbbbb")  # restarted
        t = 1.5
        events = []
        while not any(isinstance(e, ExecutorBack) for e in events):
            t = max(t + 1e-3, client.next_timer())
            events += _pump(client, server, robot, t)
        back = next(e for e in events if isinstance(e, ExecutorBack))
        assert back.restarted

    def test_lost_done_recovered_from_heartbeat(self):
        client, server, robot = ClientCore(now=0.0), ServerCore(), RecordingRobot()
        client.submit(Translate(Axis.X, 10), 0.0)
        out, _ = client.poll(0.0)
        cmd = next(d for d in out if b" CMD " in d)
        d = server.receive(cmd, 0.0, robot.state())
        assert isinstance(d, Execute)
        robot.execute(d.command, lambda o: None)
        events = client.receive(server.executed(d.sid, d.seq, None, robot.state()), 0.0)
        assert isinstance(events[0], Acked)
        server.completed(d.sid, d.seq, True, None, robot.state())  # this DONE is lost
        events = []
        t = 0.0
        while not any(isinstance(e, Completed) for e in events):
            t = max(t + 1e-3, client.next_timer())
            events += _pump(client, server, robot, t)
        assert t < 0.5
        assert next(e for e in events if isinstance(e, Completed)).ok


# net motion zero, so repeating the list stays inside the workspace
COMMANDS = [
    Translate(Axis.X, 50),
    Translate(Axis.Y, -50),
    Release(Posture.PARALLEL),
    Translate(Axis.Z, -50),
    Grasp(Posture.PARALLEL, 2),
    Translate(Axis.Z, 50),
    Translate(Axis.X, -50),
    Translate(Axis.Y, 50),
    Release(Posture.PARALLEL),
]


@pytest.mark.parametrize("seed", range(8))
def test_exactly_once_in_order_under_loss_dup_reorder(seed):
    """30 % loss, 30 % duplication, jitter 10x the latency: every command once, in order."""
    link = LossyLink(seed, loss=0.3, dup=0.3)
    client = ClientCore(now=0.0, command_deadline_s=30.0, lost_after_s=30.0)
    server, robot = ServerCore(), RecordingRobot()
    commands = COMMANDS * 6
    answered = []
    t = 0.0
    for cmd in commands:
        seq, _ = client.submit(cmd, t)
        while True:
            events = _pump(client, server, robot, t, link)
            answered += [e for e in events if isinstance(e, (Acked, Refused, Lost))]
            if answered and answered[-1].seq == seq:
                break
            nxt = [client.next_timer(), link.next_due() or float("inf")]
            t = max(t + 1e-4, min(nxt))
    assert all(isinstance(e, Acked) for e in answered)
    assert [e.seq for e in answered] == list(range(1, len(commands) + 1))
    assert robot.executed == commands
    assert link.stats["lost"] > 0 and link.stats["duplicated"] > 0
