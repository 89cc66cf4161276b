"""HEVC encoding and MPEG-TS muxing of camera frames (DESIGN.md §2).

:class:`HevcTsEncoder` is the synchronous core: one RGB frame in, its encoded
access unit and the MPEG-TS packets carrying it out (libx265 through PyAV,
one frame in gives one frame out: no B-frames, no look-ahead).
:class:`EncoderThread` is the adapter the physics thread talks to: a
non-blocking :meth:`EncoderThread.submit` into a queue of one, so a frame the
encoder cannot keep up with is replaced by the newer one (and counted) instead
of delaying physics.

Timestamps: the PES PTS of a frame is its capture time on the executor's wall
clock in 90 kHz ticks (kept strictly increasing), and every access unit carries
the stamp of :mod:`telegrasp.protocol.video_stamp` (stream id, sequence number, capture
time in ns).  The MPEG-TS muxer runs with ``mpegts_copyts=1`` so the PTS is
written as given, ``flush_packets=1`` so each frame leaves at once, and
``omit_video_pes_length=0`` so a receiver knows where a frame ends without
waiting for the next one.
"""

from __future__ import annotations

import logging
import random
import threading
import time
from collections import deque
from dataclasses import dataclass
from fractions import Fraction
from typing import Callable, Protocol, Sequence

import av
import numpy as np
from telegrasp.executor.video.config import VideoConfig
from telegrasp.protocol.video_stamp import build_sei, insert_stamp
from telegrasp.shared.stats import percentile

log = logging.getLogger(__name__)

PTS_HZ = 90_000
TIME_BASE = Fraction(1, PTS_HZ)


@dataclass(frozen=True)
class EncodedFrame:
    """One encoded camera frame, as every output sends it.

    Attributes
    ----------
    seq : int
        Encoded-frame number in this encoder run (0, 1, 2, ...).
    capture_time : float
        When the image was captured, s since the Unix epoch (executor clock).
    pts : int
        Presentation time in 90 kHz ticks (``capture_time`` * 90000, increasing).
    key : bool
        True for a keyframe (IDR with VPS/SPS/PPS in front).
    data : bytes
        The Annex B access unit, stamp included.
    ts : bytes
        The MPEG-TS packets (188 bytes each) carrying ``data``; PAT and PMT
        come first on keyframes.
    encode_s : float
        Time spent converting, encoding and muxing this frame, s.
    """

    seq: int
    capture_time: float
    pts: int
    key: bool
    data: bytes
    ts: bytes
    encode_s: float


class _Collector:
    """File-like sink that PyAV's muxer writes into; one ``take`` per frame."""

    def __init__(self) -> None:
        self._parts: list[bytes] = []

    def write(self, data: bytes) -> int:
        self._parts.append(bytes(data))
        return len(data)

    def flush(self) -> None:  # PyAV calls it; nothing is buffered here
        pass

    def take(self) -> bytes:
        out = b"".join(self._parts)
        self._parts.clear()
        return out


