"""Recorded datagrams replayed at both ends of the command link (pure cores, virtual time).

An attacker on the network can record every signed datagram and send it again
at will, from any address; it cannot forge new ones.  What that must not buy:

- the executor: a command executed twice (by evicting its session's sequence
  state with replayed first contacts, or with enough real sessions), state
  kept for datagrams that cannot be executed, or replies larger than what
  the replays cost (a reflector);
- the commander: a dead executor that looks alive, or an executor restart
  that did not happen, from replies that answer nothing it sent.
"""

from __future__ import annotations

from dataclasses import replace

from robot_double import RecordingRobot
from telegrasp.protocol.client_core import ClientCore, ExecutorBack, ExecutorLost, StateUpdate
from telegrasp.protocol.commands import Axis, Translate
from telegrasp.protocol.envelope import Kind, Request, encode, parse_reply, split_mac
from telegrasp.protocol.server_core import (
    ALLOWANCE_BYTES,
    REFILL_BYTES_PER_S,
    Drop,
    Execute,
    Send,
    ServerCore,
)
from telegrasp.protocol.state import Marker, RobotState

KEY = b"replay-test-key-0123456789abcdef"
EPOCH = "3fa9c01d"
LIVE = "0123456789abcdef"
# what a PyBullet executor in the autonomous mode reports in every reply
BUSY_TABLE = RobotState(
    objects=tuple(Marker(i, 100 + 30 * i, 200, 10 * i - 150, 40) for i in range(1, 9)),
    boxes=(Marker(1, 520, 140, 200, 200), Marker(2, 470, 330, 200, -200)),
)


def _sid(i: int) -> str:
    return f"{i:016x}"


def _cmd(sid: str, seq: int, ep: str, body: str = "[O,T,x,30]", key: bytes | None = KEY) -> bytes:
    return encode(Request(Kind.CMD, sid, seq, ep, body), key)


def _hb(sid: str, seq: int, ep: str, key: bytes | None = KEY) -> bytes:
    return encode(Request(Kind.HB, sid, seq, ep), key)


def _reply(data: bytes):
    return parse_reply(split_mac(data)[0].decode())


def _run(core: ServerCore, robot: RecordingRobot, data: bytes, now: float) -> Send | Drop | None:
    """Feed one datagram; an Execute goes to the robot and comes back as its reply."""
    d = core.receive(data, now, robot.state())
    if isinstance(d, Execute):
        refusal = robot.execute(d.command, lambda outcome: None)
        return Send(core.executed(d.sid, d.seq, refusal, robot.state()))
    return d


def _live_session(core: ServerCore, robot: RecordingRobot) -> bytes:
    """A commander of this run: first contact, then [O,T,x,30] executed; the command's bytes."""
    first = _run(core, robot, _hb(LIVE, 1, "0"), 0.0)
    assert isinstance(first, Send) and _reply(first.data).epoch == EPOCH
    cmd = _cmd(LIVE, 1, EPOCH)
    assert isinstance(_run(core, robot, cmd, 0.1), Send)
    assert robot.executed == [Translate(Axis.X, 30)]
    return cmd


