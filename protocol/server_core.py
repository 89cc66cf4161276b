"""The executor side of the command link, pure: bytes and ``now`` in, decisions out.

The asyncio shell (:mod:`protocol.aio`) feeds every datagram to
:meth:`ServerCore.receive`, which returns one :data:`Decision`:

- :class:`Drop` - answer nothing (unauthenticated, when a key is configured);
- :class:`Send` - answer these bytes (refusals, duplicates, heartbeats);
- :class:`Execute` - run this command on the robot, then call
  :meth:`ServerCore.executed` with the robot's verdict to get the reply, and
  later :meth:`ServerCore.completed` with its outcome to get the ``DONE``.

Per-session sequence rule (PROTOCOL.md §5): a sequence number above the
session's last one is new and is executed; equal to it is a duplicate and gets
the cached reply again, byte for byte, without moving the robot; below it is
stale and refused.  Sessions live in an LRU table of ``max_sessions``.
"""

from __future__ import annotations

import secrets
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Union

from protocol.commands import BodyError, Command, parse_body
from protocol.envelope import (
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
from protocol.state import RobotState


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


@dataclass
class _Session:
    last_seq: int = 0
    last_reply: bytes = b""
    last_hb: int = 0
    done_seq: int = 0
    done_result: str = "-"


@dataclass
class ServerCore:
    """Sequence, authentication and reply state of one executor.

    Parameters
    ----------
    key : bytes or None
        Pre-shared HMAC key; when set, unsigned or badly signed datagrams are
        dropped and counted, and commands must carry this executor's epoch.
    max_sessions : int
        Sessions remembered (least recently used are forgotten first).
    watchdog_s : float
        Seconds without a valid datagram after which :meth:`watchdog_due`
        fires once.
    epoch : str
        This executor run's id (8 hex digits), random by default.
    """

    key: bytes | None = None
    max_sessions: int = 1024
    watchdog_s: float = 1.0
    epoch: str = field(default_factory=lambda: secrets.token_hex(4))
    counters: Counters = field(default_factory=Counters)
    _sessions: OrderedDict[str, _Session] = field(default_factory=OrderedDict)
    _last_valid: float | None = None
    _watchdog_fired: bool = True  # nothing to hold before the first datagram

    # -- receiving ------------------------------------------------------------------
    def receive(self, data: bytes, now: float, state: RobotState) -> Decision:
        """Decide what to do with one datagram (see module docstring)."""
        self.counters.inc("received")
        try:
            text = check_text(data)
        except WireError as exc:
            return self._refuse_unparsed(exc, state)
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
                WireError("NO_KEY", "datagram is signed but this executor has no key"), state
            )
        if is_bare(text):
            return self._bare(text, now, state)
        try:
            request = parse_request(text)
        except WireError as exc:
            return self._refuse_unparsed(exc, state)
        if request.kind is Kind.HB:
            return self._heartbeat(request, now, state)
        return self._command(request, now, state)

    def _bare(self, text: str, now: float, state: RobotState) -> Decision:
        if self.key is not None:  # unreachable: a bare body has no valid tag
            self.counters.inc("dropped")
            return Drop("AUTH_REQUIRED")
        try:
            command = parse_body(text)
        except BodyError as exc:
            return self._send(Reply(Kind.NAK, BARE, None, self.epoch, state, exc.code), exc.code)
        self._mark_valid(now)
        self.counters.inc("dispatched")
        return Execute(BARE, None, command)

    def _heartbeat(self, request: Request, now: float, state: RobotState) -> Decision:
        session = self._session(request.sid)
        if request.seq <= session.last_hb:
            self.counters.inc("stale_heartbeats")
            return Drop("STALE")
        session.last_hb = request.seq
        # With a key, only a heartbeat naming this run's epoch keeps the robot
        # going: one recorded from an earlier run is answered (so a commander
        # learns the epoch) but feeds no watchdog.
        if self.key is None or request.epoch == self.epoch:
            self._mark_valid(now)
        return self._send(self._reply(Kind.HBA, request, state, None, session))

    def _command(self, request: Request, now: float, state: RobotState) -> Decision:
        session = self._session(request.sid)
        if self.key is not None and request.epoch != self.epoch:
            return self._send(self._reply(Kind.NAK, request, state, "EPOCH", session), "EPOCH")
        if request.seq == session.last_seq:
            self.counters.inc("duplicates")
            return Send(session.last_reply)
        if request.seq < session.last_seq:
            return self._send(self._reply(Kind.NAK, request, state, "STALE", session), "STALE")
        self._mark_valid(now)
        assert request.body is not None
        session.last_seq = request.seq
        try:
            command = parse_body(request.body)
        except BodyError as exc:
            reply = encode(self._reply(Kind.NAK, request, state, exc.code, session), self.key)
            session.last_reply = reply
            self._count_refusal(exc.code)
            return Send(reply, exc.code)
        # The shell calls executed() before it reads the next datagram, so
        # last_reply is set before any duplicate of this request can arrive.
        self.counters.inc("dispatched")
        return Execute(request.sid, request.seq, command)

    # -- after the robot ----------------------------------------------------------
    def executed(self, sid: str, seq: int | None, refusal: str | None, state: RobotState) -> bytes:
        """The reply to a command the robot accepted (``refusal`` None) or refused."""
        session = self._sessions.get(sid) if sid != BARE else None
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
        session = self._sessions.get(sid) if sid != BARE else None
        if session is not None and seq is not None and seq >= session.done_seq:
            session.done_seq, session.done_result = seq, result
        done_seq, done_result = (session.done_seq, session.done_result) if session else (0, "-")
        self.counters.inc("completed")
        return encode(
            Reply(Kind.DONE, sid, seq, self.epoch, state, result, done_seq, done_result), self.key
        )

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

    def _session(self, sid: str) -> _Session:
        session = self._sessions.get(sid)
        if session is None:
            session = self._sessions[sid] = _Session()
            if len(self._sessions) > self.max_sessions:
                self._sessions.popitem(last=False)
                self.counters.inc("sessions_forgotten")
        else:
            self._sessions.move_to_end(sid)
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
        )

    def _send(self, reply: Reply, reason: str | None = None) -> Send:
        if reason is not None:
            self._count_refusal(reason)
        return Send(encode(reply, self.key), reason)

    def _refuse_unparsed(self, exc: WireError, state: RobotState) -> Decision:
        if self.key is not None:
            # unauthenticated garbage: answering would only help a prober
            self.counters.inc("dropped")
            self.counters.inc("dropped_" + exc.code)
            return Drop(exc.code)
        sid = exc.sid or BARE
        reply = Reply(Kind.NAK, sid, exc.seq, self.epoch, state, exc.code)
        return self._send(reply, exc.code)

    def _count_refusal(self, code: str) -> None:
        self.counters.inc("refused")
        self.counters.inc("refused_" + code)
