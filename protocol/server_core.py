"""The executor side of the command link, pure: bytes and ``now`` in, decisions out.

The asyncio shell (:mod:`telegrasp.protocol.aio`) feeds every datagram to
:meth:`ServerCore.receive`, which returns one :data:`Decision`:

- :class:`Drop` - answer nothing (unauthenticated, when a key is configured);
- :class:`Send` - answer these bytes (refusals, duplicates, heartbeats);
- :class:`Execute` - run this command on the robot, then call
  :meth:`ServerCore.executed` with the robot's verdict to get the reply, and
  later :meth:`ServerCore.completed` with its outcome to get the ``DONE``.

Per-session sequence rule (PROTOCOL.md §5): a sequence number above the
session's last one is new and is executed; equal to it is a duplicate and gets
the cached reply again, byte for byte, without moving the robot; below it is
stale and refused.

Replay (PROTOCOL.md §3, §7): only a datagram that can be executed (validly
signed and naming this run's epoch when a key is set, and fresh) creates or
refreshes a session; a first contact or a datagram of another run is answered
without leaving state behind.  Sessions live in an LRU table of
``max_sessions``; with a key, one pushed out of it leaves its high-water marks
in a second bounded table, and when that is full too a new session is refused
rather than an old one forgotten, so no recorded command of this run can ever
run again.  Answers to datagrams that executed nothing carry no markers and
are paid for by what such datagrams brought in (:data:`ALLOWANCE_BYTES` and
:data:`REFILL_BYTES_PER_S` on top), so the executor is no reflector.
"""

from __future__ import annotations

import secrets
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from typing import Final, Hashable, Mapping, Union

from telegrasp.protocol.commands import BodyError, Command, parse_body
from telegrasp.protocol.envelope import (
    BARE,
    Counters,
    Kind,
    Reply,
    Request,
    WireError,
    check_text,
    encode,
    is_bare,
    parse_request,
    split_mac,
    verify,
)
from telegrasp.protocol.state import RobotState


@dataclass(frozen=True, slots=True)
class Drop:
    """Send nothing back; ``reason`` is counted."""

    reason: str


@dataclass(frozen=True, slots=True)
class Send:
    """Send ``data`` back to the sender; ``reason`` names a refusal, if it is one."""

    data: bytes
    reason: str | None = None


@dataclass(frozen=True, slots=True)
class Execute:
    """Run ``command``; ``sid``/``seq`` are ``BARE``/``None`` for a bare body."""

    sid: str
    seq: int | None
    command: Command


Decision = Union[Drop, Send, Execute]

#: Bytes of answers to datagrams that executed nothing the executor may send
#: beyond what such datagrams brought in (the first contacts of a few
#: commanders, a person typing at an unkeyed executor).
ALLOWANCE_BYTES: Final[int] = 4096
#: ... and the rate at which that allowance comes back, bytes per second.
REFILL_BYTES_PER_S: Final[float] = 512.0
#: Of that allowance, what one source (address) may draw beyond what it sent.
SOURCE_ALLOWANCE_BYTES: Final[int] = 1024
#: Sources whose reply budget is remembered (least recently heard forgotten first).
MAX_SOURCES: Final[int] = 1024
#: Sessions whose high-water marks are kept, per ``max_sessions``, by default.
MARKS_PER_SESSION: Final[int] = 16


@dataclass(frozen=True, slots=True)
class _Arrival:
    """What the reply budget needs to know of a datagram."""

    size: int
    source: Hashable


@dataclass(slots=True)
class _Bucket:
    """Bytes of answers a sender has paid for: capped at ``allowance``, refilled over time."""

    allowance: float
    credit: float = -1.0
    at: float | None = None

    def __post_init__(self) -> None:
        if self.credit < 0:
            self.credit = self.allowance

    def fill(self, size: int, now: float) -> None:
        if self.at is not None:
            self.credit += max(0.0, now - self.at) * REFILL_BYTES_PER_S
        self.at = now
        self.credit = min(self.allowance, self.credit + size)


@dataclass(slots=True)
class _Session:
    last_seq: int = 0
    last_reply: bytes = b""  # b"" once the session has left the LRU table
    last_hb: int = 0
    done_seq: int = 0
    done_result: str = "-"
    source: Hashable = None  # where the last command came from


