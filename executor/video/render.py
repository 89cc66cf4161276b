"""Rendering the stream in the encoder process from the world's visual state.

The physics thread used to render every frame itself (``getCameraImage``,
15-30 ms with llvmpipe, holding the GIL), so physics and camera took turns on
one thread and a loaded machine slowed both.  Now, where the simulation offers
a :class:`RenderSource`, the physics thread only captures the *visual state*
at each video tick -- a flat float64 vector of what moves (joint angles, body
poses, which object is crushed), a few hundred numbers read in well under a
millisecond -- and the encoder process
(:mod:`telegrasp.executor.video.worker`) keeps a replica of the scene in its
own PyBullet DIRECT client (:class:`SceneView`, built from a picklable
:class:`SceneSpec` the way the simulation builds its scene, never stepped),
puts the state into it and renders there, then encodes.

The frame's capture time (its stamp, :mod:`telegrasp.protocol.video_stamp`) is the
wall-clock instant
at which the physics thread captured the state, as it was the instant before
rendering when the physics thread rendered: the image shows the world as it
was at that instant either way.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable, Protocol

import numpy as np
from numpy.typing import NDArray
from telegrasp.executor.video.camera import Camera
from telegrasp.executor.video.config import CameraConfig
from telegrasp.shared.stats import percentiles

log = logging.getLogger(__name__)

#: Samples kept of each per-frame time.
SAMPLES = 1000
#: Longest wait of a render for the encoder and server to finish the last frame, s.
READY_WAIT_S = 0.03


class SceneView(Protocol):
    """A replica of a simulated scene that only shows states (no physics)."""

    @property
    def client_id(self) -> int:
        """The replica's PyBullet client (EGL loaded, for :class:`Camera`)."""
        ...

    def apply(self, state: NDArray[np.float64]) -> None:
        """Pose every body as ``state`` (from the source's capture) says."""
        ...

    def close(self) -> None:
        """Disconnect the replica."""
        ...


class SceneSpec(Protocol):
    """Picklable recipe of a :class:`SceneView` (sent to the encoder process)."""

    def build(self) -> SceneView:
        """Connect a client, load EGL and build the scene (on the rendering thread)."""
        ...


@dataclass(frozen=True)
class RenderSource:
    """What a simulation offers to be rendered elsewhere.

    Attributes
    ----------
    spec : SceneSpec
        Builds the replica in the encoder process.
    capture : callable
        The visual state now, a 1-D float64 vector; called on the physics thread.
    """

    spec: SceneSpec
    capture: Callable[[], NDArray[np.float64]]


def _pct(values: deque[float]) -> dict[str, float] | None:
    return percentiles(values, (50, 95)) if values else None


class StateRenderer:
    """The encoder process's render thread: newest state in, RGB frame to ``submit`` out.

    Builds the replica on its own thread (PyBullet's EGL context belongs to the
    thread that loaded it), then renders the newest state offered
    (:meth:`offer`); states that arrive while it renders are superseded by
    the next, never queued, so the stream shows the latest world.

    Parameters
    ----------
    spec : SceneSpec
        The scene to replicate.
    camera : CameraConfig
        The camera's pose and render size.
    out_size : (int, int)
        (width, height) of the stream.
    submit : callable
        ``submit(rgb, capture_time)``: the encoder's input.
    ready : callable, optional
        True once the threads that share this process's GIL (the encoder, the
        server) have dealt with the last frame.  A render holds the GIL for all
        of its 15-30 ms, so a render started while the encoder still works on
        the previous frame would stall it that long; each render waits for
        ``ready`` (at most ``READY_WAIT_S``) first.
    """

    def __init__(self, spec: SceneSpec, camera: CameraConfig, out_size: tuple[int, int],
                 submit: Callable[[np.ndarray, float], None],
                 ready: Callable[[], bool] | None = None) -> None:
        self._ready = ready
        self._spec = spec
        self._camera_cfg = camera
        self._out_size = out_size
        self._submit = submit
        self._cond = threading.Condition()
        self._latest: tuple[NDArray[np.float64], float, float] | None = None
        self._stop = False
        self.state = "starting"  # "rendering" once built, "failed" when it could not be
        self.error: str | None = None
        self.rendered = 0
        self.superseded = 0
        self.errors = 0
        self._render_ms: deque[float] = deque(maxlen=SAMPLES)
        self._apply_ms: deque[float] = deque(maxlen=SAMPLES)
        self._transfer_ms: deque[float] = deque(maxlen=SAMPLES)
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="video-render", daemon=True)

    def start(self) -> None:
        """Start the render thread (it builds the replica first)."""
        self._thread.start()

    def offer(self, state: NDArray[np.float64], capture_time: float) -> None:
        """The newest state; replaces one not yet rendered."""
        received = time.time()
        with self._cond:
            if self._latest is not None:
                self.superseded += 1
            self._latest = (state, capture_time, received)
            self._cond.notify()

    def _run(self) -> None:
        try:
            view = self._spec.build()
            camera = Camera(view.client_id, self._camera_cfg, self._out_size)
        except Exception as exc:
            log.exception("video: the render process could not build the scene")
            self.error = f"{type(exc).__name__}: {exc}"
            self.state = "failed"
            return
        self.state = "rendering"
        log.info("video: rendering in the encoder process")
        try:
            while True:
                with self._cond:
                    while self._latest is None and not self._stop:
                        self._cond.wait()
                    if self._stop:
                        return
                    assert self._latest is not None
                    state, capture, received = self._latest
                    self._latest = None
                if self._ready is not None:
                    end = time.perf_counter() + READY_WAIT_S
                    while not self._ready() and time.perf_counter() < end:
                        time.sleep(0.0005)
                    with self._cond:  # a newer state may have come meanwhile
                        if self._latest is not None:
                            state, capture, received = self._latest
                            self._latest = None
                            self.superseded += 1
                t0 = time.perf_counter()
                try:
                    view.apply(state)
                    t1 = time.perf_counter()
                    rgb = camera.render()
                except Exception:
                    self.errors += 1
                    if self.errors == 1 or self.errors % 100 == 0:
                        log.exception("video: rendering failed (%d times)", self.errors)
                    continue
                t2 = time.perf_counter()
                with self._lock:
                    self._apply_ms.append((t1 - t0) * 1e3)
                    self._render_ms.append((t2 - t1) * 1e3)
                    self._transfer_ms.append((received - capture) * 1e3)
                    self.rendered += 1
                self._submit(rgb, capture)
        finally:
            view.close()

    def stats(self, samples: bool = False) -> dict[str, Any]:
        """Counters and times (``samples``: the last per-frame times as lists too)."""
        with self._lock:
            out: dict[str, Any] = {
                "state": self.state,
                "error": self.error,
                "rendered": self.rendered,
                "superseded": self.superseded,
                "errors": self.errors,
                "apply_ms": _pct(self._apply_ms),
                "render_ms": _pct(self._render_ms),
                "transfer_ms": _pct(self._transfer_ms),
            }
            if samples:
                out["render_samples_ms"] = list(self._render_ms)
                out["transfer_samples_ms"] = list(self._transfer_ms)
        return out

    def close(self, timeout: float = 5.0) -> None:
        """Stop the render thread and disconnect the replica."""
        with self._cond:
            self._stop = True
            self._cond.notify()
        if self._thread.is_alive():
            self._thread.join(timeout)
