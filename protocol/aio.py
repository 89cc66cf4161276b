"""Thin asyncio shells around the pure cores: the executor's command server and
the commander's client.  All protocol decisions live in :mod:`telegrasp.protocol.server_core`
and :mod:`telegrasp.protocol.client_core`; this module only moves bytes and time.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Mapping

from telegrasp.protocol.client_core import Acked, ClientCore, Completed, Event, Lost, Refused
from telegrasp.protocol.commands import Command
from telegrasp.protocol.config import NetworkConfig
from telegrasp.protocol.envelope import BARE
from telegrasp.protocol.ratelimit import RateLimiter
from telegrasp.protocol.server_core import Drop, Execute, Send, ServerCore

if TYPE_CHECKING:
    from telegrasp.protocol.robot_port import Outcome, Robot, Ticket

log = logging.getLogger(__name__)
Addr = Any  # (host, port) for IPv4, (host, port, flow, scope) for IPv6


#: How long the server waits for the robot's verdict on a command before it
#: refuses it ``STALLED`` (the robot then never runs it), s.  The PyBullet robot
#: answers within a physics step (about 4 ms); this stays well inside the
#: commander's 1 s command deadline, so that the commander hears the refusal
#: rather than giving up on its own.
VERDICT_TIMEOUT_S = 0.5
#: When that cancel comes too late (the robot had just taken the command up and
#: is starting it), how much longer the server waits for the verdict before it
#: holds the robot, s: with the verdict timeout, the commander's 1 s command
#: deadline, after which nobody waits for the answer of a motion.
HOLD_AFTER_S = 0.5
#: Refusal and drop log lines per reason and second; the others are counted
#: and summarised in one line (the protocol counters count every datagram).
LOG_BURST = 5


@dataclass
class _Pending:
    """A command handed to the robot whose verdict has not been answered yet."""

    sid: str
    seq: int | None
    command: Command
    addr: Addr
    ticket: Ticket | None = None
    timer: asyncio.TimerHandle | None = None
    held: bool = False  # the robot was held for want of this verdict


class CommandServer(asyncio.DatagramProtocol):
    """The executor's UDP endpoint: datagrams to :class:`ServerCore`, commands to the robot.

    The event loop never waits for the robot: a command goes to
    :meth:`Robot.submit <executor.interface.Robot.submit>` and its verdict is
    answered when it comes back, while heartbeats keep being answered and the
    watchdog keeps watching.  A verdict that does not come within
    ``verdict_timeout_s`` is answered ``STALLED`` by cancelling the command's
    ticket, which the robot then never runs; a newer command of the same
    session, a watchdog hold and the server's own close cancel a pending
    command the same way (``STALE``, ``WATCHDOG``, ``CLOSED``).  A refusal is
    final.  A robot that has taken the command up already cannot be cancelled;
    when its verdict is still missing ``hold_after_s`` later, the server holds
    the robot, and again when that verdict turns out an ``ACK``, so that
    nothing moves for long without an answered verdict.
    """

    def __init__(
        self,
        core: ServerCore,
        robot: Robot,
        loop: asyncio.AbstractEventLoop,
        verdict_timeout_s: float = VERDICT_TIMEOUT_S,
        clock: Callable[[], float] = time.monotonic,
        hold_after_s: float = HOLD_AFTER_S,
    ):
        self.core = core
        self.robot = robot
        self.loop = loop
        self.verdict_timeout_s = verdict_timeout_s
        self.hold_after_s = hold_after_s
        self.clock = clock
        self.transport: asyncio.DatagramTransport | None = None
        self._watchdog: asyncio.Task[None] | None = None
        self._pending: dict[int, _Pending] = {}
        self._tokens = itertools.count()
        self._limiter = RateLimiter(burst=LOG_BURST, window_s=1.0)
        self._levels: dict[str, int] = {}
        self._log_timer: asyncio.TimerHandle | None = None

    # asyncio.DatagramProtocol ----------------------------------------------------
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        self._watchdog = self.loop.create_task(self._watch())

    def connection_lost(self, exc: Exception | None) -> None:
        if self._watchdog is not None:
            self._watchdog.cancel()
        if self._log_timer is not None:
            self._log_timer.cancel()
            self._log_timer = None
        self._flush_log(float("inf"))
        # nobody can be answered any more: nothing still waiting may run later
        self._cancel_pending("CLOSED")

    def error_received(self, exc: Exception) -> None:
        # ICMP port-unreachable from a vanished commander, say: keep serving
        log.debug("UDP error: %s", exc)

    def datagram_received(self, data: bytes, addr: Addr) -> None:
        try:
            decision = self.core.receive(data, self.clock(), self.robot.state(), addr[0],
                                         wall_us=time.time_ns() // 1000)
            if isinstance(decision, Send):
                if decision.reason:
                    self._log(logging.INFO, f"refused {decision.reason}",
                              "refused %s from %s: %s", _preview(data), addr[0], decision.reason)
                self._send(decision.data, addr)
            elif isinstance(decision, Execute):
                self._execute(decision, addr)
            elif isinstance(decision, Drop):
                self._log(logging.DEBUG, f"dropped {decision.reason}",
                          "dropped datagram from %s: %s", addr[0], decision.reason)
        except Exception:  # a bug must not take the server down
            log.exception("error handling datagram from %s", addr)

    # internals -------------------------------------------------------------------
    def _execute(self, decision: Execute, addr: Addr) -> None:
        sid, seq, command = decision.sid, decision.seq, decision.command
        if sid != BARE:
            # The session has moved on (its commander gave up on the older
            # command, or a stop superseded it): the older one never starts.
            for pending in list(self._pending.values()):
                if pending.sid == sid and pending.ticket is not None:
                    pending.ticket.cancel("STALE")
        token = next(self._tokens)
        pending = self._pending[token] = _Pending(sid, seq, command, addr)

        def on_verdict(refusal: str | None) -> None:
            self._threadsafe(self._verdict, token, refusal)

        def on_done(outcome: Outcome) -> None:
            self._threadsafe(self._completed, sid, seq, addr, outcome)

        try:
            ticket = self.robot.submit(command, on_verdict, on_done)
        except Exception:
            log.exception("robot failed on %s", command)
            self._verdict(token, "ROBOT_ERROR")
            return
        pending.ticket = ticket
        if not ticket.decided:
            pending.timer = self.loop.call_later(self.verdict_timeout_s, self._overdue, token)

    def _verdict(self, token: int, refusal: str | None) -> None:
        pending = self._pending.pop(token, None)
        if pending is None:
            return
        if pending.timer is not None:
            pending.timer.cancel()
        sid, seq, command = pending.sid, pending.seq, pending.command
        if refusal is None and pending.held:
            # Started after the hold that its missing verdict caused: the
            # commander has given up on it by now, so nobody watches it move.
            log.error("the robot started %s after it was held for want of a verdict: "
                      "holding it again", command)
            self._hold()
        elif refusal is None:
            log.info("executing %s (session %s seq %s)", command, sid, seq)
        else:
            self._log(logging.INFO, f"robot refused {refusal}",
                      "robot refused %s: %s", command, refusal)
        self._send(self.core.executed(sid, seq, refusal, self.robot.state()), pending.addr)

    def _overdue(self, token: int) -> None:
        pending = self._pending.get(token)
        if pending is None or pending.ticket is None:
            return
        if pending.ticket.cancel("STALLED"):
            self._log(logging.ERROR, "stalled",
                      "the robot gave no verdict on %s within %.1f s: refused STALLED, "
                      "it will not run", pending.command, self.verdict_timeout_s)
            return
        # The robot took it up just now and is starting it: its own verdict is
        # on its way, but a robot stuck in that start must not stay unanswered.
        pending.timer = self.loop.call_later(self.hold_after_s, self._unanswered, token)

    def _unanswered(self, token: int) -> None:
        pending = self._pending.get(token)
        if pending is None or pending.ticket is None or pending.ticket.decided:
            return  # answered, or the verdict is on its way to this loop
        self._log(logging.ERROR, "no verdict",
                  "the robot took up %s but gave no verdict within %.1f s: holding it",
                  pending.command, self.verdict_timeout_s + self.hold_after_s)
        pending.held = True
        self._hold()

    def _cancel_pending(self, reason: str) -> None:
        for pending in list(self._pending.values()):
            if pending.ticket is not None:
                pending.ticket.cancel(reason)

    def _completed(self, sid: str, seq: int | None, addr: Addr, outcome: Outcome) -> None:
        log.info("done seq %s: %s %s", seq, "ok" if outcome.ok else outcome.reason, outcome.detail)
        data = self.core.completed(sid, seq, outcome.ok, outcome.reason, self.robot.state())
        self._send(data, addr)

    def _threadsafe(self, fn: Callable[..., None], *args: Any) -> None:
        try:
            self.loop.call_soon_threadsafe(fn, *args)
        except RuntimeError:  # the loop is closed: nobody is left to answer
            pass

    def _send(self, data: bytes, addr: Addr) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.sendto(data, addr)

    def _log(self, level: int, key: str, msg: str, *args: object) -> None:
        """A refusal or drop line, at most ``LOG_BURST`` a second per ``key``."""
        if not log.isEnabledFor(level):
            return
        now = self.clock()
        self._flush_log(now)
        self._levels.setdefault(key, level)
        if self._limiter.allow(key, now):
            log.log(level, msg, *args)
            return
        self.core.counters.inc("log_suppressed")
        if self._log_timer is None:
            due = self._limiter.next_expiry()
            if due is not None:
                self._log_timer = self.loop.call_later(max(0.0, due - now), self._on_log_timer)

    def _on_log_timer(self) -> None:
        self._log_timer = None
        now = self.clock()
        self._flush_log(now)
        due = self._limiter.next_expiry()
        if due is not None:
            self._log_timer = self.loop.call_later(max(0.0, due - now), self._on_log_timer)

    def _flush_log(self, now: float) -> None:
        for key, n in self._limiter.expired(now):
            log.log(self._levels.get(key, logging.INFO),
                    "%d more '%s' lines not logged in the last %.0f s (the counters count them)",
                    n, key, self._limiter.window_s)

    async def _watch(self) -> None:
        while True:
            due = self.core.next_watchdog()
            # nothing to watch until a datagram arrives: look again in 50 ms
            await asyncio.sleep(0.05 if due is None else max(0.0, due - self.clock()))
            if self.core.watchdog_due(self.clock()):
                log.warning("no datagram for %.2f s: holding the robot", self.core.watchdog_s)
                # what waits for a verdict would otherwise start after the hold
                self._cancel_pending("WATCHDOG")
                self._hold()

    def _hold(self) -> None:
        try:
            self.robot.hold()
        except Exception:
            log.exception("robot hold failed")


@dataclass
class ServerHandle:
    """A running command server."""

    transport: asyncio.DatagramTransport
    protocol: CommandServer

    @property
    def address(self) -> tuple[str, int]:
        sockname = self.transport.get_extra_info("sockname")
        return sockname[0], sockname[1]

    @property
    def core(self) -> ServerCore:
        return self.protocol.core

    def close(self) -> None:
        self.transport.close()


async def start_server(
    robot: Robot,
    host: str,
    port: int,
    network: NetworkConfig,
    key: bytes | None = None,
    verdict_timeout_s: float = VERDICT_TIMEOUT_S,
    *,
    epoch: str | None = None,
    marks: Mapping[str, tuple[int, int]] | None = None,
) -> ServerHandle:
    """Bind the executor's UDP command server (``port`` 0 picks a free one).

    ``epoch`` is this run's (random by default); ``marks`` are the sessions'
    high-water marks of an earlier run whose world this one goes on with
    (:meth:`ServerCore.remember`).
    """
    loop = asyncio.get_running_loop()
    core = ServerCore(key=key, max_sessions=network.max_sessions, watchdog_s=network.watchdog_s)
    if epoch is not None:
        core.epoch = epoch
    if marks:
        core.remember(marks)
    transport, protocol = await loop.create_datagram_endpoint(
        lambda: CommandServer(core, robot, loop, verdict_timeout_s), local_addr=(host, port)
    )
    return ServerHandle(transport, protocol)


class _ClientProtocol(asyncio.DatagramProtocol):
    def __init__(self, client: CommandClient):
        self.client = client

    def datagram_received(self, data: bytes, addr: Addr) -> None:
        self.client._on_datagram(data)

    def error_received(self, exc: Exception) -> None:
        # "connection refused" while the executor is down: liveness handles it
        log.debug("UDP error: %s", exc)


class CommandClient:
    """The commander's UDP endpoint around :class:`ClientCore`.

    Events (acknowledgements, refusals, completions, lost / back) are put on
    :attr:`events`, an :class:`asyncio.Queue`; :meth:`request` is a
    convenience that submits and waits for the command's answer.
    """

    def __init__(self, core: ClientCore):
        self.core = core
        self.events: asyncio.Queue[Event] = asyncio.Queue()
        self._transport: asyncio.DatagramTransport | None = None
        self._wake = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        # seq -> (future of the answer, future of the completion)
        self._waiters: dict[int, tuple[asyncio.Future[Event], asyncio.Future[Event]]] = {}

    @classmethod
    async def connect(
        cls, host: str, port: int, network: NetworkConfig, key: bytes | None = None
    ) -> CommandClient:
        """Open a socket towards the executor at ``host:port`` and start heartbeats."""
        loop = asyncio.get_running_loop()
        core = ClientCore(
            now=time.monotonic(),
            key=key,
            heartbeat_s=network.heartbeat_s,
            retransmit_initial_s=network.retransmit_initial_s,
            retransmit_max_s=network.retransmit_max_s,
            command_deadline_s=network.command_deadline_s,
            lost_after_s=network.lost_after_s,
            command_copies=network.command_copies,
            copy_gap_s=network.copy_gap_s,
        )
        client = cls(core)
        transport, _ = await loop.create_datagram_endpoint(
            lambda: _ClientProtocol(client), remote_addr=(host, port)
        )
        client._transport = transport
        client._task = loop.create_task(client._run())
        return client

    def submit(self, command: Command) -> int:
        """Queue ``command``; returns its sequence number at once."""
        seq, events = self.core.submit(command, time.monotonic())
        self._publish(events)
        self._wake.set()
        return seq

    async def request(self, command: Command, *, until_done: bool = False) -> Event:
        """Submit ``command`` and wait for its answer.

        Returns :class:`Acked`, :class:`Refused` or :class:`Lost`; with
        ``until_done``, an accepted command's :class:`Completed` instead.
        """
        loop = asyncio.get_running_loop()
        answer: asyncio.Future[Event] = loop.create_future()
        done: asyncio.Future[Event] = loop.create_future()
        # registered before submit() so that no event can slip past
        seq = self.core.next_seq
        self._waiters[seq] = (answer, done)
        try:
            assert self.submit(command) == seq
            first = await answer
            return await done if until_done and isinstance(first, Acked) else first
        finally:
            self._waiters.pop(seq, None)

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        if self._transport is not None:
            self._transport.close()

    # internals -------------------------------------------------------------------
    def _on_datagram(self, data: bytes) -> None:
        self._publish(self.core.receive(data, time.monotonic(), time.time()))
        self._wake.set()

    def _publish(self, events: list[Event]) -> None:
        for event in events:
            self.events.put_nowait(event)
            if not isinstance(event, (Acked, Refused, Lost, Completed)):
                continue
            waiters = self._waiters.get(event.seq)
            if waiters is None:
                continue
            answer, done = waiters
            if not isinstance(event, Completed) and not answer.done():
                answer.set_result(event)
            if not isinstance(event, Acked) and not done.done():
                done.set_result(event)

    async def _run(self) -> None:
        while True:
            datagrams, events = self.core.poll(time.monotonic(), time.time())
            for data in datagrams:
                if self._transport is not None:
                    self._transport.sendto(data)
            self._publish(events)
            delay = self.core.next_timer() - time.monotonic()
            if delay > 0:
                # a timer handle, not asyncio.wait_for: before Python 3.12,
                # wait_for can swallow a cancellation that races its timeout,
                # and close() would then wait forever
                self._wake.clear()
                handle = asyncio.get_running_loop().call_later(delay, self._wake.set)
                try:
                    await self._wake.wait()
                finally:
                    handle.cancel()


def _preview(data: bytes) -> str:
    text = data[:60].decode("ascii", "replace")
    return repr(text + ("..." if len(data) > 60 else ""))
