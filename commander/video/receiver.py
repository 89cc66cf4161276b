"""The commander's video receiver: TCP bytes → own TS depacketiser → HEVC decoder → newest frame.

One worker thread connects to the executor's MPEG-TS server, reassembles
access units with :class:`~telegrasp.commander.video.ts.TsDemuxer`, lets
:class:`~telegrasp.commander.video.gate.FrameGate` decide what may be decoded and shown,
decodes with ``av.CodecContext('hevc')`` (low delay, one thread) and puts the
frame into a slot of one: the GUI always gets the newest frame, and a frame
replaced before anyone took it is counted as dropped.  When it is behind (the
GOP a server replays to a joining viewer, a burst after a network stall) it
decodes every frame but converts and shows only the newest, once no more
bytes are waiting; the skipped ones count as dropped too.

Capture time and latency: every frame's capture time comes from the stamp SEI
the executor writes into each access unit (see ``telegrasp.protocol.video_stamp``;
ns since the Unix epoch on the executor's clock, plus a sequence number that
exposes lost frames).  For a stream without the stamp (another encoder), the
33-bit PES PTS is read as the capture time in 90 kHz ticks of the Unix epoch,
unwrapped against the local clock.  Latency = local wall-clock time when the
frame is decoded − capture time, so across hosts it is only as good as the two
clocks' synchronisation (NTP/PTP); on one host it is exact.

Authentication: with the pre-shared key, every connection first passes the
video hello of PROTOCOL.md §10 (:mod:`telegrasp.protocol.video_auth`) before a byte is
decoded; the executor proves the key too, so video from anyone else is never
shown.  The commander's receiver identifies as ``commander`` and always gets a
place at the executor; other tools say ``viewer``.

Faults: when the executor goes away or restarts the receiver reconnects every
``reconnect_s`` (and logs that it keeps trying); after connections that end
without a frame (a server that refuses by hanging up) the wait doubles up to
``reconnect_max_s``; when no frame came for
``stale_after_s`` the video is :attr:`VideoReceiver.stale`; the last good frame
stays available (frozen) through every fault.
"""

from __future__ import annotations

import asyncio
import logging
import os
import select
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, AsyncIterator, Callable

import av
import numpy as np
from telegrasp.commander.video.config import VideoReceiverConfig
from telegrasp.commander.video.gate import FrameGate
from telegrasp.commander.video.ts import AccessUnit, Gap, TsDemuxer
from telegrasp.protocol.video_auth import NONCE_BYTES, ClientHandshake, Role, VideoAuthError
from telegrasp.protocol.video_stamp import Stamp, find_stamp, is_irap
from telegrasp.shared.stats import percentiles

log = logging.getLogger(__name__)

PTS_HZ = 90_000
PTS_WRAP = 1 << 33


def unwrap_pts(pts: int, now: float) -> float:
    """Seconds since the Unix epoch of a 33-bit 90 kHz PTS, unwrapped near ``now``.

    The wrap is every 26.5 h, so any clock within 13 h of the sender's recovers it.
    """
    ref = round(now * PTS_HZ)
    k = round((ref - pts) / PTS_WRAP)
    return (pts + k * PTS_WRAP) / PTS_HZ


#: While catching up, a decoded frame waits at most this long for a newer one, s.
CATCH_UP_MAX_S = 0.05

#: Why a hello failed, by :class:`VideoAuthError` code, as the receiver reports it.
HELLO_ERRORS = {
    "PLAIN": "the executor sent the stream without a video hello: it has no key and this "
    "receiver has one (configure the same key on both, or none)",
    "AUTH": "the executor failed to prove the key (a different key, or not the executor)",
    "FULL": "the executor has no free viewer place (video.max_viewers)",
}


def _readable(sock: socket.socket) -> bool:
    """True when more bytes are already waiting on ``sock``."""
    ready, _, _ = select.select([sock], [], [], 0)
    return bool(ready)


