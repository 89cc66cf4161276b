"""The MPEG-TS/TCP server: any number of viewers, none of them able to stall the encoder.

:class:`~.fanout.Fanout` is the pure core (:mod:`telegrasp.executor.video.fanout`):
which viewer gets which bytes, where a viewer starts, and when one is dropped for
falling behind (too many unsent bytes, or its oldest unsent frame too old). A
joining viewer starts at a keyframe chunk (which begins with PAT and PMT, so it is a
clean start for any demuxer): the server keeps the current GOP (the last keyframe
and the frames since) and sends it to a new viewer at once, so the viewer can decode
up to the newest frame within milliseconds instead of waiting for a keyframe to be
encoded (a forced keyframe follows anyway, as DESIGN §2 asks).
:class:`TsServer` is the socket shell: one I/O thread with a selector that
accepts viewers, writes with non-blocking sockets, and reads (and discards)
whatever viewers send, so garbage, silence and vanishing peers cost nothing.
The encoder thread only appends to a queue and wakes the I/O thread.

With a key, every connection first goes through the video hello of
PROTOCOL.md §10 (:mod:`telegrasp.protocol.video_auth`): it is *pending* until it has
answered the challenge, gets no byte of the stream meanwhile, and is closed at
once on a wrong answer or after ``hello_timeout_s`` of silence.  Pending
connections are bounded on their own by :class:`~.fanout.PendingTable` (at most
``max_pending_per_source`` from one source, refused beyond that; at most
``max_pending`` in all, where a newcomer takes the place of the newest
connection of the source holding the most) and never hold one of the
``max_viewers`` places, which only authenticated viewers take; a viewer that
authenticates as the commander always gets one (the longest-connected ordinary
viewer is dropped for it).
Without a key there is no hello: the stream starts at the first byte, as
``ffplay tcp://...`` expects.
"""

from __future__ import annotations

import errno
import logging
import os
import selectors
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable

from telegrasp.executor.video.config import VideoConfig
from telegrasp.executor.video.encoder import EncodedFrame
from telegrasp.executor.video.fanout import UNKEYED, Drop, Fanout, PendingTable, source_of
from telegrasp.protocol.video_auth import (
    NONCE_BYTES,
    Admitted,
    Role,
    ServerHandshake,
    Status,
    VideoAuthError,
)

log = logging.getLogger(__name__)

#: How long to keep trying a port that is still in use (a previous executor exiting), s.
BIND_RETRY_S = 3.0

#: At most one warning about refused viewers per this long (a viewer that retries
#: at once would otherwise fill the log), s.
REFUSAL_LOG_EVERY_S = 10.0

#: Encoded frames the encoder may queue for the I/O thread; beyond that the oldest
#: is dropped (and counted), so a stalled I/O thread cannot grow memory without end.
INBOX_FRAMES = 90

#: Pause after an unexpected error in the I/O loop, so a persistent one cannot spin, s.
ERROR_PAUSE_S = 0.05

#: Most bytes read at once from a connection still in the hello (its line is < 160).
HELLO_READ = 512



class _LogLimiter:
    """At most one log line per ``every_s``; counts the ones held back."""

    def __init__(self, every_s: float) -> None:
        self.every_s = every_s
        self._next = float("-inf")
        self._held = 0

    def ready(self, now: float) -> str | None:
        """None to stay quiet now; else a suffix naming the lines held back (maybe "")."""
        if now < self._next:
            self._held += 1
            return None
        more = f" ({self._held} more since the last warning)" if self._held else ""
        self._held = 0
        self._next = now + self.every_s
        return more


@dataclass(frozen=True)
class ServerStats:
    """Counters of a :class:`TsServer` since start."""

    address: tuple[str, int]
    viewers: int
    pending: int
    accepted: int
    refused: int
    dropped_slow: int
    closed_by_peer: int
    garbage_bytes: int
    bytes_sent: int
    inbox_dropped: int
    io_errors: int
    hello_failed: int
    hello_timeouts: int
    pending_refused: int
    pending_evicted: int
    evicted_for_commander: int


@dataclass
class _Pending:
    """A connection still in the video hello."""

    sock: socket.socket
    name: str
    hello: ServerHandshake
    deadline: float


