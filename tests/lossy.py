"""Lossy links for protocol tests: an in-memory pair in virtual time, and a real UDP proxy.

Both drop, duplicate and reorder datagrams with given probabilities from a
seeded random generator, so a failing run can be replayed.
"""

from __future__ import annotations

import asyncio
import heapq
import random
from dataclasses import dataclass, field
from typing import Any


@dataclass(order=True)
class _Packet:
    due: float
    order: int
    data: bytes = field(compare=False)
    to: str = field(compare=False)


class LossyLink:
    """Two endpoints, "a" and "b", joined by a lossy, duplicating, reordering wire.

    ``send(data, to, now)`` schedules delivery after a random delay (base
    latency plus jitter large enough to reorder); ``deliver(now)`` returns the
    packets due by ``now`` as (endpoint, data) pairs.
    """

    def __init__(
        self,
        seed: int,
        loss: float = 0.3,
        dup: float = 0.3,
        latency_s: float = 0.002,
        jitter_s: float = 0.02,
    ):
        self.rng = random.Random(seed)
        self.loss, self.dup = loss, dup
        self.latency_s, self.jitter_s = latency_s, jitter_s
        self._heap: list[_Packet] = []
        self._order = 0
        self.stats = {"sent": 0, "lost": 0, "duplicated": 0}

    def send(self, data: bytes, to: str, now: float) -> None:
        self.stats["sent"] += 1
        copies = 2 if self.rng.random() < self.dup else 1
        if copies == 2:
            self.stats["duplicated"] += 1
        for _ in range(copies):
            if self.rng.random() < self.loss:
                self.stats["lost"] += 1
                continue
            self._order += 1
            due = now + self.latency_s + self.rng.random() * self.jitter_s
            heapq.heappush(self._heap, _Packet(due, self._order, data, to))

    def next_due(self) -> float | None:
        return self._heap[0].due if self._heap else None

    def deliver(self, now: float) -> list[tuple[str, bytes]]:
        out = []
        while self._heap and self._heap[0].due <= now:
            p = heapq.heappop(self._heap)
            out.append((p.to, p.data))
        return out


class UdpLossyProxy(asyncio.DatagramProtocol):
    """A real UDP proxy on loopback between one client and one server address.

    Datagrams from the client go to ``upstream``; datagrams from upstream go
    back to the last client address.  Each is dropped, duplicated and delayed
    (reordering) at random.
    """

    def __init__(
        self,
        upstream: tuple[str, int],
        seed: int,
        loss: float = 0.3,
        dup: float = 0.3,
        jitter_s: float = 0.01,
    ):
        self.upstream = upstream
        self.rng = random.Random(seed)
        self.loss, self.dup, self.jitter_s = loss, dup, jitter_s
        self.client: Any | None = None
        self.transport: asyncio.DatagramTransport | None = None
        self.stats = {"forwarded": 0, "lost": 0, "duplicated": 0}
        self._handles: list[asyncio.TimerHandle] = []

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: Any) -> None:
        if addr[:2] == self.upstream:
            dest = self.client
        else:
            self.client = addr
            dest = self.upstream
        if dest is None:
            return
        copies = 2 if self.rng.random() < self.dup else 1
        self.stats["duplicated"] += copies - 1
        loop = asyncio.get_running_loop()
        for _ in range(copies):
            if self.rng.random() < self.loss:
                self.stats["lost"] += 1
                continue
            self.stats["forwarded"] += 1
            self._handles.append(
                loop.call_later(self.rng.random() * self.jitter_s, self._out, data, dest)
            )

    def _out(self, data: bytes, dest: Any) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.sendto(data, dest)

    def close(self) -> None:
        for h in self._handles:
            h.cancel()
        if self.transport is not None:
            self.transport.close()
