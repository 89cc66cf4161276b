"""Encoding and serving in a child process, fed through shared memory.

Why a process: PyBullet holds the GIL for the whole of ``getCameraImage``
(20-30 ms with llvmpipe) and of every ``stepSimulation``, so an encoder
*thread* in the physics process gets the GIL only in the gaps; measured on 2
cores with the robot scene it took ~60 ms per frame that way instead of ~5 ms
and dropped most frames.  In a child process the encoder, the TCP server and
the RTSP push never wait for the physics thread's GIL.

Transport: a ring of ``SLOTS`` frame buffers in one shared-memory block.  The
physics thread copies a frame into the next slot (a seqlock generation number
written before and after, so a slot overwritten while the child copies it is
detected and discarded, never encoded torn) and sends a ~40-byte notice over a
pipe.  A reader thread in the child copies the slot out and hands it to the
usual :class:`~telegrasp.executor.video.encoder.EncoderThread`.  A shared flag tells the
parent whether anyone watches, so it can skip rendering.

Rendering here: given a scene (:meth:`EncoderProcess.set_scene`, a picklable
:class:`~telegrasp.executor.video.render.SceneSpec`), the child builds a replica
of it and renders on its own thread
(:class:`~telegrasp.executor.video.render.StateRenderer`); the physics thread then
sends the world's visual state (a float64 vector, :meth:`EncoderProcess.submit_state`)
through the same ring instead of frames, and never renders.  A second shared
flag says whether the child renders (1), is still building the replica (0) or
could not (-1, the parent renders again).
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import signal
import threading
import time
from dataclasses import dataclass
from multiprocessing import shared_memory
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray
from telegrasp.executor.video.config import CameraConfig, VideoConfig
from telegrasp.executor.video.encoder import EncoderThread, HevcTsEncoder, _check_frame
from telegrasp.executor.video.render import SceneSpec, StateRenderer
from telegrasp.executor.video.rtsp import RtspPusher
from telegrasp.executor.video.server import TsServer
from telegrasp.shared.logs import setup_logging

log = logging.getLogger(__name__)

SLOTS = 3
#: Fewest seconds between two restarts of a dead encoder process.
RESTART_AFTER_S = 1.0
_HEADER = 16  # u64 generation, f64 capture time


def _slot_views(
    buf: memoryview | None, size: int, width: int, height: int
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(generation (1,) u64, capture time (1,) f64, frame (H, W, 3) u8) views per slot."""
    if buf is None:  # the segment was closed
        raise ValueError("shared memory segment has no buffer")
    views = []
    for k in range(SLOTS):
        base = k * size
        gen = np.ndarray((1,), np.uint64, buf, base)
        t = np.ndarray((1,), np.float64, buf, base + 8)
        frame = np.ndarray((height, width, 3), np.uint8, buf, base + _HEADER)
        views.append((gen, t, frame))
    return views


def _raise_nice() -> str:
    """Give the calling thread (and the threads it starts) a negative nice value.

    Not ``SCHED_FIFO``: the commander's display thread asks for that on the same
    machine, and its flips come first; a raised nice value puts the stream ahead
    of ordinary (CPU-hog) work and behind real-time threads.  Returns what it got.
    """
    from telegrasp.shared.priority import RAISED_NICE

    got = "unchanged"
    if hasattr(os, "setpriority"):
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), RAISED_NICE)
            got = f"nice {RAISED_NICE}"
        except OSError:
            pass
    log.info("video encoder process priority: %s%s", got,
             "" if got != "unchanged" else " (raising it needs CAP_SYS_NICE or a nice "
             "limit; see docs/lab.md)")
    return got