class TsServer:
    """Serves the MPEG-TS stream over TCP to any number of viewers.

    Parameters
    ----------
    config : VideoConfig
        Viewer limits (queue, lag, send buffer, count).
    host, port : str, int
        Where to listen (port 0: any free port; see :attr:`address`).
    on_join : callable, optional
        Called (on the I/O thread) when a viewer connects (with a key: once it
        has authenticated); the pipeline asks the encoder for a keyframe here.
    clock : callable
        Monotonic clock, s.
    key : bytes, optional
        The pre-shared key of the command link: every viewer must pass the
        video hello with it first (PROTOCOL.md §10).  None: no hello.
    """

    def __init__(
        self,
        config: VideoConfig,
        host: str,
        port: int,
        on_join: Callable[[], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
        key: bytes | None = None,
    ) -> None:
        self.config = config
        self._on_join = on_join
        self._clock = clock
        self._key = key
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        self._listener = socket.socket(family, socket.SOCK_STREAM)
        # A restarted executor must get its port back at once, not after TIME_WAIT.
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        deadline = time.monotonic() + BIND_RETRY_S
        while True:
            try:
                self._listener.bind((host, port))
                break
            except OSError as exc:
                # A crashed executor's encoder process may hold the port for a moment more.
                if exc.errno == errno.EADDRINUSE and time.monotonic() < deadline:
                    time.sleep(0.05)
                    continue
                self._listener.close()
                raise OSError(
                    exc.errno, f"video server cannot listen on {host}:{port}: {exc.strerror}"
                ) from None
        self._listener.listen(64)
        self._listener.setblocking(False)
        self.address: tuple[str, int] = self._listener.getsockname()[:2]
        self._fanout = Fanout(
            config.viewer_queue_bytes, config.viewer_max_lag_s, gop_cache=config.gop_cache
        )
        self._socks: dict[int, socket.socket] = {}
        self._pending: dict[int, _Pending] = {}  # oldest first
        self._pending_table = PendingTable(config.max_pending, config.max_pending_per_source)
        self._inbox: deque[tuple[bytes, bool]] = deque()
        self._lock = threading.Lock()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._woken = False
        self._stop = False
        self._sel = selectors.DefaultSelector()
        self._counts = dict.fromkeys(
            (
                "accepted",
                "refused",
                "dropped_slow",
                "closed_by_peer",
                "garbage_bytes",
                "bytes_sent",
                "inbox_dropped",
                "io_errors",
                "hello_failed",
                "hello_timeouts",
                "pending_refused",
                "pending_evicted",
                "evicted_for_commander",
            ),
            0,
        )
        self._n_viewers = 0
        self._refusal_log = _LogLimiter(REFUSAL_LOG_EVERY_S)
        self._hello_log = _LogLimiter(REFUSAL_LOG_EVERY_S)
        self._thread: threading.Thread | None = None

    # -- encoder side (any thread) -------------------------------------------------

    def wants_frames(self) -> bool:
        """True while any viewer is connected."""
        return self._n_viewers > 0

    def flushed(self) -> bool:
        """No frame waits for the I/O thread."""
        with self._lock:
            return not self._inbox

    def on_frame(self, frame: EncodedFrame) -> None:
        """Queue an encoded frame for the viewers; never blocks."""
        self.publish(frame.ts, frame.key)

    def publish(self, chunk: bytes, key: bool) -> None:
        """Queue one frame's TS packets; ``key`` marks a keyframe chunk."""
        with self._lock:
            if len(self._inbox) >= INBOX_FRAMES:
                # The I/O thread is not draining (stalled): old frames are worthless
                # live; viewers see the gap and wait for the next keyframe.
                self._inbox.popleft()
                self._counts["inbox_dropped"] += 1
            self._inbox.append((chunk, key))
            wake = not self._woken
            self._woken = True
        if wake:
            try:
                self._wake_w.send(b"\0")
            except OSError:  # closed during shutdown, or already full: it will wake anyway
                pass

    # -- lifecycle -----------------------------------------------------------------

    def start(self) -> None:
        """Start the I/O thread."""
        self._sel.register(self._listener, selectors.EVENT_READ, "listen")
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._thread = threading.Thread(target=self._run, name="video-server", daemon=True)
        self._thread.start()
        log.info(
            "video: serving MPEG-TS on tcp://%s:%d (%s)",
            *self.address,
            "viewers authenticate with the key" if self._key else "no key: no hello",
        )

    def close(self) -> None:
        """Stop serving and close every socket."""
        self._stop = True
        try:
            self._wake_w.send(b"\0")
        except OSError:
            pass
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        for fd in list(self._socks):
            self._close_viewer(fd, None)
        for fd in list(self._pending):
            self._close_pending(fd)
        self._sel.close()
        for s in (self._listener, self._wake_r, self._wake_w):
            s.close()

    def stats(self) -> ServerStats:
        """A snapshot of the counters."""
        return ServerStats(
            address=self.address,
            viewers=self._n_viewers,
            pending=len(self._pending),
            **self._counts,
        )

    # -- I/O thread ----------------------------------------------------------------

    def _run(self) -> None:
        while not self._stop:
            try:
                self._step()
            except Exception:
                # One bad event must not end the service silently (the encoder would
                # go on queueing for viewers nobody serves): log, count, carry on.
                log.exception("video: error in the server's I/O loop; continuing")
                self._counts["io_errors"] += 1
                time.sleep(ERROR_PAUSE_S)

    def _step(self) -> None:
        """One round of the I/O loop: wait for events, handle them, deliver, check lag."""
        for key, events in self._sel.select(timeout=0.1):
            tag = key.data
            if tag == "listen":
                self._accept()
            elif tag == "wake":
                self._drain_wake()
            elif tag == "pending":
                self._read_pending(key.fd)
            else:
                fd = key.fd
                if events & selectors.EVENT_READ:
                    self._read(fd)
                if fd in self._socks and events & selectors.EVENT_WRITE:
                    self._flush(fd)
        self._deliver()
        now = self._clock()
        for drop in self._fanout.check(now):
            self._drop(drop)
        self._expire_pending(now)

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
                log.warning("video: accept failed: %s", exc)
                return
            name = f"{addr[0]}:{addr[1]}"
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if self._key is not None:
                self._start_hello(sock, name, source_of(addr[0]))
                continue
            if len(self._fanout) >= self.config.max_viewers:
                self._counts["refused"] += 1
                sock.close()
                self._log_refusal(name)
                continue
            self._start_viewer(sock, name, UNKEYED, b"")

    def _start_viewer(self, sock: socket.socket, name: str, role: str, preamble: bytes) -> None:
        """Serve the stream on ``sock`` from now on (``preamble`` first)."""
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.config.viewer_sndbuf_bytes)
        fd = sock.fileno()
        self._socks[fd] = sock
        self._fanout.add(fd, name, self._clock(), role, preamble)
        self._n_viewers = len(self._fanout)
        self._sel.register(sock, selectors.EVENT_READ, "viewer")
        self._counts["accepted"] += 1
        if self._key is None:
            log.info("video: viewer %s connected (%d now)", name, self._n_viewers)
        else:
            log.info("video: %s %s authenticated (%d viewers now)", role, name, self._n_viewers)
        self._flush(fd)  # the answer and the cached GOP, if any
        if self._on_join is not None:
            self._on_join()

    def _log_refusal(self, name: str) -> None:
        """Warn about a refused viewer, at most once per ``REFUSAL_LOG_EVERY_S``."""
        more = self._refusal_log.ready(self._clock())
        if more is not None:
            log.warning(
                "video: refusing viewer %s: %d viewers already (max_viewers)%s",
                name,
                len(self._fanout),
                more.replace(" more ", " more refused "),
            )

    # -- the video hello (with a key) ------------------------------------------------

    def _start_hello(self, sock: socket.socket, name: str, source: str) -> None:
        """Send the challenge; the connection is pending until it answers."""
        assert self._key is not None
        # A flood from a few sources must not push anyone else's hello (the
        # commander's among them) out before it is answered: see PendingTable.
        take, victim = self._pending_table.make_room(source)
        if not take:
            # Closed before the challenge: a flood costs no random nonce and no send.
            self._counts["pending_refused"] += 1
            sock.close()
            more = self._hello_log.ready(self._clock())
            if more is not None:
                log.warning(
                    "video: refusing %s: %d connections from %s already in the hello%s",
                    name,
                    self._pending_table.count(source),
                    source,
                    more,
                )
            return
        if victim is not None:
            self._counts["pending_evicted"] += 1
            self._close_pending(victim)
        hello = ServerHandshake(self._key, os.urandom(NONCE_BYTES))
        try:
            sent = sock.send(hello.hello)
        except OSError:
            sent = -1
        if sent != len(hello.hello):  # 50 bytes into an empty send buffer: the peer is gone
            self._counts["hello_failed"] += 1
            sock.close()
            return
        fd = sock.fileno()
        deadline = self._clock() + self.config.hello_timeout_s
        self._pending[fd] = _Pending(sock, name, hello, deadline)
        self._pending_table.add(fd, source)
        self._sel.register(sock, selectors.EVENT_READ, "pending")

    def _read_pending(self, fd: int) -> None:
        p = self._pending.get(fd)
        if p is None:
            return
        try:
            data = p.sock.recv(HELLO_READ)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            data, why = b"", f"read error: {exc.strerror}"
        else:
            why = "closed during the hello"
        try:
            if not data:
                raise VideoAuthError("CLOSED", why)
            admitted = p.hello.receive(data)
        except VideoAuthError as exc:
            self._counts["hello_failed"] += 1
            self._close_pending(fd)
            more = self._hello_log.ready(self._clock())
            if more is not None:
                log.warning("video: dropped %s in the hello: %s%s", p.name, exc, more)
            return
        if admitted is not None:
            self._admit(fd, p, admitted)

    def _admit(self, fd: int, p: _Pending, admitted: Admitted) -> None:
        """The connection proved the key: give it a place (or say FULL)."""
        del self._pending[fd]
        self._pending_table.remove(fd)
        self._sel.unregister(p.sock)
        if len(self._fanout) >= self.config.max_viewers:
            victim = self._fanout.victim() if admitted.role is Role.COMMANDER else None
            if victim is None:
                self._counts["refused"] += 1
                try:
                    p.sock.send(p.hello.answer(admitted, Status.FULL))
                except OSError:
                    pass
                p.sock.close()
                self._log_refusal(p.name)
                return
            self._counts["evicted_for_commander"] += 1
            self._close_viewer(victim, "dropped to make room for the commander")
        self._counts["garbage_bytes"] += len(admitted.rest)
        self._start_viewer(
            p.sock, p.name, admitted.role.value, p.hello.answer(admitted, Status.OK)
        )

    def _expire_pending(self, now: float) -> None:
        for fd, p in list(self._pending.items()):
            if now < p.deadline:
                break  # oldest first: the rest are younger
            self._counts["hello_timeouts"] += 1
            self._close_pending(fd)
            more = self._hello_log.ready(now)
            if more is not None:
                log.warning(
                    "video: dropped %s: no answer to the hello within %g s%s",
                    p.name,
                    self.config.hello_timeout_s,
                    more,
                )

    def _close_pending(self, fd: int) -> None:
        p = self._pending.pop(fd, None)
        if p is None:
            return
        self._pending_table.remove(fd)
        try:
            self._sel.unregister(p.sock)
        except (KeyError, ValueError):
            pass
        p.sock.close()

    def _read(self, fd: int) -> None:
        sock = self._socks[fd]
        try:
            data = sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._close_viewer(fd, f"read error: {exc.strerror}")
            self._counts["closed_by_peer"] += 1
            return
        if not data:
            self._close_viewer(fd, "closed by viewer")
            self._counts["closed_by_peer"] += 1
            return
        # Viewers have nothing to say on this stream; what they send is ignored.
        self._counts["garbage_bytes"] += len(data)

    def _deliver(self) -> None:
        with self._lock:
            items = list(self._inbox)
            self._inbox.clear()
            self._woken = False
        now = self._clock()
        for chunk, key in items:
            for drop in self._fanout.publish(chunk, key, now):
                self._drop(drop)
        if items:
            for fd in list(self._socks):
                self._flush(fd)

    def _flush(self, fd: int) -> None:
        sock = self._socks[fd]
        while (view := self._fanout.pending(fd)) is not None:
            try:
                n = sock.send(view)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                gone = exc.errno in (errno.EPIPE, errno.ECONNRESET)
                self._close_viewer(
                    fd, "closed by viewer" if gone else f"send error: {exc.strerror}"
                )
                self._counts["closed_by_peer"] += 1
                return
            self._fanout.sent(fd, n)
            self._counts["bytes_sent"] += n
        want = selectors.EVENT_READ | (selectors.EVENT_WRITE if view is not None else 0)
        self._sel.modify(sock, want, "viewer")

    def _drop(self, drop: Drop) -> None:
        if drop.viewer in self._socks:
            self._counts["dropped_slow"] += 1
            self._close_viewer(drop.viewer, f"dropped, too slow: {drop.reason}")

    def _close_viewer(self, fd: int, reason: str | None) -> None:
        sock = self._socks.pop(fd, None)
        state = self._fanout.remove(fd)
        self._n_viewers = len(self._fanout)
        if sock is None:
            return
        try:
            self._sel.unregister(sock)
        except (KeyError, ValueError):
            pass
        sock.close()
        if reason is not None and state is not None:
            log.info(
                "video: viewer %s %s after %d frames, %d bytes",
                state.name,
                reason,
                state.frames,
                state.sent_bytes,
            )
