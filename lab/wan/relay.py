"""The impaired link: a user-space relay for UDP and TCP between two hosts.

``python -m telegrasp.lab.wan.relay --listen HOST --upstream HOST --udp P[:Q]
--tcp P[:Q] --rtt-ms R ...`` listens on ``HOST:P`` and forwards to the
upstream ``HOST:Q`` (``Q`` = ``P`` when omitted), both ways, each datagram or
TCP segment delayed, lost, duplicated and reordered by
:mod:`telegrasp.lab.wan.impair` (seeded: the same seed, the same link).  The
commander talks to the relay as if it were the executor.  On SIGTERM or
SIGINT it writes its counters as JSON (``--stats PATH``) and exits.

UDP: each client address gets its own upstream socket, so the executor sees
one peer per commander, as through a NAT.  TCP: each accepted connection
opens one upstream; the bytes are cut into segments of at most
:data:`MSS` bytes and each direction delivers them in order at the times the
stream model gives (a lost segment holds everything behind it for a
retransmission timeout), reading no further while more than
:data:`MAX_QUEUED` bytes wait, as a full TCP window would.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import signal
import sys
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from telegrasp.lab.wan.impair import Direction, Impairment, StreamDirection

#: Bytes of one TCP segment (an Ethernet MTU less the IP and TCP headers).
MSS = 1448
#: Bytes a TCP direction holds before it stops reading (its window).
MAX_QUEUED = 1 << 20


@dataclass
class Counters:
    """What one direction of the relay did."""

    packets: int = 0
    bytes: int = 0
    lost: int = 0
    duplicated: int = 0
    #: The latest delays (bounded: a long video stream sends a thousand segments a second).
    delays_ms: deque[float] = field(default_factory=lambda: deque(maxlen=200_000))

    def as_dict(self) -> dict[str, Any]:
        d = sorted(self.delays_ms)
        pct = {f"p{q}": round(d[min(len(d) - 1, int(q / 100 * len(d)))], 2)
               for q in (50, 99)} if d else None
        return {"packets": self.packets, "bytes": self.bytes, "lost": self.lost,
                "duplicated": self.duplicated, "delay_ms": pct}


class _UdpSide(asyncio.DatagramProtocol):
    def __init__(self, on_datagram: Callable[[bytes, Any], None]) -> None:
        self.on_datagram = on_datagram
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.on_datagram(data, addr)


class UdpRelay:
    """UDP ``listen`` -> ``upstream``, each direction through its own :class:`Direction`."""

    def __init__(self, listen: tuple[str, int], upstream: tuple[str, int], up: Impairment,
                 down: Impairment, seed: int = 0) -> None:
        self.listen, self.upstream = listen, upstream
        self.up, self.down = Direction(up, seed), Direction(down, seed + 1)
        self.stats = {"up": Counters(), "down": Counters()}
        self._front: _UdpSide | None = None
        self._peers: dict[Any, _UdpSide] = {}

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        _, self._front = await loop.create_datagram_endpoint(
            lambda: _UdpSide(self._from_client), local_addr=self.listen)

    def _forward(self, model: Direction, counters: Counters, data: bytes,
                 send: Callable[[bytes], None]) -> None:
        loop = asyncio.get_running_loop()
        now = loop.time()
        counters.packets += 1
        counters.bytes += len(data)
        times = model.send(now, len(data))
        if not times:
            counters.lost += 1
        counters.duplicated += max(0, len(times) - 1)
        for t in times:
            counters.delays_ms.append((t - now) * 1e3)
            loop.call_at(t, send, data)

    def _from_client(self, data: bytes, addr: Any) -> None:
        peer = self._peers.get(addr)
        if peer is None:
            def back(d: bytes, _a: Any, addr: Any = addr) -> None:
                self._from_upstream(d, addr)

            peer = _UdpSide(back)
            self._peers[addr] = peer
            asyncio.get_running_loop().create_task(self._open(peer))

        def send(d: bytes, peer: _UdpSide = peer) -> None:
            if peer.transport is not None:
                peer.transport.sendto(d)

        self._forward(self.up, self.stats["up"], data, send)

    async def _open(self, peer: _UdpSide) -> None:
        loop = asyncio.get_running_loop()
        await loop.create_datagram_endpoint(lambda: peer, remote_addr=self.upstream)

    def _from_upstream(self, data: bytes, client: Any) -> None:
        def send(d: bytes) -> None:
            if self._front is not None and self._front.transport is not None:
                self._front.transport.sendto(d, client)

        self._forward(self.down, self.stats["down"], data, send)

    def close(self) -> None:
        for side in (self._front, *self._peers.values()):
            if side is not None and side.transport is not None:
                side.transport.close()


class TcpRelay:
    """TCP ``listen`` -> ``upstream``, each direction through a :class:`StreamDirection`."""

    def __init__(self, listen: tuple[str, int], upstream: tuple[str, int], up: Impairment,
                 down: Impairment, seed: int = 0) -> None:
        self.listen, self.upstream = listen, upstream
        self.up_imp, self.down_imp, self.seed = up, down, seed
        self.stats = {"up": Counters(), "down": Counters(), "connections": 0}
        self._server: asyncio.Server | None = None
        self._tasks: set[asyncio.Task[None]] = set()

    async def start(self) -> None:
        self._server = await asyncio.start_server(self._accept, *self.listen)

    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        n = self.stats["connections"]
        assert isinstance(n, int)
        self.stats["connections"] = n + 1
        try:
            up_r, up_w = await asyncio.open_connection(*self.upstream)
        except OSError:
            writer.close()
            return
        seed = self.seed + 2 * n
        a = asyncio.create_task(self._pump(reader, up_w, StreamDirection(self.up_imp, seed),
                                           self.stats["up"]))
        b = asyncio.create_task(self._pump(up_r, writer,
                                           StreamDirection(self.down_imp, seed + 1),
                                           self.stats["down"]))
        for t in (a, b):
            self._tasks.add(t)
            t.add_done_callback(self._tasks.discard)
        await asyncio.wait({a, b}, return_when=asyncio.FIRST_COMPLETED)
        for t in (a, b):
            t.cancel()
        for w in (writer, up_w):
            w.close()

    async def _pump(self, src: asyncio.StreamReader, dst: asyncio.StreamWriter,
                    model: StreamDirection, counters: Any) -> None:
        loop = asyncio.get_running_loop()
        queue: asyncio.Queue[tuple[float, bytes] | None] = asyncio.Queue()
        room = asyncio.Event()
        room.set()
        held = 0

        async def deliver() -> None:
            nonlocal held
            while (item := await queue.get()) is not None:
                due, data = item
                wait = due - loop.time()
                if wait > 0:
                    await asyncio.sleep(wait)
                dst.write(data)
                await dst.drain()
                held -= len(data)
                if held <= MAX_QUEUED:
                    room.set()

        out = asyncio.create_task(deliver())
        try:
            while chunk := await src.read(64 * 1024):
                now = loop.time()
                for i in range(0, len(chunk), MSS):
                    seg = chunk[i:i + MSS]
                    due = model.send(now, len(seg))
                    counters.packets += 1
                    counters.bytes += len(seg)
                    counters.delays_ms.append((due - now) * 1e3)
                    held += len(seg)
                    queue.put_nowait((due, seg))
                if held > MAX_QUEUED:
                    room.clear()
                    await room.wait()
            queue.put_nowait(None)
            await out
        finally:
            out.cancel()

    def close(self) -> None:
        if self._server is not None:
            self._server.close()
        for t in list(self._tasks):
            t.cancel()


def _ports(text: str) -> tuple[int, int]:
    a, _, b = text.partition(":")
    return int(a), int(b or a)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m telegrasp.lab.wan.relay",
                                description="An impaired UDP and TCP link (user space).")
    p.add_argument("--listen", required=True, help="address to listen on")
    p.add_argument("--upstream", required=True, help="address to forward to")
    p.add_argument("--udp", action="append", default=[], type=_ports, metavar="P[:Q]")
    p.add_argument("--tcp", action="append", default=[], type=_ports, metavar="P[:Q]")
    p.add_argument("--rtt-ms", type=float, default=0.0)
    p.add_argument("--jitter-ms", type=float, default=0.0, help="round-trip jitter, ms")
    p.add_argument("--loss", type=float, default=0.0, help="per direction, 0-1")
    p.add_argument("--burst", action="store_true", help="losses in bursts (Gilbert)")
    p.add_argument("--duplicate", type=float, default=0.0)
    p.add_argument("--reorder", type=float, default=0.0)
    p.add_argument("--rate-mbit", type=float, default=None, help="per direction")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--stats", type=Path, default=None, help="write the counters here at exit")
    return p.parse_args(argv)


def impairment(args: argparse.Namespace) -> Impairment:
    base = Impairment.for_rtt(args.rtt_ms, args.jitter_ms, args.loss, args.burst,
                              args.rate_mbit)
    return Impairment(base.delay_ms, base.jitter_ms, base.loss, base.burst, base.burst_len,
                      args.duplicate, args.reorder, base.reorder_ms, base.rate_mbit,
                      base.queue_ms)


async def serve(args: argparse.Namespace) -> dict[str, Any]:
    imp = impairment(args)
    relays: list[UdpRelay | TcpRelay] = []
    for i, (p, q) in enumerate(args.udp):
        relays.append(UdpRelay((args.listen, p), (args.upstream, q), imp, imp, args.seed + 10 * i))
    for i, (p, q) in enumerate(args.tcp):
        relays.append(TcpRelay((args.listen, p), (args.upstream, q), imp, imp,
                               args.seed + 100 + 10 * i))
    for r in relays:
        await r.start()
    print(f"relay ready: {args.listen} -> {args.upstream}, {imp}", flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    await stop.wait()
    for r in relays:
        r.close()
    return {f"{'udp' if isinstance(r, UdpRelay) else 'tcp'}:{r.listen[1]}":
            {k: (v.as_dict() if isinstance(v, Counters) else v) for k, v in r.stats.items()}
            for r in relays}


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    try:
        stats = asyncio.run(serve(args))
    except (OSError, ValueError) as exc:
        print(f"relay: {exc}", file=sys.stderr)
        sys.exit(2)
    if args.stats is not None:
        args.stats.write_text(json.dumps(stats, indent=1) + "\n")


if __name__ == "__main__":
    main()