def _child(
    config: VideoConfig,
    bind: tuple[str, int] | None,
    shm_name: str,
    frames_conn: Any,
    control_conn: Any,
    wants: Any,
    encoder_factory: Callable[[VideoConfig], HevcTsEncoder],
    log_level: int,
    key: bytes | None = None,
    renders: Any = None,
) -> None:
    """Child process entry point (spawn); ``key`` comes over the spawn pipe, never argv."""
    # Ctrl-C reaches the whole process group; the parent shuts the child down
    # in order (closing the pipes), so the child itself ignores SIGINT.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    setup_logging(log_level, prefix="video-encoder")
    if config.raise_priority:
        # before any thread starts: the encoder's, the server's, the renderer's (and
        # x265's and llvmpipe's own) inherit it
        _raise_nice()
    shm = shared_memory.SharedMemory(name=shm_name)
    size = _HEADER + config.width * config.height * 3
    views = _slot_views(shm.buf, size, config.width, config.height)
    encoder = EncoderThread(config, encoder_factory=encoder_factory)
    server = None
    rtsp = None
    torn = 0
    renderer: StateRenderer | None = None
    codes = {"starting": 0, "rendering": 1, "failed": -1}
    try:
        if bind is not None:
            server = TsServer(
                config, bind[0], bind[1], on_join=encoder.request_keyframe, key=key
            )
            encoder.add_sink(server)
        if config.rtsp_url is not None:
            rtsp = RtspPusher(config, on_need_key=encoder.request_keyframe)
            encoder.add_sink(rtsp)
        encoder.start()
        if server is not None:
            server.start()
        if rtsp is not None:
            rtsp.start()
    except Exception as exc:
        control_conn.send(("error", f"{type(exc).__name__}: {exc}"))
        encoder.close()
        if server is not None:
            server.close()
        views.clear()
        shm.close()
        return
    control_conn.send(("ready", None if server is None else server.address))
    stop = threading.Event()

    def watching() -> bool:
        return (
            config.encode_when_idle
            or rtsp is not None
            or (server is not None and server.wants_frames())
        )

    def read_frames() -> None:
        nonlocal torn
        while not stop.is_set():
            wants.value = int(watching())
            r = renderer
            if r is not None and renders is not None:
                renders.value = codes[r.state]
            try:
                if not frames_conn.poll(0.05):
                    continue
                notice = frames_conn.recv()
            except (EOFError, OSError):
                return
            slot, gen_sent = notice[0], notice[1]
            gen, t, frame = views[slot]
            g0 = int(gen[0])
            capture = float(t[0])
            if len(notice) == 3:  # a visual state of notice[2] float64 values
                state = np.ndarray((notice[2],), np.float64, shm.buf, slot * size + _HEADER)
                copy = state.copy()
                del state
            else:
                copy = frame.copy()
            if g0 != gen_sent or int(gen[0]) != gen_sent:
                torn += 1  # overwritten while we copied: a newer frame is on its way
                continue
            if len(notice) == 3:
                if r is not None:
                    r.offer(copy, capture)
            else:
                encoder.submit(copy, capture)

    reader = threading.Thread(target=read_frames, name="video-worker-reader", daemon=True)
    reader.start()
    try:
        while True:
            try:
                cmd = control_conn.recv()
            except (EOFError, OSError):
                # The parent is gone (even SIGKILLed: the kernel closes its pipe end), so
                # stop and free the port for a restarted executor.
                break
            if isinstance(cmd, tuple) and cmd[0] == "scene":
                if renderer is None:
                    renderer = StateRenderer(
                        cmd[1], cmd[2], (config.width, config.height), encoder.submit,
                        ready=lambda: encoder.idle() and (server is None or server.flushed()),
                    )
                    renderer.start()
            elif cmd == "stats":
                out: dict[str, Any] = {
                    "encoder": encoder.stats().__dict__,
                    "torn_frames": torn,
                    "encode_samples_ms": encoder.encode_samples_ms(),
                }
                if renderer is not None:
                    out["renderer"] = renderer.stats(samples=True)
                if server is not None:
                    out["server"] = server.stats().__dict__
                if rtsp is not None:
                    out["rtsp"] = rtsp.stats().__dict__
                control_conn.send(("stats", out))
            elif cmd == "stop":
                break
    finally:
        stop.set()
        reader.join()
        if renderer is not None:
            renderer.close()
        if rtsp is not None:
            rtsp.close()
        encoder.close()
        if server is not None:
            server.close()
        views.clear()  # the numpy views must go before the buffer can be closed
        shm.close()
        try:
            control_conn.send(("stopped",))
        except OSError:
            pass


@dataclass
class _Child:
    """One running child and what the parent holds of it."""

    proc: Any
    shm: shared_memory.SharedMemory
    views: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
    frames: Any
    control: Any
    wants: Any
    address: tuple[str, int] | None
    renders: Any = None

    def close(self, timeout: float) -> None:
        if self.proc.is_alive():
            try:
                self.control.send("stop")
                self.control.poll(timeout)
            except OSError:
                pass
        self.proc.join(timeout)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join()
        self.frames.close()
        self.control.close()
        self.views.clear()
        self.shm.close()
        self.shm.unlink()