class TestEviction:
    def test_replayed_first_contacts_do_not_evict_a_live_session(self):
        """~1100 recorded ep=0 heartbeats of past commanders, then the live command again."""
        core, robot = ServerCore(key=KEY, epoch=EPOCH), RecordingRobot()
        recorded = _live_session(core, robot)
        for i in range(1, 1101):  # every past commander's first heartbeat is signed with ep=0
            core.receive(_hb(_sid(i), 1, "0"), 1.0 + i * 1e-4, robot.state())
            core.receive(_cmd(_sid(i), 1, "0"), 1.0 + i * 1e-4, robot.state())
        d = _run(core, robot, recorded, 2.0)
        assert robot.executed == [Translate(Axis.X, 30)], "the replayed command moved the arm"
        assert not isinstance(d, Execute)
        assert core.counters["sessions_forgotten"] == 0

    def test_old_epochs_and_bad_tags_create_no_session(self):
        core, robot = ServerCore(key=KEY, epoch=EPOCH, max_sessions=2), RecordingRobot()
        recorded = _live_session(core, robot)
        for i in range(1, 200):
            sid = _sid(i)
            for data in (_hb(sid, 5, "11111111"), _cmd(sid, 5, "11111111"),
                         _cmd(sid, 5, EPOCH, key=b"x" * 32), _cmd(sid, 5, EPOCH, key=None)):
                core.receive(data, 1.0, robot.state())
        # the live session still holds its place: its retransmission gets the cached reply
        dup = core.receive(recorded, 2.0, robot.state())
        assert isinstance(dup, Send) and _reply(dup.data).kind is Kind.ACK
        assert robot.executed == [Translate(Axis.X, 30)]

    def test_stale_datagrams_do_not_refresh_a_session(self):
        """Replays of session A keep it no younger than B: a new session retires A, not B."""
        core, robot = ServerCore(key=KEY, epoch=EPOCH, max_sessions=2), RecordingRobot()
        a, b = _sid(0xA), _sid(0xB)
        for sid in (a, b):
            _run(core, robot, _cmd(sid, 1, EPOCH), 0.0)
            _run(core, robot, _cmd(sid, 2, EPOCH), 0.0)
            _run(core, robot, _hb(sid, 1, EPOCH), 0.0)
        a_old, a_last = _cmd(a, 1, EPOCH), _cmd(a, 2, EPOCH)
        for _ in range(50):  # a stale command, a duplicate, stale heartbeats
            for data in (a_old, a_last, _hb(a, 1, EPOCH)):
                core.receive(data, 1.0, robot.state())
        _run(core, robot, _cmd(_sid(0xC), 1, EPOCH), 1.5)  # one session too many
        b_dup = core.receive(_cmd(b, 2, EPOCH), 2.0, robot.state())
        assert isinstance(b_dup, Send), "B, the more recently used, lost its place"
        assert not isinstance(core.receive(a_last, 2.0, robot.state()), Execute)
        assert len(robot.executed) == 5

    def test_eviction_by_real_sessions_refuses_rather_than_forgets(self):
        """More sessions of this run than the tables hold: no old command runs again."""
        core = ServerCore(key=KEY, epoch=EPOCH, max_sessions=4, max_marks=8)
        robot = RecordingRobot()
        recorded = _live_session(core, robot)
        refused = 0
        for i in range(1, 41):
            d = _run(core, robot, _cmd(_sid(i), 1, EPOCH, "[S]"), 1.0 + i * 0.01)
            if isinstance(d, Send) and _reply(d.data).result == "TOO_MANY_SESSIONS":
                refused += 1
        assert refused > 0  # the tables filled up and new sessions were turned away
        assert not isinstance(core.receive(recorded, 2.0, robot.state()), Execute)
        assert robot.executed.count(Translate(Axis.X, 30)) == 1
        # the live commander itself carries on, its sequence state intact
        assert isinstance(core.receive(_cmd(LIVE, 2, EPOCH, "[O,T,y,10]"), 2.1, robot.state()),
                          Execute)
        assert not isinstance(core.receive(_cmd(LIVE, 1, EPOCH), 2.2, robot.state()), Execute)

    def test_unkeyed_executor_still_forgets_the_oldest(self):
        """Without a key anyone can forge any command: remembering buys nothing, so the
        LRU forgets as before (and nobody can lock new commanders out)."""
        core = ServerCore(max_sessions=2)
        for i in range(50):
            d = core.receive(_cmd(_sid(i), 1, "0", "[S]", key=None), 0.0, RobotState())
            assert isinstance(d, Execute)
        assert core.counters["sessions_forgotten"] == 48


class TestRefusalSize:
    def test_replayed_commands_and_heartbeats_are_no_amplifier(self):
        """Stale-epoch replays (124-byte commands, first-contact heartbeats): the replies
        sent back weigh no more than the replays plus a small fixed allowance."""
        core = ServerCore(key=KEY, epoch=EPOCH)
        sent = received = 0
        answered = 0
        for i in range(1100):
            for data in (_cmd(_sid(i), 1, "0"), _hb(_sid(i), 1, "0"), _cmd(_sid(i), 2, "77777777")):
                sent += len(data)
                d = core.receive(data, i * 1e-3, BUSY_TABLE)
                if isinstance(d, Send):
                    answered += 1
                    received += len(d.data)
                    if _reply(d.data).kind is Kind.NAK:  # refusals are minimal
                        assert b" obj=" not in d.data and b" box=" not in d.data
                        assert len(d.data) <= 2 * len(data)
        assert answered > 1000  # first contacts are still answered, most of them
        assert received <= sent + ALLOWANCE_BYTES + REFILL_BYTES_PER_S * 1.1, (received, sent)

    def test_a_first_contact_is_answered_with_the_markers(self):
        """A commander that just arrived builds its selection screen from the first answer:
        without markers it would take the executor for one without perception."""
        core = ServerCore(key=KEY, epoch=EPOCH)
        d = core.receive(_hb(_sid(1), 1, "0"), 0.0, BUSY_TABLE)
        assert isinstance(d, Send)
        reply = _reply(d.data)
        assert reply.kind is Kind.HBA and reply.epoch == EPOCH
        assert reply.state.objects and reply.state.boxes
        assert core.next_watchdog() is None  # and it fed no watchdog

    def test_unkeyed_garbage_is_no_amplifier(self):
        core = ServerCore()
        sent = received = 0
        for i in range(5000):
            data = bytes([0x41 + i % 26])
            sent += len(data)
            d = core.receive(data, i * 1e-4, BUSY_TABLE)
            if isinstance(d, Send):
                received += len(d.data)
                assert b" obj=" not in d.data
        assert received <= sent + ALLOWANCE_BYTES + REFILL_BYTES_PER_S * 0.5, (received, sent)
        # a person typing at the executor still gets an answer
        later = core.receive(b"hello\n", 10.0, BUSY_TABLE)
        assert isinstance(later, Send) and _reply(later.data).result == "MALFORMED"

    def test_keyed_stale_command_is_dropped(self):
        core, robot = ServerCore(key=KEY, epoch=EPOCH), RecordingRobot()
        _run(core, robot, _cmd(LIVE, 1, EPOCH), 0.0)
        _run(core, robot, _cmd(LIVE, 2, EPOCH, "[O,T,y,10]"), 0.1)
        d = core.receive(_cmd(LIVE, 1, EPOCH), 0.2, robot.state())
        assert isinstance(d, Drop) and d.reason == "STALE"

    def test_first_contact_is_answered_with_the_epoch(self):
        core = ServerCore(key=KEY, epoch=EPOCH)
        d = core.receive(_hb(LIVE, 1, "0"), 0.0, BUSY_TABLE)
        assert isinstance(d, Send)
        rep = _reply(d.data)
        assert (rep.kind, rep.seq, rep.epoch) == (Kind.HBA, 1, EPOCH)
        # and no watchdog was armed by it: nothing executable has arrived yet
        assert core.next_watchdog() is None


