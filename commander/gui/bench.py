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
   other threads an HEVC decoder decodes a 640 x 480, 30 fps clip (libx265,
   encoded beforehand with the stream's settings; decoded with one thread and
   low delay as the commander's receiver does) and feeds the GUI's video,
   and the virtual subject (``commander.virtual``) receives every frame's
   luminance through the probe and synthesises 9-channel EEG at 250 Hz in
   40 ms chunks.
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

from commander.gui.compositor import Compositor
from commander.gui.config import GuiConfig
from commander.gui.presenters import SoftwareVsyncPresenter
from commander.gui.probe import ProbePresenter
from commander.gui.runner import DemoScript, GuiRunner
from commander.gui.sources import TestPattern

log = logging.getLogger(__name__)


def _percentiles(ms: np.ndarray) -> dict[str, float]:
    p50, p95, p99 = np.percentile(ms, [50, 95, 99])
    return {"p50": round(float(p50), 3), "p95": round(float(p95), 3),
            "p99": round(float(p99), 3), "max": round(float(ms.max()), 3), "n": int(ms.size)}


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


class SubjectLoad:
    """The virtual subject: frames in from the GUI thread, EEG out in its own thread."""

    def __init__(self, t0: float, chunk_s: float = 0.04) -> None:
        from commander.virtual.config import PAPER, PopulationConfig
        from commander.virtual.subject import make_subject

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
                 progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Missed display deadlines in real time at ``refresh_hz`` (with decoder and subject)."""
    cfg = GuiConfig(width=width, height=height, refresh_hz=refresh_hz)
    comp = Compositor(cfg)
    comp.prepare()
    decoder = DecoderLoad(encode_test_clip()) if with_load else None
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
        times = runner.run(script.scene, decoder, n_frames, progress)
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
        "video_frames_decoded": decoder.decoded if decoder else 0,
        "eeg_samples": subject.samples if subject else 0,
    }
