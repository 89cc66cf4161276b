"""``telegrasp bench gui``: compositing cost and missed frame deadlines.

Two measurements:

1. **Compositing time per frame** at each canvas size, in simulated time over
   the demo cycle (so symbol, indicator and ring changes are included), with
   the video changing every 1/30 s (a new frame object each time, so the
   scaled-video cache is rebuilt as it would be with a live stream).  Static
   layers are prepared first, as the commander does at start-up.
2. **Missed deadlines at the display rate** in real time: the GUI paced by a
   software vsync at ``refresh_hz`` (a frame that is not composited, measured
   and handed to the presenters before its flip time misses it), while in
   other threads the commander's video receiver (``telegrasp.commander.video``) depacketises
   and decodes the executor's 640 x 480, 30 fps HEVC MPEG-TS stream — encoded
   beforehand by the executor's own encoder and replayed over loopback TCP, as
   the executor runs on another host — and feeds the GUI's video (without
   those modules: a PyAV decode loop of a libx265 clip), and the virtual
   subject (``telegrasp.commander.virtual``) receives every frame's luminance through
   the probe and synthesises 9-channel EEG at 250 Hz in 40 ms chunks.
"""

from __future__ import annotations

import io
import logging
import threading
import time
from fractions import Fraction
from typing import Any, Callable

import av
import numpy as np
from telegrasp.commander.gui.compositor import Compositor
from telegrasp.commander.gui.config import GuiConfig
from telegrasp.commander.gui.presenters import SoftwareVsyncPresenter
from telegrasp.commander.gui.probe import ProbePresenter
from telegrasp.commander.gui.runner import DemoScript, GuiRunner
from telegrasp.commander.gui.sources import TestPattern
from telegrasp.shared.stats import percentiles

log = logging.getLogger(__name__)


def _percentiles(ms: np.ndarray) -> dict[str, float]:
    return {**percentiles(ms, (50, 95, 99), digits=3),
            "max": round(float(ms.max()), 3), "n": int(ms.size)}


def composite_times(width: int, height: int, n_frames: int = 640,
                    refresh_hz: float = 64.0) -> dict[str, float]:
    """Compositing time per frame (ms percentiles) at ``width`` x ``height``."""
    comp = Compositor(GuiConfig(width=width, height=height, refresh_hz=refresh_hz))
    comp.prepare()
    pattern = TestPattern(lambda: 0.0)
    clip = [pattern.frame_at(i / 30) for i in range(30)]
    # Start just before a trial change so phase/indicator rebuilds are in the sample.
    script = DemoScript(trial_s=2.0)
    times = np.empty(n_frames)
    last_video = -1
    video = clip[0]
    for k in range(n_frames):
        t = k / refresh_hz
        n = int(t * 30)
        if n != last_video:  # a new decoded frame: a new object, as from the receiver
            video, last_video = clip[n % 30].copy(), n
        scene = script.scene(t)
        t0 = time.perf_counter()
        comp.compose(t, video, scene.state, scene.trial, scene.status)
        times[k] = (time.perf_counter() - t0) * 1e3
    return _percentiles(times)


def encode_test_clip(seconds: float = 2.0, fps: int = 30) -> bytes:
    """An HEVC elementary stream of the test pattern, 640 x 480, with the stream's settings."""
    buf = io.BytesIO()
    out = av.open(buf, "w", format="hevc")
    stream = out.add_stream("libx265", rate=Fraction(fps), options={
        "preset": "ultrafast", "tune": "zerolatency",
        "x265-params": "keyint=30:min-keyint=30:scenecut=0:bframes=0:rc-lookahead=0:"
                       "frame-threads=1:log-level=error"})
    stream.width, stream.height, stream.pix_fmt = 640, 480, "yuv420p"
    pattern = TestPattern(lambda: 0.0)
    for i in range(int(seconds * fps)):
        frame = av.VideoFrame.from_ndarray(pattern.frame_at(i / fps), format="rgb24")
        frame.pts = i
        for p in stream.encode(frame):
            out.mux(p)
    for p in stream.encode():
        out.mux(p)
    out.close()
    return buf.getvalue()