# -- commander side -----------------------------------------------------------------------


def _connect(client: ClientCore, server: ServerCore, t_end: float, t: float = 0.0) -> list[bytes]:
    """Run a healthy link until ``t_end``; returns every reply the executor sent."""
    replies = []
    robot = RecordingRobot()
    while t < t_end:
        out, _ = client.poll(t)
        for data in out:
            d = _run(server, robot, data, t)
            if isinstance(d, Send):
                replies.append(d.data)
                client.receive(d.data, t)
        t = max(t + 1e-3, client.next_timer())
    return replies


class TestClientFreshness:
    def test_replayed_heartbeat_answer_does_not_keep_a_dead_executor_alive(self):
        client = ClientCore(now=0.0, key=KEY, sid=LIVE, lost_after_s=1.0)
        server = ServerCore(key=KEY, epoch=EPOCH)
        replies = _connect(client, server, 2.0)
        recorded = [r for r in replies if _reply(r).kind is Kind.HBA][-1]
        assert not client.lost
        dead_at = 2.0  # the executor dies; its recorded answer is replayed every 0.1 s
        events = []
        lost_at = None
        t = dead_at
        while t < dead_at + 10.0:
            out, ev = client.poll(t)
            events += ev
            if lost_at is None and any(isinstance(e, ExecutorLost) for e in ev):
                lost_at = t
            events += client.receive(recorded, t)
            t = round(t + 0.1, 6)
        assert lost_at is not None, "a replayed answer kept the dead executor alive"
        assert lost_at <= dead_at + client.lost_after_s + 0.25
        assert not any(isinstance(e, (ExecutorBack, StateUpdate)) for e in events)
        assert client.lost

    def test_a_held_back_answer_buys_no_more_than_its_heartbeat(self):
        """Someone on the path withholds the answer to the last heartbeat before the
        executor dies and hands it over late: liveness counts from when that heartbeat
        was sent, not from when its answer arrived."""
        client = ClientCore(now=0.0, key=KEY, sid=LIVE, lost_after_s=1.0)
        server = ServerCore(key=KEY, epoch=EPOCH)
        _connect(client, server, 2.0)
        sent_at, hb = 2.0, b""
        while not hb:  # the last heartbeat the executor answers
            sent_at = max(sent_at, client.next_timer())
            hb = next((d for d in client.poll(sent_at)[0] if b" HB " in d), b"")
        held = server.receive(hb, sent_at, RobotState())
        assert isinstance(held, Send)
        lost_at = None
        t = sent_at
        while t < sent_at + 3.0 and lost_at is None:  # the executor is dead from now on
            t = round(t + 0.05, 6)
            _, events = client.poll(t)
            if t >= sent_at + 0.5 and held is not None:
                events += client.receive(held.data, t)
                held = None
            if any(isinstance(e, ExecutorLost) for e in events):
                lost_at = t
        assert lost_at is not None
        assert lost_at <= sent_at + client.lost_after_s + 0.1, (lost_at, sent_at)

    def test_reply_from_an_earlier_executor_run_is_no_restart(self):
        client = ClientCore(now=0.0, key=KEY, sid=LIVE)
        old = _connect(client, ServerCore(key=KEY, epoch="11111111"), 1.0)
        client2 = ClientCore(now=0.0, key=KEY, sid=LIVE)
        _connect(client2, ServerCore(key=KEY, epoch="22222222"), 1.0)
        # the same session id cannot meet an earlier run's replies except when it spans
        # a restart; replay the first run's answers to the client of the second
        for data in old:
            assert client2.receive(data, 1.0) == []
        assert client2.epoch == "22222222"

    def test_each_heartbeat_is_answered_once(self):
        client = ClientCore(now=0.0, key=KEY, sid=LIVE)
        server = ServerCore(key=KEY, epoch=EPOCH)
        replies = _connect(client, server, 1.0)
        last = replies[-1]
        assert client.receive(last, 1.0) == []  # the very datagram again
        assert client.counters["dropped_unsolicited"] >= 1

    def test_a_refusal_without_markers_keeps_the_known_markers(self):
        """Stateless answers carry no markers; they must not make the commander believe
        the executor lost its autonomous mode."""
        client = ClientCore(now=0.0, key=KEY, sid=LIVE)
        server = ServerCore(key=KEY, epoch=EPOCH)
        robot = RecordingRobot()
        robot._state = BUSY_TABLE
        t = 0.0
        while t < 1.0:
            out, _ = client.poll(t)
            for data in out:
                d = _run(server, robot, data, t)
                if isinstance(d, Send):
                    client.receive(d.data, t)
            t = max(t + 1e-3, client.next_timer())
        assert client.state is not None and client.state.objects == BUSY_TABLE.objects
        # a reply without markers, answering the client's next heartbeat
        out, _ = client.poll(t)
        hb = next(d for d in out if b" HB " in d)
        seq = int(hb.split(b" seq=")[1].split(b" ")[0])
        from telegrasp.protocol.envelope import Reply

        bare = encode(Reply(Kind.HBA, LIVE, seq, EPOCH, replace(BUSY_TABLE, objects=None,
                                                                  boxes=None)), KEY)
        client.receive(bare, t)
        assert client.state.objects == BUSY_TABLE.objects
        assert client.state.boxes == BUSY_TABLE.boxes


