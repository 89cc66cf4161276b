"""The recorder presenter: every presented frame into a lossless video file.

One video frame per display frame, at the display rate: a frame's timestamp is
its display frame number (``pts = index − first index`` in units of one refresh
period), so a dropped frame leaves a gap of one period in the file, as it did
on the screen.  Encoding runs in a worker thread behind a bounded queue.

When the encoder cannot keep up and the queue is full, a live session's
recorder (``drop_when_behind=True``, the commander's) drops the frame from
the recording — never a flip: a stalled presentation would be a flicker phase
error the operator's EEG sees.  The drops are counted (:attr:`dropped`), said
once when they start and again at close; the frame log beside the video still
lists every presented frame.  An offline recording (``gui-record``, where the
recording is the point) blocks instead and stays complete.

Codecs: ``libx264`` (the default, compact: YUV 4:2:0 at crf 23, about 14 MB a
minute at 640x360; fitted from its pixels, the blocks flicker at the frame
log's frequencies and phases within 0.0001 Hz and 0.1 degrees,
:mod:`~telegrasp.commander.gui.videolog`), or lossless in RGB: ``libx264rgb``
with qp 0 (about 140 MB a minute at 640x360, 6 ms per 960x540 frame) or
``ffv1`` (``bgr0``; about 32 ms per 960x540 frame: too slow for a live 64 Hz
display on one thread).
The container is Matroska (``.mkv``), whose timestamps have 1 ms resolution;
the exact flip times are in the frame log beside it.
"""

from __future__ import annotations

import logging
import queue
import threading
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
from telegrasp.commander.gui.config import GuiConfig, RecorderConfig
from telegrasp.commander.gui.presenters import Presenter

log = logging.getLogger(__name__)

_CODEC = {
    "libx264": ("yuv420p", {"preset": "ultrafast"}),  # + crf
    "libx264rgb": ("rgb24", {"qp": "0", "preset": "ultrafast"}),
    "ffv1": ("bgr0", {}),
}
_STOP = object()


class RecorderPresenter(Presenter):
    """Writes presented frames to ``path``.

    Parameters
    ----------
    config : GuiConfig
        Canvas size and refresh rate.
    path : Path
        The video file (Matroska; ``.mkv`` recommended).
    recorder : RecorderConfig, optional
        Codec, threads, queue length.
    drop_when_behind : bool
        With a full queue: drop the frame from the recording (live presentation
        never waits) instead of blocking until the encoder has room.
    """

    name = "recorder"

    def __init__(self, config: GuiConfig, path: Path,
                 recorder: RecorderConfig | None = None, drop_when_behind: bool = True) -> None:
        rc = recorder or RecorderConfig()
        self.path = Path(path)
        self.rate = Fraction(config.refresh_hz).limit_denominator(1001)
        pix_fmt, options = _CODEC[rc.codec]
        if rc.codec == "libx264":
            options = {**options, "crf": str(rc.crf)}
        self._container = av.open(str(self.path), "w", format="matroska")
        self._stream = self._container.add_stream(
            rc.codec, rate=self.rate, options={**options, "threads": str(rc.threads)}
        )
        self._stream.width, self._stream.height = config.width, config.height
        self._stream.pix_fmt = pix_fmt
        self._size = (config.height, config.width)
        self._first: int | None = None
        self._last_pts = -1
        self.frames = 0
        #: Presented frames left out of the recording because the encoder was behind.
        self.dropped = 0
        self.drop_when_behind = drop_when_behind
        self._queue: queue.Queue[object] = queue.Queue(maxsize=rc.queue_frames)
        self._error: BaseException | None = None
        self._closed = False
        self._warned = False
        self._thread = threading.Thread(target=self._run, name="gui-recorder", daemon=True)
        self._thread.start()

    def present(self, frame: np.ndarray, t_flip: float, index: int) -> float:
        if self._error is not None:
            raise RuntimeError(f"recording to {self.path} failed: {self._error}") from self._error
        if frame.shape != (*self._size, 3) or frame.dtype != np.uint8:
            raise ValueError(f"frame must be {self._size + (3,)} uint8, got {frame.shape} "
                             f"{frame.dtype}")
        if self._first is None:
            self._first = index
        pts = index - self._first
        if pts <= self._last_pts:
            raise ValueError(f"frame index {index} does not increase")
        self._last_pts = pts
        if self._queue.full():
            if not self._warned:
                log.warning("recorder %s: the encoder falls behind the display rate; %s",
                            self.path, "frames are left out of the recording, the display "
                            "goes on" if self.drop_when_behind else "presentation waits for it")
                self._warned = True
            if self.drop_when_behind:
                self.dropped += 1
                return t_flip
        self._queue.put((frame, pts))
        self.frames += 1
        return t_flip

    def _run(self) -> None:
        from telegrasp.shared.priority import lower_priority

        lower_priority("gui-recorder")  # the recording can wait; the display cannot
        tb = 1 / self.rate
        try:
            while True:
                item = self._queue.get()
                if item is _STOP:
                    break
                assert isinstance(item, tuple)
                frame, pts = item
                vf = av.VideoFrame.from_ndarray(frame, format="rgb24")
                vf.pts, vf.time_base = pts, tb
                for packet in self._stream.encode(vf):
                    self._container.mux(packet)
            for packet in self._stream.encode():
                self._container.mux(packet)
        except BaseException as exc:  # reported by present()/close()
            self._error = exc
            log.error("recorder %s failed: %s", self.path, exc)
            # Keep draining so a blocked present() can return.
            while self._queue.get() is not _STOP:
                pass
        finally:
            self._container.close()

    def close(self) -> None:
        """Flush the encoder, close the file and join the worker."""
        if self._closed:
            return
        self._closed = True
        self._queue.put(_STOP)
        self._thread.join()
        if self.dropped:
            log.warning("recorder %s: %d of %d presented frames were left out (the encoder "
                        "was behind; the frame log lists them all)", self.path, self.dropped,
                        self.frames + self.dropped)
        if self._error is not None:
            raise RuntimeError(f"recording to {self.path} failed: {self._error}") from self._error