class DecoderLoad:
    """Decodes an HEVC clip in a loop at ``fps`` in a thread; the newest frame is ``latest()``."""

    def __init__(self, data: bytes, fps: float = 30.0) -> None:
        self._packets = list(av.CodecContext.create("hevc", "r").parse(data))
        self.fps = fps
        self._latest: np.ndarray | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.decoded = 0
        self._thread = threading.Thread(target=self._run, name="bench-decoder", daemon=True)

    def start(self) -> None:
        """Start decoding."""
        self._thread.start()

    def latest(self) -> np.ndarray | None:
        with self._lock:
            return self._latest

    def _run(self) -> None:
        next_t = time.perf_counter()
        while not self._stop.is_set():
            ctx = av.CodecContext.create("hevc", "r")
            ctx.thread_count = 1
            ctx.flags |= av.codec.context.Flags.low_delay
            for packet in self._packets:
                if self._stop.is_set():
                    break
                for frame in ctx.decode(packet):
                    rgb = frame.to_ndarray(format="rgb24")
                    with self._lock:
                        self._latest = rgb
                    self.decoded += 1
                next_t += 1.0 / self.fps
                delay = next_t - time.perf_counter()
                if delay > 0:
                    self._stop.wait(delay)

    def close(self) -> None:
        """Stop and join."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()


class StreamReplay:
    """The executor's MPEG-TS stream, pre-encoded, replayed over loopback TCP at ``fps``.

    The clip is encoded beforehand with the executor's own encoder
    (``telegrasp.executor.video.encoder.HevcTsEncoder``), so the commander's real
    receiver (``telegrasp.commander.video.receiver.VideoReceiver``: TS depacketiser,
    HEVC decoder, RGB conversion) does all of its work on this machine, while
    the executor's encoding, which runs on the other host, costs nothing here.
    """

    def __init__(self, seconds: float, fps: float = 30.0) -> None:
        import socket

        from telegrasp.executor.video.config import VideoConfig
        from telegrasp.executor.video.encoder import HevcTsEncoder

        enc = HevcTsEncoder(VideoConfig(fps=fps))
        pattern = TestPattern(lambda: 0.0)
        t0 = time.time()
        self.chunks: list[bytes] = []
        try:
            for i in range(int(seconds * fps) + 1):
                for ef in enc.encode(pattern.frame_at(i / fps), t0 + i / fps):
                    self.chunks.append(ef.ts)
        finally:
            enc.close()
        self.fps = fps
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.address = self._listener.getsockname()[:2]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="bench-stream", daemon=True)

    def start(self) -> None:
        """Serve one viewer from the clip's start."""
        self._thread.start()

    def _serve(self) -> None:
        self._listener.settimeout(0.2)
        conn = None
        while conn is None and not self._stop.is_set():
            try:
                conn, _ = self._listener.accept()
            except TimeoutError:
                continue
        if conn is None:
            return
        with conn:
            next_t = time.perf_counter()
            for chunk in self.chunks:
                if self._stop.is_set():
                    break
                try:
                    conn.sendall(chunk)
                except OSError:
                    break
                next_t += 1.0 / self.fps
                self._stop.wait(max(0.0, next_t - time.perf_counter()))

    def close(self) -> None:
        """Stop serving and join."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()
        self._listener.close()


class ReceiverLoad:
    """``telegrasp.commander.video``'s receiver on a :class:`StreamReplay`, as a frame source."""

    def __init__(self, seconds: float) -> None:
        from telegrasp.commander.video.config import VideoReceiverConfig
        from telegrasp.commander.video.receiver import VideoReceiver

        self.replay = StreamReplay(seconds + 2.0)
        self.receiver = VideoReceiver(VideoReceiverConfig(), address=self.replay.address)

    def start(self) -> None:
        """Start the stream and the receiver; wait for the first frame."""
        self.replay.start()
        self.receiver.start()
        deadline = time.monotonic() + 5.0
        while self.receiver.latest() is None and time.monotonic() < deadline:
            time.sleep(0.01)

    def latest(self) -> np.ndarray | None:
        frame = self.receiver.latest()
        return None if frame is None else frame.rgb

    @property
    def decoded(self) -> int:
        """Frames decoded so far."""
        return int(self.receiver.stats().frames_decoded)

    def close(self) -> None:
        """Stop the receiver and the replay."""
        self.receiver.close()
        self.replay.close()


def video_load(seconds: float) -> tuple[Any, str]:
    """The commander's receiver on a replayed stream, or our own decode loop if it is absent."""
    try:
        return (ReceiverLoad(seconds),
                "telegrasp.commander.video VideoReceiver on a replayed executor stream")
    except ImportError as exc:
        log.info("video modules not available (%s): using a PyAV decode loop", exc)
        return DecoderLoad(encode_test_clip()), "PyAV HEVC decode loop (own)"