class HevcTsEncoder:
    """libx265 encoder plus MPEG-TS muxer for ``config.width`` x ``config.height`` RGB frames.

    Parameters
    ----------
    config : VideoConfig
        Size, frame rate, keyframe interval and quality.
    stream_id : int, optional
        The stamp's stream id (random when not given); a receiver sees a new id
        after an executor restart.

    Notes
    -----
    Not thread-safe: one thread calls :meth:`encode` (the :class:`EncoderThread`).
    """

    def __init__(self, config: VideoConfig, stream_id: int | None = None) -> None:
        self.config = config
        self.stream_id = random.getrandbits(32) if stream_id is None else stream_id
        self._sink = _Collector()
        self._out = av.open(
            self._sink,
            mode="w",
            format="mpegts",
            options={"flush_packets": "1", "omit_video_pes_length": "0", "mpegts_copyts": "1"},
        )
        stream = self._out.add_stream("libx265", rate=Fraction(config.fps).limit_denominator(1001))
        stream.width = config.width
        stream.height = config.height
        stream.pix_fmt = "yuv420p"
        stream.codec_context.time_base = TIME_BASE
        stream.options = {
            "preset": "ultrafast",
            "tune": "zerolatency",
            "crf": f"{config.crf:g}",
            # A forced keyframe must be an IDR, or a joining viewer cannot start at it.
            "forced-idr": "1",
            "x265-params": config.x265_params() + ":log-level=error",
        }
        self._stream = stream
        self._seq = 0
        self._last_pts = -1

    @property
    def stream(self) -> av.video.stream.VideoStream:
        """The PyAV output stream (a template for other outputs, e.g. RTSP)."""
        return self._stream

    def encode(
        self, rgb: np.ndarray, capture_time: float, force_key: bool = False
    ) -> list[EncodedFrame]:
        """Encode one frame.

        Parameters
        ----------
        rgb : np.ndarray
            (height, width, 3) uint8 RGB image of the configured size.
        capture_time : float
            Capture time, s since the Unix epoch.
        force_key : bool
            Make this frame an IDR keyframe.

        Returns
        -------
        list of EncodedFrame
            Normally exactly one (the encoder has no delay).
        """
        t0 = time.perf_counter()
        frame = av.VideoFrame.from_ndarray(rgb, format="rgb24").reformat(format="yuv420p")
        pts = max(self._last_pts + 1, round(capture_time * PTS_HZ))
        self._last_pts = pts
        frame.pts = pts
        frame.time_base = TIME_BASE
        if force_key:
            frame.pict_type = av.video.frame.PictureType.I
        out: list[EncodedFrame] = []
        for packet in self._stream.encode(frame):
            out.append(self._mux(packet, t0))
        return out

    def _mux(self, packet: av.Packet, t0: float) -> EncodedFrame:
        if packet.pts is None:
            raise RuntimeError("the encoder returned a packet without a timestamp")
        pts = int(packet.pts)
        capture_time = pts / PTS_HZ
        key = bool(packet.is_keyframe)
        data = insert_stamp(
            bytes(packet), build_sei(self.stream_id, self._seq, round(capture_time * 1e9))
        )
        stamped = av.Packet(data)
        stamped.pts = packet.pts
        stamped.dts = packet.dts
        stamped.time_base = packet.time_base
        stamped.is_keyframe = key
        stamped.stream = self._stream
        self._out.mux(stamped)
        ts = self._sink.take()
        frame = EncodedFrame(
            seq=self._seq,
            capture_time=capture_time,
            pts=pts,
            key=key,
            data=data,
            ts=ts,
            encode_s=time.perf_counter() - t0,
        )
        self._seq += 1
        return frame

    def close(self) -> None:
        """Close the muxer (the encoder's delayed frames, if any, are discarded)."""
        try:
            self._out.close()
        except Exception:  # closing a muxer that never wrote a header may raise
            log.debug("closing the MPEG-TS muxer failed", exc_info=True)


class KeyframeLimiter:
    """When to force a keyframe: on request, but at most one per ``min_interval_s``.

    Pure: every call takes ``now`` (s, any monotonic clock).  A request that
    arrives too soon is kept and honoured as soon as the interval has passed;
    a regular keyframe satisfies pending requests.
    """

    def __init__(self, min_interval_s: float) -> None:
        self.min_interval_s = min_interval_s
        self._requested = False
        self._last_key = float("-inf")
        self._generation = 0  # counts requests, so a cancel cannot swallow a newer one

    def request(self) -> None:
        """A viewer joined and needs a keyframe."""
        self._requested = True
        self._generation += 1

    @property
    def generation(self) -> int:
        """Number of requests so far; pass it to :meth:`cancel`."""
        return self._generation

    def cancel(self, generation: int) -> None:
        """Drop the pending request: nobody is left to receive the keyframe.

        Only when no request came after ``generation`` was read (a viewer that
        joined meanwhile keeps its request).
        """
        if generation == self._generation:
            self._requested = False

    @property
    def pending(self) -> bool:
        """True while a request waits to be honoured."""
        return self._requested

    def due_in(self, now: float) -> float:
        """Seconds until a pending request may be honoured (0 when it may be now)."""
        return max(0.0, self._last_key + self.min_interval_s - now)

    def should_force(self, now: float) -> bool:
        """True when the next frame must be forced to be a keyframe."""
        return self._requested and now - self._last_key >= self.min_interval_s

    def failed(self, now: float) -> None:
        """A forced keyframe could not be made at ``now``: retry after the interval, not at once."""
        self._last_key = now

    def keyframe_sent(self, now: float, forced: bool) -> None:
        """Note a keyframe that went out at ``now``."""
        self._requested = False
        if forced:
            self._last_key = now


