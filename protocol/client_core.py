"""The commander side of the command link, pure: commands and ``now`` in, datagrams and events out.

:class:`ClientCore` sends one command at a time (stop-and-wait): a command is
retransmitted with back-off until the executor acknowledges or refuses it, or
until its deadline passes; only then does the next queued command go out.
This keeps the executor's "higher sequence number wins" rule exactly-once and
in order under loss, duplication and reordering.  ``Stop`` is the exception:
it jumps the queue at once and supersedes whatever was in flight or queued.

Heartbeats go out every ``heartbeat_s`` and feed the executor's watchdog; their
answers carry the robot state, and the last completed command, so a lost
``DONE`` is recovered.  No valid reply for ``lost_after_s`` reports the
executor lost; the next valid reply reports it back.  :attr:`ClientCore.heartbeats`
keeps the gaps between the heartbeats sent (:class:`HeartbeatGaps`): a starved
event loop shows there as gaps longer than ``heartbeat_s``, before the
executor's watchdog sees them.

A reply is valid only when it answers something this session sent and still
waits for (PROTOCOL.md §6): a heartbeat sent within ``lost_after_s`` and not
answered yet, the command in flight, or a command awaiting its ``DONE``.  A
recorded reply replayed by someone on the network answers none of these, so
it can neither keep a dead executor looking alive nor fake a restart.

Across a wide-area link two things keep a command's answer near one round
trip (PROTOCOL.md §5): the retransmission timeout follows the path's round
trip, measured on the heartbeats (:class:`RoundTrip`, RFC 6298's smoothed
estimate; never below ``retransmit_initial_s`` nor above half the command's
deadline, so a command normally gets a second transmission before its deadline),
and with ``command_copies`` > 1 each transmission of a command goes out that many
times, ``copy_gap_s`` apart, so one lost datagram (or one lost answer: the executor answers every
copy that arrives after its verdict with the same cached reply) costs nothing.

The asyncio shell calls :meth:`ClientCore.poll` at :meth:`ClientCore.next_timer`
and after every :meth:`receive` / :meth:`submit`.
"""

from __future__ import annotations

import secrets
from collections import OrderedDict, deque
from dataclasses import dataclass, field, replace
from typing import Final, Union

from telegrasp.protocol.clock_sync import ClockOffset
from telegrasp.protocol.commands import Command, Stop
from telegrasp.protocol.envelope import (
    Counters,
    Kind,
    Reply,
    Request,
    WireError,
    check_text,
    encode,
    parse_reply,
    split_mac,
    verify,
)
from telegrasp.protocol.state import RobotState


@dataclass(frozen=True, slots=True)
class Acked:
    """The executor accepted command ``seq``; its motion has begun."""

    seq: int
    command: Command
    state: RobotState
    rtt_s: float


@dataclass(frozen=True, slots=True)
class Refused:
    """The executor refused command ``seq`` with ``reason``; the robot did not move for it."""

    seq: int
    command: Command
    reason: str
    state: RobotState


@dataclass(frozen=True, slots=True)
class Completed:
    """The motion of command ``seq`` ended (``ok``, or failed with ``reason``)."""

    seq: int
    command: Command
    ok: bool
    reason: str | None
    state: RobotState


@dataclass(frozen=True, slots=True)
class Lost:
    """No answer to command ``seq`` before its deadline (or superseded by a stop)."""

    seq: int
    command: Command
    reason: str  # "DEADLINE" or "SUPERSEDED"


@dataclass(frozen=True, slots=True)
class ExecutorLost:
    """No valid reply for ``lost_after_s``: say so, send no new commands meanwhile."""

    silent_s: float


@dataclass(frozen=True, slots=True)
class ExecutorBack:
    """A valid reply arrived after :class:`ExecutorLost`; ``restarted`` if its epoch changed."""

    restarted: bool


@dataclass(frozen=True, slots=True)
class StateUpdate:
    """The robot state from a heartbeat answer."""

    state: RobotState