@dataclass
class ServerCore:
    """Sequence, authentication and reply state of one executor.

    Parameters
    ----------
    key : bytes or None
        Pre-shared HMAC key; when set, unsigned or badly signed datagrams are
        dropped and counted, and commands must carry this executor's epoch.
    max_sessions : int
        Sessions kept in full (sequence state and cached reply), least
        recently used leaving first.  Without a key, one that leaves is
        forgotten (anyone can forge a datagram then, so remembering buys
        nothing); with a key, its high-water marks stay in a second table.
    watchdog_s : float
        Seconds without a valid datagram after which :meth:`watchdog_due`
        fires once.
    epoch : str
        This executor run's id (8 hex digits), random by default.
    max_marks : int or None
        With a key: sessions whose high-water marks are kept after they left
        the first table (default ``MARKS_PER_SESSION * max_sessions``); when
        both are full, new sessions are refused with ``TOO_MANY_SESSIONS``.
    """

    key: bytes | None = None
    max_sessions: int = 1024
    watchdog_s: float = 1.0
    epoch: str = field(default_factory=lambda: secrets.token_hex(4))
    max_marks: int | None = None
    counters: Counters = field(default_factory=Counters)
    _sessions: OrderedDict[str, _Session] = field(default_factory=OrderedDict)
    _marks: dict[str, _Session] = field(default_factory=dict)
    _last_valid: float | None = None
    _watchdog_fired: bool = True  # nothing to hold before the first datagram
    _budget: _Bucket = field(default_factory=lambda: _Bucket(ALLOWANCE_BYTES))
    _budgets: OrderedDict[Hashable, _Bucket] = field(default_factory=OrderedDict)
    _wall_us: int | None = None  # the datagram being handled: its arrival, wall clock

    # -- receiving ------------------------------------------------------------------
    def receive(
        self, data: bytes, now: float, state: RobotState, source: Hashable = None,
        wall_us: int | None = None,
    ) -> Decision:
        """Decide what to do with one datagram (see module docstring).

        ``source`` names the sender (its address, say) for the reply budget:
        answers to datagrams that executed nothing are paid per source, so a
        flood from one address cannot starve another's first contact.
        ``wall_us``: this host's wall clock at receipt, microseconds since the
        Unix epoch; a heartbeat's answer then carries it (``clk=``, §6.1), as
        both its receive and its send time (the answer is made at once).
        """
        self.counters.inc("received")
        self._wall_us = wall_us
        arrival = _Arrival(len(data), source)
        try:
            text = check_text(data)
        except WireError as exc:
            return self._refuse_unparsed(exc, arrival, now, state)
        if self.key is not None:
            signed = verify(text.encode("ascii"), self.key)
            if signed is None:
                reason = (
                    "AUTH" if split_mac(text.encode("ascii"))[1] is not None else "AUTH_REQUIRED"
                )
                self.counters.inc("dropped")
                self.counters.inc("dropped_" + reason)
                return Drop(reason)
            text = signed.decode("ascii")
        elif split_mac(text.encode("ascii"))[1] is not None and not is_bare(text):
            return self._refuse_unparsed(
                WireError("NO_KEY", "datagram is signed but this executor has no key"),
                arrival,
                now,
                state,
            )
        if is_bare(text):
            return self._bare(text, arrival, now, state)
        try:
            request = parse_request(text)
        except WireError as exc:
            return self._refuse_unparsed(exc, arrival, now, state)
        if self.key is not None and request.epoch != self.epoch:
            return self._other_epoch(request, arrival, now, state)
        if request.kind is Kind.HB:
            return self._heartbeat(request, arrival, now, state)
        return self._command(request, arrival, now, state)

    def _bare(self, text: str, arrival: _Arrival, now: float, state: RobotState) -> Decision:
        if self.key is not None:  # unreachable: a bare body has no valid tag
            self.counters.inc("dropped")
            return Drop("AUTH_REQUIRED")
        try:
            command = parse_body(text)
        except BodyError as exc:
            reply = Reply(Kind.NAK, BARE, None, self.epoch, state, exc.code)
            return self._stateless(reply, arrival, now, exc.code)
        self._mark_valid(now)
        self.counters.inc("dispatched")
        return Execute(BARE, None, command)

    def _other_epoch(
        self, request: Request, arrival: _Arrival, now: float, state: RobotState
    ) -> Decision:
        # A first contact (ep=0), a commander that has not heard from this run
        # yet, or a datagram recorded in an earlier run and replayed: nothing
        # in it can be executed, so it creates no session, refreshes none and
        # feeds no watchdog (every past commander's first heartbeat is validly
        # signed with ep=0 forever).  The answer tells this run's epoch; a
        # heartbeat's answer keeps the markers, since a commander that just
        # arrived (or whose executor restarted) builds its screen from it and
        # would take their absence for an executor without perception.  The
        # credit bounds what replays of it can draw all the same.
        if request.kind is Kind.HB:
            self.counters.inc("other_epoch_heartbeats")
            hba = Reply(Kind.HBA, request.sid, request.seq, self.epoch, state,
                        clock_us=self._clock())
            return self._stateless(hba, arrival, now, keep_markers=True)
        reply = Reply(Kind.NAK, request.sid, request.seq, self.epoch, state, "EPOCH")
        return self._stateless(reply, arrival, now, "EPOCH")

    def _heartbeat(
        self, request: Request, arrival: _Arrival, now: float, state: RobotState
    ) -> Decision:
        session = self._peek(request.sid)
        if session is not None and request.seq <= session.last_hb:
            self.counters.inc("stale_heartbeats")
            return Drop("STALE")
        session = self._admit(request.sid, session)
        if session is None:
            self.counters.inc("dropped")
            self.counters.inc("dropped_TOO_MANY_SESSIONS")
            return Drop("TOO_MANY_SESSIONS")
        session.last_hb = request.seq
        self._mark_valid(now)
        return self._send(self._reply(Kind.HBA, request, state, None, session))

    def _command(
        self, request: Request, arrival: _Arrival, now: float, state: RobotState
    ) -> Decision:
        session = self._peek(request.sid)
        if session is not None and request.seq == session.last_seq:
            self.counters.inc("duplicates")
            if not session.last_reply:
                # no reply to repeat: the verdict is not in yet, or the session
                # left the LRU table and its cached reply with it
                return Drop("DUPLICATE")
            if arrival.source is not None and arrival.source == session.source:
                # the commander's retransmission (its ACK was lost): answered
                # whatever floods arrive from elsewhere, or it would give up on
                # a command that ran.  One who forges its address only sends it
                # its own cached reply.
                self.counters.inc("duplicates_answered")
                return Send(session.last_reply)
            # from another address: a replay, or a commander whose address
            # changed; within the budget like any datagram that executes nothing
            return self._paid(session.last_reply, arrival, now, None, "DUPLICATE")
        if session is not None and request.seq < session.last_seq:
            if self.key is not None:
                # a replay of this run, or a retransmission nobody waits for
                # any more: an answer would only serve a reflector
                self.counters.inc("dropped")
                self.counters.inc("dropped_STALE")
                return Drop("STALE")
            stale = self._reply(Kind.NAK, request, state, "STALE", session)
            return self._stateless(stale, arrival, now, "STALE")
        session = self._admit(request.sid, session)
        if session is None:
            full = Reply(
                Kind.NAK, request.sid, request.seq, self.epoch, state, "TOO_MANY_SESSIONS"
            )
            return self._stateless(full, arrival, now, "TOO_MANY_SESSIONS")
        self._mark_valid(now)
        assert request.body is not None
        session.last_seq = request.seq
        session.source = arrival.source
        try:
            command = parse_body(request.body)
        except BodyError as exc:
            reply = encode(self._reply(Kind.NAK, request, state, exc.code, session), self.key)
            session.last_reply = reply
            self._count_refusal(exc.code)
            return Send(reply, exc.code)
        # The robot's verdict comes later (executed() caches its reply): until
        # then a duplicate of this request is dropped, not answered with the
        # previous command's reply.
        session.last_reply = b""
        self.counters.inc("dispatched")
        return Execute(request.sid, request.seq, command)

    # -- after the robot ----------------------------------------------------------
    def executed(self, sid: str, seq: int | None, refusal: str | None, state: RobotState) -> bytes:
        """The reply to a command the robot accepted (``refusal`` None) or refused."""
        # The session may have left the LRU table while the verdict was pending:
        # its marks still hold last_seq, and the reply is cached there too, since
        # its commander still retransmits the command and waits for exactly this
        # answer.  That costs one reply (some 400 bytes) in the few marks whose
        # session was retired in the milliseconds a verdict is pending; the next
        # command of the session, or its next retirement, replaces it.
        session = self._peek(sid) if sid != BARE else None
        kind = Kind.ACK if refusal is None else Kind.NAK
        if refusal is not None:
            self._count_refusal(refusal)
        reply = Reply(
            kind,
            sid,
            seq,
            self.epoch,
            state,
            refusal,
            session.done_seq if session else 0,
            session.done_result if session else "-",
        )
        data = encode(reply, self.key)
        if session is not None and seq == session.last_seq:
            session.last_reply = data
        return data

    def completed(
        self, sid: str, seq: int | None, ok: bool, reason: str | None, state: RobotState
    ) -> bytes:
        """The ``DONE`` datagram for a finished motion; records it for ``done=``."""
        result = "ok" if ok else (reason or "FAILED")
        session = self._peek(sid) if sid != BARE else None  # retired ones too
        if session is not None and seq is not None and seq >= session.done_seq:
            session.done_seq, session.done_result = seq, result
        done_seq, done_result = (session.done_seq, session.done_result) if session else (0, "-")
        self.counters.inc("completed")
        return encode(
            Reply(Kind.DONE, sid, seq, self.epoch, state, result, done_seq, done_result), self.key
        )

    # -- across a restart -------------------------------------------------------------
    def high_water_marks(self) -> dict[str, tuple[int, int]]:
        """Every session's last command and heartbeat sequence numbers, ``sid -> (cmd, hb)``.

        Both tables, the retired sessions first and the least recently used
        before the others: what an executor that keeps its world across a
        restart hands to :meth:`remember` in its next run.
        """
        marks = {sid: (s.last_seq, s.last_hb) for sid, s in self._marks.items()}
        for sid, s in self._sessions.items():
            marks.pop(sid, None)
            marks[sid] = (s.last_seq, s.last_hb)
        return marks

    def remember(self, marks: Mapping[str, tuple[int, int]]) -> None:
        """Take the sessions' high-water marks of an earlier run (:meth:`high_water_marks`).

        An executor that restores its world keeps the sequence numbers that
        world has seen: a command its sessions sent before the restart, and
        repeat after it with the new epoch (the commander answers an
        ``EPOCH`` refusal so), is then a duplicate or stale, never run a
        second time.  The marks go to the second table, with no cached reply;
        with a key, beyond ``max_marks`` the oldest are left out.
        """
        limit = self.max_marks if self.max_marks is not None else (
            MARKS_PER_SESSION * self.max_sessions
        )
        for sid, (seq, hb) in marks.items():
            if sid in self._sessions:
                continue
            self._marks.pop(sid, None)
            self._marks[sid] = _Session(last_seq=seq, last_hb=hb)
        while self.key is not None and len(self._marks) > limit:
            del self._marks[next(iter(self._marks))]

    # -- watchdog -----------------------------------------------------------------
    def watchdog_due(self, now: float) -> bool:
        """True once each time the link has been silent for ``watchdog_s``."""
        if self._watchdog_fired or self._last_valid is None:
            return False
        if now - self._last_valid >= self.watchdog_s:
            self._watchdog_fired = True
            self.counters.inc("watchdog_holds")
            return True
        return False

    def next_watchdog(self) -> float | None:
        """When :meth:`watchdog_due` may next fire (for the shell's timer)."""
        if self._watchdog_fired or self._last_valid is None:
            return None
        return self._last_valid + self.watchdog_s

    # -- helpers ------------------------------------------------------------------
    def _mark_valid(self, now: float) -> None:
        self._last_valid = now
        self._watchdog_fired = False

    def _peek(self, sid: str) -> _Session | None:
        """The session's state, wherever it is kept, without refreshing it."""
        session = self._sessions.get(sid)
        return session if session is not None else self._marks.get(sid)

    def _admit(self, sid: str, session: _Session | None) -> _Session | None:
        """The session of an executable datagram, refreshed (made most recently used).

        ``None`` when a key is set and both tables are full: the new session is
        refused, since making room would forget the high-water marks that stop
        an old session's recorded commands from running again.
        """
        if session is not None and sid in self._sessions:
            self._sessions.move_to_end(sid)
            return session
        marks = self.max_marks if self.max_marks is not None else (
            MARKS_PER_SESSION * self.max_sessions
        )
        if session is not None:
            del self._marks[sid]  # back into the first table; this frees a mark
        elif (
            self.key is not None
            and len(self._sessions) >= self.max_sessions
            and len(self._marks) >= marks
        ):
            self.counters.inc("sessions_refused")
            return None
        else:
            session = _Session()
        while len(self._sessions) >= self.max_sessions:
            old_sid, old = self._sessions.popitem(last=False)
            if self.key is None:
                self.counters.inc("sessions_forgotten")
                continue
            old.last_reply = b""
            self._marks[old_sid] = old
            self.counters.inc("sessions_retired")
        self._sessions[sid] = session
        return session

    def _reply(
        self, kind: Kind, request: Request, state: RobotState, result: str | None, session: _Session
    ) -> Reply:
        return Reply(
            kind,
            request.sid,
            request.seq,
            self.epoch,
            state,
            result,
            session.done_seq,
            session.done_result,
            self._clock() if kind is Kind.HBA else None,
        )

    def _clock(self) -> tuple[int, int] | None:
        w = self._wall_us
        return None if w is None else (w, w)

    def _send(self, reply: Reply, reason: str | None = None) -> Send:
        if reason is not None:
            self._count_refusal(reason)
        return Send(encode(reply, self.key), reason)

    def _stateless(
        self,
        reply: Reply,
        arrival: _Arrival,
        now: float,
        reason: str | None = None,
        *,
        keep_markers: bool = False,
    ) -> Decision:
        """Answer a datagram that executed nothing, within the budget: a refusal without
        markers (they are most of a reply's bytes and say nothing a refusal needs)."""
        if reason is not None:
            self._count_refusal(reason)
        if not keep_markers:
            reply = replace(reply, state=replace(reply.state, objects=None, boxes=None))
        return self._paid(encode(reply, self.key), arrival, now, reason, reason or "UNANSWERED")

    def _paid(
        self,
        data: bytes,
        arrival: _Arrival,
        now: float,
        reason: str | None,
        dropped: str,
    ) -> Decision:
        """``Send(data)`` when datagrams that executed nothing have paid for it, else a drop.

        Each such datagram credits its own size to its source's bucket and to
        the shared one; an answer must be covered by both and spends from both.
        Whatever the mix of replays, the bytes sent back then stay within the
        bytes received plus the allowances and their refill, per source and in
        all; and a flood from one address drains its own bucket first, so a
        commander elsewhere still has its first contact answered.
        """
        bucket = self._budgets.get(arrival.source)
        if bucket is None:
            bucket = self._budgets[arrival.source] = _Bucket(SOURCE_ALLOWANCE_BYTES)
            while len(self._budgets) > MAX_SOURCES:
                self._budgets.popitem(last=False)
        else:
            self._budgets.move_to_end(arrival.source)
        bucket.fill(arrival.size, now)
        self._budget.fill(arrival.size, now)
        cost = len(data)
        if cost > bucket.credit or cost > self._budget.credit:
            self.counters.inc("unanswered")
            return Drop(dropped)
        bucket.credit -= cost
        self._budget.credit -= cost
        return Send(data, reason)

    def _refuse_unparsed(
        self, exc: WireError, arrival: _Arrival, now: float, state: RobotState
    ) -> Decision:
        if self.key is not None:
            # unauthenticated garbage: answering would only help a prober
            self.counters.inc("dropped")
            self.counters.inc("dropped_" + exc.code)
            return Drop(exc.code)
        sid = exc.sid or BARE
        reply = Reply(Kind.NAK, sid, exc.seq, self.epoch, state, exc.code)
        return self._stateless(reply, arrival, now, exc.code)

    def _count_refusal(self, code: str) -> None:
        self.counters.inc("refused")
        self.counters.inc("refused_" + code)