class SubjectLoad:
    """The virtual subject: frames in from the GUI thread, EEG out in its own thread."""

    def __init__(self, t0: float, chunk_s: float = 0.04) -> None:
        from telegrasp.commander.virtual.config import PAPER, PopulationConfig
        from telegrasp.commander.virtual.subject import make_subject

        self.subject = make_subject(PAPER, PopulationConfig(), seed=0, subject=0, t0=t0)
        self.subject.look_at(2, t0)
        self.t0 = t0
        self.chunk_s = chunk_s
        self.samples = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-subject", daemon=True)

    def present(self, t_flip: float, luminance: np.ndarray) -> None:
        with self._lock:
            self.subject.present(t_flip, luminance)

    def start(self) -> None:
        """Start generating EEG."""
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.chunk_s):
            with self._lock:
                # Generate up to the frames presented (latency keeps them ahead).
                until = time.perf_counter()
                data, _ = self.subject.generate(until)
            self.samples += data.shape[-1]

    def close(self) -> None:
        """Stop and join."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()


def deadline_run(width: int, height: int, seconds: float, refresh_hz: float = 64.0,
                 with_load: bool = True,
                 progress: Callable[[int], None] | None = None,
                 raise_priority: bool = True) -> dict[str, Any]:
    """Missed display deadlines in real time at ``refresh_hz`` (with decoder and subject).

    The loop runs in a thread of its own, at the display thread's priority with
    ``raise_priority`` (:func:`telegrasp.shared.priority.raise_priority`, as
    :class:`~telegrasp.commander.gui.thread.GuiThread` does).
    """
    cfg = GuiConfig(width=width, height=height, refresh_hz=refresh_hz)
    comp = Compositor(cfg)
    comp.prepare()
    decoder, video_kind = video_load(seconds) if with_load else (None, "none")
    subject = SubjectLoad(time.perf_counter()) if with_load else None
    # The first flip a little after everything is built (building the subject
    # takes a while; that is start-up, not a missed frame).
    t0 = time.perf_counter() + 0.2
    vsync = SoftwareVsyncPresenter(refresh_hz)
    presenters: list[Any] = [vsync]
    if subject is not None:
        presenters.append(ProbePresenter(cfg, subject))
    script = DemoScript(trial_s=2.0, t_start=t0)
    runner = GuiRunner(comp, presenters, t0=t0, timer=time.perf_counter)
    n_frames = int(round(seconds * refresh_hz))
    try:
        if decoder is not None:
            decoder.start()
        if subject is not None:
            subject.start()
        times, priority = _run_display(runner, script.scene, decoder, n_frames, progress,
                                       raise_priority)
    finally:
        if decoder is not None:
            decoder.close()
        if subject is not None:
            subject.close()
    total = runner.presented + vsync.dropped_frames
    return {
        "canvas": f"{width}x{height}",
        "refresh_hz": refresh_hz,
        "seconds": seconds,
        "frames_presented": runner.presented,
        "deadlines_missed": vsync.dropped_frames,
        "missed_deadline_share": round(vsync.dropped_frames / max(1, total), 5),
        "composite_ms_live": _percentiles(np.asarray(times) * 1e3),
        "video_load": video_kind,
        "video_frames_decoded": decoder.decoded if decoder else 0,
        "eeg_samples": subject.samples if subject else 0,
        "display_priority": priority,
    }


def _run_display(runner: GuiRunner, scene: Callable[[float], Any], source: Any, n_frames: int,
                 progress: Callable[[int], None] | None, raise_priority: bool
                 ) -> tuple[list[float], str]:
    """``runner.run`` on a thread of its own (raised or not); its times and its priority."""
    from telegrasp.shared.priority import raise_priority as raise_

    out: dict[str, Any] = {"priority": "unchanged"}

    def run() -> None:
        try:
            if raise_priority:
                out["priority"] = raise_("bench display")
            out["times"] = runner.run(scene, source, n_frames, progress)
        except BaseException as exc:  # re-raised on the caller's thread
            out["error"] = exc

    t = threading.Thread(target=run, name="bench-display")
    t.start()
    t.join()
    if "error" in out:
        raise out["error"]
    return out["times"], out["priority"]