Event = Union[Acked, Refused, Completed, Lost, ExecutorLost, ExecutorBack, StateUpdate]

#: Most heartbeats waiting for an answer at once (a bound on memory whatever the timings).
MAX_OUTSTANDING_HEARTBEATS: Final[int] = 256
#: Heartbeat gaps :class:`HeartbeatGaps` keeps by default (13.6 min at the default 5 Hz).
HEARTBEAT_GAPS_KEPT: Final[int] = 4096


class HeartbeatGaps:
    """The time between consecutive heartbeats sent, on the core's clock (``now``), s.

    Bounded and cheap whatever the session's length: the newest ``kept`` gaps
    in a ring (for percentiles), and over the whole session the count of gaps
    and the largest one.  The first heartbeat opens the record; each later one
    adds the gap since the one before.

    Parameters
    ----------
    kept : int
        How many of the newest gaps :meth:`gaps` returns (>= 1).
    """

    __slots__ = ("_ring", "count", "max_s", "max_at", "last_sent")

    def __init__(self, kept: int = HEARTBEAT_GAPS_KEPT) -> None:
        if kept < 1:
            raise ValueError(f"kept must be >= 1, got {kept}")
        self._ring: deque[float] = deque(maxlen=kept)
        #: Gaps recorded since the start (heartbeats sent less one).
        self.count = 0
        #: The largest gap since the start, s (0.0 before the second heartbeat).
        self.max_s = 0.0
        #: When the heartbeat that ended the largest gap went out, s (None: no gap yet).
        self.max_at: float | None = None
        #: When the latest heartbeat went out, s (None before the first).
        self.last_sent: float | None = None

    @property
    def kept(self) -> int:
        """How many of the newest gaps are kept."""
        maxlen = self._ring.maxlen
        assert maxlen is not None
        return maxlen

    def sent(self, now: float) -> None:
        """A heartbeat went out at ``now``."""
        if self.last_sent is not None:
            gap = now - self.last_sent
            self._ring.append(gap)
            self.count += 1
            if self.max_at is None or gap > self.max_s:
                self.max_s, self.max_at = gap, now
        self.last_sent = now

    def gaps(self) -> list[float]:
        """The newest gaps (at most :attr:`kept`), oldest first, s."""
        return list(self._ring)

    def __repr__(self) -> str:
        return f"HeartbeatGaps(count={self.count}, max_s={self.max_s:.4f}, kept={self.kept})"


class RoundTrip:
    """The link's round-trip time from heartbeat exchanges (RFC 6298 §2).

    Heartbeats are never retransmitted, so every answer is a clean sample
    (Karn's rule holds by construction).  :meth:`rto` is ``srtt + 4 rttvar``
    between a floor and a ceiling; the floor before the first sample.
    """

    ALPHA: Final = 0.125
    BETA: Final = 0.25

    def __init__(self) -> None:
        self.srtt: float | None = None
        self.rttvar = 0.0
        self.samples = 0

    def add(self, rtt: float) -> None:
        """One round-trip sample, s."""
        self.samples += 1
        if self.srtt is None:
            self.srtt, self.rttvar = rtt, rtt / 2
            return
        self.rttvar = (1 - self.BETA) * self.rttvar + self.BETA * abs(self.srtt - rtt)
        self.srtt = (1 - self.ALPHA) * self.srtt + self.ALPHA * rtt

    def rto(self, floor: float, ceiling: float = float("inf")) -> float:
        """The retransmission timeout for this path, s: ``floor`` before any sample,
        never below ``floor`` nor above ``ceiling`` (when the two cross, ``floor``)."""
        if self.srtt is None:
            return floor
        return max(floor, min(ceiling, self.srtt + 4 * self.rttvar))


@dataclass
class _InFlight:
    seq: int
    command: Command
    first_sent: float
    next_send: float
    rto: float
    epoch_retries: int = 0
    #: When the remaining copies of the last transmission go out.
    copies_at: list[float] = field(default_factory=list)