class FrameSink(Protocol):
    """Where encoded frames go (the TCP server, the RTSP push)."""

    def wants_frames(self) -> bool:
        """True while someone is consuming frames."""
        ...

    def on_frame(self, frame: EncodedFrame) -> None:
        """Take one encoded frame; must not block."""
        ...


@dataclass(frozen=True)
class EncoderStats:
    """Counters of an :class:`EncoderThread` (all counts since start)."""

    submitted: int
    encoded: int
    dropped_busy: int
    skipped_idle: int
    keyframes: int
    forced_keyframes: int
    repeated_for_join: int
    errors: int
    bytes_out: int
    encode_ms_p50: float | None
    encode_ms_p95: float | None


def _check_frame(rgb: np.ndarray, width: int, height: int) -> None:
    if not isinstance(rgb, np.ndarray):
        raise TypeError(f"frame must be a numpy array, got {type(rgb).__name__}")
    if rgb.shape != (height, width, 3) or rgb.dtype != np.uint8:
        raise ValueError(
            f"frame must be ({height}, {width}, 3) uint8 RGB, got {rgb.shape} {rgb.dtype}"
        )


class EncoderThread:
    """Encodes submitted frames on its own thread and hands them to sinks.

    Parameters
    ----------
    config : VideoConfig
        Encoder settings.
    sinks : sequence of FrameSink
        Outputs; each gets every encoded frame.
    encoder_factory : callable, optional
        Builds the encoder (tests swap in one with a fixed stream id).
    clock : callable
        Monotonic clock for the keyframe rate limit, s.
    """

    def __init__(
        self,
        config: VideoConfig,
        sinks: Sequence[FrameSink] = (),
        encoder_factory: Callable[[VideoConfig], HevcTsEncoder] = HevcTsEncoder,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config
        self._sinks = list(sinks)
        self._factory = encoder_factory
        self._clock = clock
        self._cond = threading.Condition()
        self._slot: tuple[np.ndarray, float] | None = None
        self._stop = False
        self._limiter = KeyframeLimiter(config.keyframe_min_interval_s)
        self._counts = dict.fromkeys(
            (
                "submitted",
                "encoded",
                "dropped_busy",
                "skipped_idle",
                "keyframes",
                "forced_keyframes",
                "repeated_for_join",
                "errors",
                "bytes_out",
            ),
            0,
        )
        self._encode_ms: deque[float] = deque(maxlen=1000)
        self._thread: threading.Thread | None = None
        self._encoder: HevcTsEncoder | None = None
        self._busy = False  # a frame is being encoded or handed to the sinks
        self.stream_id: int | None = None

    def add_sink(self, sink: FrameSink) -> None:
        """Add an output (before :meth:`start`)."""
        self._sinks.append(sink)

    def start(self) -> None:
        """Start the encoding thread."""
        if self._thread is not None:
            raise RuntimeError("encoder already started")
        ready = threading.Event()
        failure: list[BaseException] = []
        self._thread = threading.Thread(
            target=self._run, args=(ready, failure), name="video-encoder", daemon=True
        )
        self._thread.start()
        ready.wait()
        if failure:
            self._thread.join()
            raise RuntimeError(f"cannot open the HEVC encoder: {failure[0]}") from failure[0]

    def submit(self, rgb: np.ndarray, capture_time: float) -> None:
        """Queue a frame for encoding; never blocks (safe from the physics thread).

        Parameters
        ----------
        rgb : np.ndarray
            (height, width, 3) uint8 RGB of the configured stream size; copied.
        capture_time : float
            Capture time, s since the Unix epoch (``time.time()`` domain).

        Raises
        ------
        ValueError, TypeError
            When the frame has the wrong shape or type (nothing is queued).
        """
        _check_frame(rgb, self.config.width, self.config.height)
        frame = np.array(rgb, copy=True, order="C")
        with self._cond:
            self._counts["submitted"] += 1
            if self._slot is not None:
                # The encoder is behind: the older frame is stale, keep the newest.
                self._counts["dropped_busy"] += 1
            self._slot = (frame, float(capture_time))
            self._cond.notify()

    def template_stream(self) -> av.video.stream.VideoStream:
        """The encoder's PyAV stream (codec parameters for other outputs); after start."""
        if self._encoder is None:
            raise RuntimeError("the encoder is not started")
        return self._encoder.stream

    def request_keyframe(self) -> None:
        """Ask for a keyframe soon (a viewer joined); thread-safe, rate-limited.

        When no new frame is waiting, the last frame is encoded again as the
        keyframe at once (its capture time stays the original one), so a
        joining viewer does not wait for the next render.
        """
        with self._cond:
            self._limiter.request()
            self._cond.notify()

    def encode_samples_ms(self) -> list[float]:
        """The last (up to 1000) per-frame encode times (convert, encode, mux), ms."""
        with self._cond:
            return list(self._encode_ms)

    def stats(self) -> EncoderStats:
        """A snapshot of the counters and encode-time percentiles."""
        with self._cond:
            counts = dict(self._counts)
            ms = list(self._encode_ms)
        return EncoderStats(
            **counts,
            encode_ms_p50=percentile(ms, 50) if ms else None,
            encode_ms_p95=percentile(ms, 95) if ms else None,
        )

    def idle(self) -> bool:
        """No frame waits and none is being encoded (a renderer sharing this process's
        GIL starts its next frame then, so as not to stall the encoder)."""
        with self._cond:
            return self._slot is None and not self._busy

    def _wants(self) -> bool:
        return self.config.encode_when_idle or any(s.wants_frames() for s in self._sinks)

    def _run(self, ready: threading.Event, failure: list[BaseException]) -> None:
        try:
            encoder = self._factory(self.config)
        except Exception as exc:  # reported to start()
            failure.append(exc)
            ready.set()
            return
        self.stream_id = encoder.stream_id
        self._encoder = encoder
        ready.set()
        last: tuple[np.ndarray, float] | None = None
        try:
            while True:
                with self._cond:
                    while not self._stop:
                        if self._slot is not None:
                            break
                        # A viewer joined and no new frame is waiting: re-encode the last
                        # one as a keyframe now instead of waiting up to a frame period
                        # plus a render for the next one.
                        if last is not None and self._limiter.should_force(self._clock()):
                            break
                        self._cond.wait(self._wait_timeout())
                    if self._stop:
                        return
                    repeat = self._slot is None
                    if repeat:
                        assert last is not None
                        rgb, capture_time = last
                        self._counts["repeated_for_join"] += 1
                    else:
                        assert self._slot is not None
                        rgb, capture_time = self._slot
                        self._slot = None
                    now = self._clock()
                    force = self._limiter.should_force(now)
                    generation = self._limiter.generation
                    self._busy = True
                try:
                    if not self._wants():
                        with self._cond:
                            self._counts["skipped_idle"] += 1
                            # The viewer that asked for a keyframe left before it was made:
                            # the request is moot, and left pending it would make the wait
                            # above break out again at once, forever (a busy loop).
                            self._limiter.cancel(generation)
                        continue
                    last = (rgb, capture_time)
                    try:
                        frames = encoder.encode(rgb, capture_time, force_key=force)
                    except Exception:
                        # One bad frame must not end the stream; the next one is tried.
                        log.exception(
                            "HEVC encoding failed for the frame captured at %.3f", capture_time
                        )
                        with self._cond:
                            self._counts["errors"] += 1
                            if force:
                                # Retrying the repeat at once would fail the same way, in a
                                # busy loop; wait out the keyframe interval first.
                                self._limiter.failed(now)
                        continue
                    for ef in frames:
                        with self._cond:
                            self._counts["encoded"] += 1
                            self._counts["bytes_out"] += len(ef.ts)
                            self._encode_ms.append(ef.encode_s * 1e3)
                            if ef.key:
                                if force:
                                    log.info(
                                        "video: keyframe forced (seq %d, %s, %.1f ms)",
                                        ef.seq,
                                        "last frame again" if repeat else "new frame",
                                        ef.encode_s * 1e3,
                                    )
                                self._counts["keyframes"] += 1
                                self._counts["forced_keyframes"] += int(force)
                                self._limiter.keyframe_sent(now, forced=force)
                        for sink in self._sinks:
                            try:
                                sink.on_frame(ef)
                            except Exception:
                                log.exception("video output %r failed", sink)
                finally:
                    with self._cond:
                        self._busy = False
        finally:
            encoder.close()

    def _wait_timeout(self) -> float | None:
        """How long to sleep when idle: until a rate-limited keyframe request is due."""
        if not self._limiter.pending:
            return None
        return max(0.001, self._limiter.due_in(self._clock()))

    def close(self) -> None:
        """Stop the thread and close the encoder; frames still queued are discarded."""
        with self._cond:
            self._stop = True
            self._cond.notify()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
