"""The executor's video path in one object: camera render → HEVC encoder → TCP server / RTSP push.

Usage from the executor process::

    pipeline = VideoPipeline(
        video_cfg, camera_cfg, bind=video_cfg.resolve_bind(cfg.bind), key=key
    )
    pipeline.start()
    pipeline.attach(simulation)     # renders on the physics thread at video_cfg.fps
    ...
    pipeline.close()

The camera renders on the physics thread (PyBullet is single-threaded); by
default the encoder, TCP server and RTSP push run in a child process
(:mod:`telegrasp.executor.video.worker`), because PyBullet keeps the GIL through every
render and step and would starve an encoder thread.  ``encoder_process=False``
keeps them in threads of this process (tests, or a process that does not step
PyBullet).  Rendering is skipped while nobody watches (no viewer, no RTSP
push, ``encode_when_idle`` off), so an unwatched executor spends nothing on video.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Any, Callable, Protocol

import numpy as np
from telegrasp.executor.video.camera import Camera
from telegrasp.executor.video.config import CameraConfig, VideoConfig
from telegrasp.executor.video.encoder import EncoderThread, HevcTsEncoder
from telegrasp.executor.video.rtsp import RtspPusher
from telegrasp.executor.video.server import TsServer
from telegrasp.executor.video.worker import EncoderProcess
from telegrasp.shared.stats import percentiles

log = logging.getLogger(__name__)


class PeriodicHost(Protocol):
    """What the pipeline needs from a simulation: a periodic hook on its physics thread."""

    def add_periodic(self, hz: float, fn: Callable[[int, float], None]) -> Any:
        """Call ``fn(client_id, sim_time)`` on the physics thread at ``hz``."""
        ...


def _pct(values: deque[float]) -> dict[str, float] | None:
    return percentiles(values, (50, 95)) if values else None


class _InProcess:
    """Encoder thread, TCP server and RTSP push in this process."""

    def __init__(
        self,
        video: VideoConfig,
        bind: tuple[str, int] | None,
        encoder_factory: Callable[[VideoConfig], HevcTsEncoder],
        key: bytes | None = None,
    ) -> None:
        self.encoder = EncoderThread(video, encoder_factory=encoder_factory)
        self.server: TsServer | None = None
        self.rtsp: RtspPusher | None = None
        self.video = video
        if bind is not None:
            self.server = TsServer(
                video, bind[0], bind[1], on_join=self.encoder.request_keyframe, key=key
            )
            self.encoder.add_sink(self.server)
        if video.rtsp_url is not None:
            self.rtsp = RtspPusher(video, on_need_key=self.encoder.request_keyframe)
            self.encoder.add_sink(self.rtsp)
        self.address = None if self.server is None else self.server.address

    def start(self) -> None:
        self.encoder.start()
        if self.server is not None:
            self.server.start()
        if self.rtsp is not None:
            self.rtsp.start()

    def wants_frames(self) -> bool:
        return (
            self.video.encode_when_idle
            or self.rtsp is not None
            or (self.server is not None and self.server.wants_frames())
        )

    def submit(self, rgb: np.ndarray, capture_time: float) -> None:
        self.encoder.submit(rgb, capture_time)

    def stats(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "encoder": self.encoder.stats().__dict__,
            "encode_samples_ms": self.encoder.encode_samples_ms(),
        }
        if self.server is not None:
            out["server"] = self.server.stats().__dict__
        if self.rtsp is not None:
            out["rtsp"] = self.rtsp.stats().__dict__
        return out

    def close(self) -> None:
        if self.rtsp is not None:
            self.rtsp.close()
        self.encoder.close()
        if self.server is not None:
            self.server.close()
            self.server = None


class VideoPipeline:
    """Camera, encoder, TCP server and optional RTSP push of one executor.

    Parameters
    ----------
    video : VideoConfig
        Stream settings.
    camera : CameraConfig
        Camera pose and render size.
    bind : (str, int) or None
        Where the TCP server listens (``video.resolve_bind(command_bind)``);
        None serves no TCP viewers (RTSP push only).
    wall_clock : callable
        Capture-time clock, s since the Unix epoch.
    encoder_factory : callable
        Builds the encoder (the benchmark wraps it to record what it encodes);
        picklable when ``video.encoder_process`` is on.
    key : bytes, optional
        The command link's pre-shared key: TCP viewers must authenticate with
        it (PROTOCOL.md §10); None serves the plain stream to anyone.
    """

    def __init__(
        self,
        video: VideoConfig,
        camera: CameraConfig,
        bind: tuple[str, int] | None,
        wall_clock: Callable[[], float] = time.time,
        encoder_factory: Callable[[VideoConfig], HevcTsEncoder] = HevcTsEncoder,
        key: bytes | None = None,
    ) -> None:
        if bind is None and video.rtsp_url is None:
            raise ValueError("video needs a TCP bind address or an rtsp_url (or both)")
        self.video = video
        self.camera_config = camera
        self._wall = wall_clock
        self._backend: Any = (
            EncoderProcess(video, bind, encoder_factory, key=key)
            if video.encoder_process
            else _InProcess(video, bind, encoder_factory, key=key)
        )
        self._camera: Camera | None = None
        self._render_ms: deque[float] = deque(maxlen=1000)
        self._rendered = 0
        self._skipped = 0
        self._render_errors = 0
        self._lock = threading.Lock()

    @property
    def address(self) -> tuple[str, int] | None:
        """Where the TCP server listens (the real port when bound to port 0), after start."""
        return self._backend.address

    def start(self) -> None:
        """Start the encoder, the TCP server and the RTSP push (a child process by default)."""
        self._backend.start()

    def attach(self, sim: PeriodicHost) -> None:
        """Render on ``sim``'s physics thread at ``video.fps``."""
        sim.add_periodic(self.video.fps, self.on_tick)

    def wants_frames(self) -> bool:
        """True when a rendered frame would be encoded."""
        return bool(self._backend.wants_frames())

    def on_tick(self, client_id: int, sim_time: float) -> None:
        """Render and submit one frame (the physics thread's periodic hook)."""
        if not self.wants_frames():
            self._skipped += 1
            return
        if self._camera is None or self._camera.client_id != client_id:
            self._camera = Camera(
                client_id, self.camera_config, (self.video.width, self.video.height)
            )
        capture = self._wall()  # the scene state being imaged is the one at this instant
        t0 = time.perf_counter()
        try:
            rgb = self._camera.render()
        except Exception:
            self._render_errors += 1
            log.exception("video: rendering failed")
            return
        with self._lock:
            self._render_ms.append((time.perf_counter() - t0) * 1e3)
            self._rendered += 1
        self._backend.submit(rgb, capture)

    def submit(self, rgb: np.ndarray, capture_time: float) -> None:
        """Stream a frame rendered elsewhere: (height, width, 3) uint8 RGB; never blocks."""
        self._backend.submit(rgb, capture_time)

    def render_samples_ms(self) -> list[float]:
        """The last (up to 1000) render times, ms."""
        with self._lock:
            return list(self._render_ms)

    def stats(self) -> dict[str, Any]:
        """Render, encoder, server and RTSP counters as plain data."""
        with self._lock:
            render = {
                "rendered": self._rendered,
                "skipped_unwatched": self._skipped,
                "errors": self._render_errors,
                "render_ms": _pct(self._render_ms),
            }
        out = dict(self._backend.stats())
        out.pop("encode_samples_ms", None)
        out["render"] = render
        return out

    def encode_samples_ms(self) -> list[float]:
        """The encoder's last (up to 1000) per-frame times, ms."""
        return list(self._backend.stats().get("encode_samples_ms", []))

    def close(self) -> None:
        """Stop everything (safe to call twice)."""
        self._backend.close()