@dataclass
class ClientCore:
    """Retransmission, heartbeat and liveness state of one commander session.

    Parameters
    ----------
    now : float
        The creation time (monotonic seconds); all other methods take ``now`` too.
    key : bytes or None
        Pre-shared HMAC key; replies that are not validly signed are dropped.
    heartbeat_s, retransmit_initial_s, retransmit_max_s, command_deadline_s, lost_after_s : float
        Timings in seconds, as in :class:`telegrasp.protocol.config.NetworkConfig`.
        The first retransmission timeout is the measured path's (:attr:`rtt`), at
        least ``retransmit_initial_s`` and at most half of ``command_deadline_s``
        (one spike of round trip, seconds long, must not leave a command a single
        transmission before its deadline); the back-off stops at ``retransmit_max_s``
        or that first timeout, whichever is larger.
    command_copies, copy_gap_s : int, float
        Datagrams per transmission of a command, and the time between them, s.
    sid : str
        This session's id (16 hex digits), random by default.
    heartbeats : HeartbeatGaps
        The gaps between the heartbeats this core has sent (filled by :meth:`poll`).
    clock : ClockOffset
        The executor's wall-clock offset from the heartbeat exchanges (§6.1), when
        :meth:`poll` and :meth:`receive` are given this host's wall clock.
    """

    now: float
    key: bytes | None = None
    heartbeat_s: float = 0.2
    retransmit_initial_s: float = 0.05
    retransmit_max_s: float = 0.2
    command_deadline_s: float = 1.0
    lost_after_s: float = 1.0
    command_copies: int = 1
    copy_gap_s: float = 0.01
    sid: str = field(default_factory=lambda: secrets.token_hex(8))
    counters: Counters = field(default_factory=Counters)
    epoch: str = "0"
    state: RobotState | None = None
    lost: bool = False
    heartbeats: HeartbeatGaps = field(default_factory=HeartbeatGaps)
    clock: ClockOffset = field(default_factory=ClockOffset)
    rtt: RoundTrip = field(default_factory=RoundTrip)

    def __post_init__(self) -> None:
        self._seq = 0
        self._hb_seq = 0
        self._queue: deque[tuple[int, Command]] = deque()
        self._in_flight: _InFlight | None = None
        self._awaiting_done: dict[int, Command] = {}
        self._last_rx: float | None = None
        self._started = self.now
        self._next_hb = self.now
        # heartbeats sent and not answered yet: seq -> when sent
        self._hb_out: OrderedDict[int, float] = OrderedDict()
        # the same heartbeats' wall-clock send times, when the shell gives them
        self._hb_wall: dict[int, float] = {}

    # -- API ----------------------------------------------------------------------
    def submit(self, command: Command, now: float) -> tuple[int, list[Event]]:
        """Queue ``command``; returns its sequence number and any events.

        ``Stop`` supersedes what is in flight or queued (each reported
        :class:`Lost` with reason ``SUPERSEDED``) and goes out first.
        """
        self._seq += 1
        events: list[Event] = []
        if isinstance(command, Stop):
            if self._in_flight is not None:
                events.append(Lost(self._in_flight.seq, self._in_flight.command, "SUPERSEDED"))
                self._in_flight = None
            events.extend(Lost(s, c, "SUPERSEDED") for s, c in self._queue)
            self._queue.clear()
        self._queue.append((self._seq, command))
        return self._seq, events

    @property
    def next_seq(self) -> int:
        """The sequence number the next :meth:`submit` will assign."""
        return self._seq + 1

    @property
    def idle(self) -> bool:
        """Nothing queued or waiting for an acknowledgement."""
        return self._in_flight is None and not self._queue

    @property
    def awaiting_completion(self) -> dict[int, Command]:
        """Acknowledged commands whose motion has not been reported ended."""
        return dict(self._awaiting_done)

    def receive(self, data: bytes, now: float, wall: float | None = None) -> list[Event]:
        """Handle one datagram from the executor (``wall``: this host's wall clock, s,
        for the clock offset)."""
        self.counters.inc("received")
        try:
            text = check_text(data)
            raw = text.encode("ascii")
            if self.key is not None:
                signed = verify(raw, self.key)
                if signed is None:
                    self.counters.inc("dropped_auth")
                    return []
                text = signed.decode("ascii")
            elif split_mac(raw)[1] is not None:
                self.counters.inc("dropped_signed_without_key")
                return []
            reply = parse_reply(text)
        except WireError:
            self.counters.inc("dropped_malformed")
            return []
        if reply.sid != self.sid:
            self.counters.inc("dropped_foreign")
            return []
        sent_wall = self._hb_wall.pop(reply.seq, None) \
            if reply.kind is Kind.HBA and reply.seq is not None else None
        alive_at = self._answers(reply, now)
        if alive_at is not None and sent_wall is not None and wall is not None \
                and reply.clock_us is not None:
            self.clock.add(sent_wall, reply.clock_us[0] / 1e6, reply.clock_us[1] / 1e6, wall)
        if alive_at is None:
            self.counters.inc("dropped_unsolicited")
            return []
        events: list[Event] = []
        restarted = self.epoch not in ("0", reply.epoch)
        s = reply.state
        if s.objects is None and s.boxes is None and self.state is not None and not restarted:
            # a refusal or a first-contact answer leaves the markers out to stay
            # small; the executor's last report of them still stands
            reply = replace(reply, state=replace(
                s, objects=self.state.objects, boxes=self.state.boxes
            ))
        if reply.epoch != self.epoch:
            if restarted:
                # the executor restarted: motions it was running are gone
                events.extend(
                    Completed(s, c, False, "EXECUTOR_RESTARTED", reply.state)
                    for s, c in sorted(self._awaiting_done.items())
                )
                self._awaiting_done.clear()
            self.epoch = reply.epoch
        self._last_rx = alive_at if self._last_rx is None else max(self._last_rx, alive_at)
        self.state = reply.state
        if self.lost:
            self.lost = False
            events.append(ExecutorBack(restarted))
        events.extend(self._handle(reply, now))
        events.extend(self._recover_done(reply))
        return events

    def poll(self, now: float, wall: float | None = None) -> tuple[list[bytes], list[Event]]:
        """Datagrams to send now and events that time produced (``wall``: this host's
        wall clock, s, for the clock offset)."""
        out: list[bytes] = []
        events: list[Event] = []
        silent_since = self._last_rx if self._last_rx is not None else self._started
        if not self.lost and now - silent_since >= self.lost_after_s:
            self.lost = True
            events.append(ExecutorLost(now - silent_since))
        flight = self._in_flight
        if flight is not None and now - flight.first_sent >= self.command_deadline_s:
            events.append(Lost(flight.seq, flight.command, "DEADLINE"))
            self.counters.inc("commands_lost")
            self._in_flight = flight = None
        if flight is None and self._queue:
            seq, command = self._queue.popleft()
            rto = self.rtt.rto(self.retransmit_initial_s, self.command_deadline_s / 2)
            flight = self._in_flight = _InFlight(seq, command, now, now, rto)
        if flight is not None and now >= flight.next_send:
            out.append(self._encode_command(flight))
            if flight.next_send > flight.first_sent:
                self.counters.inc("retransmits")
            flight.copies_at = [now + k * self.copy_gap_s for k in range(1, self.command_copies)]
            flight.next_send = now + flight.rto
            flight.rto = min(flight.rto * 1.5, max(self.retransmit_max_s, flight.rto))
        if flight is not None and flight.copies_at and now >= flight.copies_at[0]:
            flight.copies_at.pop(0)
            out.append(self._encode_command(flight))
            self.counters.inc("command_copies")
        if now >= self._next_hb:
            self._hb_seq += 1
            out.append(encode(Request(Kind.HB, self.sid, self._hb_seq, self.epoch), self.key))
            self._next_hb = now + self.heartbeat_s
            self._hb_out[self._hb_seq] = now
            if wall is not None:
                self._hb_wall[self._hb_seq] = wall
            self.heartbeats.sent(now)
            while self._hb_out and (
                len(self._hb_out) > MAX_OUTSTANDING_HEARTBEATS
                or now - next(iter(self._hb_out.values())) > self.lost_after_s
            ):
                self._hb_out.popitem(last=False)
            if len(self._hb_wall) > len(self._hb_out):  # forget the unanswered ones
                self._hb_wall = {k: v for k, v in self._hb_wall.items() if k in self._hb_out}
        self.counters.inc("sent", len(out))
        return out, events

    def next_timer(self) -> float:
        """The latest time by which :meth:`poll` must be called again."""
        times = [self._next_hb]
        if not self.lost:
            times.append(
                (self._last_rx if self._last_rx is not None else self._started) + self.lost_after_s
            )
        if self._in_flight is not None:
            times.append(self._in_flight.next_send)
            times.extend(self._in_flight.copies_at[:1])
            times.append(self._in_flight.first_sent + self.command_deadline_s)
        elif self._queue:
            return float("-inf")
        return min(times)

    # -- internals ----------------------------------------------------------------
    def _answers(self, reply: Reply, now: float) -> float | None:
        """When the executor was last known alive, if ``reply`` answers something this
        session sent and still waits for; ``None`` when it answers nothing.

        For a heartbeat answer that is when the heartbeat was sent, not ``now``:
        an answer held back on the way (and released after the executor died)
        then buys no more than the answer's own heartbeat did.
        """
        if reply.seq is None:
            return None
        if reply.kind is Kind.HBA:
            sent = self._hb_out.pop(reply.seq, None)  # each heartbeat is answered once
            if sent is None or now - sent > self.lost_after_s:
                return None
            self.rtt.add(now - sent)
            return sent
        if reply.kind is Kind.DONE:
            return now if reply.seq in self._awaiting_done else None
        flight = self._in_flight
        if flight is None or reply.seq != flight.seq:
            self.counters.inc("late_replies")
            return None
        return now if now - flight.first_sent <= self.command_deadline_s else None

    def _encode_command(self, flight: _InFlight) -> bytes:
        return encode(
            Request(Kind.CMD, self.sid, flight.seq, self.epoch, str(flight.command)), self.key
        )

    def _handle(self, reply: Reply, now: float) -> list[Event]:
        flight = self._in_flight
        if reply.kind is Kind.HBA:
            return [StateUpdate(reply.state)]
        if reply.kind is Kind.DONE:
            if reply.seq is None:
                return []
            command = self._awaiting_done.pop(reply.seq, None)
            if command is None:
                return []
            ok = reply.result == "ok"
            return [Completed(reply.seq, command, ok, None if ok else reply.result, reply.state)]
        if flight is None or reply.seq != flight.seq:  # _answers() let only the flight's through
            self.counters.inc("late_replies")
            return []
        if reply.kind is Kind.NAK and reply.result == "EPOCH" and flight.epoch_retries < 3:
            # learnt the executor's epoch from the refusal: send again at once
            flight.epoch_retries += 1
            flight.next_send = now
            return []
        self._in_flight = None
        if reply.kind is Kind.ACK:
            self._awaiting_done[flight.seq] = flight.command
            return [Acked(flight.seq, flight.command, reply.state, now - flight.first_sent)]
        assert reply.result is not None
        return [Refused(flight.seq, flight.command, reply.result, reply.state)]

    def _recover_done(self, reply: Reply) -> list[Event]:
        events: list[Event] = []
        for seq in sorted(s for s in self._awaiting_done if s <= reply.done_seq):
            command = self._awaiting_done.pop(seq)
            if seq == reply.done_seq:
                ok = reply.done_result == "ok"
                events.append(
                    Completed(seq, command, ok, None if ok else reply.done_result, reply.state)
                )
            else:
                events.append(Completed(seq, command, False, "UNREPORTED", reply.state))
        return events