def reconnect_delay(base_s: float, max_s: float, fruitless: int) -> float:
    """Wait before reconnecting after a connection ended, s.

    Parameters
    ----------
    base_s : float
        The normal wait (``reconnect_s``).
    max_s : float
        The longest wait (``reconnect_max_s``; never below ``base_s``).
    fruitless : int
        Connections in a row, this one included, that ended without a frame.

    Returns
    -------
    float
        ``base_s`` after a connection that delivered frames (an executor
        restart is followed within ``base_s``), doubling for each fruitless
        one up to ``max_s``, so a server that accepts and hangs up at once is
        not hammered with connections.
    """
    if fruitless <= 0:
        return base_s
    return min(max(base_s, max_s), base_s * 2.0 ** min(fruitless - 1, 60))


def is_stale(last_frame: float | None, now: float, stale_after_s: float) -> bool:
    """True when no frame came within ``stale_after_s`` of ``now`` (monotonic s)."""
    return last_frame is None or now - last_frame > stale_after_s


@dataclass(frozen=True)
class DecodedFrame:
    """A decoded, trustworthy video frame.

    Attributes
    ----------
    rgb : np.ndarray
        (height, width, 3) uint8 RGB, read-only.
    index : int
        Receiver-local number, 1, 2, ... (keeps counting across reconnects).
    seq : int or None
        The executor's frame sequence number (None for unstamped streams).
    stream_id : int or None
        The executor's stream id (changes when the executor restarts).
    capture_time : float
        Capture time, s since the Unix epoch, executor clock.
    receive_time : float
        When decoding finished, s since the Unix epoch, local clock.
    key : bool
        True for a keyframe.
    decode_s : float
        Decoder and RGB conversion time of this frame, s.
    clock_offset_s : float
        The executor's clock minus this host's when the frame arrived (the heartbeat
        estimate, PROTOCOL.md §6.1; 0 when none): ``capture_time - clock_offset_s``
        is the capture on this host's clock.
    """

    rgb: np.ndarray = field(repr=False)
    index: int
    seq: int | None
    stream_id: int | None
    capture_time: float
    receive_time: float
    key: bool
    decode_s: float
    clock_offset_s: float = 0.0

    @property
    def latency_s(self) -> float:
        """Capture-to-decoded latency, s (across hosts: with the clock offset)."""
        return self.receive_time - (self.capture_time - self.clock_offset_s)


@dataclass(frozen=True)
class ReceiverStats:
    """A snapshot of a :class:`VideoReceiver`'s state and counters (counts since start).

    ``frames_received``: access units that arrived; ``frames_decoded``: those
    decoded and trusted; ``dropped``: decoded frames never handed out (replaced
    in the slot of one before anyone took them, or skipped while catching up);
    ``skipped_waiting_key``: units not decoded while waiting for a keyframe;
    ``lost``: frames missing from the sequence numbers; ``damaged``/``gaps``:
    units or stretches the TS layer found broken; ``rejected_corrupt``: frames
    the decoder flagged corrupt (never shown); ``latency_ms``: capture to
    decoded, p50/p95/p99 over the last ``latency_window`` frames.
    """

    address: str
    connected: bool
    stale: bool
    connects: int
    connect_failures: int
    last_error: str | None
    waiting_for: str | None
    bytes_received: int
    frames_received: int
    frames_decoded: int
    dropped: int
    skipped_waiting_key: int
    lost: int
    damaged: int
    gaps: int
    decode_errors: int
    rejected_corrupt: int
    streams: int
    latency_ms: dict[str, float] | None
    decode_ms: dict[str, float] | None
    since_last_frame_s: float | None

    def as_dict(self) -> dict[str, object]:
        """Plain dict (for JSON)."""
        return dict(self.__dict__)


def _percentiles(values: deque[float], qs: tuple[int, ...]) -> dict[str, float] | None:
    return percentiles(values, qs) if values else None


def _new_decoder() -> av.VideoCodecContext:
    ctx = av.CodecContext.create("hevc", "r")
    ctx.thread_count = 1  # frame threads would add a frame of delay each
    ctx.flags |= av.codec.context.Flags.low_delay
    return ctx


