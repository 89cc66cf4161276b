"""Publishing the encoded stream to an existing RTSP media server (MediaMTX, GStreamer, ...).

For many viewers or a WAN, the executor pushes the same encoded stream (no
second encode) to an RTSP server with ``ANNOUNCE``/``RECORD`` over TCP
(``rtsp_transport=tcp``), which then serves it.

Why a child ``ffmpeg`` process and not PyAV's ``rtsp`` muxer in this process:
PyAV holds the GIL inside the muxer's network I/O (the RTSP handshake waits for
server replies; a dead server blocks until a timeout), which would freeze the
physics thread and the encoder with it.  The child gets exactly the MPEG-TS
bytes a TCP viewer gets, starting at a keyframe, and remuxes them with
``-c copy`` (stamp SEI included); FFmpeg's RTSP muxer does the protocol.

The push has its own thread and a bounded queue: a slow or absent server never
stalls the encoder.  When it falls behind, the queue is cleared and the push
resumes at the next keyframe; when ffmpeg exits (server unreachable, server
hung up, or killed after taking no input for ``rtsp_timeout_s``: a stalled
server), it is restarted every ``rtsp_retry_s``, and the log says so.
"""

from __future__ import annotations

import logging
import shutil
import subprocess
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable

from telegrasp.executor.video.config import VideoConfig
from telegrasp.executor.video.encoder import EncodedFrame

log = logging.getLogger(__name__)


#: After asking ffmpeg to stop (SIGTERM: it finishes and sends TEARDOWN), how long
#: to wait before killing it (it ignores SIGTERM while blocked on a stalled server), s.
STOP_GRACE_S = 1.0


def ffmpeg_command(ffmpeg: str, url: str, timeout_s: float = 5.0) -> list[str]:
    """The child's command line: MPEG-TS on stdin, RTSP push over TCP, no re-encode.

    ``timeout_s`` becomes the RTSP muxer's ``-timeout`` (µs): the TCP connect and
    every RTSP request give up when the server does not answer for that long.
    (``-rw_timeout`` is not used by FFmpeg's RTSP muxer: measured with FFmpeg
    5.1, a server that accepts and never answers kept it waiting with
    ``-rw_timeout`` and let it fail after the set time with ``-timeout``.)
    """
    return [
        ffmpeg, "-hide_banner", "-nostdin", "-loglevel", "error",
        # Start from the first bytes: no probing delay, no input buffering.
        "-fflags", "nobuffer", "-flags", "low_delay", "-probesize", "32768",
        "-analyzeduration", "0", "-f", "mpegts", "-i", "pipe:0",
        "-map", "0:v:0", "-c", "copy",
        "-f", "rtsp", "-rtsp_transport", "tcp", "-timeout", str(round(timeout_s * 1e6)), url,
    ]  # fmt: skip


def _end_process(proc: subprocess.Popen[bytes], grace_s: float) -> None:
    """Ask ``proc`` to stop, and kill it when it has not after ``grace_s``."""
    try:
        proc.terminate()
        proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    except OSError:  # already gone
        pass


@dataclass(frozen=True)
class RtspStats:
    """Counters of an :class:`RtspPusher`."""

    url: str
    running: bool
    sessions: int
    failures: int
    frames_sent: int
    frames_skipped: int
    last_error: str | None