class EncoderProcess:
    """The physics process's handle on an encoder + server child process.

    When the child dies (a crash in FFmpeg, an out-of-memory kill), the next
    :meth:`submit` starts a new one in the background on the same port, at
    most once per ``RESTART_AFTER_S``; frames meanwhile are dropped and counted,
    and viewers reconnect as they would to a restarted executor.

    Parameters
    ----------
    config : VideoConfig
        Stream settings (size, limits, RTSP).
    bind : (str, int) or None
        Where the child's TCP server listens; None for RTSP push only.
    encoder_factory : callable
        Builds the encoder in the child; must be picklable (a top-level class,
        or a ``functools.partial`` of one).
    key : bytes, optional
        The pre-shared key viewers must authenticate with (PROTOCOL.md §10).
    """

    def __init__(
        self,
        config: VideoConfig,
        bind: tuple[str, int] | None,
        encoder_factory: Callable[[VideoConfig], HevcTsEncoder] = HevcTsEncoder,
        key: bytes | None = None,
    ) -> None:
        self.config = config
        self._key = key
        self._bind = bind
        self._factory = encoder_factory
        self._size = _HEADER + config.width * config.height * 3
        self._child: _Child | None = None
        self._gens = [0] * SLOTS
        self._next = 0
        self._lock = threading.Lock()
        self._submitted = 0
        self._dropped_no_process = 0
        self._dropped_pipe_full = 0
        self._restarts = 0
        self._restarter: threading.Thread | None = None
        self._last_restart = float("-inf")
        self._closed = False
        self._scene: tuple[SceneSpec, CameraConfig] | None = None
        self._dropped_state_too_big = 0
        self.address: tuple[str, int] | None = None

    def _spawn(self, bind: tuple[str, int] | None, timeout: float) -> _Child:
        ctx = mp.get_context("spawn")
        shm = shared_memory.SharedMemory(create=True, size=self._size * SLOTS)
        views = _slot_views(shm.buf, self._size, self.config.width, self.config.height)
        frames_r, frames_w = ctx.Pipe(duplex=False)
        control_parent, control_child = ctx.Pipe()
        wants = ctx.Value("i", 0, lock=False)
        renders = ctx.Value("i", 0, lock=False)
        proc = ctx.Process(
            target=_child,
            args=(
                self.config,
                bind,
                shm.name,
                frames_r,
                control_child,
                wants,
                self._factory,
                logging.getLogger().getEffectiveLevel(),
                self._key,
                renders,
            ),
            name="video-encoder",
            daemon=True,
        )
        child = _Child(proc, shm, views, frames_w, control_parent, wants, None, renders)
        try:
            proc.start()
        except BaseException:
            views.clear()
            shm.close()
            shm.unlink()
            raise
        frames_r.close()
        control_child.close()
        # A notice is far below PIPE_BUF, so a non-blocking send is all or nothing: a
        # child that is alive but not reading (stopped, stuck) makes submit() drop the
        # notice instead of blocking the physics thread once the pipe is full.
        os.set_blocking(frames_w.fileno(), False)
        if not control_parent.poll(timeout):
            child.close(1.0)
            raise RuntimeError(f"the video encoder process did not start within {timeout:g} s")
        reply = control_parent.recv()
        if reply[0] != "ready":
            child.close(1.0)
            raise RuntimeError(f"the video encoder process failed: {reply[1]}")
        child.address = reply[1]
        scene = self._scene
        if scene is not None:
            control_parent.send(("scene", *scene))
        return child

    def start(self, timeout: float = 60.0) -> None:
        """Spawn the child and wait until it serves."""
        child = self._spawn(self._bind, timeout)
        with self._lock:
            self._child = child
            self.address = child.address

    def wants_frames(self) -> bool:
        """True while the child has a viewer or an RTSP push (or encodes when idle)."""
        child = self._child
        return bool(child is not None and child.wants.value)

    def set_scene(self, spec: SceneSpec, camera: CameraConfig) -> None:
        """Have the child (and every restarted one) replicate ``spec`` and render it.

        From then on :meth:`submit_state` feeds it; :meth:`renders` says when it
        renders.  ``spec`` must be picklable.
        """
        with self._lock:
            self._scene = (spec, camera)
            child = self._child
            if child is not None and self._restarter is None and child.proc.is_alive():
                try:
                    child.control.send(("scene", spec, camera))
                except OSError:
                    pass

    def renders(self) -> int:
        """1 while the child renders the scene, 0 while it builds it (or has none),
        -1 when it could not build it."""
        child = self._child
        if child is None or child.renders is None or self._restarter is not None:
            return 0
        return int(child.renders.value)

    def submit_state(self, state: NDArray[np.float64], capture_time: float) -> None:
        """Hand a visual state (1-D float64) to the child's renderer; never blocks."""
        n = int(state.shape[0])
        if n * 8 > self._size - _HEADER:
            self._dropped_state_too_big += 1
            return
        self._write(lambda buf, base: np.copyto(
            np.ndarray((n,), np.float64, buf, base), state), capture_time, n)

    def _write(self, fill: Callable[[Any, int], None], capture_time: float,
               n: int | None) -> None:
        """Write one slot of the ring under its seqlock and send the notice."""
        with self._lock:
            child = self._child
            if child is None or self._closed:
                return
            if self._restarter is not None or not child.proc.is_alive():
                self._dropped_no_process += 1
                self._maybe_restart(child)
                return
            slot = self._next
            self._next = (slot + 1) % SLOTS
            gen, t, _frame = child.views[slot]
            g = self._gens[slot] + 1
            gen[0] = g  # odd: being written
            fill(child.shm.buf, slot * self._size + _HEADER)
            t[0] = capture_time
            g += 1
            gen[0] = g
            self._gens[slot] = g
            self._submitted += 1
            try:
                child.frames.send((slot, g) if n is None else (slot, g, n))
            except BlockingIOError:
                # The child does not keep up with its notices: this frame is dropped
                # (the slot is overwritten later; the seqlock guards a stale notice).
                self._dropped_pipe_full += 1
            except OSError:
                pass

    def submit(self, rgb: np.ndarray, capture_time: float) -> None:
        """Hand a frame to the child: one copy into shared memory and a short notice.

        Never blocks on the child.  Raises ValueError/TypeError for a frame of
        the wrong shape or type.
        """
        _check_frame(rgb, self.config.width, self.config.height)

        def fill(buf: Any, base: int) -> None:
            np.copyto(np.ndarray(rgb.shape, np.uint8, buf, base), rgb)

        self._write(fill, capture_time, None)

    def _maybe_restart(self, dead: _Child) -> None:
        """(lock held) Start a restart thread unless one runs or one ran just now."""
        now = time.monotonic()
        if self._restarter is not None or now - self._last_restart < RESTART_AFTER_S:
            return
        self._last_restart = now
        log.error(
            "video: the encoder process died (exit code %s); starting a new one",
            dead.proc.exitcode,
        )
        self._restarter = threading.Thread(
            target=self._restart, args=(dead,), name="video-encoder-restart", daemon=True
        )
        self._restarter.start()

    def _restart(self, dead: _Child) -> None:
        dead.close(1.0)
        # The same port as before, so viewers find the new one where they reconnect.
        bind = dead.address if dead.address is not None else self._bind
        try:
            child: _Child | None = self._spawn(bind, 60.0)
        except Exception:
            log.exception("video: the encoder process could not be restarted; will retry")
            child = None
        with self._lock:
            self._restarter = None
            self._last_restart = time.monotonic()
            if child is None:
                return
            if self._closed:
                child.close(1.0)
                return
            self._child = child
            self._gens = [0] * SLOTS
            self._restarts += 1
        log.info("video: encoder process restarted (%d so far)", self._restarts)

    def stats(self, timeout: float = 5.0) -> dict[str, Any]:
        """The child's encoder/server/RTSP counters plus the parent's own."""
        own = {
            "submitted_to_process": self._submitted,
            "dropped_no_process": self._dropped_no_process,
            "dropped_pipe_full": self._dropped_pipe_full,
            "dropped_state_too_big": self._dropped_state_too_big,
            "process_restarts": self._restarts,
        }
        with self._lock:
            child = self._child
            if child is None or self._restarter is not None or not child.proc.is_alive():
                return own
            try:
                child.control.send("stats")
                if not child.control.poll(timeout):
                    return own
                return dict(child.control.recv()[1], **own)
            except (OSError, EOFError):
                return own

    def close(self, timeout: float = 10.0) -> None:
        """Stop the child (it closes its sockets) and free the shared memory."""
        with self._lock:
            self._closed = True
            restarter = self._restarter
        if restarter is not None:
            restarter.join()
        with self._lock:
            child, self._child = self._child, None
        if child is not None:
            child.close(timeout)