class VideoReceiver:
    """Receives the executor's stream and keeps the newest good frame.

    Parameters
    ----------
    config : VideoReceiverConfig
        Timing and address (``config.url``).
    address : (str, int), optional
        Where the stream is; overrides ``config.url`` (use
        ``config.resolve(executor)`` to derive it from the command address).
    clock, wall_clock : callable
        Monotonic clock (staleness, retries) and wall clock (latency), s.
    key : bytes, optional
        The pre-shared key: pass the video hello with it on every connection
        (the executor must have the same key).  None: expect a plain stream.
    role : Role
        Who this receiver says it is in the hello: ``COMMANDER`` (the
        commander's own video, always given a place) or ``VIEWER``.
    """

    def __init__(
        self,
        config: VideoReceiverConfig,
        address: tuple[str, int] | None = None,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
        key: bytes | None = None,
        role: Role = Role.COMMANDER,
    ) -> None:
        if address is None:
            if config.url is None:
                raise ValueError("VideoReceiver needs an address: set video url or pass address")
            address = config.resolve("0.0.0.0:0")
        self.config = config
        self.host, self.port = address
        self._key = key
        self._role = role
        self._clock = clock
        self._wall = wall_clock
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None
        self._gate = FrameGate()
        self._latest: DecodedFrame | None = None
        self._latest_taken = True
        self._last_frame_mono: float | None = None
        self._index = 0
        # (loop, future, after): resolved by the first frame with index > after.
        self._waiters: list[
            tuple[asyncio.AbstractEventLoop, asyncio.Future[DecodedFrame | None], int]
        ] = []
        self._listeners: list[Callable[[DecodedFrame], None]] = []
        self._stream_listeners: list[Callable[[bytes, bool], None]] = []
        self._latency: deque[float] = deque(maxlen=config.latency_window)
        self._clock_offset = 0.0
        self._decode: deque[float] = deque(maxlen=config.latency_window)
        self._connected = False
        self._connects = 0
        self._connect_failures = 0
        self._last_error: str | None = None
        self._bytes = 0
        self._dropped = 0
        # The newest decoded frame not yet shown: (monotonic time, av frame, stamp, pts,
        # keyframe, decode s).  Only the receiver thread touches it.
        self._pending: tuple[float, Any, Stamp | None, int | None, bool, float] | None = None

    @property
    def address(self) -> str:
        """The stream's ``HOST:PORT``."""
        return f"{self.host}:{self.port}"

    # -- lifecycle -------------------------------------------------------------------

    def start(self) -> None:
        """Start connecting and receiving (returns at once)."""
        if self._thread is not None:
            raise RuntimeError("receiver already started")
        self._thread = threading.Thread(target=self._run, name="video-receiver", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the worker thread and close the connection."""
        self._stop.set()
        sock = self._sock
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        # Whoever still waits in next_frame() gets None now, not at its timeout
        # (or never, without one).
        with self._lock:
            waiters, self._waiters = self._waiters, []
        for loop, fut, _ in waiters:
            try:
                loop.call_soon_threadsafe(_resolve, fut, None)
            except RuntimeError:  # that loop is closed; its waiter is gone too
                pass

    def __enter__(self) -> VideoReceiver:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- consumers -------------------------------------------------------------------

    def latest(self) -> DecodedFrame | None:
        """The newest good frame (None before the first); stays frozen during faults."""
        with self._lock:
            self._latest_taken = True
            return self._latest

    @property
    def stale(self) -> bool:
        """True when no new frame came for ``stale_after_s`` (or none yet)."""
        return is_stale(self._last_frame_mono, self._clock(), self.config.stale_after_s)

    @property
    def connected(self) -> bool:
        """True while a TCP connection to the executor is open."""
        return self._connected

    def set_clock_offset(self, offset_s: float | None) -> None:
        """The executor's clock minus this host's, s (None: unknown, taken as 0), for
        the latency of the frames from now on."""
        self._clock_offset = 0.0 if offset_s is None else float(offset_s)

    def add_listener(self, fn: Callable[[DecodedFrame], None]) -> None:
        """Call ``fn(frame)`` on the receiver thread for every shown frame (keep it quick)."""
        self._listeners.append(fn)

    def add_stream_listener(self, fn: Callable[[bytes, bool], None]) -> None:
        """Call ``fn(ts_bytes, fresh)`` on the receiver thread with every block of stream
        bytes as received (after the hello); ``fresh`` is True on the first block of
        each connection.  Call before :meth:`start`; keep it quick."""
        self._stream_listeners.append(fn)

    async def next_frame(self, after: int = 0, timeout: float | None = None) -> DecodedFrame | None:
        """Wait for a frame newer than index ``after``; None on timeout or after :meth:`close`.

        Returns the newest frame at once when it is newer than ``after``.
        """
        loop = asyncio.get_running_loop()
        with self._lock:
            if self._latest is not None and self._latest.index > after:
                self._latest_taken = True
                return self._latest
            if self._stop.is_set():
                return None  # closed: no frame will come
            fut: asyncio.Future[DecodedFrame | None] = loop.create_future()
            waiter = (loop, fut, after)
            self._waiters.append(waiter)
        try:
            frame = await asyncio.wait_for(fut, timeout)
        except TimeoutError:
            return None
        finally:
            with self._lock:
                if waiter in self._waiters:
                    self._waiters.remove(waiter)
        if frame is None:  # the receiver was closed
            return None
        with self._lock:
            self._latest_taken = True
            # A newer one may have come while the loop was busy: hand out the newest.
            latest = self._latest
            return latest if latest is not None and latest.index > frame.index else frame

    async def frames(self) -> AsyncIterator[DecodedFrame]:
        """Yield each newest frame as it comes (frames missed while busy are skipped)."""
        last = 0
        while not self._stop.is_set():
            frame = await self.next_frame(last, timeout=0.5)
            if frame is not None:
                last = frame.index
                yield frame

    def stats(self) -> ReceiverStats:
        """Counters, latency percentiles (ms) and state."""
        now = self._clock()
        with self._lock:
            c = self._gate.counters
            return ReceiverStats(
                address=self.address,
                connected=self._connected,
                stale=is_stale(self._last_frame_mono, now, self.config.stale_after_s),
                connects=self._connects,
                connect_failures=self._connect_failures,
                last_error=self._last_error,
                waiting_for=self._gate.reason if self._gate.need_key else None,
                bytes_received=self._bytes,
                frames_received=c.units,
                frames_decoded=c.shown,
                dropped=self._dropped,
                skipped_waiting_key=c.skipped_waiting_key,
                lost=c.lost,
                damaged=c.damaged,
                gaps=c.gaps,
                decode_errors=c.decode_errors,
                rejected_corrupt=c.rejected_corrupt,
                streams=c.streams,
                latency_ms=_percentiles(self._latency, (50, 95, 99)),
                decode_ms=_percentiles(self._decode, (50, 95)),
                since_last_frame_s=None
                if self._last_frame_mono is None
                else now - self._last_frame_mono,
            )

    # -- worker thread ---------------------------------------------------------------

    def _run(self) -> None:
        attempts = 0
        failing_since: float | None = None
        next_log = 0.0
        fruitless = 0  # connections in a row that ended without a frame
        while not self._stop.is_set():
            try:
                sock = socket.create_connection(
                    (self.host, self.port), timeout=self.config.connect_timeout_s
                )
            except OSError as exc:
                attempts += 1
                now = self._clock()
                reason = exc.strerror or str(exc) or type(exc).__name__
                with self._lock:
                    self._connect_failures += 1
                    self._last_error = f"connect: {reason}"
                if failing_since is None:
                    failing_since = now
                    next_log = now + self.config.retry_log_every_s
                    log.warning(
                        "video: no stream at %s (%s); retrying every %g s",
                        self.address,
                        reason,
                        self.config.reconnect_s,
                    )
                elif now >= next_log:
                    next_log = now + self.config.retry_log_every_s
                    log.warning(
                        "video: still no stream at %s after %d attempts in %.1f s (%s); "
                        "still trying",
                        self.address,
                        attempts,
                        now - failing_since,
                        reason,
                    )
                self._stop.wait(self.config.reconnect_s)
                continue
            if failing_since is not None:
                log.info("video: connected to %s after %d failed attempts", self.address, attempts)
            else:
                log.info("video: connected to %s", self.address)
            attempts = 0
            failing_since = None
            with self._lock:
                shown_before = self._gate.counters.shown
            why = self._serve(sock)
            with self._lock:
                got_frames = self._gate.counters.shown > shown_before
            fruitless = 0 if got_frames else fruitless + 1
            if not self._stop.is_set():
                # Also after a connection that ended: a server that accepts and closes
                # at once (all viewer places taken) must not get a connect per millisecond.
                delay = reconnect_delay(
                    self.config.reconnect_s, self.config.reconnect_max_s, fruitless
                )
                log.warning(
                    "video: stream from %s ended (%s); reconnecting in %g s",
                    self.address,
                    why,
                    delay,
                )
                with self._lock:
                    self._last_error = why
                self._stop.wait(delay)

    def _serve(self, sock: socket.socket) -> str:
        """Read one connection until it ends; returns why it ended."""
        sock.settimeout(0.05)  # wake often enough to notice close() and silence
        self._sock = sock
        demux = TsDemuxer()
        with self._lock:
            self._connected = True
            self._connects += 1
            self._gate.restart()
        decoder: av.VideoCodecContext | None = None
        last_bytes = self._clock()
        why = "closed"
        try:
            early = b""
            if self._key is not None:
                hello = self._hello(sock, self._key)
                if isinstance(hello, str):
                    return hello
                early = hello
            fresh = True
            while not self._stop.is_set():
                if early:
                    data, early = early, b""
                else:
                    try:
                        data = sock.recv(self.config.recv_bytes)
                    except TimeoutError:
                        if self._clock() - last_bytes > self.config.silence_reconnect_s:
                            why = f"no data for {self.config.silence_reconnect_s:g} s"
                            break
                        continue
                    except OSError as exc:
                        why = f"receive error: {exc.strerror or exc}"
                        break
                if not data:
                    why = "executor closed the connection"
                    break
                if fresh and self._key is None and data.startswith(b"TGV"):
                    why = (
                        "the executor's stream needs the key (it opens with the video hello; "
                        "set TELEGRASP_KEY or network.key_file as on the executor)"
                    )
                    break
                last_bytes = self._clock()
                with self._lock:
                    self._bytes += len(data)
                for fn in self._stream_listeners:
                    try:
                        fn(data, fresh)
                    except Exception:
                        log.exception("video stream listener %r failed", fn)
                fresh = False
                for event in demux.feed(data):
                    decoder = self._handle(event, decoder)
                # Behind (a GOP replayed on joining, a burst after a stall): decode
                # everything, but show only the newest frame once caught up.
                if self._pending is not None and (
                    not _readable(sock) or self._clock() - self._pending[0] > CATCH_UP_MAX_S
                ):
                    self._show_pending()
            for event in demux.flush():  # a unit cut mid-frame is damaged, never shown
                decoder = self._handle(event, decoder)
            self._show_pending()
        finally:
            self._sock = None
            sock.close()
            with self._lock:
                self._connected = False
        return why

    def _hello(self, sock: socket.socket, key: bytes) -> bytes | str:
        """The video hello on a new connection: the stream's first bytes, or why it failed."""
        hello = ClientHandshake(key, os.urandom(NONCE_BYTES), self._role)
        deadline = self._clock() + self.config.hello_timeout_s
        while not self._stop.is_set():
            if self._clock() > deadline:
                return f"no video hello from the executor within {self.config.hello_timeout_s:g} s"
            try:
                data = sock.recv(4096)
            except TimeoutError:
                continue
            except OSError as exc:
                return f"receive error in the video hello: {exc.strerror or exc}"
            if not data:
                return "the executor closed the connection in the video hello (a different key?)"
            try:
                out = hello.receive(data)
                if out is None:
                    continue
                to_send, rest = out
                if to_send:
                    sock.sendall(to_send)
            except VideoAuthError as exc:
                return HELLO_ERRORS.get(exc.code, f"bad video hello from the executor: {exc}")
            except OSError as exc:
                return f"send error in the video hello: {exc.strerror or exc}"
            if hello.done:
                return rest
        return "closed"

    def _handle(
        self, event: object, decoder: av.VideoCodecContext | None
    ) -> av.VideoCodecContext | None:
        if isinstance(event, Gap):
            with self._lock:
                self._gate.gap(event.reason)
            return decoder
        assert isinstance(event, AccessUnit)
        irap = is_irap(event.data)
        stamp = find_stamp(event.data)
        with self._lock:
            was_waiting = self._gate.need_key
            ok = self._gate.admit(event.damaged, irap, stamp)
        if event.damaged:
            log.debug("video: damaged access unit skipped: %s", event.damaged)
        if not ok:
            return decoder
        if decoder is None or was_waiting:
            # Start clean at the keyframe: no references left over from damage.
            decoder = _new_decoder()
        t0 = time.perf_counter()
        packet = av.Packet(event.data)
        packet.pts = event.pts
        try:
            frames = decoder.decode(packet)
        except av.error.FFmpegError as exc:
            with self._lock:
                self._gate.decode_error(str(exc))
            log.warning("video: decode error (%s); freezing until the next keyframe", exc)
            return None
        for frame in frames:
            with self._lock:
                show = self._gate.decoded(bool(frame.is_corrupt))
            if not show:
                # A good frame decoded before this one (catching up) is the last good
                # frame: show it, then freeze on it, rather than losing it uncounted.
                self._show_pending()
                log.warning(
                    "video: decoder flagged a frame corrupt; freezing until the next keyframe"
                )
                return None
            if self._pending is not None:
                with self._lock:
                    self._dropped += 1  # superseded before it was shown (catching up)
            self._pending = (self._clock(), frame, stamp, event.pts, irap, time.perf_counter() - t0)
        return decoder

    def _show_pending(self) -> None:
        """Convert the newest decoded frame to RGB and hand it out."""
        if self._pending is None:
            return
        _, frame, stamp, pts, key, decode_s = self._pending
        self._pending = None
        t0 = time.perf_counter()
        rgb = frame.to_ndarray(format="rgb24")
        rgb.setflags(write=False)
        receive = self._wall()
        decode_s += time.perf_counter() - t0
        if stamp is not None:
            capture = stamp.capture_time
        elif pts is not None:
            capture = unwrap_pts(pts, receive)
        else:
            capture = float("nan")
        self._publish(rgb, stamp, capture, receive, key, decode_s)

    def _publish(
        self,
        rgb: np.ndarray,
        stamp: Stamp | None,
        capture: float,
        receive: float,
        key: bool,
        decode_s: float,
    ) -> None:
        with self._lock:
            self._index += 1
            frame = DecodedFrame(
                rgb=rgb,
                index=self._index,
                seq=None if stamp is None else stamp.seq,
                stream_id=None if stamp is None else stamp.stream_id,
                capture_time=capture,
                receive_time=receive,
                key=key,
                decode_s=decode_s,
                clock_offset_s=self._clock_offset,
            )
            if not self._latest_taken:
                self._dropped += 1
            self._latest = frame
            # A listener consumes every frame; otherwise latest()/next_frame() must take it.
            self._latest_taken = bool(self._listeners)
            self._last_frame_mono = self._clock()
            if capture == capture:  # not NaN
                self._latency.append(frame.latency_s * 1e3)
            self._decode.append(decode_s * 1e3)
            waiters = [w for w in self._waiters if frame.index > w[2]]
            self._waiters = [w for w in self._waiters if frame.index <= w[2]]
        for loop, fut, _ in waiters:
            try:
                loop.call_soon_threadsafe(_resolve, fut, frame)
            except RuntimeError:  # that loop is closed; its waiter is gone too
                pass
        for fn in self._listeners:
            try:
                fn(frame)
            except Exception:
                log.exception("video frame listener %r failed", fn)


def _resolve(fut: asyncio.Future[DecodedFrame | None], frame: DecodedFrame | None) -> None:
    if not fut.done():
        fut.set_result(frame)