class RtspPusher:
    """Pushes the TS of :class:`EncodedFrame` objects to ``config.rtsp_url`` via ffmpeg.

    Parameters
    ----------
    config : VideoConfig
        ``rtsp_url``, ``rtsp_retry_s``, ``rtsp_queue_frames``, ``rtsp_ffmpeg``.
    on_need_key : callable, optional
        Asks the encoder for a keyframe (a new ffmpeg must start at one).
    """

    def __init__(self, config: VideoConfig, on_need_key: Callable[[], None] | None = None) -> None:
        if config.rtsp_url is None:
            raise ValueError("RtspPusher needs video.rtsp_url")
        ffmpeg = shutil.which(config.rtsp_ffmpeg)
        if ffmpeg is None:
            raise FileNotFoundError(
                f"video.rtsp_url is set but video.rtsp_ffmpeg {config.rtsp_ffmpeg!r} is not an "
                "executable on PATH (Debian: apt-get install ffmpeg)"
            )
        self.url = config.rtsp_url
        self.config = config
        self._cmd = ffmpeg_command(ffmpeg, config.rtsp_url, config.rtsp_timeout_s)
        self._on_need_key = on_need_key
        self._queue: deque[EncodedFrame] = deque()
        self._cond = threading.Condition()
        self._stop = False
        self._thread: threading.Thread | None = None
        self._proc: subprocess.Popen[bytes] | None = None
        self._writing = False  # the push thread is writing to (or about to write to) ffmpeg
        self._write_started: float | None = None  # when the write in progress began
        self._counts = {"sessions": 0, "failures": 0, "frames_sent": 0, "frames_skipped": 0}
        self._last_error: str | None = None

    # -- FrameSink -------------------------------------------------------------------

    def wants_frames(self) -> bool:
        """Always: the push needs frames to (re)start at all."""
        return True

    def on_frame(self, frame: EncodedFrame) -> None:
        """Queue a frame for the push; never blocks."""
        with self._cond:
            self._check_stall(time.monotonic())
            if len(self._queue) >= self.config.rtsp_queue_frames:
                # Behind: old frames are useless live, and a partial GOP cannot be
                # decoded, so restart at the next keyframe.
                self._counts["frames_skipped"] += len(self._queue)
                self._queue.clear()
            if not self._queue and not frame.key and self._need_key:
                self._counts["frames_skipped"] += 1
                return
            self._need_key = False
            self._queue.append(frame)
            self._cond.notify()

    _need_key = True

    def _check_stall(self, now: float) -> None:
        """(lock held) Kill an ffmpeg that has not taken a frame for ``rtsp_timeout_s``.

        FFmpeg's ``-timeout`` bounds the RTSP requests but not the interleaved
        RTP writes (measured with FFmpeg 5.1: against a server that stopped
        reading after RECORD it waited until killed), so a stalled server would
        hold the push for ever; killed, the session fails and is retried.
        """
        started, proc = self._write_started, self._proc
        if started is None or proc is None or now - started <= self.config.rtsp_timeout_s:
            return
        self._write_started = None  # once per stall
        log.warning(
            "video: ffmpeg (RTSP push to %s) took no input for %.1f s; stopping it",
            self.url,
            now - started,
        )
        try:
            proc.kill()
        except OSError:  # already gone
            pass

    # -- lifecycle -------------------------------------------------------------------

    def start(self) -> None:
        """Start the push thread."""
        self._thread = threading.Thread(target=self._run, name="video-rtsp", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop pushing; ffmpeg gets end-of-input (and sends TEARDOWN) or is stopped.

        When the push thread is idle it ends the session itself (end of input,
        ffmpeg finishes).  When it is writing (possibly blocked: an ffmpeg that
        stopped reading because its server stalled), closing the pipe here
        would wait on the writer's lock forever, so ffmpeg is terminated, and
        killed after :data:`STOP_GRACE_S`, which breaks the pipe and frees the
        thread.
        """
        with self._cond:
            self._stop = True
            self._cond.notify()
            proc = self._proc if self._writing else None
        if proc is not None:
            _end_process(proc, STOP_GRACE_S)
        if self._thread is not None:
            self._thread.join()
            self._thread = None

    def stats(self) -> RtspStats:
        """A snapshot of the counters."""
        with self._cond:
            running = self._proc is not None and self._proc.poll() is None
            return RtspStats(self.url, running, last_error=self._last_error, **self._counts)

    # -- push thread -----------------------------------------------------------------

    def _next(self) -> EncodedFrame | None:
        """The next frame to write (and mark the thread as writing), None when stopping."""
        with self._cond:
            self._writing = False
            while not self._queue and not self._stop:
                self._cond.wait()
            if self._stop:
                return None
            # Set together with taking the frame, so close() either sees the write
            # coming or this thread sees the stop.
            self._writing = True
            return self._queue.popleft()

    def _run(self) -> None:
        while True:
            with self._cond:
                self._need_key = True
                self._queue.clear()
            if self._on_need_key is not None:
                self._on_need_key()
            frame = self._next()
            if frame is None:
                return
            error = self._session(frame)
            with self._cond:
                if self._stop:
                    return
                self._counts["failures"] += 1
                self._last_error = error
                failures = self._counts["failures"]
            log.warning(
                "video: RTSP push to %s stopped (%s); retrying in %g s (failure %d)",
                self.url,
                error,
                self.config.rtsp_retry_s,
                failures,
            )
            with self._cond:
                self._cond.wait_for(lambda: self._stop, self.config.rtsp_retry_s)
                if self._stop:
                    return

    def _session(self, first: EncodedFrame) -> str:
        """Run one ffmpeg child until it fails or we stop; returns why it ended."""
        proc = subprocess.Popen(
            self._cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
        )
        errors: list[str] = []
        reader = threading.Thread(
            target=_read_errors, args=(proc, errors), name="video-rtsp-log", daemon=True
        )
        reader.start()
        with self._cond:
            self._proc = proc
            self._counts["sessions"] += 1
            stopping = self._stop
        if stopping:  # close() came while ffmpeg started; it did not see this process
            _end_process(proc, STOP_GRACE_S)
        log.info("video: pushing to %s (ffmpeg pid %d)", self.url, proc.pid)
        assert proc.stdin is not None
        frame: EncodedFrame | None = None if stopping else first
        why = "stopped"
        try:
            while frame is not None:
                with self._cond:
                    self._write_started = time.monotonic()
                try:
                    # A blocking write is fine here: only this thread waits, the
                    # encoder's on_frame() skips ahead if it waits too long, and
                    # kills ffmpeg if it takes nothing for rtsp_timeout_s.
                    proc.stdin.write(frame.ts)
                    proc.stdin.flush()
                except (BrokenPipeError, ValueError, OSError):
                    why = "ffmpeg exited"
                    break
                finally:
                    with self._cond:
                        self._write_started = None
                with self._cond:
                    self._counts["frames_sent"] += 1
                frame = self._next()
        finally:
            try:
                proc.stdin.close()
            except OSError:
                pass
            try:
                code = proc.wait(timeout=3.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                code = proc.wait()
            reader.join(timeout=1.0)
            with self._cond:
                self._proc = None
        detail = "; ".join(errors[-3:]) if errors else ""
        return f"{why}, exit code {code}" + (f": {detail}" if detail else "")


def _read_errors(proc: subprocess.Popen[bytes], errors: list[str]) -> None:
    """Log ffmpeg's error lines (and keep them for the failure message)."""
    assert proc.stderr is not None
    for raw in proc.stderr:
        line = raw.decode(errors="replace").strip()
        if line:
            errors.append(line)
            del errors[:-10]
            log.warning("video: ffmpeg (RTSP push): %s", line)
