"""Thin asyncio shells around the pure cores: the executor's command server and
the commander's client.  All protocol decisions live in :mod:`protocol.server_core`
and :mod:`protocol.client_core`; this module only moves bytes and time.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from protocol.client_core import Acked, ClientCore, Completed, Event, Lost, Refused
from protocol.commands import Command
from protocol.config import NetworkConfig
from protocol.server_core import Drop, Execute, Send, ServerCore

if TYPE_CHECKING:
    from executor.interface import Outcome, Robot

log = logging.getLogger(__name__)
Addr = Any  # (host, port) for IPv4, (host, port, flow, scope) for IPv6


class CommandServer(asyncio.DatagramProtocol):
    """The executor's UDP endpoint: datagrams to :class:`ServerCore`, commands to the robot."""

    def __init__(self, core: ServerCore, robot: Robot, loop: asyncio.AbstractEventLoop):
        self.core = core
        self.robot = robot
        self.loop = loop
        self.transport: asyncio.DatagramTransport | None = None
        self._watchdog: asyncio.Task[None] | None = None

    # asyncio.DatagramProtocol ----------------------------------------------------
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        self._watchdog = self.loop.create_task(self._watch())

    def connection_lost(self, exc: Exception | None) -> None:
        if self._watchdog is not None:
            self._watchdog.cancel()

    def error_received(self, exc: Exception) -> None:
        # ICMP port-unreachable from a vanished commander, say: keep serving
        log.debug("UDP error: %s", exc)

    def datagram_received(self, data: bytes, addr: Addr) -> None:
        try:
            decision = self.core.receive(data, time.monotonic(), self.robot.state())
            if isinstance(decision, Send):
                if decision.reason:
                    log.info("refused %s from %s: %s", _preview(data), addr[0], decision.reason)
                self._send(decision.data, addr)
            elif isinstance(decision, Execute):
                self._execute(decision, addr)
            elif isinstance(decision, Drop):
                log.debug("dropped datagram from %s: %s", addr[0], decision.reason)
        except Exception:  # a bug must not take the server down
            log.exception("error handling datagram from %s", addr)

    # internals -------------------------------------------------------------------
    def _execute(self, decision: Execute, addr: Addr) -> None:
        sid, seq, command = decision.sid, decision.seq, decision.command

        def on_done(outcome: Outcome) -> None:
            self.loop.call_soon_threadsafe(self._completed, sid, seq, addr, outcome)

        try:
            refusal = self.robot.execute(command, on_done)
        except Exception:
            log.exception("robot failed on %s", command)
            refusal = "ROBOT_ERROR"
        if refusal is None:
            log.info("executing %s (session %s seq %s)", command, sid, seq)
        else:
            log.info("robot refused %s: %s", command, refusal)
        self._send(self.core.executed(sid, seq, refusal, self.robot.state()), addr)

    def _completed(self, sid: str, seq: int | None, addr: Addr, outcome: Outcome) -> None:
        log.info("done seq %s: %s %s", seq, "ok" if outcome.ok else outcome.reason, outcome.detail)
        data = self.core.completed(sid, seq, outcome.ok, outcome.reason, self.robot.state())
        self._send(data, addr)

    def _send(self, data: bytes, addr: Addr) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.sendto(data, addr)

    async def _watch(self) -> None:
        while True:
            due = self.core.next_watchdog()
            # nothing to watch until a datagram arrives: look again in 50 ms
            await asyncio.sleep(0.05 if due is None else max(0.0, due - time.monotonic()))
            if self.core.watchdog_due(time.monotonic()):
                log.warning("no datagram for %.2f s: holding the robot", self.core.watchdog_s)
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
    robot: Robot, host: str, port: int, network: NetworkConfig, key: bytes | None = None
) -> ServerHandle:
    """Bind the executor's UDP command server (``port`` 0 picks a free one)."""
    loop = asyncio.get_running_loop()
    core = ServerCore(key=key, max_sessions=network.max_sessions, watchdog_s=network.watchdog_s)
    transport, protocol = await loop.create_datagram_endpoint(
        lambda: CommandServer(core, robot, loop), local_addr=(host, port)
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
        self._publish(self.core.receive(data, time.monotonic()))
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
            datagrams, events = self.core.poll(time.monotonic())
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
