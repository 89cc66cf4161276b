"""Who gets which bytes of the video stream: the server's pure bookkeeping, no sockets.

:class:`Fanout` decides which viewer gets which TS bytes, where a viewer starts
(at a keyframe chunk, with the current GOP sent at once), and when one is
dropped for falling behind.  :class:`PendingTable` bounds the connections still
in the video hello, per source (:func:`source_of`) and in all.  The socket
shell that drives both is :class:`telegrasp.executor.video.server.TsServer`.
"""

from __future__ import annotations

import ipaddress
from collections import deque
from dataclasses import dataclass, field

from telegrasp.protocol.video_auth import Role

#: The role of every viewer of a server without a key (there is no hello to tell).
UNKEYED = "viewer"


def source_of(host: str) -> str:
    """The source a connection from ``host`` counts against in the pending table.

    An IPv4 address (also one mapped into IPv6 by a dual-stack listener) is its
    own source; IPv6 addresses count by their /64, the smallest block an end site
    is given, since one host can pick addresses from it at will.
    """
    try:
        ip = ipaddress.ip_address(host.partition("%")[0])
    except ValueError:
        return host
    if isinstance(ip, ipaddress.IPv6Address):
        if ip.ipv4_mapped is not None:
            return str(ip.ipv4_mapped)
        return str(ipaddress.IPv6Network((ip, 64), strict=False))
    return str(ip)


class PendingTable:
    """Which connections may wait in the video hello: pure bookkeeping, no sockets.

    A source holds at most ``max_per_source`` connections; a new one beyond
    that is refused, so a source that floods only ever competes with itself.
    When all ``max_pending`` places are taken, a newcomer takes the place of the
    newest connection of the source holding the most (the one whose first
    connection is the oldest among equals), provided that source still holds
    at least as many as the newcomer's afterwards; else the newcomer is
    refused, unless its source has nothing pending: that one always gets in.
    So a source with one connection loses it only when every pending
    connection comes from a different source (then the oldest goes): the
    commander's hello survives any number of connections from fewer than
    ``max_pending`` other sources.

    Parameters
    ----------
    max_pending : int
        Most connections in the hello in all, count.
    max_per_source : int
        Most connections in the hello from one source (:func:`source_of`), count.
    """

    def __init__(self, max_pending: int, max_per_source: int) -> None:
        if max_pending < 1 or max_per_source < 1:
            raise ValueError(
                f"max_pending ({max_pending}) and max_per_source ({max_per_source}) must be >= 1"
            )
        self.max_pending = max_pending
        self.max_per_source = max_per_source
        # source -> {connection: arrival number}, oldest first
        self._sources: dict[str, dict[int, int]] = {}
        self._source: dict[int, str] = {}
        self._arrivals = 0

    def __len__(self) -> int:
        return len(self._source)

    def __contains__(self, conn: int) -> bool:
        return conn in self._source

    def count(self, source: str) -> int:
        """Connections from ``source`` in the hello now."""
        return len(self._sources.get(source, ()))

    def make_room(self, source: str) -> tuple[bool, int | None]:
        """Before a new connection from ``source`` is added: whether to take it, and
        which connection to close first to make room for it (None: no need)."""
        n = self.count(source)
        if n >= self.max_per_source:
            return False, None
        if len(self._source) < self.max_pending:
            return True, None
        largest = max(
            ((len(c), -next(iter(c.values())), s) for s, c in self._sources.items() if s != source),
            default=None,
        )
        if largest is None:  # all of them are this source's own
            return False, None
        most, _, victim = largest
        if most >= n + 2 or n == 0:
            return True, next(reversed(self._sources[victim]))
        return False, None

    def add(self, conn: int, source: str) -> None:
        """``conn`` from ``source`` is now in the hello (after :meth:`make_room`)."""
        self._arrivals += 1
        self._sources.setdefault(source, {})[conn] = self._arrivals
        self._source[conn] = source

    def remove(self, conn: int) -> None:
        """``conn`` left the hello (admitted, failed, timed out, evicted)."""
        source = self._source.pop(conn, None)
        if source is None:
            return
        conns = self._sources[source]
        del conns[conn]
        if not conns:
            del self._sources[source]


@dataclass
class _Viewer:
    """Fan-out state of one viewer."""

    name: str
    joined_at: float
    role: str = UNKEYED
    live: bool = False  # has received the start of a keyframe
    queue: deque[tuple[memoryview, float]] = field(default_factory=deque)
    queued_bytes: int = 0
    sent_bytes: int = 0
    frames: int = 0


