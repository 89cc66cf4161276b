"""Publishing the encoded stream to an existing RTSP media server (MediaMTX, GStreamer, ...).

For many viewers or a WAN, the executor pushes the same encoded frames (no
second encode) to an RTSP server with ``ANNOUNCE``/``RECORD`` over TCP
(``rtsp_transport=tcp``), which then serves them.  The push runs on its own
thread with a bounded queue: a slow or absent server never stalls the encoder.
When it falls behind, the queue is cleared and the push resumes at the next
keyframe; when the server is unreachable or drops the connection, it retries
every ``rtsp_retry_s`` and logs that it does.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from dataclasses import dataclass
from fractions import Fraction
from typing import Callable, Optional

import av

from executor.video.config import VideoConfig
from executor.video.encoder import PTS_HZ, EncodedFrame

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RtspStats:
    """Counters of an :class:`RtspPusher`."""

    url: str
    connected: bool
    connects: int
    failures: int
    frames_sent: int
    frames_skipped: int
    last_error: Optional[str]


class RtspPusher:
    """Pushes :class:`EncodedFrame` objects to ``config.rtsp_url``.

    Parameters
    ----------
    config : VideoConfig
        ``rtsp_url``, ``rtsp_retry_s``, ``rtsp_queue_frames``, size and rate.
    template : callable
        Returns the encoder's PyAV stream, whose codec parameters the RTSP
        stream copies (called once the first keyframe exists, when the
        encoder is open).
    on_need_key : callable, optional
        Asks the encoder for a keyframe (after connecting, or after skipping).
    """

    def __init__(
        self,
        config: VideoConfig,
        template: Callable[[], "av.video.stream.VideoStream"],
        on_need_key: Optional[Callable[[], None]] = None,
    ) -> None:
        if config.rtsp_url is None:
            raise ValueError("RtspPusher needs video.rtsp_url")
        self.url = config.rtsp_url
        self.config = config
        self._template = template
        self._on_need_key = on_need_key
        self._queue: deque[EncodedFrame] = deque()
        self._cond = threading.Condition()
        self._stop = False
        self._thread: Optional[threading.Thread] = None
        self._connected = False
        self._counts = {"connects": 0, "failures": 0, "frames_sent": 0, "frames_skipped": 0}
        self._last_error: Optional[str] = None

    # -- FrameSink -------------------------------------------------------------------

    def wants_frames(self) -> bool:
        """Always: the push needs frames to (re)connect at all."""
        return True

    def on_frame(self, frame: EncodedFrame) -> None:
        """Queue a frame for the push; never blocks."""
        with self._cond:
            if len(self._queue) >= self.config.rtsp_queue_frames:
                # Behind: old frames are useless live, and a partial GOP cannot be
                # decoded, so restart at the next keyframe.
                self._counts["frames_skipped"] += len(self._queue)
                self._queue.clear()
            if not self._queue and not frame.key:
                self._counts["frames_skipped"] += 1
                return
            self._queue.append(frame)
            self._cond.notify()

    # -- lifecycle -------------------------------------------------------------------

    def start(self) -> None:
        """Start the push thread."""
        self._thread = threading.Thread(target=self._run, name="video-rtsp", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop pushing and close the connection."""
        with self._cond:
            self._stop = True
            self._cond.notify()
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def stats(self) -> RtspStats:
        """A snapshot of the counters."""
        with self._cond:
            return RtspStats(self.url, self._connected, last_error=self._last_error, **self._counts)

    # -- push thread -----------------------------------------------------------------

    def _next(self) -> Optional[EncodedFrame]:
        with self._cond:
            while not self._queue and not self._stop:
                self._cond.wait()
            return None if self._stop else self._queue.popleft()

    def _run(self) -> None:
        while True:
            frame = self._next()
            if frame is None:
                return
            try:
                self._session(frame)
            except Exception as exc:  # FFmpeg errors, refused connections, resets
                with self._cond:
                    self._connected = False
                    self._counts["failures"] += 1
                    self._last_error = str(exc)
                    failures = self._counts["failures"]
                    self._queue.clear()
                log.warning(
                    "video: RTSP push to %s failed (%s); retrying in %g s (failure %d)",
                    self.url, exc, self.config.rtsp_retry_s, failures,
                )
                with self._cond:
                    self._cond.wait_for(lambda: self._stop, self.config.rtsp_retry_s)
                    if self._stop:
                        return
                    self._queue.clear()
                if self._on_need_key is not None:
                    self._on_need_key()

    def _session(self, first: EncodedFrame) -> None:
        """One connection: open, push until an error or stop, close."""
        out = av.open(
            self.url,
            mode="w",
            format="rtsp",
            options={"rtsp_transport": "tcp"},
            timeout=5.0,
        )
        try:
            stream = out.add_stream_from_template(self._template())
            stream.time_base = Fraction(1, PTS_HZ)
            t0: Optional[int] = None
            frame: Optional[EncodedFrame] = first
            while frame is not None:
                packet = av.Packet(frame.data)
                if t0 is None:
                    t0 = frame.pts
                # The push starts its own clock at 0: RTP timestamps only need to be relative.
                packet.pts = packet.dts = frame.pts - t0
                packet.time_base = Fraction(1, PTS_HZ)
                packet.is_keyframe = frame.key
                packet.stream = stream
                out.mux(packet)  # the first mux performs ANNOUNCE, SETUP and RECORD
                with self._cond:
                    if not self._connected:
                        self._connected = True
                        self._counts["connects"] += 1
                        log.info("video: pushing to %s", self.url)
                    self._counts["frames_sent"] += 1
                frame = self._next()
        finally:
            with self._cond:
                self._connected = False
            try:
                out.close()
            except Exception:
                log.debug("closing the RTSP output failed", exc_info=True)