class TestFloodFromElsewhere:
    """A flood of replays from one address drains only that address's reply budget."""

    FLOODER, COMMANDER = "203.0.113.9", "198.51.100.7"

    def _flood(self, core: ServerCore, t0: float, t1: float, rate: float = 400.0,
               own: dict[float, bytes] | None = None) -> list[Send | Drop | Execute]:
        """Replayed first contacts at ``rate`` from ``t0`` to ``t1``; the commander's own
        datagrams ``own`` (time -> bytes) go in between; their decisions, in order."""
        own, theirs, i = dict(own or {}), [], 0
        while t0 + i / rate < t1:
            now = t0 + i / rate
            for at in sorted(t for t in own if t <= now):
                theirs.append(core.receive(own.pop(at), at, BUSY_TABLE, self.COMMANDER))
            core.receive(_hb(_sid(1000 + i % 1100), 1, "0"), now, BUSY_TABLE, self.FLOODER)
            i += 1
        return theirs

    def test_a_new_commander_is_still_answered_during_a_flood(self):
        core = ServerCore(key=KEY, epoch=EPOCH)
        # commanders that just started say hello (each until it hears the epoch)
        hellos = {1.0 + 0.5 * k + 0.0007 * k: _hb(_sid(k), 1, "0") for k in range(5)}
        decisions = self._flood(core, 0.0, 4.0, own=hellos)
        assert len(decisions) == 5
        for d in decisions:
            assert isinstance(d, Send), d
            assert _reply(d.data).epoch == EPOCH and _reply(d.data).state.boxes
        assert core.counters["unanswered"] > 500  # the flood itself mostly is not

    def test_a_live_commanders_retransmissions_are_still_answered_during_a_flood(self):
        core, robot = ServerCore(key=KEY, epoch=EPOCH), RecordingRobot()
        first = core.receive(_hb(LIVE, 1, "0"), 0.0, BUSY_TABLE, self.COMMANDER)
        assert isinstance(first, Send)
        cmd = _cmd(LIVE, 1, EPOCH)
        d = core.receive(cmd, 0.1, BUSY_TABLE, self.COMMANDER)
        assert isinstance(d, Execute)
        ack = core.executed(d.sid, d.seq, robot.execute(d.command, lambda o: None), BUSY_TABLE)
        # the ACK was lost on the way: the commander sends the command again, 5 times
        again = {2.0 + 0.1 * k + 0.0003 * k: cmd for k in range(5)}
        decisions = self._flood(core, 0.2, 3.0, own=again)
        assert [isinstance(d, Send) and d.data == ack for d in decisions] == [True] * 5
        assert robot.executed == [Translate(Axis.X, 30)]
