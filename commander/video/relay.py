"""Re-serve a received stream as plain MPEG-TS on loopback (``video-view --serve``).

Standard tools (``ffplay tcp://...``, ``ffprobe``) cannot pass the video hello
of a keyed executor; the commander's receiver can, and hands the bytes it
receives to a :class:`TsRelay`, which serves them with no hello to any
number of local clients.  Fed with the pieces of
:class:`~telegrasp.commander.video.ts.TsSegmenter`, a client starts at a
piece marked as a start (PAT, PMT and a keyframe): the relay keeps the pieces
since the newest start (when they fit) and sends them to a joining client at
once, otherwise the client waits for the next start.  The limits are those
of the executor's own server (:mod:`telegrasp.executor.video.config` defaults).

The relay offers an unauthenticated copy of the stream, so it listens on a
loopback address only.  One I/O thread with a selector accepts clients,
writes with non-blocking sockets and discards whatever clients send.  Each
client's queue is bounded: one with more than ``max_queue_bytes`` unsent, or
whose oldest unsent piece is older than ``max_lag_s``, is dropped, so a
stalled client costs the others nothing.
"""

from __future__ import annotations

import errno
import logging
import selectors
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

from telegrasp.commander.video.ts import TsSegmenter
from telegrasp.shared.config import is_loopback

log = logging.getLogger(__name__)

#: Unsent bytes one client may have queued before it is dropped.
MAX_QUEUE_BYTES = 1 << 20

#: A client whose oldest unsent piece was published longer ago is dropped, s.
MAX_LAG_S = 1.0

#: Most clients at once; a client beyond that is closed at once.
MAX_CLIENTS = 32

#: Kernel send buffer asked for each client socket: small, so a slow client
#: shows up in its queue (and is dropped) instead of hiding in the kernel.
SNDBUF_BYTES = 256 * 1024

#: Pieces the receiver may queue for the I/O thread before the oldest is dropped.
INBOX_PIECES = 512


@dataclass
class _Client:
    name: str
    live: bool = False  # has been sent the start of a keyframe
    queue: deque[tuple[memoryview, float]] = field(default_factory=deque)
    queued_bytes: int = 0


