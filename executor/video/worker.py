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
usual :class:`~executor.video.encoder.EncoderThread`.  A shared flag tells the
parent whether anyone watches, so it can skip rendering.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import threading
from multiprocessing import shared_memory
from typing import Any, Callable

import numpy as np

from executor.video.config import VideoConfig
from executor.video.encoder import EncoderThread, HevcTsEncoder, _check_frame
from executor.video.rtsp import RtspPusher
from executor.video.server import TsServer

log = logging.getLogger(__name__)

SLOTS = 3
_HEADER = 16  # u64 generation, f64 capture time


def _slot_views(
    buf: memoryview, size: int, width: int, height: int
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(generation (1,) u64, capture time (1,) f64, frame (H, W, 3) u8) views per slot."""
    views = []
    for k in range(SLOTS):
        base = k * size
        gen = np.ndarray((1,), np.uint64, buf, base)
        t = np.ndarray((1,), np.float64, buf, base + 8)
        frame = np.ndarray((height, width, 3), np.uint8, buf, base + _HEADER)
        views.append((gen, t, frame))
    return views


def _child(
    config: VideoConfig,
    bind: tuple[str, int] | None,
    shm_name: str,
    frames_conn: Any,
    control_conn: Any,
    wants: Any,
    encoder_factory: Callable[[VideoConfig], HevcTsEncoder],
    log_level: int,
) -> None:
    """Child process entry point (spawn)."""
    logging.basicConfig(level=log_level, format="video-encoder %(levelname)s %(name)s: %(message)s")
    shm = shared_memory.SharedMemory(name=shm_name)
    size = _HEADER + config.width * config.height * 3
    views = _slot_views(shm.buf, size, config.width, config.height)
    encoder = EncoderThread(config, encoder_factory=encoder_factory)
    server = None
    rtsp = None
    torn = 0
    try:
        if bind is not None:
            server = TsServer(config, bind[0], bind[1], on_join=encoder.request_keyframe)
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
            try:
                if not frames_conn.poll(0.05):
                    continue
                slot, gen_sent = frames_conn.recv()
            except (EOFError, OSError):
                return
            gen, t, frame = views[slot]
            g0 = int(gen[0])
            capture = float(t[0])
            copy = frame.copy()
            if g0 != gen_sent or int(gen[0]) != gen_sent:
                torn += 1  # overwritten while we copied: a newer frame is on its way
                continue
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
            if cmd == "stats":
                out: dict[str, Any] = {
                    "encoder": encoder.stats().__dict__,
                    "torn_frames": torn,
                    "encode_samples_ms": encoder.encode_samples_ms(),
                }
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


class EncoderProcess:
    """The physics process's handle on an encoder + server child process.

    Parameters
    ----------
    config : VideoConfig
        Stream settings (size, limits, RTSP).
    bind : (str, int) or None
        Where the child's TCP server listens; None for RTSP push only.
    encoder_factory : callable
        Builds the encoder in the child; must be picklable (a top-level class,
        or a ``functools.partial`` of one).
    """

    def __init__(
        self,
        config: VideoConfig,
        bind: tuple[str, int] | None,
        encoder_factory: Callable[[VideoConfig], HevcTsEncoder] = HevcTsEncoder,
    ) -> None:
        self.config = config
        self._bind = bind
        self._factory = encoder_factory
        self._size = _HEADER + config.width * config.height * 3
        self._shm: shared_memory.SharedMemory | None = None
        self._views: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._gens = [0] * SLOTS
        self._next = 0
        self._proc: Any | None = None
        self._frames: Any = None
        self._control: Any = None
        self._wants: Any = None
        self._lock = threading.Lock()
        self._submitted = 0
        self._lost_child = False
        self.address: tuple[str, int] | None = None

    def start(self, timeout: float = 60.0) -> None:
        """Spawn the child and wait until it serves."""
        ctx = mp.get_context("spawn")
        self._shm = shared_memory.SharedMemory(create=True, size=self._size * SLOTS)
        self._views = _slot_views(self._shm.buf, self._size, self.config.width, self.config.height)
        frames_r, frames_w = ctx.Pipe(duplex=False)
        control_parent, control_child = ctx.Pipe()
        self._wants = ctx.Value("i", 0, lock=False)
        self._proc = ctx.Process(
            target=_child,
            args=(
                self.config,
                self._bind,
                self._shm.name,
                frames_r,
                control_child,
                self._wants,
                self._factory,
                logging.getLogger().getEffectiveLevel(),
            ),
            name="video-encoder",
            daemon=True,
        )
        try:
            self._proc.start()
        except BaseException:
            self._proc = None
            self.close()
            raise
        frames_r.close()
        control_child.close()
        self._frames, self._control = frames_w, control_parent
        if not self._control.poll(timeout):
            self.close()
            raise RuntimeError(f"the video encoder process did not start within {timeout:g} s")
        reply = self._control.recv()
        if reply[0] != "ready":
            self.close()
            raise RuntimeError(f"the video encoder process failed: {reply[1]}")
        self.address = reply[1]

    def wants_frames(self) -> bool:
        """True while the child has a viewer or an RTSP push (or encodes when idle)."""
        return bool(self._wants is not None and self._wants.value)

    def submit(self, rgb: np.ndarray, capture_time: float) -> None:
        """Hand a frame to the child: one copy into shared memory and a short notice.

        Raises ValueError/TypeError for a frame of the wrong shape or type.
        """
        _check_frame(rgb, self.config.width, self.config.height)
        with self._lock:
            if self._proc is None or not self._proc.is_alive():
                if not self._lost_child and self._proc is not None:
                    self._lost_child = True
                    log.error(
                        "video: the encoder process died (exit code %s); no video",
                        self._proc.exitcode,
                    )
                return
            slot = self._next
            self._next = (slot + 1) % SLOTS
            gen, t, frame = self._views[slot]
            g = self._gens[slot] + 1
            gen[0] = g  # odd: being written
            frame[...] = rgb
            t[0] = capture_time
            g += 1
            gen[0] = g
            self._gens[slot] = g
            self._submitted += 1
            try:
                self._frames.send((slot, g))
            except OSError:
                pass

    def stats(self, timeout: float = 5.0) -> dict[str, Any]:
        """The child's encoder/server/RTSP counters (empty when it is gone)."""
        with self._lock:
            if self._control is None or self._proc is None or not self._proc.is_alive():
                return {}
            self._control.send("stats")
            if not self._control.poll(timeout):
                return {}
            return dict(self._control.recv()[1], submitted_to_process=self._submitted)

    def close(self, timeout: float = 10.0) -> None:
        """Stop the child (it closes its sockets) and free the shared memory."""
        with self._lock:
            if self._proc is not None:
                if self._proc.is_alive() and self._control is not None:
                    try:
                        self._control.send("stop")
                        self._control.poll(timeout)
                    except OSError:
                        pass
                self._proc.join(timeout)
                if self._proc.is_alive():
                    self._proc.kill()
                    self._proc.join()
                self._proc = None
            for c in (self._frames, self._control):
                if c is not None:
                    c.close()
            self._frames = self._control = None
            self._views = []
            if self._shm is not None:
                self._shm.close()
                self._shm.unlink()
                self._shm = None
