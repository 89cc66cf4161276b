"""The executor's video path in one object: camera render → HEVC encoder → TCP server / RTSP push.

Usage from the executor process::

    pipeline = VideoPipeline(
        video_cfg, camera_cfg, bind=video_cfg.resolve_bind(cfg.bind), key=key
    )
    pipeline.start()
    pipeline.attach(simulation)     # a periodic hook on the physics thread at video_cfg.fps
    ...
    pipeline.close()

By default the encoder, TCP server and RTSP push run in a child process
(:mod:`telegrasp.executor.video.worker`), because PyBullet keeps the GIL through every
render and step and would starve an encoder thread.  Where the simulation
offers a :class:`~telegrasp.executor.video.render.RenderSource` (``render_source()``)
and ``render_process`` is on, the child renders too: the physics thread only
captures the world's visual state at each tick and hands it over
(:mod:`telegrasp.executor.video.render`).  Otherwise -- ``encoder_process=False``
(tests, or a process that does not step PyBullet), a host without a render
source, or a child that could not build the scene -- the camera renders on the
physics thread (PyBullet is single-threaded).  Nothing is captured or rendered
while nobody watches (no viewer, no RTSP push, ``encode_when_idle`` off), so an
unwatched executor spends nothing on video.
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
from telegrasp.executor.video.render import RenderSource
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
        self._snapshot_ms: deque[float] = deque(maxlen=1000)
        self._source: RenderSource | None = None
        self._fallback_logged = False
        self._states = 0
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
        """Hook onto ``sim``'s physics thread at ``video.fps``.

        With ``render_process`` (and the encoder process) and a host that has
        ``render_source()``, the encoder process renders from the states the
        hook captures; otherwise the hook renders.
        """
        source_fn = getattr(sim, "render_source", None)
        if (self.video.render_process and isinstance(self._backend, EncoderProcess)
                and source_fn is not None):
            source = source_fn()
            if source is not None:
                self._source = source
                self._backend.set_scene(source.spec, self.camera_config)
        sim.add_periodic(self.video.fps, self.on_tick)

    @property
    def render_where(self) -> str:
        """Where frames are rendered now: "encoder process" or "physics thread"."""
        if self._source is not None and self._backend.renders() >= 0:
            return "encoder process"
        return "physics thread"

    def wants_frames(self) -> bool:
        """True when a rendered frame would be encoded."""
        return bool(self._backend.wants_frames())

    def on_tick(self, client_id: int, sim_time: float) -> None:
        """Render and submit one frame (the physics thread's periodic hook)."""
        if not self.wants_frames():
            self._skipped += 1
            return
        if self._source is not None:
            renders = self._backend.renders()
            if renders >= 0:
                self._send_state(renders)
                return
            if not self._fallback_logged:
                self._fallback_logged = True
                log.warning("video: the encoder process cannot render the scene; "
                            "rendering on the physics thread")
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

    def _send_state(self, renders: int) -> None:
        """Capture the visual state and hand it to the render process (physics thread)."""
        assert self._source is not None
        capture = self._wall()  # the instant whose world the frame shows
        t0 = time.perf_counter()
        try:
            state = self._source.capture()
        except Exception:
            self._render_errors += 1
            log.exception("video: capturing the visual state failed")
            return
        self._backend.submit_state(state, capture)
        with self._lock:
            self._snapshot_ms.append((time.perf_counter() - t0) * 1e3)
            self._states += 1

    def submit(self, rgb: np.ndarray, capture_time: float) -> None:
        """Stream a frame rendered elsewhere: (height, width, 3) uint8 RGB; never blocks."""
        self._backend.submit(rgb, capture_time)

    def render_samples_ms(self) -> list[float]:
        """The last (up to 1000) render times on the physics thread, ms."""
        with self._lock:
            return list(self._render_ms)

    def snapshot_samples_ms(self) -> list[float]:
        """The last (up to 1000) visual-state captures and hand-overs on the physics
        thread, ms."""
        with self._lock:
            return list(self._snapshot_ms)

    def stats(self) -> dict[str, Any]:
        """Render, encoder, server and RTSP counters as plain data."""
        with self._lock:
            render = {
                "rendered": self._rendered,
                "skipped_unwatched": self._skipped,
                "errors": self._render_errors,
                "render_ms": _pct(self._render_ms),
                "states_sent": self._states,
                "snapshot_ms": _pct(self._snapshot_ms),
                "where": self.render_where,
            }
        out = dict(self._backend.stats())
        out.pop("encode_samples_ms", None)
        renderer = out.get("renderer")
        if renderer is not None:
            out["renderer"] = {k: v for k, v in renderer.items() if not k.endswith("_samples_ms")}
        out["render"] = render
        return out

    def renderer_stats(self) -> dict[str, Any] | None:
        """The encoder process's renderer, with its last per-frame times (None: none)."""
        if self._source is None:
            return None
        return self._backend.stats().get("renderer")  # type: ignore[no-any-return]

    def encode_samples_ms(self) -> list[float]:
        """The encoder's last (up to 1000) per-frame times, ms."""
        return list(self._backend.stats().get("encode_samples_ms", []))

    def close(self) -> None:
        """Stop everything (safe to call twice)."""
        self._backend.close()