class TsRelay:
    """A plain MPEG-TS server on loopback, fed piece by piece.

    Parameters
    ----------
    host, port : str, int
        Where to listen: a loopback address (port 0: any free port; see
        :attr:`address`).
    max_queue_bytes : int
        A client with more unsent bytes is dropped.
    max_lag_s : float
        A client whose oldest unsent piece was published longer ago is dropped, s.
    max_clients : int
        Most clients at once.
    clock : callable
        Monotonic clock, s.

    Raises
    ------
    ValueError
        When ``host`` is not a loopback address.
    OSError
        When the address cannot be bound.
    """

    def __init__(self, host: str, port: int, max_queue_bytes: int = MAX_QUEUE_BYTES,
                 max_lag_s: float = MAX_LAG_S, max_clients: int = MAX_CLIENTS,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not is_loopback(host):
            raise ValueError(f"{host}: the relay serves on a loopback address only")
        self.max_queue_bytes = max_queue_bytes
        self.max_lag_s = max_lag_s
        self.max_clients = max_clients
        self._clock = clock
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._listener = socket.socket(family, socket.SOCK_STREAM)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._listener.bind((host, port))
        except OSError:
            self._listener.close()
            raise
        self._listener.listen(16)
        self._listener.setblocking(False)
        self.address: tuple[str, int] = self._listener.getsockname()[:2]
        self._clients: dict[int, tuple[socket.socket, _Client]] = {}
        self._gop: list[bytes] = []  # the newest start piece and the pieces since
        self._gop_bytes = 0
        self._inbox: deque[tuple[bytes, bool]] = deque(maxlen=INBOX_PIECES)
        self._lock = threading.Lock()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._stop = False
        self._sel = selectors.DefaultSelector()
        self._thread: threading.Thread | None = None
        self.dropped_slow = 0

    @property
    def clients(self) -> int:
        """Clients connected now."""
        return len(self._clients)

    # -- feeding side (any thread) -------------------------------------------------

    def publish(self, piece: bytes, start: bool) -> None:
        """Queue one piece of whole TS packets; ``start``: a client may begin here."""
        with self._lock:
            self._inbox.append((piece, start))
        self._wake()

    def feeder(self) -> Callable[[bytes, bool], None]:
        """A receiver stream listener, ``fn(data, fresh)``, that cuts and publishes."""
        segmenter = TsSegmenter()

        def on_bytes(data: bytes, fresh: bool) -> None:
            if fresh:
                segmenter.reset()
            for piece, start in segmenter.feed(data):
                self.publish(piece, start)

        return on_bytes

    # -- lifecycle -----------------------------------------------------------------

    def start(self) -> None:
        """Start the I/O thread."""
        self._sel.register(self._listener, selectors.EVENT_READ, None)
        self._sel.register(self._wake_r, selectors.EVENT_READ, None)
        self._thread = threading.Thread(target=self._run, name="video-relay", daemon=True)
        self._thread.start()
        log.info("video: re-serving plain MPEG-TS on tcp://%s:%d", *self.address)

    def close(self) -> None:
        """Stop serving and close every socket."""
        self._stop = True
        self._wake()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        for fd in list(self._clients):
            self._close(fd, None)
        self._sel.close()
        for s in (self._listener, self._wake_r, self._wake_w):
            s.close()

    def _wake(self) -> None:
        try:
            self._wake_w.send(b"\0")
        except OSError:  # full (it will wake anyway) or closed during shutdown
            pass

    # -- I/O thread ----------------------------------------------------------------

    def _run(self) -> None:
        while not self._stop:
            try:
                self._step()
            except Exception:  # one bad event must not end the relay silently
                log.exception("video relay: error in the I/O loop; continuing")
                time.sleep(0.05)

    def _step(self) -> None:
        """One round: wait for events, handle them, deliver, drop the clients behind."""
        for key, events in self._sel.select(timeout=0.1):
            if key.fileobj is self._listener:
                self._accept()
            elif key.fileobj is self._wake_r:
                self._drain_wake()
            else:
                if key.fd in self._clients and events & selectors.EVENT_READ:
                    self._read(key.fd)
                if key.fd in self._clients and events & selectors.EVENT_WRITE:
                    self._flush(key.fd)
        self._deliver()
        now = self._clock()
        for fd, (_, c) in list(self._clients.items()):
            self._check(fd, c, now)

    def _drain_wake(self) -> None:
        try:
            while self._wake_r.recv(4096):
                pass
        except BlockingIOError:
            pass

    def _accept(self) -> None:
        while True:
            try:
                sock, addr = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # e.g. EMFILE: keep serving those we have
                log.warning("video relay: accept failed: %s", exc)
                return
            name = f"{addr[0]}:{addr[1]}"
            if len(self._clients) >= self.max_clients:
                log.warning("video relay: refusing %s: %d clients already", name,
                            len(self._clients))
                sock.close()
                continue
            sock.setblocking(False)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SNDBUF_BYTES)
            client, now = _Client(name), self._clock()
            if self._gop:
                client.live = True
                for piece in self._gop:
                    client.queue.append((memoryview(piece), now))
                    client.queued_bytes += len(piece)
            fd = sock.fileno()
            self._clients[fd] = (sock, client)
            self._sel.register(sock, selectors.EVENT_READ, None)
            log.info("video relay: client %s connected (%d now)", name, len(self._clients))
            self._flush(fd)

    def _deliver(self) -> None:
        with self._lock:
            items = list(self._inbox)
            self._inbox.clear()
        now = self._clock()
        for piece, start in items:
            self._keep(piece, start)
            view = memoryview(piece)
            for fd, (_, c) in list(self._clients.items()):
                if not c.live and not start:
                    continue
                c.live = True
                c.queue.append((view, now))
                c.queued_bytes += len(piece)
                self._check(fd, c, now)
        if items:
            for fd in list(self._clients):
                self._flush(fd)

    def _check(self, fd: int, c: _Client, now: float) -> None:
        """Drop ``c`` when it is too far behind."""
        if c.queued_bytes > self.max_queue_bytes:
            why = f"{c.queued_bytes} bytes unsent (limit {self.max_queue_bytes})"
        elif c.queue and now - c.queue[0][1] > self.max_lag_s:
            why = f"{now - c.queue[0][1]:.2f} s behind (limit {self.max_lag_s:g} s)"
        else:
            return
        self.dropped_slow += 1
        self._close(fd, f"dropped, too slow: {why}")

    def _keep(self, piece: bytes, start: bool) -> None:
        """The pieces a joining client gets at once: since the newest start, if they fit."""
        if start:
            self._gop, self._gop_bytes = [piece], len(piece)
        elif self._gop:
            self._gop.append(piece)
            self._gop_bytes += len(piece)
            if self._gop_bytes > self.max_queue_bytes // 2:
                self._gop, self._gop_bytes = [], 0  # joiners wait for the next start

    def _read(self, fd: int) -> None:
        sock, _ = self._clients[fd]
        try:
            data = sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._close(fd, f"read error: {exc.strerror}")
            return
        if not data:
            self._close(fd, "closed by client")
        # whatever a client sends is ignored

    def _flush(self, fd: int) -> None:
        sock, c = self._clients[fd]
        while c.queue:
            head, t = c.queue[0]
            try:
                n = sock.send(head)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                gone = exc.errno in (errno.EPIPE, errno.ECONNRESET)
                self._close(fd, "closed by client" if gone else f"send error: {exc.strerror}")
                return
            c.queued_bytes -= n
            if n >= len(head):
                c.queue.popleft()
            else:
                c.queue[0] = (head[n:], t)
        want = selectors.EVENT_READ | (selectors.EVENT_WRITE if c.queue else 0)
        self._sel.modify(sock, want, None)

    def _close(self, fd: int, reason: str | None) -> None:
        entry = self._clients.pop(fd, None)
        if entry is None:
            return
        sock, c = entry
        try:
            self._sel.unregister(sock)
        except (KeyError, ValueError):
            pass
        sock.close()
        if reason is not None:
            log.info("video relay: client %s %s", c.name, reason)