@dataclass(frozen=True)
class Drop:
    """A viewer the fan-out gave up on, and why."""

    viewer: int
    reason: str


class Fanout:
    """Who gets which TS bytes: pure bookkeeping, no sockets.

    Parameters
    ----------
    max_queue_bytes : int
        A viewer with more unsent bytes is dropped.
    max_lag_s : float
        A viewer whose oldest unsent chunk was published longer ago is dropped, s.
    """

    def __init__(self, max_queue_bytes: int, max_lag_s: float, gop_cache: bool = True) -> None:
        self.max_queue_bytes = max_queue_bytes
        self.max_lag_s = max_lag_s
        self.gop_cache = gop_cache
        self._viewers: dict[int, _Viewer] = {}
        self._gop: list[bytes] = []  # the last keyframe chunk and the chunks since
        self._gop_bytes = 0

    def __len__(self) -> int:
        return len(self._viewers)

    def __contains__(self, viewer: int) -> bool:
        return viewer in self._viewers

    def add(
        self, viewer: int, name: str, now: float, role: str = UNKEYED, preamble: bytes = b""
    ) -> None:
        """A viewer connected: it gets the current GOP at once, or waits for a keyframe.

        ``preamble`` (the hello's answer) goes out before any stream byte.
        """
        v = _Viewer(name, now, role)
        self._viewers[viewer] = v
        if preamble:
            v.queue.append((memoryview(preamble), now))
            v.queued_bytes += len(preamble)
        # Only a GOP that fits comfortably in the viewer's queue is replayed.
        if self._gop and self._gop_bytes <= self.max_queue_bytes // 2:
            v.live = True
            for chunk in self._gop:
                v.queue.append((memoryview(chunk), now))
                v.queued_bytes += len(chunk)
                v.frames += 1

    def remove(self, viewer: int) -> _Viewer | None:
        """Forget a viewer (closed or dropped); returns its state."""
        return self._viewers.pop(viewer, None)

    def victim(self) -> int | None:
        """Whom to drop so the commander gets a place: the longest-connected ordinary
        viewer; with only commanders, the oldest of them (most likely a stale
        connection of a commander that has since reconnected); None when empty."""
        commander = Role.COMMANDER.value
        for pool in (
            [(v.joined_at, vid) for vid, v in self._viewers.items() if v.role != commander],
            [(v.joined_at, vid) for vid, v in self._viewers.items()],
        ):
            if pool:
                return min(pool)[1]
        return None

    def publish(self, chunk: bytes, key: bool, now: float) -> list[Drop]:
        """Queue one frame's TS chunk for every live viewer.

        A waiting viewer goes live at a keyframe.  Returns the viewers that
        have fallen too far behind; the caller closes and removes them.
        """
        if self.gop_cache:
            if key:
                self._gop, self._gop_bytes = [chunk], len(chunk)
            elif self._gop:
                self._gop.append(chunk)
                self._gop_bytes += len(chunk)
        view = memoryview(chunk)
        drops: list[Drop] = []
        for vid, v in self._viewers.items():
            if not v.live and not key:
                continue
            v.live = True
            v.queue.append((view, now))
            v.queued_bytes += len(chunk)
            v.frames += 1
            reason = self._behind(v, now)
            if reason:
                drops.append(Drop(vid, reason))
        return drops

    def _behind(self, v: _Viewer, now: float) -> str | None:
        if v.queued_bytes > self.max_queue_bytes:
            return f"{v.queued_bytes} bytes unsent (limit {self.max_queue_bytes})"
        if v.queue and now - v.queue[0][1] > self.max_lag_s:
            return f"{now - v.queue[0][1]:.2f} s behind (limit {self.max_lag_s:g} s)"
        return None

    def pending(self, viewer: int) -> memoryview | None:
        """The next bytes to send to ``viewer``, or None when it is up to date."""
        v = self._viewers[viewer]
        return v.queue[0][0] if v.queue else None

    def sent(self, viewer: int, n: int) -> None:
        """``n`` bytes of :meth:`pending` went out."""
        v = self._viewers[viewer]
        v.sent_bytes += n
        v.queued_bytes -= n
        head, t = v.queue[0]
        if n >= len(head):
            v.queue.popleft()
        else:
            v.queue[0] = (head[n:], t)

    def check(self, now: float) -> list[Drop]:
        """Viewers that are behind at ``now`` even without new frames."""
        return [Drop(vid, r) for vid, v in self._viewers.items() if (r := self._behind(v, now))]

    def has_live(self) -> bool:
        """True when at least one viewer is connected (live or waiting)."""
        return bool(self._viewers)
